"""Speed of the reference-size networks: a training step's forward+backward at batch 64 and
one inference forward at batch 1, with parameter counts; prints a markdown table.

The vision policy encodes ``obs_horizon = 2`` frames of 96x96 per sample (128 images for a
batch of 64) with ResNet-18+GroupNorm, then the UNet denoises a ``(B, pred_horizon=16, 2)``
action sequence conditioned on ``2 * (512 + 2)`` features. The state policy's UNet takes
``2 * 5``. An inference forward is one denoising step; a rollout does one encoder pass and
then 100 (DDPM) or about 10 to 16 (DDIM) UNet passes per action chunk.

    python benchmarks/bench_networks.py [--repeats 3] [--device cpu]

Timings are the best of ``--repeats`` runs after one warm-up: on a shared machine other
processes only ever add time, so the fastest run is the least disturbed. They still depend
on the machine and its load; the script prints both.
"""

import argparse
import os
import platform
import time

import torch

from dp_tutorial.unet import ConditionalUnet1D
from dp_tutorial.vision import ImageEncoder

OBS_HORIZON, PRED_HORIZON, ACTION_DIM, AGENT_POS_DIM, STATE_DIM = 2, 16, 2, 2, 5


def best_seconds(step, repeats: int, device: torch.device) -> float:
    """Fastest wall time of ``step()`` over ``repeats`` runs, after one warm-up."""
    times = []
    for i in range(repeats + 1):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        step()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        if i:  # the first run pays for allocation and kernel selection
            times.append(time.perf_counter() - start)
    return min(times)


def n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=64, help="training batch (the Colab's 64)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per figure")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()
    device = torch.device(args.device)
    torch.manual_seed(0)

    encoder = ImageEncoder().to(device)  # the Colab's: resnet18, GroupNorm, avg pool, no crop
    feature_dim = OBS_HORIZON * (encoder.out_dim + AGENT_POS_DIM)
    vision_unet = ConditionalUnet1D(ACTION_DIM, global_cond_dim=feature_dim).to(device)
    state_unet = ConditionalUnet1D(ACTION_DIM, global_cond_dim=OBS_HORIZON * STATE_DIM).to(device)

    def inputs(batch: int, cond_dim: int):
        return (
            torch.randn(batch, PRED_HORIZON, ACTION_DIM, device=device),  # noisy actions
            torch.randint(0, 100, (batch,), device=device),  # diffusion steps
            torch.randn(batch, cond_dim, device=device),
        )

    def vision_step(batch: int, backward: bool) -> None:
        images = torch.rand(batch, OBS_HORIZON, 3, 96, 96, device=device)
        agent_pos = torch.randn(batch, OBS_HORIZON, AGENT_POS_DIM, device=device)
        with torch.set_grad_enabled(backward):
            features = encoder(images)  # (B, To, 3, 96, 96) -> (B, To, 512)
            cond = torch.cat([features, agent_pos], dim=-1).flatten(1)  # (B, To * 514)
            sample, k, _ = inputs(batch, 0)
            loss = vision_unet(sample, k, cond).square().mean()
        if backward:
            loss.backward()

    def encoder_step(batch: int, backward: bool) -> None:
        images = torch.rand(batch * OBS_HORIZON, 3, 96, 96, device=device)  # To frames each
        with torch.set_grad_enabled(backward):
            loss = encoder(images).square().mean()
        if backward:
            loss.backward()

    def unet_step(net: ConditionalUnet1D, batch: int, backward: bool) -> None:
        with torch.set_grad_enabled(backward):
            loss = net(*inputs(batch, net.global_cond_dim)).square().mean()
        if backward:
            loss.backward()

    b, r = args.batch, args.repeats
    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    rows = [
        ("vision encoder (ResNet-18+GN)", n_params(encoder),
         best_seconds(lambda: encoder_step(b, True), r, device),
         best_seconds(lambda: encoder_step(1, False), 3 * r, device)),
        ("vision UNet", n_params(vision_unet),
         best_seconds(lambda: unet_step(vision_unet, b, True), r, device),
         best_seconds(lambda: unet_step(vision_unet, 1, False), 3 * r, device)),
        ("vision policy (encoder + UNet)", n_params(encoder) + n_params(vision_unet),
         best_seconds(lambda: vision_step(b, True), r, device),
         best_seconds(lambda: vision_step(1, False), 3 * r, device)),
        ("state UNet", n_params(state_unet),
         best_seconds(lambda: unet_step(state_unet, b, True), r, device),
         best_seconds(lambda: unet_step(state_unet, 1, False), 3 * r, device)),
    ]  # fmt: skip

    where = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor()
    load_after = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"device: {device} ({where or platform.machine()}), torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, "
          f"1-min load average {load_before:.2f} before, {load_after:.2f} after")  # fmt: skip
    print(f"\n| network | parameters | train fwd+bwd, B={b} (s) | inference fwd, B=1 (ms) |")
    print("| --- | ---: | ---: | ---: |")
    for name, params, train_s, infer_s in rows:
        print(f"| {name} | {params:,} | {train_s:.2f} | {1000 * infer_s:.1f} |")


if __name__ == "__main__":
    main()
