"""Rollout videos for the Diffusion Policy tutorial: frames -> H.264 mp4 or GIF, shown inline
(a leaf: numpy, imageio, Pillow and the ``files`` leaf; IPython when showing one).

Uses imageio with imageio-ffmpeg's bundled FFmpeg for the mp4, Pillow for the GIF. The mp4 is
H.264 in yuv420p with even sides, which browsers, Jupyter and Colab play. A video is moved into
place only once its writer has finished and, for an mp4, FFmpeg counts every frame in it: a
writer stopped early (a Ctrl-C, a full disk) leaves no truncated video under the final name.
"""

from __future__ import annotations

import base64
import os
from collections.abc import Sequence
from pathlib import Path

import imageio.v2 as imageio
import imageio_ffmpeg
import numpy as np
from PIL import Image

from dp_tutorial.files import atomic_path


def _check_frames(frames: Sequence[np.ndarray] | np.ndarray, fps: float) -> np.ndarray:
    """Validate and stack frames into (T, H, W, 3) uint8; check ``fps``."""
    if not isinstance(frames, np.ndarray):
        frames = [np.asarray(f) for f in frames]
        if len(shapes := {f.shape for f in frames}) > 1:
            raise ValueError(f"all frames must have one shape, got shapes {sorted(shapes)}")
        frames = np.stack(frames) if frames else np.empty((0,), np.uint8)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[0] == 0:
        raise ValueError(f"frames must be T >= 1 frames of shape (H, W, 3), got {frames.shape}")
    if frames.dtype != np.uint8:
        raise TypeError(f"frames must be uint8 RGB (0..255), got dtype {frames.dtype}")
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    return frames


def write_mp4(frames, path: str | os.PathLike, fps: float = 10) -> Path:
    """Write frames (list or array of (H, W, 3) uint8) as a browser-playable H.264 mp4."""
    stack = _check_frames(frames, fps)
    # yuv420p halves chroma resolution, so H.264 needs even sides: pad by edge replication.
    pad_h, pad_w = stack.shape[1] % 2, stack.shape[2] % 2
    if pad_h or pad_w:
        stack = np.pad(stack, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    with atomic_path(path) as tmp:
        with imageio.get_writer(tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264",
                                pixelformat="yuv420p", macro_block_size=1,
                                output_params=["-movflags", "+faststart"]) as writer:  # fmt: skip
            for frame in stack:
                writer.append_data(frame)
        try:
            frames_in_file, _ = imageio_ffmpeg.count_frames_and_secs(str(tmp))
        except (OSError, RuntimeError) as error:
            frames_in_file = f"none readable ({str(error).splitlines()[0][:80]})"
        if frames_in_file != len(stack):
            raise OSError(f"writing {path} stopped early: the video holds {frames_in_file} of "
                          f"{len(stack)} frames; nothing was kept")
    return Path(path)


def _gif_delay_ms(fps: float) -> int:
    """The delay each frame of a GIF at ``fps`` carries, in ms: 1000 / fps rounded to 10 ms.

    GIF stores delays in hundredths of a second, so fps 5 -> 200 ms and 10 -> 100 ms are exact,
    while fps 30 -> 30 ms (33.3 Hz) is not. At least 20 ms: browsers show shorter delays
    (0 or 10 ms) as 100 ms, so above 50 fps a GIF plays at 50 fps rather than 10."""
    return 10 * max(2, round(100 / fps))


def write_gif(frames, path: str | os.PathLike, fps: float = 10) -> Path:
    """Write frames (list or array of (H, W, 3) uint8) as a GIF that loops forever, each frame
    shown 1000 / fps ms, rounded to GIF's 10 ms (``_gif_delay_ms``). Pillow stores a run of
    identical frames as one frame shown as long, so reading it back can give fewer frames."""
    stack = _check_frames(frames, fps)
    # Pillow itself, whose `duration` is ms in every version: imageio's v2 mimsave took seconds
    # before its pillow plugin replaced GIF-PIL, and seconds passed as ms round to 0 ms delays.
    images = [Image.fromarray(frame) for frame in stack]
    with atomic_path(path) as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                       duration=_gif_delay_ms(fps), loop=0)  # loop=0: repeat forever
    return Path(path)


def show_video(path: str | os.PathLike, width: int = 384):
    """An IPython display object playing the mp4 (or showing the GIF) at ``path``, embedded as
    base64 so that it plays in Colab and in saved notebooks too."""
    from IPython.display import HTML

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no video at {path}")
    if path.suffix.lower() not in (".mp4", ".gif"):
        raise ValueError(f"show_video plays .mp4 or .gif files, got {path.name!r}")
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    if path.suffix.lower() == ".gif":
        return HTML(f'<img src="data:image/gif;base64,{data}" width="{width}"/>')
    return HTML(f'<video width="{width}" controls autoplay loop muted playsinline>'
                f'<source src="data:video/mp4;base64,{data}" type="video/mp4"></video>')
