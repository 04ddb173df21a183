"""Speed of one training step of the `cpu` preset, today's reference path against the opt-in
CPU path (`cpu_speed.speed_up_training`), side by side in one run.

    python benchmarks/bench_train_step.py                 # both paths, the preset's threads
    python benchmarks/bench_train_step.py --threads 1 2   # each thread count
    python benchmarks/bench_train_step.py --busy          # beside a process spinning on one core
    python benchmarks/bench_train_step.py --net transformer   # the preset's transformer, eager
    python benchmarks/bench_train_step.py --obs image --rounds 3 --steps 5
        # the image preset's small encoder against the paper-size one (both compiled UNets)

A step is everything the training loop does per batch: fetch, loss, backward, fused AdamW and
the EMA update. The paths alternate in rounds (`--rounds` of `--steps` steps each) so that a
machine whose speed drifts affects both alike; each path's figure is its median round. Before
timing, both paths take the same first steps on the same batches and noise, and the largest
difference of their losses is printed (float rounding only: the same function is computed;
with ``--obs image`` the two are different encoders, so no difference is printed).
"""

import argparse
import multiprocessing
import statistics
import time

import torch
from diffusers.training_utils import EMAModel

from dp_tutorial.cpu_speed import speed_up_training, use_fast_mish
from dp_tutorial.dataset import PushTImageDataset, PushTStateDataset, make_dataloader
from dp_tutorial.policy import DiffusionPolicy
from dp_tutorial.train import make_config


def _spin() -> None:
    while True:
        pass


class Path:
    """One way of training the preset's policy, with its own weights, optimizer and EMA."""

    def __init__(self, name: str, cfg, stats, fast: bool):
        torch.manual_seed(cfg.seed)
        self.name = name
        self.policy = DiffusionPolicy(cfg.policy, stats).train()
        params = list(self.policy.parameters())
        if fast:
            params = speed_up_training(self.policy)
        else:
            use_fast_mish(self.policy)  # what the preset did before the compiled path
        self.optimizer = torch.optim.AdamW(params, lr=cfg.lr, betas=cfg.betas,
                                           weight_decay=cfg.weight_decay, fused=True)
        self.ema = EMAModel(params, decay=cfg.ema_max_decay, use_ema_warmup=True,
                            power=cfg.ema_power, foreach=True)
        self.params = params

    def step(self, batch, noise=None, t=None) -> float:
        self.optimizer.zero_grad(set_to_none=True)
        loss = self.policy.compute_loss(batch, noise=noise, t=t)
        loss.backward()
        self.optimizer.step()
        self.ema.step(self.params)
        return loss.item()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[torch.get_num_threads()],
                        help="torch thread counts to measure (default: torch's, here "
                             f"{torch.get_num_threads()})")
    parser.add_argument("--rounds", type=int, default=7, help="alternating rounds (default 7)")
    parser.add_argument("--steps", type=int, default=20, help="steps a round (default 20)")
    parser.add_argument("--busy", action="store_true",
                        help="run beside a process that keeps one core busy")
    parser.add_argument("--data", help="Push-T store or its folder (default: $DP_TUTORIAL_DATA)")
    parser.add_argument("--net", choices=("unet", "transformer"), default="unet",
                        help="unet: both paths; transformer: its eager step alone (it has no "
                             "compiled path)")
    parser.add_argument("--obs", choices=("keypoints", "image"), default="keypoints",
                        help="image: the preset's small encoder against the paper-size one")
    args = parser.parse_args()

    if args.obs == "image":  # frames as training hands them on: uint8
        dataset = PushTImageDataset(args.data, image_dtype=torch.uint8)
        cfg = make_config("cpu", "image", "unused")
        paper_size = make_config("cpu", "image", "unused", policy={
            "vision_stages": 4, "vision_downsample": 1, "crop_shape": (84, 84)})
    else:
        dataset = PushTStateDataset(args.data, obs_type="keypoints")
        cfg = make_config("cpu", "keypoints", "unused", policy={"network": args.net})
    neighbour = None
    if args.busy:
        neighbour = multiprocessing.Process(target=_spin, daemon=True)
        neighbour.start()
    try:
        print(f"torch {torch.__version__}; batch {cfg.batch_size}; "
              f"{'beside a busy process' if args.busy else 'quiet'}\n")
        print("| threads | path | ms a step | samples/s | speed-up |")
        print("|---|---|---|---|---|")
        for threads in args.threads:
            torch.set_num_threads(threads)
            if args.obs == "image":
                paths = [Path("paper-size encoder (84 px, 4 stages)", paper_size, dataset.stats,
                              fast=True),
                         Path("preset encoder (42 px, stem + layer1)", cfg, dataset.stats,
                              fast=True)]
            elif args.net == "transformer":
                paths = [Path("transformer (eager)", cfg, dataset.stats, fast=False)]
            else:
                paths = [Path("reference (FastMish)", cfg, dataset.stats, fast=False),
                         Path("compiled time-major", cfg, dataset.stats, fast=True)]
            batches = make_dataloader(dataset, cfg.batch_size, seed=0, drop_last=True)
            feed = iter(batches)
            # The same first steps for both (the first compiles): their losses must agree.
            worst = 0.0
            for _ in range(5):
                batch = next(feed)
                noise, t = paths[0].policy.draw_noise(cfg.batch_size)
                losses = [p.step(batch, noise, t) for p in paths]
                worst = max(worst, abs(losses[0] - losses[-1]) / abs(losses[0]))
            times = {p.name: [] for p in paths}
            for _ in range(args.rounds):
                for path in paths:
                    started = time.perf_counter()
                    for _ in range(args.steps):
                        try:
                            batch = next(feed)
                        except StopIteration:
                            feed = iter(batches)
                            batch = next(feed)
                        path.step(batch)
                    times[path.name].append((time.perf_counter() - started) / args.steps)
            base = statistics.median(times[paths[0].name])
            for path in paths:
                seconds = statistics.median(times[path.name])
                print(f"| {threads} | {path.name} | {seconds * 1e3:.1f} | "
                      f"{cfg.batch_size / seconds:,.0f} | {base / seconds:.2f}x |", flush=True)
            if len(paths) == 2 and args.obs != "image":
                print(f"\n(threads {threads}: the two paths' losses over the same 5 steps differ "
                      f"by at most {worst:.1e} of the loss)\n")
    finally:
        if neighbour is not None:
            neighbour.terminate()


if __name__ == "__main__":
    main()
