"""The paper-size policies on a GPU: training samples/s of the policy's own step (bf16 autocast,
channels-last images, fused AdamW, as ``train.py`` runs it on CUDA) and the latency of one
DDIM-10 plan at batch 1, for the image UNet policy and the low-dim transformer.

    python benchmarks/bench_gpu.py                  # on CUDA (the default when present)
    python benchmarks/bench_gpu.py --device cpu --preset tiny --steps 2   # a CPU smoke run

The batches are random tensors of the real shapes (the speed does not depend on their values);
the training commands these policies stand for are

    python -m dp_tutorial.train --preset paper --obs image --out runs/image
    python -m dp_tutorial.train --preset paper --obs keypoints --net transformer --out runs/tf

Prints a markdown table with the device's name.
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import torch

from dp_tutorial.policy import DiffusionPolicy
from dp_tutorial.presets import make_config

POLICIES = {"image UNet": ("image", {}), "transformer": ("keypoints", {"network": "transformer"})}


def pixel_stats(width: int) -> dict:
    return {"min": np.zeros(width, np.float32), "max": np.full(width, 512.0, np.float32)}


def build(preset: str, obs_type: str, policy: dict, device: torch.device):
    cfg = make_config(preset, obs_type, "unused", policy=policy)
    stats = {"action": pixel_stats(2)}
    stats["agent_pos" if obs_type == "image" else "obs"] = pixel_stats(
        2 if obs_type == "image" else 20)
    torch.manual_seed(0)
    model = DiffusionPolicy(cfg.policy, stats).to(device)
    if device.type == "cuda" and obs_type == "image":
        model.to(memory_format=torch.channels_last)
    return cfg, model


def random_batch(cfg, batch: int, device: torch.device) -> dict:
    p = cfg.policy
    out = {"action": torch.rand(batch, p.pred_horizon, 2, device=device) * 2 - 1}
    if p.obs_type == "image":
        out["image"] = torch.randint(0, 256, (batch, p.obs_horizon, 3, 96, 96), device=device,
                                     dtype=torch.uint8)
        out["agent_pos"] = torch.rand(batch, p.obs_horizon, 2, device=device) * 2 - 1
    else:
        out["obs"] = torch.rand(batch, p.obs_horizon, 20, device=device) * 2 - 1
    return out


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def train_samples_per_s(cfg, model, device: torch.device, steps: int) -> float:
    batch = random_batch(cfg, cfg.batch_size, device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr,
                                  fused=device.type in ("cpu", "cuda") or None)
    model.train()

    def step():
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
            loss = model.compute_loss(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    step()  # warm-up: kernels chosen, memory allocated
    synchronize(device)
    started = time.perf_counter()
    for _ in range(steps):
        step()
    synchronize(device)
    return steps * cfg.batch_size / (time.perf_counter() - started)


def ddim10_ms(cfg, model, device: torch.device, repeats: int) -> float:
    model.eval()
    p = cfg.policy
    obs = ({"image": torch.rand(1, p.obs_horizon, 3, 96, 96, device=device),
            "agent_pos": torch.rand(1, p.obs_horizon, 2, device=device) * 512}
           if p.obs_type == "image" else
           {"obs": torch.rand(1, p.obs_horizon, 20, device=device) * 512})
    plan = lambda: model.predict_action(obs, num_inference_steps=10, sampler="ddim")  # noqa: E731
    plan()
    synchronize(device)
    best = float("inf")
    for _ in range(repeats):
        started = time.perf_counter()
        plan()
        synchronize(device)
        best = min(best, time.perf_counter() - started)
    return 1e3 * best


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else None,
                        help="cuda, cuda:N or cpu (default: cuda; required without one)")
    parser.add_argument("--preset", default="paper", choices=("paper", "tiny"))
    parser.add_argument("--steps", type=int, default=20, help="timed training steps")
    parser.add_argument("--repeats", type=int, default=10, help="timed plans (the best counts)")
    args = parser.parse_args(argv)
    if args.device is None:
        parser.error("no CUDA device here: pass --device cpu for a (slow) CPU run")
    device = torch.device(args.device)
    where = (torch.cuda.get_device_name(device) if device.type == "cuda"
             else platform.processor() or platform.machine())
    print(f"{where}, torch {torch.__version__}, preset {args.preset}\n")
    print("| policy | parameters | batch | training samples/s | DDIM-10 plan, batch 1 (ms) |")
    print("|---|---|---|---|---|")
    for name, (obs_type, policy) in POLICIES.items():
        cfg, model = build(args.preset, obs_type, policy, device)
        parameters = sum(p.numel() for p in model.parameters())
        rate = train_samples_per_s(cfg, model, device, args.steps)
        latency = ddim10_ms(cfg, model, device, args.repeats)
        print(f"| {name} | {parameters:,} | {cfg.batch_size} | {rate:,.0f} | {latency:.1f} |")


if __name__ == "__main__":
    main()
