"""dp_tutorial.video: mp4 and GIF written atomically, read back with the right frames."""

import imageio.v2 as imageio
import numpy as np
import pytest

from dp_tutorial.video import show_video, write_gif, write_mp4


def _frames(n=7, h=50, w=66):
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    return [np.roll(base, 3 * i, axis=1) for i in range(n)]


def test_mp4_reads_back_h264(tmp_path):
    path = write_mp4(_frames(), tmp_path / "sub" / "clip.mp4", fps=10)
    reader = imageio.get_reader(path)
    meta = reader.get_meta_data()
    frames = [f for f in reader]
    assert meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p")
    assert len(frames) == 7 and frames[0].shape == (50, 66, 3)
    assert [p.name for p in path.parent.iterdir()] == ["clip.mp4"]  # no temp file left behind


def test_mp4_pads_odd_sizes_to_even(tmp_path):
    path = write_mp4(np.stack(_frames(h=51, w=65)), tmp_path / "odd.mp4")
    assert imageio.get_reader(path).get_data(0).shape == (52, 66, 3)


def test_gif_reads_back(tmp_path):
    path = write_gif(_frames(n=5), tmp_path / "clip.gif", fps=5)
    frames = imageio.mimread(path)
    assert len(frames) == 5 and frames[0].shape[:2] == (50, 66)


def _gif_delays(path):
    """Each frame's delay in ms and the loop count, as Pillow reads them from the file."""
    from PIL import Image, ImageSequence

    with Image.open(path) as im:
        return [f.info.get("duration") for f in ImageSequence.Iterator(im)], im.info.get("loop")


@pytest.mark.parametrize("fps, delay_ms", [(5, 200), (10, 100), (30, 30), (1000, 20)])
def test_gif_frames_carry_the_delay_of_their_fps_and_loop(tmp_path, fps, delay_ms):
    # GIF stores delays in 10 ms steps: fps 30 rounds to 30 ms; browsers show under 20 ms as 100
    delays, loop = _gif_delays(write_gif(_frames(n=6), tmp_path / "clip.gif", fps=fps))
    assert delays == [delay_ms] * 6 and loop == 0  # loop 0: forever


def test_gif_repeated_frames_keep_their_time(tmp_path):
    a, b = _frames(n=2)
    delays, _ = _gif_delays(write_gif([a, b, b, b, a], tmp_path / "hold.gif", fps=5))
    assert delays == [200, 600, 200]  # Pillow stores a held frame once, shown as long


@pytest.mark.parametrize(
    "frames, error",
    [([], ValueError), (np.zeros((3, 8, 8), np.uint8), ValueError),
     ([np.zeros((8, 8, 3), np.uint8), np.zeros((8, 9, 3), np.uint8)], ValueError),
     (np.zeros((2, 8, 8, 4), np.uint8), ValueError), (np.zeros((2, 8, 8, 3)), TypeError)],
)  # fmt: skip
def test_bad_frames_raise(tmp_path, frames, error):
    with pytest.raises(error, match="frame"):
        write_mp4(frames, tmp_path / "x.mp4")
    with pytest.raises(error, match="frame"):
        write_gif(frames, tmp_path / "x.gif")
    assert not list(tmp_path.iterdir())


def test_show_video_embeds_base64(tmp_path):
    path = write_mp4(_frames(), tmp_path / "clip.mp4")
    html = show_video(path, width=200).data
    assert "data:video/mp4;base64," in html and 'width="200"' in html
    with pytest.raises(FileNotFoundError):
        show_video(tmp_path / "missing.mp4")


def test_videos_get_the_permissions_of_a_normal_file(tmp_path):
    import os
    import stat

    old = os.umask(0o027)
    try:
        path = write_gif(_frames(3), tmp_path / "clip.gif")
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o640
