"""Batched receding-horizon evaluation of a Diffusion Policy on Push-T, and its CLI
(Chi et al., 2023, Sec. 3.1 closed-loop action sequences; Sec. 5 the Push-T protocol).

    python -m dp_tutorial.evaluate --ckpt runs/cpu/last.pt --out runs/cpu/eval

The paper's protocol by default: 50 episodes from seed 100000 (legacy reset order, as its test
environments), at most 300 steps each; score = mean over episodes of the episode's best reward;
success = coverage > 0.95 at some step. All unfinished environments share one `predict_action`
call per decision, which is where batching pays: the network runs once for 50 environments.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from dp_tutorial.env import DEMO_END_COVERAGE, PushTEnv
from dp_tutorial.policy import DiffusionPolicy
from dp_tutorial.video import write_gif, write_mp4

PAPER_START_SEED = 100_000  # the paper's 50 test seeds are 100000 .. 100049


@dataclass
class EvalConfig:
    """One evaluation. Defaults are the paper's Push-T protocol."""

    episodes: int = 50  # paper
    start_seed: int = PAPER_START_SEED  # paper's test seeds
    max_steps: int = 300  # paper's episode limit (30 s at 10 Hz)
    num_inference_steps: int | None = None  # None: the policy's own default
    sampler: str | None = None  # "ddim" or "ddpm"; None: the policy's own default
    legacy: bool = True  # the paper's test envs set block position before angle
    videos: int = 1  # record the first K episodes
    batched: bool = True  # False: one environment at a time (the baseline batching beats)
    seed: int = 0  # diffusion noise seed: a rerun gives the same rollouts

    def __post_init__(self):
        if self.episodes < 1 or self.max_steps < 1:
            raise ValueError(
                f"episodes={self.episodes}, max_steps={self.max_steps}; both must be >= 1"
            )
        if not 0 <= self.videos <= self.episodes:
            raise ValueError(f"videos={self.videos}; expected 0..episodes={self.episodes}")


def stack_history(histories: list[deque], obs_type: str):
    """Per-env deques of the last To observations -> the policy's batched input (B, To, ...)."""
    if obs_type == "image":
        return {
            "image": np.stack([[o["image"] for o in h] for h in histories]),  # (B, To, 3, H, W)
            "agent_pos": np.stack([[o["agent_pos"] for o in h] for h in histories]),  # (B, To, 2)
        }
    return np.stack([np.stack(list(h)) for h in histories])  # (B, To, D)


def run_episodes(policy: DiffusionPolicy, seeds: list[int], cfg: EvalConfig,
                 record: set[int], generator: torch.Generator,
                 on_episode_done=None) -> tuple[list, dict]:
    """Roll out one environment per seed together; return per-episode results and videos."""
    pcfg = policy.config
    envs = [PushTEnv(obs_type=pcfg.obs_type, legacy=cfg.legacy) for _ in seeds]
    histories, frames = [], {}
    for env, seed in zip(envs, seeds, strict=True):
        obs, _ = env.reset(seed=seed)
        histories.append(deque([obs] * pcfg.obs_horizon, maxlen=pcfg.obs_horizon))
        if seed in record:
            frames[seed] = [env.render()]
    # steps_to_demo_coverage: the first step at the demonstrations' final coverage (0.90), None if
    # never; success needs the last 5% beyond it, which the data never shows.
    results = [{"seed": s, "max_reward": 0.0, "success": False, "steps": 0,
                "steps_to_demo_coverage": None} for s in seeds]
    active = list(range(len(seeds)))
    while active:
        obs_batch = stack_history([histories[i] for i in active], pcfg.obs_type)
        chunk = policy.predict_action(obs_batch, num_inference_steps=cfg.num_inference_steps,
                                      sampler=cfg.sampler, generator=generator)["action"]
        chunk = chunk.cpu().numpy()  # (B_active, Ta, 2)
        still_active = []
        for row, i in enumerate(active):
            env, result = envs[i], results[i]
            for action in chunk[row]:
                obs, reward, terminated, truncated, info = env.step(action)
                histories[i].append(obs)
                result["steps"] += 1
                reached = info["coverage"] >= DEMO_END_COVERAGE
                if reached and result["steps_to_demo_coverage"] is None:
                    result["steps_to_demo_coverage"] = result["steps"]
                result["max_reward"] = max(result["max_reward"], float(reward))
                result["success"] |= bool(terminated)
                if result["seed"] in frames:
                    frames[result["seed"]].append(env.render())
                finished = terminated or truncated or result["steps"] >= cfg.max_steps
                if finished:
                    break
            if not finished:
                still_active.append(i)
            elif on_episode_done:
                on_episode_done(1)
        active = still_active
    for env in envs:
        env.close()
    return results, frames


def evaluate(policy: DiffusionPolicy, cfg: EvalConfig | None = None, out: str | None = None,
             progress: bool = True) -> dict:
    """Run the protocol; write ``metrics.json`` and videos to ``out`` when given."""
    cfg = cfg or EvalConfig()
    policy.eval()
    seeds = [cfg.start_seed + k for k in range(cfg.episodes)]
    record = set(seeds[: cfg.videos])
    generator = torch.Generator(device=policy.device).manual_seed(cfg.seed)
    groups = [seeds] if cfg.batched else [[s] for s in seeds]
    results, frames = [], {}
    started = time.perf_counter()
    with tqdm(total=len(seeds), desc="episodes", disable=not progress) as bar:
        for group in groups:
            group_results, group_frames = run_episodes(policy, group, cfg, record, generator,
                                                       on_episode_done=bar.update)
            results += group_results
            frames.update(group_frames)
    seconds = time.perf_counter() - started
    metrics = {
        "mean_max_reward": float(np.mean([r["max_reward"] for r in results])),
        "success_rate": float(np.mean([r["success"] for r in results])),
        "demo_coverage_rate": float(np.mean([r["steps_to_demo_coverage"] is not None
                                             for r in results])),
        "episodes": results,
        # The sampler predict_action used, so its defaults are decided in one place.
        "num_inference_steps": len(
            policy.make_sampler(cfg.num_inference_steps, cfg.sampler).timesteps
        ),
        "sampler": cfg.sampler or policy.config.sampler,
        "int8": policy.is_int8,
        "seconds": seconds,
        "config": dataclasses.asdict(cfg),
    }
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(metrics, out / "metrics.json")
        for seed, episode_frames in frames.items():
            write_mp4(episode_frames, out / f"episode_{seed}.mp4", fps=10)
            write_gif(episode_frames[::2], out / f"episode_{seed}.gif", fps=5)
    return metrics


def write_json_atomic(obj, path: Path) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=2)
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m dp_tutorial.evaluate",
        description="Evaluate a Diffusion Policy checkpoint on Push-T (the paper's protocol).",
    )
    parser.add_argument("--ckpt", required=True, help="checkpoint written by dp_tutorial.train")
    parser.add_argument("--out", required=True, help="folder for metrics.json and videos")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--start-seed", type=int, default=PAPER_START_SEED)
    parser.add_argument("--max-steps", type=int, default=300)
    parser.add_argument("--num-inference-steps", type=int, help="default: the policy's own")
    parser.add_argument("--sampler", choices=("ddim", "ddpm"), help="default: the policy's own")
    parser.add_argument("--videos", type=int, default=1, help="record the first K episodes")
    parser.add_argument("--sequential", action="store_true",
                        help="one environment at a time (to measure what batching buys)")
    parser.add_argument("--seed", type=int, default=0, help="diffusion noise seed")
    parser.add_argument("--raw", action="store_true", help="use raw instead of EMA weights")
    parser.add_argument("--int8", action="store_true",
                        help="run the UNet with int8 weights (CPU only; faster at small batches)")
    parser.add_argument("--device", help="cuda, mps or cpu (default: CUDA if available)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    try:
        cfg = EvalConfig(episodes=args.episodes, start_seed=args.start_seed,
                         max_steps=args.max_steps, num_inference_steps=args.num_inference_steps,
                         sampler=args.sampler, videos=args.videos, batched=not args.sequential,
                         seed=args.seed)
        device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
        policy = DiffusionPolicy.load(args.ckpt, use_ema=not args.raw).to(device)
        if args.int8:
            try:
                policy = policy.to_int8()
            except RuntimeError as err:  # this torch lacks the int8 kernels
                raise ValueError(f"--int8: {err}; run without --int8") from err
        metrics = evaluate(policy, cfg, out=args.out, progress=not args.no_progress)
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(f"mean max reward {metrics['mean_max_reward']:.3f}, success "
          f"{metrics['success_rate']:.0%} (the demonstrations' final {DEMO_END_COVERAGE:.2f} "
          f"coverage: {metrics['demo_coverage_rate']:.0%}) over {cfg.episodes} episodes "
          f"({metrics['sampler']}-{metrics['num_inference_steps']}, {metrics['seconds']:.0f} s); "
          f"wrote {Path(args.out) / 'metrics.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
