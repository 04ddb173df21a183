"""What lets the transformer learn Push-T at a CPU budget: its conditioning choices, side by side
over the first epochs of training.

    python benchmarks/transformer_levers.py            # four variants, 5 epochs each (~25 min)
    python benchmarks/transformer_levers.py --epochs 3 --runs /tmp/levers

Each variant is the `cpu` preset's transformer (keypoints, 4 layers, width 128, 1.2M
parameters, lr 5e-4 with 1,000 warm-up steps) with the official model's choices or this
preset's: causal or full attention, the condition tokens with or without a LayerNorm, weight
decay 0.1 (the official Push-T value) or 1e-3 (the official block-push value). Same data, seed
and steps for all, one thread each (so that two can run side by side). Reported per variant: the
training and validation loss after every epoch, and how much the network's output moves when
each sample's observations are swapped for another sample's (0: the observations are ignored),
with the loss it then gets. Writes ``docs/transformer_levers.json``; a finished run is reused.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

from dp_tutorial.dataset import PushTStateDataset, make_dataloader
from dp_tutorial.files import atomic_write_json
from dp_tutorial.policy import DiffusionPolicy
from dp_tutorial.train import CHECKPOINT, make_config, train

ROOT = Path(__file__).resolve().parents[1]
OFFICIAL = {"causal_attn": True, "memory_norm": False}
VARIANTS = {  # name: (what changes, policy fields, training fields)
    "official": ("the official choices: causal attention, no LayerNorm on the condition tokens, "
                 "weight decay 0.1", OFFICIAL, {"weight_decay": 0.1}),
    "memory_norm": ("LayerNorm on the condition tokens and weight decay 1e-3",
                    {**OFFICIAL, "memory_norm": True}, {"weight_decay": 1e-3}),
    "full_attention": ("full attention (no causal masks), otherwise official",
                       {**OFFICIAL, "causal_attn": False}, {"weight_decay": 0.1}),
    "preset": ("full attention, LayerNorm on the condition tokens, weight decay 1e-3 (the cpu "
               "preset's transformer)", {"causal_attn": False, "memory_norm": True},
               {"weight_decay": 1e-3}),
}


def train_variant(name: str, folder: Path, epochs: int) -> list[dict]:
    """Train (or reuse) one variant's run; return its per-epoch history."""
    _, policy, training = VARIANTS[name]
    cfg = make_config("cpu", "keypoints", str(folder), policy={"network": "transformer", **policy},
                      epochs=epochs, threads=1, **training)
    checkpoint = folder / CHECKPOINT
    if checkpoint.is_file():
        saved = torch.load(checkpoint, weights_only=True, map_location="cpu")
        if saved["epoch"] == epochs:
            return saved["history"]
    return train(cfg, resume=checkpoint.is_file(), progress=False)


@torch.no_grad()
def observation_use(policy: DiffusionPolicy, batch: dict) -> dict:
    """The EMA network's loss on one batch, and with each sample's observations swapped for the
    next sample's: how far the output moves (relative) and the loss it then gets."""
    policy.eval()
    torch.manual_seed(0)
    noise, t = policy.draw_noise(len(batch["action"]))
    noisy = policy.noise_scheduler.add_noise(batch["action"], noise, t)
    cond = policy.encode_obs({"obs": batch["obs"][:, : policy.config.obs_horizon]})
    out = policy.noise_pred_net(noisy, t, global_cond=cond)
    swapped = policy.noise_pred_net(noisy, t, global_cond=cond.roll(1, dims=0))
    return {"loss": F.mse_loss(out, noise).item(),
            "loss_obs_swapped": F.mse_loss(swapped, noise).item(),
            "output_change_obs_swapped": ((out - swapped).norm() / out.norm()).item()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--only", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--runs", default=str(ROOT / "runs" / "transformer_levers"))
    parser.add_argument("--json", default=str(ROOT / "docs" / "transformer_levers.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    dataset = PushTStateDataset(None, obs_type="keypoints")
    batch = next(iter(make_dataloader(dataset, 256, seed=1, drop_last=True)))
    json_path = Path(args.json)
    rows = json.loads(json_path.read_text())["variants"] if json_path.is_file() else {}
    for name in args.only:
        history = train_variant(name, Path(args.runs) / name, args.epochs)
        policy = DiffusionPolicy.load(Path(args.runs) / name / CHECKPOINT)
        rows[name] = {"change": VARIANTS[name][0], "epochs": len(history),
                      "steps": history[-1]["step"],
                      "train_loss": [h["train_loss"] for h in history],
                      "val_loss": [h["val_loss"] for h in history],
                      **observation_use(policy, batch)}
        row = rows[name]
        print(f"{name:>15}: train loss {row['train_loss'][-1]:.4f}, val {row['val_loss'][-1]:.4f}; "
              f"swapping the observations moves the output {row['output_change_obs_swapped']:.0%}",
              flush=True)
        atomic_write_json(json_path, {"command": "python benchmarks/transformer_levers.py",
                                      "threads": 1, "variants": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
