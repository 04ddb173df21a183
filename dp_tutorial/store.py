"""The Push-T demonstration store of Diffusion Policy (Chi et al., 2023, Sec. V): find it,
download it, open it and check it before anything learns from it (a leaf: numpy, zarr and the
``files`` leaf; gdown only when a download is needed).

The store is the zarr group ``pusht_cchi_v7_replay.zarr`` (a directory, or zipped as
``.zarr.zip``). Opening it checks what zarr would read silently as zeros or garbage: each array
present with its dtype and shape, every chunk there, a zip's CRCs, episode ends that partition
the frames; reading an array names the first non-finite value or undecodable chunk.

``python -m dp_tutorial.store [--data PATH] [--check-only]`` fetches the store once, ahead of
training, saying where it goes, and checks it (the zip's sha256, then opening it).
"""

from __future__ import annotations

import argparse
import asyncio
import glob
import os
import sys
import zipfile
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import zarr

from dp_tutorial.files import atomic_path, sha256_of

STORE_NAME = "pusht_cchi_v7_replay.zarr"
ZIP_NAME = f"{STORE_NAME}.zip"
ENV_VAR = "DP_TUTORIAL_DATA"
GDRIVE_FILE_ID = "1KY1InLurpMvJDRb14L9NlXT_fEsCvVUq"  # the file the reference Colab downloads
ZIP_SHA256 = "ab34e86bb104fe7e1710eb3cce98cf85312f728cc684df6b01850ff7a8969b21"
ZIP_BYTES = 31_146_151  # that file's size, measured: announced before a download starts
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
Say = Callable[[str], None]  # where a progress line goes (where None is allowed, it silences)


def say_to_stderr(line: str) -> None:
    """The default ``say``: stderr (looked up at each call, so pytest's capsys sees it)."""
    print(line, file=sys.stderr, flush=True)


def _first_line(error: BaseException) -> str:
    return (str(error).splitlines() or [type(error).__name__])[0]


# ---------------------------------------------------------------- getting the data


def gdown_download(file_id: str, destination: Path) -> None:
    """The default downloader: gdown with its progress bar (imported only when needed)."""
    try:
        import gdown
    except ImportError as error:
        raise ImportError("downloading Push-T needs gdown: pip install gdown") from error
    try:
        fetched = gdown.download(id=file_id, output=str(destination), quiet=False)
    except Exception as error:  # requests' network errors, Drive's quota page, ...
        raise ConnectionError(f"gdown failed: {type(error).__name__}: {_first_line(error)}"
                              ) from error
    finally:  # gdown keeps a failed transfer's bytes for a resume we never ask for
        destination = Path(destination)
        for part in destination.parent.glob(f"{glob.escape(destination.name)}*.gdown.part"):
            part.unlink(missing_ok=True)
    if fetched is None or not Path(destination).is_file():
        raise ConnectionError(f"gdown could not fetch Google Drive file {file_id}")


def download_pusht(data_dir: str | os.PathLike = DEFAULT_DATA_DIR,
                   downloader: Downloader | None = None, file_id: str = GDRIVE_FILE_ID,
                   sha256: str = ZIP_SHA256, say: Say | None = say_to_stderr) -> Path:
    """Download the store zip into ``data_dir``, check its sha256, and only then move it in
    place: an interrupted or corrupt download never leaves a ``.zarr.zip`` a later run loads.
    First ``say`` one line of what, how big and where (stderr; ``None`` says nothing), so a
    first training's pause has a reason."""
    data_dir = Path(data_dir)
    if say is not None:
        say(f"downloading the Push-T demonstrations ({ZIP_BYTES / 1e6:.1f} MB, the Google Drive "
            f"file the Diffusion Policy Colab uses) to {(data_dir / ZIP_NAME).resolve()}; "
            "later runs find it there")
    with atomic_path(data_dir / ZIP_NAME) as partial:
        try:
            (downloader or gdown_download)(file_id, partial)
        except OSError as error:  # ConnectionError included: say what to do instead
            # What to do first: the network's own words are long and come last.
            raise ConnectionError(f"could not download Push-T. Offline? Put {ZIP_NAME} "
                                  f"({ZIP_BYTES:,} bytes, sha256 {sha256}) in "
                                  f"{data_dir.resolve()}, or point ${ENV_VAR} at a folder "
                                  f"holding it. ({_first_line(error)})") from error
        if (got := sha256_of(partial)) != sha256:
            raise ValueError(f"downloaded {ZIP_NAME} has sha256 {got} ({partial.stat().st_size:,} "
                             f"bytes), expected {sha256}; nothing was kept. Retry, or put a good "
                             f"copy in {data_dir.resolve()}.")
    return data_dir / ZIP_NAME


def _store_in(candidate: Path) -> Path | None:
    """The store at ``candidate`` (a zip, a zarr directory, or a folder holding one), or None."""
    is_zarr_dir = (candidate / ".zgroup").is_file() or (candidate / "zarr.json").is_file()
    if candidate.is_file() or is_zarr_dir:
        return candidate
    # Prefer the unpacked directory: no zip to inflate.
    return next((candidate / n for n in (STORE_NAME, ZIP_NAME) if (candidate / n).exists()), None)


def _named_place(path: str | os.PathLike | None, label: str = "path") -> tuple[str, Path] | None:
    """The first place named, ``path`` then ``$DP_TUTORIAL_DATA``, as (who named it, place)."""
    for source, value in ((label, path), (f"${ENV_VAR}", os.environ.get(ENV_VAR))):
        if value is None:
            continue
        if str(value) == "":
            raise FileNotFoundError(f"{source} is empty; expected a Push-T store or its folder")
        return source, Path(value).expanduser()
    return None


def get_data_path(path: str | os.PathLike | None = None, download: bool = True,
                  downloader: Downloader | None = None, say: Say | None = say_to_stderr) -> Path:
    """Return a local Push-T store: ``path``, then ``$DP_TUTORIAL_DATA``, then ``data/``.

    Each may name the store itself or a folder holding it. A place you named that holds no store
    is an error, not a silent download. With nothing found, the zip is downloaded into ``data/``
    (``download=False`` raises instead), announced through ``say``; ``downloader`` replaces
    gdown, e.g. in tests.
    """
    if (named := _named_place(path)) is not None:
        source, place = named
        if (found := _store_in(place)) is None:
            raise FileNotFoundError(f"{source}={str(place)!r} is neither a zarr store nor a "
                                    f"folder holding {STORE_NAME} or {ZIP_NAME}")
        return found
    if (found := _store_in(DEFAULT_DATA_DIR)) is not None:
        return found
    if not download:
        raise FileNotFoundError(f"no Push-T store in {DEFAULT_DATA_DIR.resolve()} and "
                                f"download=False: put {ZIP_NAME} there, or set ${ENV_VAR} to a "
                                "folder holding it")
    return download_pusht(DEFAULT_DATA_DIR, downloader=downloader, say=say)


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


# ---------------------------------------------------------------- the command


def locate(data: str | os.PathLike | None = None) -> tuple[str, Path, Path | None]:
    """Where the command looks, ``data`` then ``$DP_TUTORIAL_DATA`` then ``data/``, as (who
    named it, the place, the store found there or None). With none found, the place is the
    folder to download into, so a named place that holds no store is filled, not refused."""
    source, place = _named_place(data, "--data") or ("data/", DEFAULT_DATA_DIR)
    found = _store_in(place)
    if found is None and place.name.endswith((".zip", ".zarr")):  # a store's name, not a folder's
        what = "is not a zarr store" if place.exists() else "does not exist"
        raise FileNotFoundError(f"{source}={str(place)!r} {what}; expected a Push-T store or a "
                                f"folder to download {ZIP_NAME} into")
    return source, place, found


def check_store(path: Path, say: Say = print) -> zarr.Group:
    """Check a found store as the command does: a zip against the published sha256 (one placed
    by hand is checked like a download), then every store by opening it."""
    if path.is_file():
        if (got := sha256_of(path)) != ZIP_SHA256:
            raise ValueError(f"{path.resolve()} has sha256 {got} ({path.stat().st_size:,} bytes), "
                             f"expected {ZIP_SHA256} ({ZIP_BYTES:,} bytes): it is not the "
                             f"published {ZIP_NAME}; delete it and run this again, or replace "
                             "it with a good copy")
        say(f"sha256 {got} matches the published zip")
    else:
        say("a directory store has no published sha256: checking it by opening it")
    root = open_pusht_zarr(path)
    ends = read_array(root["meta/episode_ends"], str(path))
    say(f"ok: {path.resolve()}: {len(ends)} episodes, {int(ends[-1]):,} frames")
    return root


def fetch_and_check(data: str | os.PathLike | None = None, check_only: bool = False,
                    downloader: Downloader | None = None, say: Say = print) -> Path:
    """The command's work: check the store found, else say where it will go and download it
    (unless ``check_only``), then check it. Returns the store's path."""
    source, place, found = locate(data)
    if found is not None:
        say(f"found a Push-T store at {found.resolve()} ({source}): checking it, not downloading")
    else:
        say(f"no Push-T store in {place.resolve()} ({source}); it goes to "
            f"{place.resolve() / ZIP_NAME}: {ZIP_BYTES:,} bytes, sha256 {ZIP_SHA256}")
        if check_only:
            raise FileNotFoundError(f"--check-only: nothing downloaded. Put {ZIP_NAME} "
                                    f"({ZIP_BYTES:,} bytes, sha256 {ZIP_SHA256}) in "
                                    f"{place.resolve()}, or point ${ENV_VAR} at a folder "
                                    "holding it")
        found = download_pusht(place, downloader=downloader, say=say)
    check_store(found, say)
    return found


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m dp_tutorial.store",
        description=f"Fetch the Push-T demonstrations ({ZIP_NAME}, {ZIP_BYTES / 1e6:.1f} MB) "
                    "once, ahead of training, and check them: the zip's sha256, then every "
                    "array, chunk and episode. A store already found is checked, not fetched "
                    "again.")
    parser.add_argument("--data", metavar="PATH",
                        help="the store, or the folder to look in and download into (default: "
                             f"${ENV_VAR}, then {DEFAULT_DATA_DIR})")
    parser.add_argument("--check-only", action="store_true",
                        help="never download: check the store found, or say where to put one")
    return parser


def main(argv: Sequence[str] | None = None, downloader: Downloader | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        # Flushed: gdown's bar goes to stderr, and a log of both must keep their order.
        fetch_and_check(args.data, args.check_only, downloader,
                        say=lambda line: print(line, flush=True))
    except KeyboardInterrupt:
        print("\ninterrupted: a partial download is never kept", file=sys.stderr)
        return 130
    except (OSError, ValueError, ImportError) as error:  # each says what to do, in its message
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
