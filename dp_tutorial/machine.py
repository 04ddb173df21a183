"""Where to run: the torch device, and how many CPU threads to use, the cores that are idle now
(a leaf: torch and the standard library).

The device is the one asked for (checked), else CUDA, then Apple's MPS, then the CPU. torch's
default thread count takes every core; beside another busy process its pool then waits on a
thread that is not running, and a training step or a denoising plan becomes several times
slower than with one thread fewer (docs/benchmarks.md measures it). So training, evaluation
and the notebooks ask for the cores idle over a fifth of a second (``/proc/stat``); where that
file does not exist (macOS, Windows) they keep torch's choice.
"""

from __future__ import annotations

import os
import time

import torch


def _cpu_times() -> tuple[int, int] | None:
    """(idle, total) jiffies of all CPUs since boot, or None where /proc/stat is missing."""
    try:
        with open("/proc/stat") as f:
            fields = [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    return idle, sum(fields[:8])


def usable_cores() -> int:
    """The cores this process may run on (its affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # macOS, Windows
        return max(1, os.cpu_count() or 1)


def idle_cores(seconds: float = 0.2) -> float | None:
    """How many cores were idle over the next ``seconds`` (0.0 to the core count), or None
    where it cannot be measured."""
    before = _cpu_times()
    if before is None:
        return None
    time.sleep(seconds)
    after = _cpu_times()
    total = after[1] - before[1]
    if total <= 0:
        return None
    return (os.cpu_count() or 1) * (after[0] - before[0]) / total


def choose_threads(requested: int | None = None) -> int:
    """``requested`` (checked), else ``$OMP_NUM_THREADS`` if set (torch honours it), else the
    idle usable cores now (at least 1), else torch's own choice."""
    if requested is not None:
        if isinstance(requested, bool) or not isinstance(requested, int) or requested < 1:
            raise ValueError(f"threads={requested!r}; expected an integer >= 1")
        return requested
    if os.environ.get("OMP_NUM_THREADS"):
        return torch.get_num_threads()
    idle = idle_cores()
    if idle is None:
        return torch.get_num_threads()
    return max(1, min(usable_cores(), round(idle)))


def use_idle_cores(requested: int | None = None) -> int:
    """Set torch's thread count to :func:`choose_threads` and return it."""
    threads = choose_threads(requested)
    torch.set_num_threads(threads)
    return threads


def pick_device(requested: str | None = None) -> torch.device:
    """``requested`` (checked: it must exist here), else CUDA, then Apple's MPS, then the CPU."""
    mps = getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available()
    if not requested:
        return torch.device("cuda" if torch.cuda.is_available() else "mps" if mps else "cpu")
    try:
        device = torch.device(requested)
    except (RuntimeError, ValueError):
        raise ValueError(f"device={requested!r} is not a torch device; expected cpu, cuda, "
                         "cuda:N or mps") from None
    available = {"cpu": True, "cuda": torch.cuda.is_available(), "mps": mps}
    if not available.get(device.type, False):
        raise ValueError(f"device={requested!r} is not available here (torch "
                         f"{torch.__version__}; CUDA available: {torch.cuda.is_available()}, "
                         f"MPS available: {mps}); use --device cpu or leave it out")
    if device.type == "cuda" and device.index is not None \
            and device.index >= torch.cuda.device_count():
        raise ValueError(f"device={requested!r}: only {torch.cuda.device_count()} CUDA devices")
    return device
