"""The Push-T demonstration store of Diffusion Policy (Chi et al., 2023, Sec. V): find it,
download it, open it and check it before anything learns from it (a leaf: numpy, zarr and the
``files`` leaf; gdown only when a download is needed).

The store is the zarr group ``pusht_cchi_v7_replay.zarr`` (a directory, or zipped as
``.zarr.zip``). Opening it checks what zarr would read silently as zeros or garbage: each array
present with its dtype and shape, every chunk there, a zip's CRCs, episode ends that partition
the frames; reading an array names the first non-finite value or undecodable chunk.
"""

from __future__ import annotations

import asyncio
import hashlib
import os
import zipfile
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import zarr

from dp_tutorial.files import atomic_path

STORE_NAME = "pusht_cchi_v7_replay.zarr"
ZIP_NAME = f"{STORE_NAME}.zip"
ENV_VAR = "DP_TUTORIAL_DATA"
GDRIVE_FILE_ID = "1KY1InLurpMvJDRb14L9NlXT_fEsCvVUq"  # the file the reference Colab downloads
ZIP_SHA256 = "ab34e86bb104fe7e1710eb3cce98cf85312f728cc684df6b01850ff7a8969b21"
# Each array: (dtype kind "i" or "f", shape after the frame axis with None for any size, meaning)
LAYOUT = {
    "meta/episode_ends": ("i", (), "int (E): exclusive end frame of each episode"),
    "data/state": ("f", (5,), "float32 (N, 5): agent x, y, block x, y, block angle (pixels, "
                   "radians)"),
    "data/action": ("f", (2,), "float32 (N, 2): commanded agent target x, y (pixels)"),
    "data/img": ("f", (None, None, 3), "float32 (N, 96, 96, 3): RGB frames, 0..255"),
    "data/keypoint": ("f", (9, 2), "float32 (N, 9, 2): block keypoints (pixels)"),
}
LAYOUT_TEXT = "\n".join(f"  {key:18s} {what}" for key, (_, _, what) in LAYOUT.items())

_checkout = Path(__file__).resolve().parent.parent
# Downloads land in the checkout's data/ (git-ignored); an installed copy uses ./data instead.
DEFAULT_DATA_DIR = _checkout / "data" if (_checkout / "pyproject.toml").exists() else Path("data")

Downloader = Callable[[str, Path], None]  # (Google Drive file id, destination file) -> None


# ---------------------------------------------------------------- getting the data


def sha256_of(path: str | os.PathLike) -> str:
    """Hex sha256 of a file, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def gdown_download(file_id: str, destination: Path) -> None:
    """The default downloader: gdown with its progress bar (imported only when needed)."""
    try:
        import gdown
    except ImportError as error:
        raise ImportError("downloading Push-T needs gdown: pip install gdown") from error
    try:
        fetched = gdown.download(id=file_id, output=str(destination), quiet=False)
    except Exception as error:  # requests' network errors, Drive's quota page, ...
        raise ConnectionError(f"gdown failed: {type(error).__name__}: {error}") from error
    if fetched is None or not Path(destination).is_file():
        raise ConnectionError(f"gdown could not fetch Google Drive file {file_id}")


def download_pusht(data_dir: str | os.PathLike = DEFAULT_DATA_DIR,
                   downloader: Downloader | None = None, file_id: str = GDRIVE_FILE_ID,
                   sha256: str = ZIP_SHA256) -> Path:
    """Download the store zip into ``data_dir``, check its sha256, and only then move it in
    place: an interrupted or corrupt download never leaves a ``.zarr.zip`` a later run loads."""
    data_dir = Path(data_dir)
    with atomic_path(data_dir / ZIP_NAME) as partial:
        try:
            (downloader or gdown_download)(file_id, partial)
        except OSError as error:  # ConnectionError included: say what to do instead
            raise ConnectionError(f"could not download Push-T ({error}). Offline? Put {ZIP_NAME} "
                                  f"(sha256 {sha256}) in {data_dir.resolve()}, or point "
                                  f"${ENV_VAR} at a folder holding it.") from error
        if (got := sha256_of(partial)) != sha256:
            raise ValueError(f"downloaded {ZIP_NAME} has sha256 {got}, expected {sha256}; nothing "
                             f"was kept. Retry, or put a good copy in {data_dir.resolve()}.")
    return data_dir / ZIP_NAME


def _store_in(candidate: Path) -> Path | None:
    """The store at ``candidate`` (a zip, a zarr directory, or a folder holding one), or None."""
    is_zarr_dir = (candidate / ".zgroup").is_file() or (candidate / "zarr.json").is_file()
    if candidate.is_file() or is_zarr_dir:
        return candidate
    # Prefer the unpacked directory: no zip to inflate.
    return next((candidate / n for n in (STORE_NAME, ZIP_NAME) if (candidate / n).exists()), None)


def get_data_path(path: str | os.PathLike | None = None, download: bool = True,
                  downloader: Downloader | None = None) -> Path:
    """Return a local Push-T store: ``path``, then ``$DP_TUTORIAL_DATA``, then ``data/``.

    Each may name the store itself or a folder holding it. A place you named that holds no store
    is an error, not a silent download. With nothing found, the zip is downloaded into ``data/``
    (``download=False`` raises instead); ``downloader`` replaces gdown, e.g. in tests.
    """
    for source, value in (("path", path), (f"${ENV_VAR}", os.environ.get(ENV_VAR))):
        if value is None:
            continue
        if str(value) == "":
            raise FileNotFoundError(f"{source} is empty; expected a Push-T store or its folder")
        if (found := _store_in(Path(value).expanduser())) is None:
            raise FileNotFoundError(f"{source}={str(value)!r} is neither a zarr store nor a "
                                    f"folder holding {STORE_NAME} or {ZIP_NAME}")
        return found
    if (found := _store_in(DEFAULT_DATA_DIR)) is not None:
        return found
    if not download:
        raise FileNotFoundError(f"no Push-T store in {DEFAULT_DATA_DIR.resolve()} and "
                                f"download=False: put {ZIP_NAME} there, or set ${ENV_VAR} to a "
                                "folder holding it")
    return download_pusht(DEFAULT_DATA_DIR, downloader=downloader)


# ---------------------------------------------------------------- reading arrays


def _cancel_pending_reads() -> None:
    """Cancel the reads a failed one leaves pending on zarr 3's event loop (else asyncio prints
    a page of "Task was destroyed but it is pending!" at exit). A private zarr API."""
    try:
        from zarr.core.sync import _get_loop
        loop = _get_loop()
    except Exception:  # another zarr: nothing to clean
        return

    async def cancel_others():
        tasks = [task for task in asyncio.all_tasks() if task is not asyncio.current_task()]
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)  # let each finish cancelling

    asyncio.run_coroutine_threadsafe(cancel_others(), loop).result(timeout=10)


def read_array(array: zarr.Array, where: str, selection=slice(None),
               finite: bool = False) -> np.ndarray:
    """``array[selection]`` as numpy, with a one-line error naming a chunk that cannot decode
    and, with ``finite``, the first NaN or infinity (by frame)."""
    name = array.name.lstrip("/")
    try:
        values = np.asarray(array[selection])
    except Exception as error:  # blosc/zstd errors on garbage bytes, truncated chunks, ...
        _cancel_pending_reads()
        detail = str(error).splitlines()[0] if str(error) else "no details"
        raise ValueError(f"{where}: cannot read {name} ({type(error).__name__}: {detail}); the "
                         "store is damaged, download it again") from None
    if finite and not np.isfinite(values).all():
        bad = np.argwhere(~np.isfinite(values))[0]
        start = selection.start or 0 if isinstance(selection, slice) else 0
        raise ValueError(f"{where}: {name} holds {values[tuple(bad)]} at frame "
                         f"{start + int(bad[0])}; a policy cannot learn from non-finite values")
    return values


# ---------------------------------------------------------------- opening the store


def check_layout(root: zarr.Group, where: str = "store") -> zarr.Group:
    """Raise ValueError naming every array missing from ``root``, then any of the wrong dtype or
    shape, any incomplete one, or episode ends that do not partition the frames; return it."""
    missing = [key for key in LAYOUT if key not in root]
    if missing:
        raise ValueError(f"{where} lacks {', '.join(missing)}; a Push-T store holds:\n"
                         f"{LAYOUT_TEXT}")
    wrong = []
    for key, (kind, tail, _) in LAYOUT.items():
        array = root[key]
        shape_ok = len(array.shape) == 1 + len(tail) and all(
            want in (None, got) for want, got in zip(tail, array.shape[1:], strict=True))
        if array.dtype.kind not in ("iu" if kind == "i" else "f") or not shape_ok:
            wrong.append(f"{key} is {array.dtype} {tuple(array.shape)}")
    if wrong:
        raise ValueError(f"{where}: {'; '.join(wrong)}; a Push-T store holds:\n{LAYOUT_TEXT}")
    check_complete(root, where, keys=("meta/episode_ends",))  # it would read as zeros below
    ends = read_array(root["meta/episode_ends"], where).astype(np.int64)
    if len(ends) == 0 or ends[0] <= 0 or (np.diff(ends) <= 0).any():
        raise ValueError(f"{where}: meta/episode_ends must increase strictly from > 0 (one end "
                         f"per episode), got {ends[:10].tolist()}{'...' if len(ends) > 10 else ''}")
    rows = {key: root[key].shape[0] for key in LAYOUT if key.startswith("data/")}
    if any(n != ends[-1] for n in rows.values()):
        raise ValueError(f"{where}: the last episode ends at frame {ends[-1]}, but rows are {rows}")
    return check_complete(root, where)


def check_complete(root: zarr.Group, where: str = "store",
                   keys: Sequence[str] = tuple(LAYOUT)) -> zarr.Group:
    """Raise ValueError naming every array with missing chunks (zarr would read them as zeros,
    silently); return ``root``. Only arrays a policy learns from: their chunks are never all
    zero in real data (zarr 3 may skip writing an all-zero chunk, as for ``n_contacts``)."""
    incomplete = []
    for key in keys:
        array = root[key]
        if missing := array.nchunks - array.nchunks_initialized:
            incomplete.append(f"{key} lacks {missing} of its {array.nchunks} chunks")
    if incomplete:
        raise ValueError(f"{where} is incomplete: {'; '.join(incomplete)} (zarr would read them "
                         "as zeros). Restore the files or download the store again")
    return root


def open_pusht_zarr(path: str | os.PathLike) -> zarr.Group:
    """Open a Push-T store read-only, a directory or a ``.zip`` (zarr 2 or 3 format), and check
    it (``check_layout``; for a zip, every member's CRC too)."""
    path = Path(path).expanduser()
    if not path.exists():
        raise FileNotFoundError(f"no Push-T store at {path}; expected a directory {STORE_NAME}/ "
                                f"or a file {ZIP_NAME} (see get_data_path) holding:\n{LAYOUT_TEXT}")
    if path.is_file():  # a zip's own CRC per member: cheap, and it catches flipped bits
        try:
            with zipfile.ZipFile(path) as archive:
                bad = archive.testzip()
        except (zipfile.BadZipFile, OSError, EOFError) as error:
            raise ValueError(f"{path} is not a zarr store: not a readable zip ({error}); download "
                             f"it, or point at the {STORE_NAME} directory") from None
        if bad is not None:
            raise ValueError(f"{path} is damaged: its member {bad!r} fails its CRC check; "
                             "download it again")
    try:  # zarr 3 opens a zip only through a ZipStore
        store = zarr.storage.ZipStore(str(path), mode="r") if path.is_file() else str(path)
        root = zarr.open_group(store, mode="r")
    except Exception as error:  # zipfile.BadZipFile, GroupNotFoundError, bad metadata, ...
        raise ValueError(f"{path} is not a zarr store ({type(error).__name__}: {error}); "
                         f"expected a zarr directory or zip holding:\n{LAYOUT_TEXT}") from None
    return check_layout(root, where=str(path))
