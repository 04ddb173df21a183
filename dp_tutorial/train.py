"""Training loop and CLI for Diffusion Policy on Push-T (Chi et al., 2023, Sec. II-B and App. A).

    python -m dp_tutorial.train --preset cpu --obs keypoints --out runs/cpu
    python -m dp_tutorial.train --out runs/cpu --resume
    torchrun --nproc_per_node 4 -m dp_tutorial.train --preset paper --obs image --out runs/img

The loop is the one notebook 05 writes by hand: take a batch, add noise at a random step,
regress the noise, step AdamW, the cosine LR schedule and the EMA of the weights (torch and
diffusers). Everything random is a function of (seed, epoch) for the data order and of
(seed, step) for the noise, so a run resumed from its checkpoint continues exactly; the run
folder, signals and torchrun live in ``runs.py`` and ``distributed.py`` and appear here as
calls. Read it top to bottom: the config and presets, the pieces, the :class:`Trainer` whose
``fit`` is the loop, the CLI.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from diffusers.optimization import get_scheduler
from diffusers.training_utils import EMAModel

from dp_tutorial.dataset import PushTImageDataset, PushTStateDataset, make_dataloader
from dp_tutorial.distributed import Processes, start_processes
from dp_tutorial.files import CorruptFileError, atomic_write, atomic_write_json, atomic_write_text
from dp_tutorial.policy import (
    NETWORKS,
    OBJECTIVES,
    OBS_TYPES,
    DiffusionPolicy,
    PolicyConfig,
    check_compatible,
    frozen_copy,
    load_weights,
    read_checkpoint,
)
from dp_tutorial.runs import FolderInUse, RunFolder, StopRequest, library_versions, progress_bar
from dp_tutorial.threads import use_idle_cores

PRESETS = ("tiny", "cpu", "paper")
CHECKPOINT, LOG, CURVE, CONFIG = "last.pt", "log.jsonl", "loss_curve.png", "config.json"
RUN_FILES = (CHECKPOINT, LOG, CURVE, CONFIG)  # the checkpoint first: it is what makes a run


@dataclass
class TrainConfig:
    """One training run. Defaults are the paper's optimizer settings (App. A, Table 11)."""

    out: str = "runs/default"  # run folder: checkpoint, log, loss curve
    obs_type: str = "keypoints"
    epochs: int = 100
    batch_size: int = 256  # the global batch: split over the processes of a torchrun
    lr: float = 1e-4  # the paper's AdamW learning rate for the CNN policy
    weight_decay: float = 1e-6  # paper (CNN); the transformer's groups use their own
    betas: tuple[float, float] = (0.95, 0.999)  # paper: a shorter first-moment memory than 0.9
    warmup_steps: int = 500  # paper: 500 LR warm-up steps, then cosine decay to 0
    ema_power: float = 0.75  # the official code's EMA warm-up power (use_ema_warmup in diffusers)
    ema_max_decay: float = 0.9999  # cap of the EMA decay
    save_every: int = 10  # epochs between checkpoints (also written at the end and on Ctrl-C)
    seed: int = 0  # fixes data order, noise and init: CPU runs repeat exactly per thread count
    num_workers: int = 0  # batched fetching is fast enough in-process on 2 cores
    max_episodes: int | None = None  # None: all 206 demonstrations
    val_ratio: float = 0.02  # episodes held out for a validation loss (paper: 2%)
    data: str | None = None  # store path; None: $DP_TUTORIAL_DATA, then data/, then download
    device: str | None = None  # None: CUDA, then MPS, then CPU
    threads: int | None = None  # CPU threads; None: the cores idle when the run starts
    cpu_speed: bool = False  # the compiled time-major UNet step (cpu_speed.speed_up_training)
    eval_every: int = 0  # epochs between short rollouts of the EMA policy (0: none)
    eval_episodes: int = 20  # episodes of each of those, on seeds outside the test range
    preset: str = "custom"
    policy: PolicyConfig = field(default_factory=PolicyConfig)

    def __post_init__(self):
        if isinstance(self.policy, dict):
            self.policy = PolicyConfig.from_dict(self.policy)
        self.betas = tuple(self.betas)
        if self.policy.obs_type != self.obs_type:
            raise ValueError(
                f"obs_type={self.obs_type!r} but policy.obs_type={self.policy.obs_type!r}"
            )
        for name in ("epochs", "batch_size", "save_every", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)}; expected >= 1")
        if not 0.0 <= self.val_ratio < 1.0:
            raise ValueError(f"val_ratio={self.val_ratio}; expected 0 <= val_ratio < 1")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr={self.lr}; expected a finite number > 0")
        for name in ("seed", "num_workers", "warmup_steps", "eval_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)}; expected >= 0")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads={self.threads}; expected >= 1")

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        out["betas"] = list(self.betas)
        out["policy"] = self.policy.to_dict()
        return out


def make_config(preset: str, obs_type: str, out: str, policy: dict | None = None,
                **overrides) -> TrainConfig:
    """The three presets. ``policy`` overrides policy fields (e.g. ``{"objective": "flow"}``),
    ``overrides`` training fields (e.g. ``epochs=5``); both win over the preset."""
    if preset not in PRESETS:
        raise ValueError(f"preset={preset!r}; expected one of {PRESETS}")
    if obs_type not in OBS_TYPES:
        raise ValueError(f"obs_type={obs_type!r}; expected one of {OBS_TYPES}")
    policy = dict(policy or {})
    image, transformer = obs_type == "image", policy.get("network") == "transformer"
    if preset == "tiny":  # seconds on a CPU: for tests and notebooks
        sizes = dict(down_dims=(16, 32, 64), diffusion_step_embed_dim=16, n_layer=2, n_head=2,
                     n_emb=32, num_inference_steps=4, crop_shape=(84, 84) if image else None)
        settings = dict(epochs=2, batch_size=16, max_episodes=3, val_ratio=0.34, save_every=1,
                        warmup_steps=5)
    elif preset == "cpu":  # the best policy a 2-core CPU trains in 20 minutes (docs/results.md)
        # A narrow UNet: in a fixed time more optimizer steps beat width, and steps lifted
        # success more than any other choice (docs/ablations.md); few steps want a larger
        # learning rate than the paper's 1e-4, tuned for thousands of epochs. DDPM-100:
        # stochastic sampling beat DDIM here.
        sizes = dict(down_dims=(32, 64, 128), diffusion_step_embed_dim=64, n_layer=4, n_head=4,
                     n_emb=128, sampler="ddpm", num_inference_steps=100)
        settings = dict(epochs=84, batch_size=64, lr=5e-4, save_every=3, cpu_speed=True)
    else:  # the Colab's sizes (the transformer's: the official low-dim Push-T config)
        sizes = dict(crop_shape=None)
        settings = dict(epochs=100, batch_size=64 if image else 256, save_every=10)
    if transformer:  # the official transformer's optimizer: decay on weights only, 0.1
        settings.update(weight_decay=0.1, betas=(0.9, 0.95), warmup_steps=1000, cpu_speed=False)
        if preset == "tiny":
            settings["warmup_steps"] = 5
    if policy.get("objective") == "flow" and "sampler" not in policy:
        sizes.update(sampler="euler", num_inference_steps=10)  # Euler steps of a straight path
    policy_config = PolicyConfig(obs_type=obs_type, **{**sizes, **policy})
    settings.update(overrides)
    return TrainConfig(out=out, obs_type=obs_type, preset=preset, policy=policy_config, **settings)


# -----------------------------------------------------------------------------------------------
# Pieces of the loop.


def build_datasets(cfg: TrainConfig, stats: dict | None = None):
    """The train split (normalized by its own statistics, or by ``stats``) and the validation
    split (by the same ones)."""
    pcfg = cfg.policy
    common = dict(pred_horizon=pcfg.pred_horizon, obs_horizon=pcfg.obs_horizon,
                  action_horizon=pcfg.action_horizon, max_episodes=cfg.max_episodes,
                  seed=cfg.seed, val_ratio=cfg.val_ratio)
    if cfg.obs_type == "image":  # frames travel as uint8; the policy converts them on its device
        kind, dataset_class = dict(image_dtype=torch.uint8), PushTImageDataset
    else:
        kind, dataset_class = dict(obs_type=cfg.obs_type), PushTStateDataset
    train_set = dataset_class(cfg.data, split="train", stats=stats, **kind, **common)
    val_set = None
    if cfg.val_ratio > 0:
        val_set = dataset_class(cfg.data, split="val", stats=train_set.stats, **kind, **common)
    return train_set, val_set


def epoch_batches(n_windows: int, cfg: TrainConfig, epoch: int) -> list[list[int]]:
    """This epoch's batches of window indices, an order fixed by (seed, epoch) alone. Every
    batch is full: the last ``n_windows % batch_size`` of each epoch's order wait for the next
    (so the compiled CPU step, and every process of a torchrun, sees one batch shape)."""
    generator = torch.Generator().manual_seed(cfg.seed * 100_003 + epoch)
    order = torch.randperm(n_windows, generator=generator)
    steps = n_windows // cfg.batch_size
    return order[: steps * cfg.batch_size].view(steps, cfg.batch_size).tolist()


def step_seed(seed: int, step: int) -> int:
    """The seed of one optimizer step's randomness (noise, diffusion steps, crops, dropout)."""
    return (seed * 1_000_003 + step) % 2**63


@torch.no_grad()
def validation_loss(policy: DiffusionPolicy, val_set, batch_size: int, seed: int) -> float:
    """Mean loss on held-out episodes, with fixed noise so that epochs compare."""
    generator = torch.Generator(device=policy.device).manual_seed(seed)
    total, count = 0.0, 0
    batches = [list(range(i, min(i + batch_size, len(val_set))))
               for i in range(0, len(val_set), batch_size)]
    for batch in make_dataloader(val_set, batches=batches):
        n = batch["action"].shape[0]
        total += policy.compute_loss(batch, generator=generator).item() * n
        count += n
    return total / max(count, 1)


def plot_losses(history: list[dict], path: Path) -> None:
    """Loss-curve PNG (and success, when the run evaluates), rewritten with each checkpoint."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 3.5))
    ax = fig.add_subplot()
    epochs = [h["epoch"] for h in history]
    ax.plot(epochs, [h["train_loss"] for h in history], label="train")
    if any(h.get("val_loss") is not None for h in history):
        ax.plot(epochs, [h["val_loss"] for h in history], label="validation (EMA)")
    ax.set(xlabel="epoch", ylabel="loss (MSE)", yscale="log", title="Diffusion Policy training")
    ax.legend(loc="upper center")
    rated = [(h["epoch"], h["success_rate"]) for h in history if h.get("success_rate") is not None]
    if rated:
        right = ax.twinx()
        right.plot(*zip(*rated, strict=True), "o-", color="tab:green", label="success (EMA)")
        right.set(ylabel="success rate", ylim=(0, 1))
        right.legend(loc="upper right")
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=100))


class TrainingDiverged(RuntimeError):
    """The loss became NaN/inf; the last good checkpoint is kept."""


class ProcessFailed(RuntimeError):
    """Another process of a data-parallel run failed; the main process has said so."""


class Interrupted(KeyboardInterrupt):
    """Training stopped on request, after writing a checkpoint that ``--resume`` continues."""


# -----------------------------------------------------------------------------------------------
# Resuming: the checkpoint is the one source of truth.

# Fields a resumed run may change; every other one is the run's own (its data order, noise,
# optimizer and schedule depend on them).
RESUMABLE = ("out", "epochs", "data", "device", "num_workers", "save_every", "threads",
             "eval_every", "eval_episodes")
FLAGS = {"lr": "--lr", "batch_size": "--batch-size", "seed": "--seed", "preset": "--preset",
         "obs_type": "--obs"}


def read_training_state(path: Path) -> dict:
    """A checkpoint that can be resumed: ours, of this format, with a run's state."""
    checkpoint = read_checkpoint(path)
    missing = [k for k in ("train_config", "optimizer", "lr_scheduler", "ema", "step",
                           "losses", "history", "data") if k not in checkpoint]
    if missing:
        raise ValueError(f"{path} holds a policy but not a training run's state "
                         f"({', '.join(missing)} missing): it cannot be resumed")
    return checkpoint


def saved_config(checkpoint: dict, path) -> TrainConfig:
    """The run's own config, as its checkpoint holds it."""
    try:
        return TrainConfig(**{**checkpoint["train_config"], "policy": checkpoint["config"]})
    except (TypeError, ValueError) as error:
        raise ValueError(f"{path}: its training settings do not load ({error})") from None


def resumed_config(checkpoint: dict, requested: TrainConfig) -> TrainConfig:
    """The saved run's config, with what may change on resume taken from ``requested``; any
    other difference is refused, naming the flag and the saved value."""
    path = Path(requested.out) / CHECKPOINT
    check_compatible(checkpoint, requested.policy)  # e.g. --obs image on a keypoints run
    saved = saved_config(checkpoint, path)
    wanted = requested.to_dict()
    differ = [f"{FLAGS.get(k, k)} {wanted[k]!r} (the run's is {v!r})"
              for k, v in saved.to_dict().items()
              if k not in RESUMABLE and k != "policy" and wanted[k] != v]
    if differ:
        raise ValueError("--resume continues a run with its own settings; these differ: "
                         + "; ".join(differ) + ". Drop them, or start a new run in another --out")
    changes = {k: getattr(requested, k) for k in RESUMABLE if getattr(requested, k) is not None}
    return dataclasses.replace(saved, **changes)


def check_same_data(checkpoint: dict, train_set, cfg: TrainConfig) -> None:
    """Refuse to resume on other demonstrations than the run's, naming both."""
    saved, now = checkpoint["data"], train_set.fingerprint
    if saved != now:
        before = checkpoint["train_config"].get("data") or "the default store"
        raise ValueError(f"--data {cfg.data or 'the default store'} holds other demonstrations "
                         f"({now}) than the run trained on ({before}: {saved}); resume with "
                         "that data, or start a new run")


# -----------------------------------------------------------------------------------------------
# The trainer: the state of a run and the loop over it.


class Trainer:
    """A run's data, policy, EMA copy, optimizer and schedule, and where it stands (``step``,
    the loss of every step so far, the per-epoch ``history``)."""

    def __init__(self, cfg: TrainConfig, procs: Processes, device: torch.device,
                 checkpoint: dict | None = None):
        self.cfg, self.procs, self.device = cfg, procs, device
        self.train_set, self.val_set = build_datasets(
            cfg, stats=checkpoint["stats"] if checkpoint else None)
        if checkpoint is not None:
            check_same_data(checkpoint, self.train_set, cfg)
        if cfg.batch_size % procs.world:
            raise ValueError(f"--batch-size {cfg.batch_size} (the global batch) is not divisible "
                             f"by the {procs.world} processes; pick a multiple of {procs.world}")
        self.steps_per_epoch = len(self.train_set) // cfg.batch_size
        if self.steps_per_epoch == 0:
            raise ValueError(f"--batch-size {cfg.batch_size} exceeds the {len(self.train_set)} "
                             "training windows")
        self.total_steps = self.steps_per_epoch * cfg.epochs
        torch.manual_seed(cfg.seed)  # the initial weights
        self.policy = DiffusionPolicy(cfg.policy, self.train_set.stats).to(device)
        self.ema_policy = frozen_copy(self.policy)  # the EMA writes its weights here
        if cfg.cpu_speed and device.type == "cpu" and procs.world == 1:
            from dp_tutorial.cpu_speed import speed_up_training  # opt-in: CPU speed only

            self.params = speed_up_training(self.policy)
            self.ema_params = speed_up_training(self.ema_policy)
        else:
            self.params = list(self.policy.parameters())
            self.ema_params = list(self.ema_policy.parameters())
        if device.type == "cuda" and cfg.obs_type == "image":
            self.policy.to(memory_format=torch.channels_last)
        self.model = procs.wrap(self.policy, device)
        self.optimizer = torch.optim.AdamW(self.optimizer_groups(), lr=cfg.lr, betas=cfg.betas,
                                           fused=device.type in ("cpu", "cuda") or None)
        self.lr_scheduler = get_scheduler("cosine", optimizer=self.optimizer,
                                          num_warmup_steps=cfg.warmup_steps,
                                          num_training_steps=self.total_steps)
        self.ema = EMAModel(self.params, decay=cfg.ema_max_decay, use_ema_warmup=True,
                            power=cfg.ema_power, foreach=True)
        self.step, self.losses, self.history = 0, [], []
        if checkpoint is not None:
            self.restore(checkpoint)

    def optimizer_groups(self) -> list[dict]:
        """AdamW's parameter groups: one for the UNet; the transformer's official two (decay on
        matrices only), with its image encoder, if any, at the paper's 1e-6."""
        if self.cfg.policy.network != "transformer":
            return [{"params": self.params, "weight_decay": self.cfg.weight_decay}]
        groups = self.policy.noise_pred_net.get_optim_groups(self.cfg.weight_decay)
        if self.policy.obs_encoder is not None:
            groups.append({"params": list(self.policy.obs_encoder.parameters()),
                           "weight_decay": 1e-6})
        return groups

    def restore(self, checkpoint: dict) -> None:
        """Continue from a checkpoint: weights, optimizer, schedule, EMA and position."""
        if self.cfg.epochs * self.steps_per_epoch < checkpoint["step"]:
            raise ValueError(f"--epochs {self.cfg.epochs}: the run has already trained "
                             f"{checkpoint['step'] // self.steps_per_epoch} epochs; ask for "
                             "more to continue it")
        load_weights(self.policy, checkpoint["model"], Path(self.cfg.out) / CHECKPOINT)
        self.optimizer.load_state_dict(checkpoint["optimizer"])
        self.lr_scheduler.load_state_dict(checkpoint["lr_scheduler"])
        self.ema.load_state_dict(checkpoint["ema"])
        self.ema.shadow_params = [p.to(self.device) for p in self.ema.shadow_params]
        self.step, self.history = checkpoint["step"], list(checkpoint["history"])
        self.losses = checkpoint["losses"].tolist()

    def train_step(self, batch: dict, n_global: int, stop: StopRequest) -> bool:
        """One optimizer step on ``batch`` (this process's rows of ``n_global``); returns
        whether any process was asked to stop."""
        cfg, procs, step = self.cfg, self.procs, self.step
        torch.manual_seed(step_seed(cfg.seed, step))  # this step's noise, steps, crops, dropout
        drawn = procs.shared_noise(self.policy, n_global)
        with torch.autocast(self.device.type, dtype=torch.bfloat16,
                            enabled=self.device.type == "cuda"), \
                procs.per_process_rng(cfg.seed, step, self.device):
            loss = self.model(batch, **drawn)
        n_local = batch["action"].shape[0]
        # Each process averages its rows; weighting by its share of the global batch makes DDP's
        # average of gradients the gradient of the global batch's mean.
        self.optimizer.zero_grad(set_to_none=True)
        (loss * (n_local * procs.world / n_global)).backward()
        loss_sum, stops = procs.sum([loss.item() * n_local, float(stop.requested)], self.device)
        if not math.isfinite(loss_sum):
            raise TrainingDiverged(f"loss is {loss_sum / n_global} at step {step}; stopped. The "
                                   f"last good checkpoint is kept at {Path(cfg.out) / CHECKPOINT} "
                                   "(if one was written); try a lower --lr")
        self.optimizer.step()
        self.lr_scheduler.step()
        self.ema.step(self.params)
        self.losses.append(loss_sum / n_global)
        self.step += 1
        return stops > 0

    def end_epoch(self, epoch: int, seconds: float) -> None:
        """Validate the EMA weights, optionally roll them out, and log the epoch."""
        cfg = self.cfg
        self.ema.copy_to(self.ema_params)
        record = {"epoch": epoch + 1, "step": self.step,
                  "train_loss": float(np.mean(self.losses[-self.steps_per_epoch:])),
                  "val_loss": (validation_loss(self.ema_policy, self.val_set, cfg.batch_size,
                                               cfg.seed) if self.val_set is not None else None),
                  "lr": self.lr_scheduler.get_last_lr()[0], "seconds": seconds}
        if cfg.eval_every and (epoch + 1) % cfg.eval_every == 0 and self.procs.is_main:
            from dp_tutorial.evaluate import quick_success

            record.update(quick_success(self.ema_policy, cfg.eval_episodes))
        self.history.append(record)
        self.write_log()

    def write_log(self) -> None:
        """``log.jsonl``, one line per finished epoch, rewritten whole: after a crash and a
        resume it agrees with the checkpoint's history, never with a line twice."""
        text = "".join(json.dumps(record) + "\n" for record in self.history)
        self.procs.on_main(lambda: atomic_write_text(Path(self.cfg.out) / LOG, text))

    def save(self) -> None:
        """Write the checkpoint (and the loss curve); every process stops if it fails."""
        out = Path(self.cfg.out)

        def write() -> None:
            self.ema.copy_to(self.ema_params)
            try:
                self.policy.save(
                    out / CHECKPOINT, ema_model=self.ema_policy,
                    optimizer=self.optimizer.state_dict(),
                    lr_scheduler=self.lr_scheduler.state_dict(), ema=self.ema.state_dict(),
                    step=self.step, epoch=self.step // self.steps_per_epoch,
                    losses=torch.tensor(self.losses, dtype=torch.float64),
                    history=self.history, data=self.train_set.fingerprint,
                    train_config={k: v for k, v in self.cfg.to_dict().items() if k != "policy"},
                )
            except OSError as error:  # e.g. a full disk: the previous checkpoint is intact
                raise OSError(f"could not write {out / CHECKPOINT} ({error.strerror or error}); "
                              "the previous checkpoint, if any, is intact") from None
            if self.history:
                plot_losses(self.history, out / CURVE)

        self.procs.on_main(write)

    def fit(self, progress: bool = True) -> list[dict]:
        """The loop: every remaining step of every remaining epoch, then the history."""
        cfg, procs = self.cfg, self.procs
        bar = progress_bar(total=self.total_steps, initial=self.step, unit="step",
                           disable=not (progress and procs.is_main))
        with StopRequest() as stop, bar:
            for epoch in range(self.step // self.steps_per_epoch, cfg.epochs):
                started = time.perf_counter()
                done = self.step - epoch * self.steps_per_epoch  # > 0 when resuming mid-epoch
                batches = epoch_batches(len(self.train_set), cfg, epoch)[done:]
                loader = make_dataloader(self.train_set, batches=[procs.rows(b) for b in batches],
                                         num_workers=cfg.num_workers,
                                         pin_memory=self.device.type == "cuda")
                for i, (rows, batch) in enumerate(zip(batches, loader, strict=True)):
                    stop_now = self.train_step(batch, len(rows), stop)
                    bar.update()
                    bar.set_postfix(loss=f"{self.losses[-1]:.4f}", epoch=epoch + 1,
                                    refresh=False)
                    end_of_epoch = i == len(batches) - 1
                    if end_of_epoch:
                        self.end_epoch(epoch, time.perf_counter() - started)
                    last = self.step == self.total_steps
                    if last or stop_now or (end_of_epoch and (epoch + 1) % cfg.save_every == 0):
                        self.save()
                    if stop_now and not last:
                        raise Interrupted(f"interrupted: saved {Path(cfg.out) / CHECKPOINT} at "
                                          f"step {self.step} (epoch {epoch + 1}); continue "
                                          "with --resume")
        return self.history


def train(cfg: TrainConfig, resume: bool = False, overwrite: bool = False,
          progress: bool = True) -> list[dict]:
    """Train (or continue) the run in ``cfg.out``; return the per-epoch history."""
    if resume and overwrite:
        raise ValueError("--resume and --overwrite contradict each other; pick one")
    mode = "resume" if resume else "overwrite" if overwrite else "new"
    procs, device = start_processes(cfg.device)
    try:
        with contextlib.ExitStack() as stack:
            folder = RunFolder(cfg.out, RUN_FILES, mode)  # held by the main process only
            procs.on_main(lambda: stack.enter_context(folder))
            checkpoint = read_training_state(folder.marker) if resume else None
            if checkpoint is not None:
                cfg = resumed_config(checkpoint, cfg)
            else:
                procs.on_main(folder.remove_old)  # an --overwrite, or a run that never saved
            threads = use_idle_cores(cfg.threads) if device.type == "cpu" else None
            cfg = dataclasses.replace(cfg, threads=threads)  # resumed alike: same rounding
            trainer = Trainer(cfg, procs, device, checkpoint)
            del checkpoint  # its tensors now live in the modules
            trainer.write_log()  # a resumed run's log agrees with its checkpoint from the start
            procs.on_main(lambda: atomic_write_json(
                folder.path / CONFIG, {**cfg.to_dict(), "versions": library_versions()}))
            return trainer.fit(progress)
    except RuntimeError as error:
        if procs.world == 1 or isinstance(error, TrainingDiverged):
            raise  # one process: a bug, with its traceback; a NaN says so itself
        # Another process died; say so now, while a SIGTERM from torchrun cannot cut it short.
        detail = str(error).splitlines()[0].split("] ", 1)[-1][:120]  # gloo's file:line
        message = (f"a process of this run failed ({detail}); the last checkpoint "
                   f"({Path(cfg.out) / CHECKPOINT}) is intact")
        if procs.is_main:
            print(f"error: {message}", file=sys.stderr, flush=True)
        raise ProcessFailed(message) from None
    finally:
        procs.close()


# -----------------------------------------------------------------------------------------------
# CLI.

# Flags that set training fields, and the policy fields the flags --net, --objective and
# --loss-from-current set.
TRAINING_FLAGS = ("epochs", "batch_size", "lr", "seed", "data", "device", "threads",
                  "eval_every", "eval_episodes")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m dp_tutorial.train",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description="Train a Diffusion Policy on Push-T. Several processes (torchrun "
                    "--nproc_per_node N -m dp_tutorial.train ...) train data-parallel with the "
                    "same flags. With --resume, the run's own settings apply; only --epochs, "
                    "--data, --device, --threads and the --eval flags may change.")
    add = parser.add_argument
    add("--out", required=True, help="run folder: last.pt, log.jsonl, loss_curve.png, config.json")
    add("--preset", choices=PRESETS, help="tiny: seconds (tests); cpu: the best a 2-core CPU "
        "trains in about 20 minutes; paper: the Colab's sizes (default: cpu)")
    add("--obs", choices=OBS_TYPES, help="observation type (default: keypoints)")
    add("--net", choices=NETWORKS, help="noise network (default: unet)")
    add("--objective", choices=OBJECTIVES,
        help="epsilon (the paper), sample (predict x0) or flow (default: epsilon)")
    add("--loss-from-current", action="store_true",
        help="leave the obs_horizon-1 past actions out of the loss")
    add("--epochs", type=int, help="override the preset's epochs (with --resume: extend the run; "
        "its LR schedule is then recomputed for the new total)")
    add("--batch-size", type=int, help="override the preset's batch size (the global batch, split "
        "over the processes of a torchrun)")
    add("--lr", type=float, help="override the preset's learning rate")
    add("--seed", type=int, help="data order, noise and initial weights (default: 0)")
    add("--data", help="Push-T store or its folder (default: $DP_TUTORIAL_DATA, then data/)")
    add("--device", help="cuda, cuda:N, mps or cpu (default: the best available)")
    add("--threads", type=int, help="CPU threads (default: the cores idle at the start, or "
        "$OMP_NUM_THREADS)")
    add("--eval-every", type=int, help="every N epochs, roll out the EMA policy on seeds outside "
        "the test range and log its success (default: 0, never)")
    add("--eval-episodes", type=int, help="episodes of each of those rollouts (default: 20)")
    add("--resume", action="store_true", help="continue the run in --out")
    add("--overwrite", action="store_true", help="replace the run in --out")
    add("--no-progress", action="store_true", help="hide the progress bar")
    return parser


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """A new run's config from its preset and flags, or, with ``--resume``, the run's own config
    from its checkpoint with the flags that may change applied; any other flag that was given
    with another value than the run's is refused, naming it."""
    policy = {k: v for k, v in (("network", args.net), ("objective", args.objective),
                                ("past_action_loss", False if args.loss_from_current else None))
              if v is not None}
    given = {k: getattr(args, k) for k in TRAINING_FLAGS if getattr(args, k) is not None}
    if not args.resume:
        return make_config(args.preset or "cpu", args.obs or "keypoints", args.out,
                           policy=policy, **given)
    path = Path(args.out) / CHECKPOINT
    if not path.is_file():
        raise FileNotFoundError(f"--resume: no checkpoint {path} to continue from; start a new "
                                "run without --resume")
    saved = saved_config(read_training_state(path), path)
    fixed = {"--preset": (args.preset, saved.preset), "--obs": (args.obs, saved.obs_type),
             **{f"--{k.replace('_', '-')}": (v, getattr(saved, k)) for k, v in given.items()
                if k not in RESUMABLE},
             **{f"policy {k}": (v, getattr(saved.policy, k)) for k, v in policy.items()}}
    differ = [f"{flag} {value!r} (the run's is {own!r})" for flag, (value, own) in fixed.items()
              if value is not None and value != own]
    if differ:
        raise ValueError("--resume continues a run with its own settings; these differ: "
                         + "; ".join(differ) + ". Drop them, or start a new run in another --out")
    return dataclasses.replace(saved, out=args.out,
                               **{k: v for k, v in given.items() if k in RESUMABLE})


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    main_process = int(os.environ.get("RANK", "0")) == 0
    say = (lambda text: print(text, file=sys.stderr)) if main_process else (lambda text: None)
    try:
        cfg = config_from_args(args)
        started = time.perf_counter()
        history = train(cfg, resume=args.resume, overwrite=args.overwrite,
                        progress=not args.no_progress)
    except Interrupted as stop:
        say(f"\n{stop}")
        return 130
    except KeyboardInterrupt:
        say("\ninterrupted: stopped at once; the last checkpoint, if any, is intact")
        return 130
    except (OSError, ValueError, TrainingDiverged, CorruptFileError, FolderInUse) as err:
        say(f"error: {err}")
        return 1
    except ProcessFailed:
        return 1  # the main process has printed why
    if main_process:
        last = history[-1] if history else {}
        print(f"done: {len(history)} epochs, {(time.perf_counter() - started) / 60:.1f} min, "
              f"final train loss {last.get('train_loss', float('nan')):.4f}; checkpoint "
              f"{Path(cfg.out) / CHECKPOINT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
