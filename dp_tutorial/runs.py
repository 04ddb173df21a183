"""Run folders for training and evaluation: one process owns a folder for its life, nothing it
did not write is touched, nothing half-written carries a final name (run management around the
loop of Chi et al., 2023, App. A; composing: the ``files`` leaf).

A :class:`RunFolder` opens a folder in one of three modes (a new run, ``overwrite``,
``resume``), refuses what would lose data (an existing run without ``--overwrite``, an empty or
file path, a folder another process holds), takes an exclusive lock that the operating system
releases when the process ends (even on ``kill -9``), and removes only its own files' temporary
leftovers. :class:`StopRequest` turns Ctrl-C and SIGTERM into a request the loop acts on.
"""

from __future__ import annotations

import importlib.util
import os
import platform
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

from dp_tutorial.files import remove_own_temps

try:  # POSIX; elsewhere a folder is not locked (one process per folder is then up to you)
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None

MODES = ("new", "overwrite", "resume")


class FolderInUse(OSError):
    """Another process holds the run folder."""


class RunFolder:
    """A folder that holds one run's (or one evaluation's) files.

    ``files``: the names (or glob patterns) of every file the run writes; the first is the one
    whose presence means "a run is here" (``last.pt``, ``metrics.json``). ``flag``: how the
    command line names the folder, for messages. Use as a context manager: the lock is held
    until the block ends.
    """

    def __init__(self, path, files: Sequence[str], mode: str = "new", flag: str = "--out",
                 kind: str = "run"):
        if mode not in MODES:
            raise ValueError(f"mode={mode!r}; expected one of {MODES}")
        if path is None or str(path).strip() == "":
            raise ValueError(f"{flag} is empty; expected a folder for the {kind}")
        self.path, self.files, self.mode = Path(path), tuple(files), mode
        self.flag, self.kind = flag, kind
        self._fd: int | None = None

    @property
    def marker(self) -> Path:
        return self.path / self.files[0]

    def existing(self) -> list[str]:
        """The names of this run's files already in the folder."""
        if not self.path.is_dir():
            return []
        return sorted({p.name for pattern in self.files for p in self.path.glob(pattern)
                       if p.is_file()})

    def __enter__(self) -> RunFolder:
        if self.path.exists() and not self.path.is_dir():
            raise FileExistsError(f"{self.flag} {self.path} is a file, not a folder")
        if self.mode == "resume" and not self.marker.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint {self.marker} to continue from; "
                                    "start a new run without --resume")
        self.path.mkdir(parents=True, exist_ok=True)
        self._lock()
        try:
            if self.mode == "new" and self.marker.is_file():
                raise FileExistsError(
                    f"{self.path} already holds a {self.kind} ({', '.join(self.existing()[:4])}); "
                    + ("pass --resume to continue it or --overwrite to start over"
                       if self.kind == "run" else
                       f"pass --overwrite to replace it or choose another {self.flag}"))
            remove_own_temps(self.path, self.files)  # left by a writer killed mid-write
        except BaseException:
            self._unlock()
            raise
        return self

    def remove_old(self) -> None:
        """Delete this run's files (``overwrite``, or leftovers of a run that never saved)."""
        for name in self.existing():
            (self.path / name).unlink(missing_ok=True)

    def __exit__(self, *exc) -> bool:
        self._unlock()
        return False

    def _lock(self) -> None:
        if fcntl is None:
            return
        fd = os.open(self.path, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise FolderInUse(f"{self.path} is in use by another training or evaluation; wait "
                              f"for it to finish or choose another {self.flag}") from None
        self._fd = fd

    def _unlock(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor releases the lock
            self._fd = None


class StopRequest:
    """Turns Ctrl-C (SIGINT) and SIGTERM into a request that the loop acts on between steps, so a
    checkpoint always holds a whole number of optimizer steps. A second Ctrl-C stops at once,
    keeping the last checkpoint."""

    def __init__(self):
        self.requested = False
        self._previous: dict[int, object] = {}

    def _handle(self, signum, frame):
        if self.requested:  # asked twice: stop now
            raise KeyboardInterrupt
        self.requested = True

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc) -> bool:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        return False


def progress_bar(**options):
    """A tqdm bar: the notebook widget where Jupyter has ipywidgets, else text refreshed at
    most every few seconds (a notebook without the widget would print every update)."""
    in_notebook = "ipykernel" in sys.modules
    if in_notebook and importlib.util.find_spec("ipywidgets") is not None:
        from tqdm.auto import tqdm
    else:
        from tqdm.std import tqdm

        options.setdefault("mininterval", 5.0 if in_notebook else 0.5)
    return tqdm(**options)


def library_versions() -> dict[str, str]:
    """What a result depends on (the replay fidelity on pymunk's, for one)."""
    import diffusers
    import numpy as np
    import pymunk
    import torch
    import zarr

    from dp_tutorial import __version__

    return {"dp_tutorial": __version__, "python": platform.python_version(),
            "torch": torch.__version__, "diffusers": diffusers.__version__,
            "numpy": np.__version__, "pymunk": pymunk.version, "zarr": zarr.__version__}
