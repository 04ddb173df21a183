"""The reference Diffusion Policy Colab's published weights (Chi et al., 2023): download them and
load them into this project's ``DiffusionPolicy``.

The Colab released two 100-epoch checkpoints on Google Drive: a state policy (the bare UNet's
state dict) and an image policy (``vision_encoder.*`` and ``noise_pred_net.*``). Their names and
shapes match ``unet.py`` and ``vision.py`` exactly, so loading is a renaming. The files hold
weights only: the normalization statistics come from the dataset, as in the Colab (read only
by ``trained_policy``, which imports the dataset when it needs it).
"""

from __future__ import annotations

import os
from pathlib import Path

from dp_tutorial.files import atomic_path, safe_torch_load
from dp_tutorial.policy import DiffusionPolicy, PolicyConfig

COLAB_WEIGHTS = {
    # obs_type: (file name, Google Drive id)
    "image": ("pusht_vision_100ep.ckpt", "1XKpfNSlwYMGaF5CncoFaLKCDTWoLAHf1"),
    "state": ("pusht_state_100ep.ckpt", "1mHDr_DEZSdiGo9yecL50BBQYzR8Fjhl_"),
}


def colab_state_dict_to_policy(state_dict: dict, obs_type: str) -> dict:
    """Rename a Colab state dict to this policy's parameter names.

    image: ``vision_encoder.*`` -> ``obs_encoder.backbone.*``, ``noise_pred_net.*`` unchanged;
    state: the bare UNet dict -> ``noise_pred_net.*``.
    """
    if obs_type == "state":
        return {f"noise_pred_net.{k}": v for k, v in state_dict.items()}
    renamed = {}
    for key, value in state_dict.items():
        if key.startswith("vision_encoder."):
            renamed["obs_encoder.backbone." + key[len("vision_encoder."):]] = value
        elif key.startswith("noise_pred_net."):
            renamed[key] = value
        else:
            raise ValueError(
                f"unexpected key {key!r} in a Colab image checkpoint; expected 'vision_encoder.*' "
                "or 'noise_pred_net.*'"
            )
    return renamed


def download_colab_weights(obs_type: str, folder: str | os.PathLike = "data") -> Path:
    """Fetch the Colab's ``.ckpt`` for ``obs_type`` into ``folder`` with gdown (atomic: a failed
    or interrupted download leaves nothing under the final name)."""
    if obs_type not in COLAB_WEIGHTS:
        raise ValueError(f"obs_type={obs_type!r}; the Colab published {sorted(COLAB_WEIGHTS)}")
    name, file_id = COLAB_WEIGHTS[obs_type]
    target = Path(folder) / name
    if target.is_file():
        return target
    from dp_tutorial.store import gdown_download  # the one downloader (zarr only when used)

    try:
        with atomic_path(target) as partial:  # a failed or interrupted download keeps nothing
            gdown_download(file_id, partial)
    except (ConnectionError, ImportError) as error:  # offline, Drive's quota page: what to do
        raise ConnectionError(
            f"could not download the Colab's {name} (Google Drive id {file_id}): "
            f"{str(error).splitlines()[0] if str(error) else type(error).__name__}. "
            f"Offline? Put the file at {target} by hand."
        ) from None
    return target


def load_colab_policy(
    obs_type: str,
    stats: dict,
    path: str | os.PathLike | None = None,
    download_dir: str | os.PathLike = "data",
) -> DiffusionPolicy:
    """A DiffusionPolicy holding the Colab's published weights (downloaded when ``path`` is None).

    ``stats`` must come from the full dataset, as the Colab computed them
    (``PushTImageDataset(...).stats`` / ``PushTStateDataset(..., obs_type="state").stats``).
    """
    if obs_type not in COLAB_WEIGHTS:
        raise ValueError(f"obs_type={obs_type!r}; the Colab published {sorted(COLAB_WEIGHTS)}")
    if path is None:
        path = download_colab_weights(obs_type, download_dir)
    state_dict = safe_torch_load(path, what="Colab checkpoint")
    config = PolicyConfig(obs_type=obs_type, num_inference_steps=10)
    policy = DiffusionPolicy(config, stats)
    policy.load_state_dict(colab_state_dict_to_policy(state_dict, obs_type), strict=True)
    return policy.eval()


def trained_policy(checkpoints=("runs/cpu/last.pt",), colab: bool = True,
                   fallbacks=("runs/notebook_05/last.pt",), data=None,
                   download_dir: str | os.PathLike = "data") -> tuple[DiffusionPolicy, str]:
    """The best trained policy at hand and a line saying which it is: the first of
    ``checkpoints`` that exists, else the Colab's published state policy (downloaded once; needs
    the internet and the dataset for its statistics), else the first of ``fallbacks``.

    Raises FileNotFoundError naming everything it tried.
    """
    for path in map(Path, checkpoints):
        if path.is_file():
            return DiffusionPolicy.load(path), f"your checkpoint {path}"
    tried = [f"no {p}" for p in checkpoints]
    if colab:
        try:
            from dp_tutorial.dataset import PushTStateDataset
            from dp_tutorial.store import get_data_path

            weights = download_colab_weights("state", download_dir)
            stats = PushTStateDataset(get_data_path(data), obs_type="state").stats
            policy = load_colab_policy("state", stats, path=weights)
            return policy, f"the Colab's published state policy ({weights})"
        except (OSError, ValueError) as error:
            tried.append(f"the Colab's weights: {error}")
    for path in map(Path, fallbacks):
        if path.is_file():
            return DiffusionPolicy.load(path), f"the short run {path} (only a few epochs)"
    tried += [f"no {p}" for p in fallbacks]
    raise FileNotFoundError("no trained policy found: " + "; ".join(tried) + ". Train one: "
                            "python -m dp_tutorial.train --preset cpu --obs keypoints --out "
                            "runs/cpu")
