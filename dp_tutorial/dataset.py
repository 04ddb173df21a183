"""Push-T demonstration data for Diffusion Policy (Chi et al., 2023, Sec. 5): zarr store,
download, sequence indexing, normalization and torch Datasets.

(Stub by the lead: helper for issue 3 owns this file and fills it in; keep these signatures.)
"""

import os
from pathlib import Path

import zarr

STORE_NAME = "pusht_cchi_v7_replay.zarr"
ENV_VAR = "DP_TUTORIAL_DATA"
REPO_DATA_DIR = Path(__file__).resolve().parent.parent / "data"


def get_data_path(path: str | os.PathLike | None = None) -> Path:
    """Return a local Push-T store: ``path``, then ``$DP_TUTORIAL_DATA``, then ``data/``."""
    for candidate in (path, os.environ.get(ENV_VAR), REPO_DATA_DIR):
        if not candidate:
            continue
        candidate = Path(candidate).expanduser()
        if candidate.name.startswith(STORE_NAME) and candidate.exists():
            return candidate
        for name in (STORE_NAME, f"{STORE_NAME}.zip"):
            if (candidate / name).exists():
                return candidate / name
    raise FileNotFoundError(f"no {STORE_NAME}[.zip] found; set {ENV_VAR}")


def open_pusht_zarr(path: str | os.PathLike) -> zarr.Group:
    """Open the store read-only, from a directory or a ``.zip``."""
    path = Path(path)
    if path.suffix == ".zip":
        return zarr.open_group(zarr.storage.ZipStore(str(path), mode="r"), mode="r")
    return zarr.open_group(str(path), mode="r")
