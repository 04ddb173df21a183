"""Min-max normalization of Diffusion Policy's inputs and outputs to [-1, 1] (Chi et al., 2023,
App. A; the range that DDPM's ``clip_sample`` assumes): statistics, normalize, unnormalize.

A leaf (numpy and torch only), shared by the datasets, the policy and the notebooks. Statistics
are a dict ``{name: {"min": (D,), "max": (D,)}}`` of float32 arrays, one entry per normalized
quantity (``"obs"`` or ``"agent_pos"``, and ``"action"``).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

MIN_MAX = ("min", "max")  # the keys of one quantity's statistics


def as_numpy(value, dtype=None) -> np.ndarray:
    """A numpy array of ``value`` (array, list or tensor on any device)."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return np.asarray(value, dtype=dtype)


def get_data_stats(data: np.ndarray | torch.Tensor) -> dict[str, np.ndarray]:
    """Per-dimension min and max of ``(..., D)`` data, as plain float32 arrays ``(D,)``."""
    data = as_numpy(data)
    if data.ndim == 0 or data.size == 0:
        raise ValueError(f"need a non-empty array (..., D) for statistics, got shape {data.shape}")
    flat = data.reshape(-1, data.shape[-1])  # (frames, D)
    return {"min": flat.min(axis=0).astype(np.float32), "max": flat.max(axis=0).astype(np.float32)}


def check_stats(stats: Mapping, widths: Mapping[str, int]) -> dict[str, dict[str, np.ndarray]]:
    """``stats`` as float32 arrays, checked: every name of ``widths`` present with a finite
    ``min`` and ``max`` of that width. Raises ValueError naming what is wrong."""
    out = {}
    for name, width in widths.items():
        pair = stats.get(name) if isinstance(stats, Mapping) else None
        if not isinstance(pair, Mapping) or set(MIN_MAX) - set(pair):
            got = sorted(stats) if isinstance(stats, Mapping) else stats
            raise ValueError(f"statistics lack {name!r} with 'min' and 'max'; expected "
                             f"{list(widths)}, got {got!r}")
        arrays = {k: as_numpy(pair[k], np.float32).reshape(-1) for k in MIN_MAX}
        for k, a in arrays.items():
            if a.shape != (width,) or not np.isfinite(a).all():
                raise ValueError(f"statistics {name}[{k!r}] must be {width} finite numbers, got "
                                 f"{a.tolist()}")
        out[name] = arrays
    return out


def _low_and_range(stats: Mapping, like: np.ndarray | torch.Tensor):
    """``(like, low, range)``: ``like`` as numpy unless it is a tensor, and the stats in its array
    type, dtype and device.

    A constant dimension (max == min == v) is taken as the range [v - 1, v + 1]: no division
    by zero, it maps to 0, and any value maps back exactly.
    """
    if isinstance(like, torch.Tensor):
        dtype = like.dtype if like.is_floating_point() else torch.float32
        lo, hi = (torch.as_tensor(stats[k], dtype=dtype, device=like.device) for k in MIN_MAX)
        where = torch.where
    else:
        like = np.asarray(like)
        dtype = like.dtype if np.issubdtype(like.dtype, np.floating) else np.float32
        lo, hi = (as_numpy(stats[k], dtype) for k in MIN_MAX)
        where = np.where
    constant = hi <= lo
    return like, where(constant, lo - 1, lo), where(constant, 2, hi - lo)


def normalize_data(x: np.ndarray | torch.Tensor, stats: Mapping) -> np.ndarray | torch.Tensor:
    """Min-max to [-1, 1] per last dimension; numpy in, numpy out; tensor in, tensor out.

    Written as ``(x - min) / (max - min)`` so that data inside [min, max] lands inside
    [-1, 1] exactly, float rounding included.
    """
    x, lo, span = _low_and_range(stats, x)
    return (x - lo) / span * 2 - 1


def unnormalize_data(x: np.ndarray | torch.Tensor, stats: Mapping) -> np.ndarray | torch.Tensor:
    """Inverse of ``normalize_data``: [-1, 1] back to data units."""
    x, lo, span = _low_and_range(stats, x)
    return (x + 1) / 2 * span + lo
