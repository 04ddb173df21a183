"""Speed and fidelity of dp_tutorial.env's Push-T: steps/s with random actions, replay error.

Usage: python benchmarks/bench_env.py [--steps 3000] [--data PATH]
Prints image and state env steps/s (single process, random uniform actions, resetting on
termination or after 300 steps), then, when the real data is found, replay / keypoint / render
fidelity against it.
"""

import argparse
import time

import numpy as np

from dp_tutorial.env import PushTEnv, block_keypoints, render_frame


def steps_per_second(obs_type: str, steps: int, seed: int = 0) -> tuple[float, float]:
    """(steps per wall-clock second, steps per CPU second of this process). On a shared machine
    the second is what an idle machine would give; on an idle one they agree."""
    env = PushTEnv(obs_type=obs_type)
    env.reset(seed=seed)
    actions = np.random.default_rng(seed).uniform(0, 512, size=(steps, 2))
    start, cpu_start, t = time.perf_counter(), time.process_time(), 0
    for action in actions:
        _, _, terminated, _, _ = env.step(action)
        t += 1
        if terminated or t == 300:
            env.reset()
            t = 0
    return steps / (time.perf_counter() - start), steps / (time.process_time() - cpu_start)


def fidelity(data: str | None) -> None:
    from dp_tutorial.store import get_data_path, open_pusht_zarr

    root = open_pusht_zarr(get_data_path(data))
    ends = np.asarray(root["meta/episode_ends"][:])
    state, action = np.asarray(root["data/state"][:]), np.asarray(root["data/action"][:])
    starts = np.r_[0, ends[:-1]]
    env, errors = PushTEnv(), []
    for s, e in zip(starts, ends, strict=True):
        env.reset(options={"reset_to_state": state[s]})
        replayed = np.stack([env.step(a)[0] for a in action[s : e - 1]])  # (T - 1, 5)
        errors.append(np.abs(replayed[:, :4] - state[s + 1 : e, :4]).max())
    errors = np.array(errors)
    print(f"replay: {np.sum(errors < 0.001)} / {len(errors)} episodes within 0.001 px, "
          f"{np.sum(errors < 0.01)} within 0.01 px, {np.sum(errors < 1)} within 1 px")  # fmt: skip
    keypoints = np.stack([block_keypoints(p) for p in state[:, 2:5].astype(np.float64)])
    kp_error = np.linalg.norm(keypoints - root["data/keypoint"][:], axis=-1).max(axis=1)
    print(f"keypoints: median {np.median(kp_error):.2g} px, {np.sum(kp_error <= 1)} / "
          f"{len(kp_error)} frames within 1 px, max {kp_error.max():.2f} px")  # fmt: skip
    frames = np.linspace(0, len(state) - 1, 256).astype(int)
    images = root["data/img"]
    mad = np.mean([np.abs(render_frame(state[i], 96) - images[i]).mean() for i in frames])
    print(f"render: mean abs diff {mad:.3f} (0..255) over {len(frames)} frames")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="steps timed per env")
    parser.add_argument("--data", default=None, help="Push-T store (default: $DP_TUTORIAL_DATA)")
    parser.add_argument("--no-fidelity", action="store_true", help="skip the real-data checks")
    args = parser.parse_args()
    for obs_type in ("image", "state"):
        wall, cpu = steps_per_second(obs_type, args.steps)
        print(f"{obs_type:>5} env: {wall:,.0f} steps/s ({cpu:,.0f} per CPU-second)")
    if not args.no_fidelity:
        fidelity(args.data)


if __name__ == "__main__":
    main()
