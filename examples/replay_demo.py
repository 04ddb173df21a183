"""Replay a real Push-T demonstration in dp_tutorial's environment and save it as an mp4.

    python examples/replay_demo.py [EPISODE] [--out runs/replay/episode_000.mp4] [--data PATH]

Finds the demonstrations through --data, $DP_TUTORIAL_DATA or data/ (see data/README.md),
replays the episode's recorded actions from its recorded first state and reports how far the
replayed block drifts from the recording (docs/results.md gives the figures for all 206).
"""

import argparse
from pathlib import Path

import numpy as np

from dp_tutorial.env import replay
from dp_tutorial.store import get_data_path, open_pusht_zarr
from dp_tutorial.video import write_mp4


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("episode", nargs="?", type=int, default=0, help="episode index (0..205)")
    parser.add_argument("--out", type=Path, default=None,
                        help="mp4 path (default runs/replay/episode_NNN.mp4)")  # fmt: skip
    parser.add_argument("--data", default=None, help="Push-T store or the folder holding it")
    parser.add_argument("--size", type=int, default=256, help="video side in pixels")
    args = parser.parse_args()

    root = open_pusht_zarr(get_data_path(args.data))
    ends = np.asarray(root["meta/episode_ends"][:])
    if not 0 <= args.episode < len(ends):
        parser.error(f"episode must be in 0..{len(ends) - 1}, got {args.episode}")
    start, end = (0 if args.episode == 0 else int(ends[args.episode - 1])), int(ends[args.episode])
    recorded = np.asarray(root["data/state"][start:end])  # (T, 5)
    actions = np.asarray(root["data/action"][start : end - 1])  # (T - 1, 2)

    states, frames = replay(recorded[0], actions, video_size=args.size)
    drift = np.abs(states[:, :4] - recorded[:, :4]).max()
    out = args.out or Path("runs/replay") / f"episode_{args.episode:03d}.mp4"
    write_mp4(frames, out, fps=10)
    print(f"episode {args.episode}: {len(frames)} frames, max drift from the record {drift:.2g} px")
    print(f"wrote {out.resolve()}")


if __name__ == "__main__":
    main()
