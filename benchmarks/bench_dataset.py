"""Benchmark the Push-T image dataset: samples/s through a DataLoader, and peak memory to build it.

    python benchmarks/bench_dataset.py [--data PATH] [--batch-size 64] [--batches 150]

1. Peak resident memory (``ru_maxrss``) of a fresh process that builds ``PushTImageDataset`` on the
   whole recording, next to one that only imports torch and the module (the floor).
2. Samples/s at batch 64, single process: per-sample ``__getitem__`` + ``default_collate`` (what a
   plain Dataset does) against ``make_dataloader``'s one ``__getitems__`` gather per batch, with
   float32 frames in [0, 1] (the default) and with uint8 frames (``image_dtype=torch.uint8``,
   what ``train.py`` uses: the policy converts them on its device).

``--threads`` (default 1) sets torch's intra-op threads for the timing, as in DataLoader workers:
on a busy shared machine, torch's pool turns each small ``default_collate`` stack into a stall
(70 ms a batch measured here with 2 threads), which would flatter the batched path.
"""

import argparse
import copy
import subprocess
import sys
import time

import torch
from torch.utils.data import DataLoader, Dataset

from dp_tutorial.dataset import PushTImageDataset, make_dataloader
from dp_tutorial.store import get_data_path

PEAK_RSS = """
import resource, sys, time
from dp_tutorial.dataset import PushTImageDataset
start = time.perf_counter()
if sys.argv[1] == "build":
    PushTImageDataset(sys.argv[2])
elapsed = time.perf_counter() - start
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, elapsed)  # Linux: KiB -> MiB
"""


class PerSample(Dataset):
    """The dataset seen only through ``__getitem__``: the DataLoader fetches and collates 1 by 1."""

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, index):
        return self.dataset[index]


def peak_rss(mode: str, path: str) -> tuple[float, float]:
    """(peak MiB, seconds) of a fresh process that imports, and builds the dataset if asked."""
    out = subprocess.run(
        [sys.executable, "-c", PEAK_RSS, mode, path], check=True, capture_output=True, text=True
    ).stdout.split()
    return float(out[0]), float(out[1])


def samples_per_second(loader: DataLoader, batches: int) -> float:
    """Throughput over ``batches`` batches after a few warm-up ones."""
    iterator = iter(loader)
    for _ in range(5):
        next(iterator)
    start, seen = time.perf_counter(), 0
    for _ in range(batches):
        seen += len(next(iterator)["action"])
    return seen / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=None, help="store or folder (default: get_data_path())")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--batches", type=int, default=150)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    path = str(get_data_path(args.data, download=False))

    floor, _ = peak_rss("import", path)
    peak, build_s = peak_rss("build", path)
    print(f"peak RSS, import torch + dataset module: {floor:7.0f} MiB")
    print(f"peak RSS, build PushTImageDataset:      {peak:7.0f} MiB  (built in {build_s:.1f} s)")

    dataset = PushTImageDataset(path)
    frames_mib = dataset.frames.nbytes / 2**20
    print(f"{len(dataset)} windows; frames in memory: {frames_mib:.0f} MiB as uint8")
    loaders = {
        "per-sample __getitem__ + default_collate": DataLoader(
            PerSample(dataset), batch_size=args.batch_size, shuffle=True
        ),
        "batched __getitems__ (make_dataloader)": make_dataloader(dataset, args.batch_size),
    }
    # The same gather handing on uint8 frames, as train.py does: the policy converts them on its
    # device (free on a GPU, and 4x fewer bytes to pin and copy there).
    stored = copy.copy(dataset)  # shares the frames: no second decode of the store
    stored.image_dtype = torch.uint8
    loaders["batched, uint8 frames (what train.py uses)"] = make_dataloader(stored, args.batch_size)
    rates = {name: samples_per_second(loader, args.batches) for name, loader in loaders.items()}
    for name, rate in rates.items():
        print(
            f"{name:42s} {rate:7.0f} samples/s  (batch {args.batch_size}, 0 workers, "
            f"{args.threads} torch threads)"
        )
    baseline, batched, uint8 = rates.values()
    print(f"speed-up: {batched / baseline:.1f}x with float32 frames, "
          f"{uint8 / baseline:.1f}x with uint8 frames")


if __name__ == "__main__":
    main()
