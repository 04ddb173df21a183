"""Files that must not be lost or misread: atomic writes, marked temporary files and safe
checkpoint reading (a leaf: imports only torch and the standard library).

Each write goes to a temporary file beside its target, is flushed to disk and only then renamed
over it (atomic within one folder): a crash, a Ctrl-C or a full disk never leaves a half-written
file. The temporary name carries this project's mark and the target's name
(``.last.pt.<random>.dp-tmp.pt``), so a later run removes only its own leftovers. Checkpoints
load with ``weights_only=True`` (running no code from the file); a broken one gets a one-line
error naming the file and the problem.
"""

from __future__ import annotations

import contextlib
import fnmatch
import hashlib
import json
import os
import re
import secrets
import zipfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import IO, Any

import torch

TEMP_MARK = ".dp-tmp"
_TEMP_NAME = re.compile(r"^\.(?P<target>.+)\.[0-9a-f]{12}" + re.escape(TEMP_MARK) + r"(\.[^.]*)?$")


def _umask() -> int:
    """The process's umask: read from /proc on Linux, else set and restored (the portable way)."""
    try:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1], 8) for line in f if line.startswith("Umask:"))
    except (OSError, StopIteration, ValueError):
        mask = os.umask(0)
        os.umask(mask)
        return mask


def temp_path_for(path: str | os.PathLike) -> Path:
    """A fresh temporary name beside ``path`` that carries the mark and the target's name, and
    keeps its extension (writers such as FFmpeg pick the format from it)."""
    path = Path(path)
    return path.with_name(f".{path.name}.{secrets.token_hex(6)}{TEMP_MARK}{path.suffix}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` for a writer to fill, synced and renamed over
    ``path`` when the block ends without an error; on any failure it is removed instead."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path_for(path)
    try:
        yield tmp
        with open(tmp, "rb+") as f:  # the writer may have closed it without syncing
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # a temp file's 0600 is not the result's
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)  # after a failure; a no-op after the rename


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], None]) -> Path:
    """Call ``write(f)`` on a temporary binary file beside ``path``, then move it into place."""
    with atomic_path(path) as tmp, open(tmp, "xb") as f:
        write(f)
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write(path, lambda f: f.write(text.encode("utf-8")))


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=2) + "\n")


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` that never leaves a half-written file."""
    return atomic_write(path, lambda f: torch.save(obj, f))


def remove_own_temps(folder: str | os.PathLike, targets: Iterable[str]) -> list[Path]:
    """Delete and return the temporary files a killed writer left in ``folder`` for ``targets``
    (names or globs such as ``episode_*.mp4``); anything else stays. Call it only while no
    other process writes there (the run folder's lock sees to that)."""
    folder, patterns = Path(folder), list(targets)
    removed = [path for path in (folder.glob(f".*{TEMP_MARK}*") if folder.is_dir() else [])
               if (match := _TEMP_NAME.match(path.name)) and path.is_file()
               and any(fnmatch.fnmatchcase(match["target"], pattern) for pattern in patterns)]
    for path in removed:
        path.unlink(missing_ok=True)
    return removed


def sha256_of(path: str | os.PathLike) -> str:
    """Hex sha256 of a file, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


class CorruptFileError(ValueError):
    """A file exists but cannot be read as what it should be; the message is one line."""


def check_map_location(map_location) -> None:
    """Raise a one-line ValueError unless ``map_location`` (a device name or torch.device) is a
    device this machine has: torch would fail mid-load, as if the file were unreadable. Dicts
    and functions (torch's other forms) are left to torch."""
    if not isinstance(map_location, str | torch.device):
        return
    try:
        device = torch.device(map_location)
    except (RuntimeError, TypeError, ValueError):
        raise ValueError(f"map_location={map_location!r}: expected a device such as 'cpu', "
                         "'cuda' or 'cuda:1'") from None
    mps = getattr(torch.backends, "mps", None)
    count = {"cuda": torch.cuda.device_count() if torch.cuda.is_available() else 0,
             "mps": int(mps is not None and mps.is_available())}.get(device.type)
    if count == 0:
        raise ValueError(f"map_location={map_location!r}: {device.type.upper()} is not available "
                         "on this machine; load with map_location='cpu'")
    if count is not None and (device.index or 0) >= count:
        raise ValueError(f"map_location={map_location!r}: this machine has {count} "
                         f"{device.type.upper()} device(s), {device.type}:0 to "
                         f"{device.type}:{count - 1}")


def _describe_unreadable(path: Path, error: Exception) -> str:
    """Why ``torch.load`` failed, in words: never torch's own advice to load unsafely."""
    if (size := path.stat().st_size) == 0:
        return "it is empty (0 bytes)"
    if isinstance(error, MemoryError | torch.cuda.OutOfMemoryError):
        return f"its {size:,} bytes do not fit in the memory left"
    with open(path, "rb") as f:
        head = f.read(8)
    if head.startswith(b"PK"):
        try:
            with zipfile.ZipFile(path) as archive:
                bad = archive.testzip()
        except (zipfile.BadZipFile, OSError, EOFError):
            return f"it is a truncated or damaged torch archive ({size:,} bytes)"
        if bad is not None:
            return f"its archive member {bad!r} is damaged (a bad CRC)"
        if isinstance(error, torch.serialization.pickle.UnpicklingError):
            return ("it holds Python objects that safe loading (weights_only=True) refuses to "
                    "run; it was not written by this project")
        # The first sentence of torch's words, without its C++ source location.
        detail = re.sub(r"^\[enforce fail at [^\]]*\]\W*", "", str(error).strip())
        detail = detail.splitlines()[0].split(". ")[0][:120] if detail else ""
        keep = detail and "weights_only" not in detail  # torch's advice to load unsafely: drop it
        return f"torch cannot read it ({type(error).__name__}{': ' + detail if keep else ''})"
    if head[:1] == b"\x80":  # a bare pickle (torch's legacy format or plain pickle)
        return ("it is a plain pickle, not a torch archive; safe loading refuses it (it could "
                "run code)")
    if all(32 <= b < 127 or b in (9, 10, 13) for b in head):
        return f"it is a text file (starts with {head.decode('ascii', 'replace')!r})"
    return f"it is not a torch checkpoint (starts with bytes {head!r})"


def safe_torch_load(path: str | os.PathLike, map_location="cpu", what: str = "checkpoint"):
    """``torch.load(path, weights_only=True)`` with one-line errors: ``FileNotFoundError`` when
    there is no file, :class:`CorruptFileError` when it cannot be read safely."""
    path = Path(path)
    if not path.is_file():
        kind = "a folder, not a file" if path.is_dir() else "nothing there"
        raise FileNotFoundError(f"no {what} at {path} ({kind})")
    try:
        check_map_location(map_location)
    except ValueError as error:
        raise ValueError(f"cannot load {what} {path}: {error}") from None
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # every torch/zip/pickle failure: say what is wrong, in one line
        try:
            reason = _describe_unreadable(path, error)
        except OSError as unreadable:  # no permission, or it vanished: say that instead
            reason = unreadable.strerror or str(unreadable)
        raise CorruptFileError(f"cannot read {what} {path}: {reason}") from None
