"""Evaluation throughput: all environments batched into one `predict_action` call per decision
vs one environment at a time, with the same policy, in one run.

    python benchmarks/bench_eval.py --ckpt runs/cpu/last.pt                 # DDIM-10
    python benchmarks/bench_eval.py --ckpt runs/cpu/last.pt --sampler ddpm  # DDPM-100 (slow)

Without --ckpt a randomly initialised `cpu`-preset policy is used (throughput does not depend
on the weights, but episode lengths do: a trained policy finishes episodes early).
"""

import argparse

import numpy as np
import torch

from dp_tutorial.evaluate import EvalConfig, evaluate
from dp_tutorial.policy import DiffusionPolicy
from dp_tutorial.train import make_config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt", help="checkpoint (default: an untrained cpu-preset policy)")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--sampler", choices=("ddim", "ddpm"), default="ddim")
    parser.add_argument("--num-inference-steps", type=int, default=10)
    args = parser.parse_args()
    if args.ckpt:
        policy = DiffusionPolicy.load(args.ckpt)
    else:
        torch.manual_seed(0)
        stats = {"obs": {"min": np.zeros(20, np.float32), "max": np.full(20, 512, np.float32)},
                 "action": {"min": np.zeros(2, np.float32), "max": np.full(2, 512, np.float32)}}
        policy = DiffusionPolicy(make_config("cpu", "keypoints", "unused").policy, stats)
    steps = None if args.sampler == "ddpm" else args.num_inference_steps
    results = {}
    settings = dict(videos=0, sampler=args.sampler, num_inference_steps=steps)
    for batched in (True, False):
        if batched:  # every environment in one predict_action call per decision
            runs = [evaluate(policy, EvalConfig(episodes=args.episodes, **settings),
                             progress=False)]
        else:  # one environment at a time
            runs = [evaluate(policy, EvalConfig(episodes=1, start_seed=100_000 + k, **settings),
                             progress=False) for k in range(args.episodes)]
        episodes = [e for metrics in runs for e in metrics["episodes"]]
        seconds = sum(metrics["seconds"] for metrics in runs)
        results[batched] = seconds
        print(f"{'batched   ' if batched else 'sequential'}: {seconds:7.1f} s, "
              f"{sum(e['steps'] for e in episodes) / seconds:6.0f} env steps/s, mean max reward "
              f"{np.mean([e['max_reward'] for e in episodes]):.3f}, success "
              f"{np.mean([e['success'] for e in episodes]):.0%}", flush=True)
    print(f"speed-up of batching: {results[False] / results[True]:.1f}x "
          f"({args.episodes} episodes, {runs[0]['sampler']}-{runs[0]['num_inference_steps']})")


if __name__ == "__main__":
    main()
