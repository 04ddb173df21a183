"""The diffusion step as a network input (Chi et al., 2023, Sec. III-A; Vaswani et al., 2017):
the sinusoidal embedding both noise networks use, and the one coercion of a step argument to
one step per sample (a leaf: torch only).
"""

from __future__ import annotations

import math
import numbers

import torch
from torch import nn


def steps_per_sample(timestep, batch: int, device: torch.device) -> torch.Tensor:
    """A diffusion step argument as ``(B,)``: an int or float, a 0-d or ``(1,)`` tensor (one
    step for the whole batch, expanded), or a ``(B,)`` tensor (one per sample). Floats are
    allowed: continuous-time objectives (flow matching) pass real steps."""
    if isinstance(timestep, bool) or not isinstance(timestep, numbers.Real | torch.Tensor):
        raise TypeError(
            f"timestep must be a number, a 0-d or (B,) tensor, got {type(timestep).__name__}"
        )
    k = torch.as_tensor(timestep, device=device)
    if k.ndim == 0 or k.shape == (1,):
        return k.reshape(1).expand(batch)  # one step for the whole batch: () -> (B,)
    if k.shape != (batch,):
        raise ValueError(f"timestep must be 0-d, (1,) or (B,)=({batch},), got shape "
                         f"{tuple(k.shape)}")
    return k


class SinusoidalPosEmb(nn.Module):
    """The Transformer's sinusoidal position code, used here to embed the diffusion step ``k``.

    Half of the ``dim`` outputs are ``sin(k * f_i)``, half ``cos(k * f_i)``, with frequencies
    ``f_i`` spaced geometrically from 1 down to 1/10000: nearby steps get similar codes, far
    ones different codes, and the layers after it can read the step at any scale.
    """

    def __init__(self, dim: int):
        super().__init__()
        if dim < 4 or dim % 2:
            raise ValueError(f"dim must be even and >= 4 (half sin, half cos), got {dim}")
        self.dim = dim

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        """``k (B,)`` diffusion steps (any real dtype) -> ``(B, dim)`` float32 embedding."""
        half = self.dim // 2
        exponents = torch.arange(half, device=k.device, dtype=torch.float32) / (half - 1)
        freqs = torch.exp(-math.log(10000.0) * exponents)  # (half,) from 1 to 1e-4
        angles = k.float()[:, None] * freqs[None, :]  # (B,) -> (B, half)
        return torch.cat([angles.sin(), angles.cos()], dim=-1)  # (B, dim)
