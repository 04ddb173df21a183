"""Data-parallel training with ``torchrun``, as an opt-in object that is a no-op for one process
(the training of Chi et al., 2023, App. A, on several devices; composing: the policy).

``start_processes`` joins the process group when torchrun started this process (its environment
says so) and returns :class:`Processes`; for a plain ``python -m dp_tutorial.train`` it returns
the one-process object, whose every method does nothing or the obvious. NCCL on GPUs, gloo on
CPUs. Every process draws the same global batch and noise (their RNGs are seeded alike) and
keeps its rows, so together they train on exactly what one process would.
"""

from __future__ import annotations

import contextlib
import os
import sys
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist

from dp_tutorial.machine import pick_device
from dp_tutorial.policy import DiffusionPolicy


@dataclass
class Processes:
    """Where this process stands in a (possibly one-process) data-parallel run."""

    rank: int = 0
    world: int = 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def share(self, n: int) -> slice:
        """This process's rows of a global batch of ``n``: contiguous, sizes differing by <= 1."""
        bounds = np.linspace(0, n, self.world + 1).round().astype(int)
        return slice(bounds[self.rank], bounds[self.rank + 1])

    def rows(self, batch: list[int]) -> list[int]:
        """This process's share of a global batch of dataset indices."""
        return batch[self.share(len(batch))]

    def on_main(self, action) -> None:
        """Run ``action`` on the main process only; if it raises, every process raises the same
        error (instead of the others waiting forever)."""
        error = None
        if self.is_main:
            try:
                action()
            except Exception as caught:  # re-raised below, on every process
                error = caught
        if self.world > 1:
            shared = [error]
            dist.broadcast_object_list(shared, src=0)
            error = shared[0]
        if error is not None:
            raise error

    def shared_noise(self, policy: DiffusionPolicy, n_global: int) -> dict:
        """One process draws its own noise (inside ``compute_loss``). Several draw the global
        batch's noise alike and each keeps its rows."""
        if self.world == 1:
            return {}
        noise, t = policy.draw_noise(n_global)
        rows = self.share(n_global)
        return {"noise": noise[rows], "t": t[rows]}

    @contextlib.contextmanager
    def per_process_rng(self, seed: int, step: int, device: torch.device):
        """Within this context, random draws (image crops, dropout) differ between processes;
        outside it, every process's RNG stays the same, so they keep drawing the same noise."""
        if self.world == 1:
            yield
            return
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
            torch.manual_seed((seed * 1_000_003 + step) * 1009 + self.rank)
            yield

    def sum(self, values: list[float], device: torch.device) -> list[float]:
        """Sum numbers over all processes (identity for one)."""
        if self.world == 1:
            return values
        tensor = torch.tensor(values, dtype=torch.float64, device=device)
        dist.all_reduce(tensor)
        return tensor.tolist()

    def wrap(self, model: torch.nn.Module, device: torch.device) -> torch.nn.Module:
        """The module to call for the loss: ``model`` itself, or its DDP wrapper, which averages
        gradients over the processes after each backward."""
        if self.world == 1:
            return model
        return torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None)

    def failure(self, error: RuntimeError, checkpoint) -> str:
        """Another process died (gloo/NCCL raised here): say so now, on the main process, while
        a SIGTERM from torchrun cannot cut it short; return the message."""
        detail = str(error).splitlines()[0].split("] ", 1)[-1][:120]  # gloo's file:line
        message = (f"a process of this run failed ({detail}); the last checkpoint "
                   f"({checkpoint}) is intact")
        if self.is_main:
            print(f"error: {message}", file=sys.stderr, flush=True)
        return message

    def close(self) -> None:
        if self.world > 1 and dist.is_initialized():
            dist.destroy_process_group()


RANK_VARIABLES = ("RANK", "WORLD_SIZE", "LOCAL_RANK")  # torchrun sets them all, for every process
RENDEZVOUS_VARIABLES = ("MASTER_ADDR", "MASTER_PORT")  # and these, where the processes meet


def torchrun_ranks() -> tuple[int, int, int]:
    """``(rank, world size, local rank)`` from torchrun's variables; ``(0, 1, 0)`` when none is
    set. Raises a one-line ValueError when only some are set (a stray export, another launcher)
    or a value is no integer or out of range."""
    values = {name: os.environ.get(name) or None for name in RANK_VARIABLES}
    if all(value is None for value in values.values()):
        return 0, 1, 0
    _require(RANK_VARIABLES)
    if bad := [name for name, value in values.items() if not value.strip().isdecimal()]:
        raise ValueError(f"{', '.join(bad)} must be whole numbers (as torchrun sets them), got "
                         f"{_shown(values)}")
    rank, world, local = (int(values[name]) for name in RANK_VARIABLES)
    if not 0 <= local <= rank < world:
        raise ValueError(f"torchrun's variables are out of range: {_shown(values)}; expected "
                         "0 <= LOCAL_RANK <= RANK < WORLD_SIZE")
    if world > 1:
        _require(RANK_VARIABLES + RENDEZVOUS_VARIABLES)
    return rank, world, local


def is_main_process() -> bool:
    """Whether this process should speak: rank 0, or any process whose torchrun variables are
    broken (it is alone, and must say why it stops)."""
    try:
        return torchrun_ranks()[0] == 0
    except ValueError:
        return True


def _require(names: tuple[str, ...]) -> None:
    """Raise naming which of ``names`` are set and which are missing, unless all are set."""
    values = {name: os.environ.get(name) or None for name in names}
    if missing := [name for name, value in values.items() if value is None]:
        given = {name: value for name, value in values.items() if value is not None}
        raise ValueError(f"{_shown(given)} set but {', '.join(missing)} missing: torchrun sets "
                         f"all of {', '.join(RANK_VARIABLES + RENDEZVOUS_VARIABLES)}; start "
                         "with torchrun, or unset them for one process")


def _shown(values: dict) -> str:
    return ", ".join(f"{name}={value!r}" for name, value in values.items())


def start_processes(requested_device: str | None) -> tuple[Processes, torch.device]:
    """Join the torchrun group when started by torchrun (its environment variables say so)."""
    rank, world, local_rank = torchrun_ranks()
    if world == 1:
        return Processes(), pick_device(requested_device)
    device = pick_device(requested_device)
    if device.index is not None:
        raise ValueError(f"--device {requested_device}: under torchrun each process takes the "
                         "GPU of its local rank; pass --device cuda (or leave it out)")
    if device.type == "cuda":
        if local_rank >= torch.cuda.device_count():
            raise ValueError(f"LOCAL_RANK={local_rank}, but this machine has "
                             f"{torch.cuda.device_count()} CUDA device(s): start at most that "
                             "many processes per machine (torchrun --nproc_per_node)")
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Processes(rank, world), device
