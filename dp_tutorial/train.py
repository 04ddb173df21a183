"""Training loop and CLI for Diffusion Policy on Push-T (Chi et al., 2023, Sec. 4 and App. A).

    python -m dp_tutorial.train --preset cpu --obs keypoints --out runs/cpu
    python -m dp_tutorial.train --preset cpu --obs keypoints --out runs/cpu --resume

The loop is the textbook one -- sample a batch, add noise at a random step, regress the noise --
with the pieces a real run needs: AdamW, a cosine LR schedule with warm-up and an EMA of the
weights (all three from torch/diffusers), per-epoch logs and a loss curve, atomic checkpoints
every N epochs, at the end and on Ctrl-C, exact resumption, and a stop on a NaN loss.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from diffusers.optimization import get_scheduler
from diffusers.training_utils import EMAModel
from torch.utils.data import DataLoader
from tqdm.auto import tqdm

from dp_tutorial.dataset import (
    PushTImageDataset,
    PushTStateDataset,
    collate_stacked,
    make_dataloader,
)
from dp_tutorial.policy import (
    DiffusionPolicy,
    PolicyConfig,
    check_compatible,
    frozen_copy,
    read_checkpoint,
)

PRESETS = ("tiny", "cpu", "paper")
CHECKPOINT = "last.pt"
LOG = "log.jsonl"
CURVE = "loss_curve.png"
RUN_FILES = (CHECKPOINT, LOG, CURVE, "config.json")


@dataclass
class TrainConfig:
    """One training run. Defaults are the paper's optimizer settings (App. A, Table 11)."""

    out: str = "runs/default"  # run folder: checkpoint, log, loss curve
    obs_type: str = "keypoints"
    epochs: int = 100
    batch_size: int = 256
    lr: float = 1e-4  # the paper's AdamW learning rate for the CNN policy
    weight_decay: float = 1e-6  # paper
    betas: tuple[float, float] = (0.95, 0.999)  # paper: a shorter first-moment memory than 0.9
    warmup_steps: int = 500  # paper: 500 LR warm-up steps, then cosine decay to 0
    ema_power: float = 0.75  # paper's EMA warm-up power (needs use_ema_warmup=True in diffusers)
    ema_max_decay: float = 0.9999  # cap of the EMA decay
    save_every: int = 10  # epochs between checkpoints (also written at the end and on Ctrl-C)
    seed: int = 0  # one seed fixes data order, noise and init: CPU runs repeat exactly
    num_workers: int = 0  # batched fetching is fast enough in-process on 2 cores
    max_episodes: int | None = None  # None: all 206 demonstrations
    val_ratio: float = 0.02  # episodes held out for a validation loss (paper: 2%)
    data: str | None = None  # store path; None: $DP_TUTORIAL_DATA, then data/, then download
    device: str | None = None  # None: CUDA, then MPS, then CPU
    preset: str = "custom"
    policy: PolicyConfig = field(default_factory=PolicyConfig)

    def __post_init__(self):
        if isinstance(self.policy, dict):
            self.policy = PolicyConfig(**self.policy)
        self.betas = tuple(self.betas)
        if self.policy.obs_type != self.obs_type:
            raise ValueError(
                f"obs_type={self.obs_type!r} but policy.obs_type={self.policy.obs_type!r}"
            )
        for name in ("epochs", "batch_size", "save_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)}; expected >= 1")
        if not 0.0 <= self.val_ratio < 1.0:
            raise ValueError(f"val_ratio={self.val_ratio}; expected 0 <= val_ratio < 1")
        if self.lr <= 0:
            raise ValueError(f"lr={self.lr}; expected > 0")

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        out["betas"] = list(self.betas)
        out["policy"] = self.policy.to_dict()
        return out


def make_config(preset: str, obs_type: str, out: str, **overrides) -> TrainConfig:
    """The three presets. ``overrides`` (e.g. ``epochs=5``) win over the preset."""
    if preset not in PRESETS:
        raise ValueError(f"preset={preset!r}; expected one of {PRESETS}")
    image = obs_type == "image"
    if preset == "tiny":  # seconds on a CPU: for tests and notebooks in CI
        policy = PolicyConfig(
            obs_type=obs_type, down_dims=(16, 32, 64), diffusion_step_embed_dim=16,
            num_inference_steps=4, crop_shape=(84, 84) if image else None,
        )
        settings = dict(epochs=2, batch_size=16, max_episodes=3, val_ratio=0.34, save_every=1,
                        warmup_steps=5)
    elif preset == "cpu":  # the best policy this 2-core machine trains in 30 minutes (README)
        # Measured here (keypoints, 2 threads): a (64, 128, 256) UNet (4.2M parameters) trains
        # at 270 samples/s at batch 64, 316 at 128, 339 at 256; wider ones are 2-4x slower. In
        # a fixed time more optimizer steps beat bigger batches, so batch 64. So few steps want
        # a larger learning rate than the paper's 1e-4 (tuned for thousands of epochs): 5e-4
        # lifted success on the paper seeds from 10-16% to 40-44% (17 epochs of the 4.2M net);
        # 1e-3 was worse again. Narrower nets take fewer seconds an epoch (4.2M: 86 s, 2.5M
        # (48, 96, 192): 59 s, 1.2M (32, 64, 128): 41 s), so more epochs fit in the budget: 19,
        # 27 and 38. Over 200 episodes with DDPM-100 that gave 36%, 44% and 46% success (score
        # 0.954, 0.961, 0.971; README, Results), so the narrowest. unet.Mish (one exp, its own
        # backward) then cut an epoch from 40 to 37 s: 42 epochs (15,624 steps) in the budget.
        # Batches of 128 (lr 7e-4, 57 epochs) and 256 (lr 1e-3, 70 epochs) fill the same budget
        # on this net and tied with it: 98 of 200 successes each, against 91 and 103 for two
        # seeds at 64. DDPM-100 sampling is the default: on this briefly trained network it
        # beats DDIM-10 (46% against 42% success over 200 episodes, score 0.971 against 0.937).
        policy = PolicyConfig(
            obs_type=obs_type, down_dims=(32, 64, 128), diffusion_step_embed_dim=64,
            sampler="ddpm", num_inference_steps=100,
        )
        settings = dict(epochs=42, batch_size=64, lr=5e-4, save_every=3)
    else:  # the Colab's sizes
        policy = PolicyConfig(obs_type=obs_type, crop_shape=None)
        settings = dict(epochs=100, batch_size=64 if image else 256, save_every=10)
    settings.update(overrides)
    return TrainConfig(out=out, obs_type=obs_type, preset=preset, policy=policy, **settings)


# -----------------------------------------------------------------------------------------------
# Pieces of the loop.


def pick_device(requested: str | None = None) -> torch.device:
    if requested:
        return torch.device(requested)
    if torch.cuda.is_available():
        return torch.device("cuda")
    if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
        return torch.device("mps")
    return torch.device("cpu")


def build_datasets(cfg: TrainConfig):
    pcfg = cfg.policy
    common = dict(
        pred_horizon=pcfg.pred_horizon, obs_horizon=pcfg.obs_horizon,
        action_horizon=pcfg.action_horizon, max_episodes=cfg.max_episodes, seed=cfg.seed,
    )
    if cfg.obs_type == "image":
        # Frames travel as uint8 (4x fewer bytes to gather, pin and copy); the policy converts
        # them on its device.
        common["image_dtype"] = torch.uint8
        train_set = PushTImageDataset(cfg.data, val_ratio=cfg.val_ratio, split="train", **common)
        make_val = lambda: PushTImageDataset(  # noqa: E731
            cfg.data, val_ratio=cfg.val_ratio, split="val", stats=train_set.stats, **common
        )
    else:
        kind = dict(obs_type=cfg.obs_type)
        train_set = PushTStateDataset(cfg.data, val_ratio=cfg.val_ratio, split="train",
                                      **kind, **common)
        make_val = lambda: PushTStateDataset(  # noqa: E731
            cfg.data, val_ratio=cfg.val_ratio, split="val", stats=train_set.stats, **kind, **common
        )
    return train_set, (make_val() if cfg.val_ratio > 0 else None)


def epoch_loader(dataset, cfg: TrainConfig, epoch: int, skip_batches: int, pin_memory: bool):
    """This epoch's batches, in an order fixed by (seed, epoch) alone, minus the first
    ``skip_batches`` (already trained on before an interruption): a resumed run sees exactly
    the batches the uninterrupted one would."""
    generator = torch.Generator().manual_seed(cfg.seed * 100_003 + epoch)
    order = torch.randperm(len(dataset), generator=generator)
    batches = [b.tolist() for b in order.split(cfg.batch_size)][skip_batches:]
    # Our generator also seeds the workers: without one, the DataLoader would draw from the
    # global RNG and shift the noise stream of a resumed run.
    return DataLoader(dataset, batch_sampler=batches, collate_fn=collate_stacked,
                      num_workers=cfg.num_workers, pin_memory=pin_memory, generator=generator)


def rng_state() -> dict:
    """Python, NumPy and torch RNG states as plain values/tensors (weights_only-loadable)."""
    np_state = np.random.get_state()  # noqa: NPY002 - libraries may draw from it
    return {
        "python": list(random.getstate()[1]),
        "python_extra": [random.getstate()[0], random.getstate()[2]],
        "numpy": torch.from_numpy(np_state[1].astype(np.int64)),
        "numpy_extra": [int(np_state[2]), int(np_state[3]), float(np_state[4])],
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def set_rng_state(state: dict) -> None:
    version, gauss = state["python_extra"]
    random.setstate((version, tuple(state["python"]), gauss))
    pos, has_gauss, cached = state["numpy_extra"]
    keys = state["numpy"].numpy().astype(np.uint32)
    np.random.set_state(("MT19937", keys, pos, has_gauss, cached))  # noqa: NPY002
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


@torch.no_grad()
def validation_loss(policy: DiffusionPolicy, val_set, batch_size: int, seed: int) -> float:
    """Mean noise-prediction loss on held-out episodes, with fixed noise so epochs compare."""
    was_training = policy.training
    policy.eval()
    total, count = 0.0, 0
    with torch.random.fork_rng(devices=[]):  # leaves the training RNG stream untouched
        torch.manual_seed(seed)
        for batch in make_dataloader(val_set, batch_size=batch_size, shuffle=False):
            n = batch["action"].shape[0]
            total += policy.compute_loss(batch).item() * n
            count += n
    policy.train(was_training)
    return total / max(count, 1)


def plot_losses(history: list[dict], path: Path) -> None:
    """Loss-curve PNG, rewritten after every epoch (matplotlib's Agg: no display needed)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    epochs = [h["epoch"] for h in history]
    ax.plot(epochs, [h["train_loss"] for h in history], label="train")
    if any(h.get("val_loss") is not None for h in history):
        ax.plot(epochs, [h["val_loss"] for h in history], label="validation (EMA)")
    ax.set(xlabel="epoch", ylabel="noise MSE", yscale="log", title="Diffusion Policy training")
    ax.legend()
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)


def prepare_run_dir(out: Path, resume: bool, overwrite: bool) -> None:
    """Refuse to clobber an existing run unless told: nothing is lost by accident."""
    if resume and overwrite:
        raise ValueError("--resume and --overwrite contradict each other; pick one")
    existing = [name for name in RUN_FILES if (out / name).exists()]
    if resume:
        if not (out / CHECKPOINT).is_file():
            raise FileNotFoundError(
                f"--resume: no checkpoint {out / CHECKPOINT} to continue from; start a new run "
                "without --resume"
            )
        return
    if existing and not overwrite:
        raise FileExistsError(
            f"{out} already holds a run ({', '.join(existing)}); pass --resume to continue it "
            "or --overwrite to start over"
        )
    for name in existing:
        (out / name).unlink()
    out.mkdir(parents=True, exist_ok=True)


class TrainingDiverged(RuntimeError):
    """The loss became NaN/inf; the last good checkpoint is kept."""


# -----------------------------------------------------------------------------------------------
# The loop.


def train(cfg: TrainConfig, resume: bool = False, overwrite: bool = False,
          progress: bool = True) -> list[dict]:
    """Train (or continue) the run in ``cfg.out``; return the per-epoch history."""
    out = Path(cfg.out)
    prepare_run_dir(out, resume, overwrite)
    checkpoint = read_checkpoint(out / CHECKPOINT) if resume else None
    if checkpoint is not None:
        check_compatible(checkpoint, cfg.policy)  # e.g. --obs image on a keypoints run
        saved = TrainConfig(**{**checkpoint["train_config"], "policy": checkpoint["config"]})
        cfg = dataclasses.replace(saved, epochs=cfg.epochs, out=str(out))  # --epochs may extend

    device = pick_device(cfg.device)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)  # noqa: NPY002 - for any library drawing from the global RNG
    random.seed(cfg.seed)

    train_set, val_set = build_datasets(cfg)
    policy = DiffusionPolicy(cfg.policy, train_set.stats).to(device)
    if device.type == "cuda" and cfg.obs_type == "image":
        policy = policy.to(memory_format=torch.channels_last)
    ema_policy = frozen_copy(policy)  # the EMA writes its weights here
    # fused: one kernel over all parameters instead of a loop over 148 tensors (21.7 -> 6.0 ms a
    # step for the cpu preset's UNet on this CPU); CPU and CUDA have it.
    fused = True if device.type in ("cpu", "cuda") else None
    optimizer = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, betas=cfg.betas,
                                  weight_decay=cfg.weight_decay, fused=fused)
    steps_per_epoch = math.ceil(len(train_set) / cfg.batch_size)
    lr_scheduler = get_scheduler("cosine", optimizer=optimizer,
                                 num_warmup_steps=cfg.warmup_steps,
                                 num_training_steps=steps_per_epoch * cfg.epochs)
    ema = EMAModel(policy.parameters(), decay=cfg.ema_max_decay, use_ema_warmup=True,
                   power=cfg.ema_power, foreach=True)  # foreach: 8.6 -> 5.9 ms a step here

    start_epoch, skip_batches, global_step = 0, 0, 0
    partial = {"loss_sum": 0.0, "count": 0}
    history: list[dict] = []
    if checkpoint is not None:
        policy.load_state_dict(checkpoint["model"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        lr_scheduler.load_state_dict(checkpoint["lr_scheduler"])
        ema.load_state_dict(checkpoint["ema"])
        ema.shadow_params = [p.to(device) for p in ema.shadow_params]
        set_rng_state(checkpoint["rng"])
        start_epoch, global_step = checkpoint["epoch"], checkpoint["step"]
        skip_batches = checkpoint["batch_in_epoch"]
        partial = dict(checkpoint["partial_epoch"])
        history = list(checkpoint["history"])
    else:
        (out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))

    def save(epoch: int, batch_in_epoch: int) -> None:
        ema.copy_to(ema_policy.parameters())
        policy.save(
            out / CHECKPOINT, ema_model=ema_policy,
            optimizer=optimizer.state_dict(), lr_scheduler=lr_scheduler.state_dict(),
            ema=ema.state_dict(), epoch=epoch, step=global_step, batch_in_epoch=batch_in_epoch,
            partial_epoch=dict(partial), history=history, rng=rng_state(),
            train_config={k: v for k, v in cfg.to_dict().items() if k != "policy"},
        )

    use_bf16 = device.type == "cuda"
    policy.train()
    epoch = start_epoch
    done_in_epoch = skip_batches  # batches of the current epoch already trained on
    epoch_bar = tqdm(range(start_epoch, cfg.epochs), desc="epoch", disable=not progress,
                     initial=start_epoch, total=cfg.epochs)
    try:
        for epoch in epoch_bar:
            started = time.perf_counter()
            loader = epoch_loader(train_set, cfg, epoch, skip_batches, device.type == "cuda")
            batch_bar = tqdm(loader, desc=f"epoch {epoch}", leave=False, disable=not progress,
                             initial=skip_batches, total=steps_per_epoch)
            for batch in batch_bar:
                with torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_bf16):
                    loss = policy.compute_loss(batch)
                if not torch.isfinite(loss):
                    raise TrainingDiverged(
                        f"loss is {loss.item()} at epoch {epoch}, step {global_step}; stopped. "
                        f"The last good checkpoint is kept at {out / CHECKPOINT} (if one was "
                        "written); try a lower --lr"
                    )
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                lr_scheduler.step()
                ema.step(policy.parameters())
                global_step += 1
                partial["loss_sum"] += loss.item() * batch["action"].shape[0]
                partial["count"] += batch["action"].shape[0]
                done_in_epoch += 1
                batch_bar.set_postfix(loss=f"{loss.item():.4f}")
            done_in_epoch, skip_batches = 0, 0

            ema.copy_to(ema_policy.parameters())
            record = {
                "epoch": epoch + 1,
                "step": global_step,
                "train_loss": partial["loss_sum"] / max(partial["count"], 1),
                "val_loss": (validation_loss(ema_policy, val_set, cfg.batch_size, cfg.seed)
                             if val_set is not None else None),
                "lr": lr_scheduler.get_last_lr()[0],
                "seconds": time.perf_counter() - started,
            }
            partial = {"loss_sum": 0.0, "count": 0}
            history.append(record)
            with open(out / LOG, "a") as f:
                f.write(json.dumps(record) + "\n")
            epoch_bar.set_postfix(loss=f"{record['train_loss']:.4f}")
            if (epoch + 1) % cfg.save_every == 0 or epoch + 1 == cfg.epochs:
                save(epoch + 1, 0)
                plot_losses(history, out / CURVE)  # ~0.2 s: only as often as checkpoints
    except KeyboardInterrupt:
        save(epoch, done_in_epoch)
        print(f"\ninterrupted: saved {out / CHECKPOINT}; continue with --resume", file=sys.stderr)
        raise
    return history


# -----------------------------------------------------------------------------------------------
# CLI.


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m dp_tutorial.train", description="Train a Diffusion Policy on Push-T."
    )
    parser.add_argument("--preset", choices=PRESETS, default="cpu",
                        help="tiny: seconds (tests); cpu: best in 30 min on 2 cores; paper: Colab")
    parser.add_argument("--obs", choices=("state", "keypoints", "image"), default="keypoints")
    parser.add_argument("--out", required=True, help="run folder (checkpoint, log, loss curve)")
    parser.add_argument("--epochs", type=int, help="override the preset's number of epochs")
    parser.add_argument("--batch-size", type=int, help="override the preset's batch size")
    parser.add_argument("--lr", type=float, help="override the preset's learning rate")
    parser.add_argument("--seed", type=int, help="override the seed (default 0)")
    parser.add_argument("--data", help="Push-T store or its folder (default: $DP_TUTORIAL_DATA)")
    parser.add_argument("--device", help="cuda, mps or cpu (default: the best available)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out")
    parser.add_argument("--overwrite", action="store_true", help="replace the run in --out")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    args = parser.parse_args(argv)

    overrides = {k: v for k, v in dict(epochs=args.epochs, batch_size=args.batch_size,
                                       lr=args.lr, seed=args.seed, data=args.data,
                                       device=args.device).items() if v is not None}
    try:
        cfg = make_config(args.preset, args.obs, args.out, **overrides)
        started = time.perf_counter()
        history = train(cfg, resume=args.resume, overwrite=args.overwrite,
                        progress=not args.no_progress)
    except (FileExistsError, FileNotFoundError, ValueError, TrainingDiverged) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    minutes = (time.perf_counter() - started) / 60
    last = history[-1] if history else {}
    print(f"done: {len(history)} epochs, {minutes:.1f} min, final train loss "
          f"{last.get('train_loss', float('nan')):.4f}; checkpoint {Path(cfg.out) / CHECKPOINT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
