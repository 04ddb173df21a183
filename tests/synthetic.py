"""Synthetic Push-T stores for tests that must run without the real data: the real layout and
dtypes, with values that encode their frame number so that tests can tell which frame they got;
and the reference Colab's per-sample window function, which the vectorized one must equal."""

from pathlib import Path

import numpy as np
import zarr

STORE_NAME = "pusht_cchi_v7_replay.zarr"
TINY_LENGTHS = (6, 9, 3, 12)  # the third episode is shorter than any 8-step window
TRAINING_LENGTHS = (40, 36, 44, 32, 48)  # enough windows for the tiny preset to train on


def tiny_arrays(lengths=TINY_LENGTHS, image_size=8) -> dict[str, np.ndarray]:
    """Push-T-shaped arrays whose values encode their frame number (frame f: state[f, 0] = f)."""
    n = sum(lengths)
    frame = np.arange(n, dtype=np.float32)
    return {
        "meta/episode_ends": np.cumsum(lengths).astype(np.int64),
        "data/state": np.stack([frame, -frame, 2 * frame, frame % 5, np.full(n, 0.5)], 1),
        "data/action": np.stack([frame + 0.5, 3 * frame], 1).astype(np.float32),
        "data/keypoint": (frame[:, None, None] + np.arange(18).reshape(1, 9, 2)).astype(np.float32),
        "data/img": (frame[:, None, None, None] * 7 + np.arange(3))
        % 256
        * np.ones((1, image_size, image_size, 1), np.float32),
    }


def write_store(root: zarr.Group, skip=(), chunk=4, lengths=TINY_LENGTHS, image_size=8) -> None:
    """The arrays as a zarr store, in chunks of a few frames (so reads cross chunks)."""
    for key, value in tiny_arrays(lengths, image_size).items():
        if key not in skip:
            value = value.astype(np.int64 if key.startswith("meta") else np.float32)
            put_array(root, key, value, chunks=(chunk, *value.shape[1:]))


def training_store(folder: Path) -> Path:
    """A folder holding a synthetic store the tiny preset trains on (96 x 96 frames)."""
    write_store(zarr.open_group(str(folder / STORE_NAME), mode="w"), chunk=16,
                lengths=TRAINING_LENGTHS, image_size=96)
    return folder


def sample_sequence(train_data, sequence_length, buffer_start_idx, buffer_end_idx,
                    sample_start_idx, sample_end_idx) -> dict[str, np.ndarray]:
    """One window of every array, as the reference Colab cuts it: the real frames in the
    middle, the episode's edge frames repeated as padding: ``(sequence_length, ...)`` each."""
    if buffer_end_idx - buffer_start_idx != sample_end_idx - sample_start_idx or not (
        0 <= sample_start_idx < sample_end_idx <= sequence_length
    ):
        raise ValueError(f"inconsistent window: buffer [{buffer_start_idx}, {buffer_end_idx}) "
                         f"into sample [{sample_start_idx}, {sample_end_idx})")
    window = {}
    for key, array in train_data.items():
        real = array[buffer_start_idx:buffer_end_idx]
        out = np.empty((sequence_length, *array.shape[1:]), dtype=array.dtype)
        out[:sample_start_idx] = real[0]  # before the episode: its first frame
        out[sample_start_idx:sample_end_idx] = real
        out[sample_end_idx:] = real[-1]  # after the episode: its last frame
        window[key] = out
    return window


def chunk_files(store: Path, key: str) -> list[Path]:
    """The chunk files of one array of a directory store (to damage them in tests)."""
    folder = store / key
    return sorted(p for p in folder.rglob("*") if p.is_file() and not p.name.startswith(".")
                  and p.name not in ("zarr.json", ".zarray", ".zattrs"))


def put_array(root, key: str, value: np.ndarray, chunks=None) -> None:
    """``root[key] = value`` as a zarr array (create, then fill: every zarr 3 release can)."""
    array = root.create_array(key, shape=value.shape, dtype=value.dtype,
                              chunks=chunks or value.shape)
    array[...] = value
