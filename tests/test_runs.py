"""Run folders and what a run keeps: a folder has one owner at a time, nothing a run did not
write is touched, resume takes everything from the checkpoint (and refuses other data), a
folder that never got a checkpoint holds no run, and interrupted evaluations and failing video
writers leave nothing half-written under a final name."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from dp_tutorial.evaluate import EvalConfig, evaluate, write_outputs
from dp_tutorial.files import temp_path_for
from dp_tutorial.policy import DiffusionPolicy, PolicyConfig
from dp_tutorial.runs import FolderInUse, RunFolder
from dp_tutorial.train import RUN_FILES, main, make_config, train

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "dp_tutorial.train", "--preset", "tiny", "--obs", "keypoints",
            "--no-progress", *args]


def wait_for(path: Path, proc: subprocess.Popen, seconds: float = 120) -> None:
    deadline = time.monotonic() + seconds
    while not (path.exists() and path.stat().st_size):
        assert proc.poll() is None, proc.communicate()[1]
        assert time.monotonic() < deadline, f"no {path.name} within {seconds} s"
        time.sleep(0.02)


def log_of(folder: Path) -> list[tuple]:
    lines = [json.loads(x) for x in (folder / "log.jsonl").read_text().splitlines()]
    return [(x["epoch"], x["step"], x["train_loss"], x["val_loss"]) for x in lines]


# ---------------------------------------------------------------- the folder


def test_the_folder_refuses_what_would_lose_data(tmp_path):
    with pytest.raises(ValueError, match="--out is empty"):
        RunFolder("", RUN_FILES)
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(FileExistsError, match="is a file, not a folder"):
        RunFolder(tmp_path / "a_file", RUN_FILES).__enter__()
    with pytest.raises(FileNotFoundError, match="--resume: no checkpoint"):
        RunFolder(tmp_path / "none", RUN_FILES, "resume").__enter__()
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "last.pt").write_bytes(b"a run")
    with pytest.raises(FileExistsError, match="--resume to continue it or --overwrite"):
        RunFolder(tmp_path / "run", RUN_FILES).__enter__()


def test_one_owner_at_a_time_and_the_lock_goes_with_the_owner(tmp_path):
    with RunFolder(tmp_path / "run", RUN_FILES), pytest.raises(FolderInUse, match="in use"):
        RunFolder(tmp_path / "run", RUN_FILES, "overwrite").__enter__()
    with RunFolder(tmp_path / "run", RUN_FILES, "overwrite"):  # released: free again
        pass


def test_a_folder_that_never_got_a_checkpoint_holds_no_run(synthetic_data, tmp_path, capsys):
    out = tmp_path / "r"
    out.mkdir()
    (out / "config.json").write_text('{"a run killed": "before its first checkpoint"}')
    args = ["--preset", "tiny", "--out", str(out), "--epochs", "1", "--no-progress",
            "--data", str(synthetic_data)]
    assert main([*args, "--resume"]) == 1
    assert "--resume: no checkpoint" in capsys.readouterr().err  # and not "pass --resume"
    assert main(args) == 0  # a new run, without --overwrite
    assert json.loads((out / "config.json").read_text())["epochs"] == 1


def test_an_empty_out_is_refused_in_one_line(synthetic_data, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["--preset", "tiny", "--out", "", "--data", str(synthetic_data)]) == 1
    err = capsys.readouterr().err
    assert "--out is empty" in err and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == []  # nothing written into the current folder


@pytest.mark.slow
def test_two_trainings_racing_for_one_folder(synthetic_data, tmp_path):
    out = tmp_path / "race"
    first = subprocess.Popen(cli("--out", str(out), "--epochs", "40", "--data",
                                 str(synthetic_data)), cwd=REPO, env=ENV, stderr=subprocess.PIPE,
                             text=True)
    try:
        wait_for(out / "config.json", first)
        second = subprocess.run(cli("--out", str(out), "--epochs", "1", "--seed", "5", "--data",
                                    str(synthetic_data), "--overwrite"), cwd=REPO, env=ENV,
                                capture_output=True, text=True, timeout=120)
        assert second.returncode == 1 and "in use by another training" in second.stderr
    finally:
        first.send_signal(signal.SIGINT)
        first.communicate(timeout=120)
    saved = torch.load(out / "last.pt", weights_only=True)
    config = json.loads((out / "config.json").read_text())
    assert config["seed"] == saved["train_config"]["seed"] == 0  # one run's files, not two


def test_two_evaluations_into_one_folder(tmp_path, keypoint_policy):
    with RunFolder(tmp_path / "eval", ("metrics.json",), kind="evaluation"), \
            pytest.raises(FolderInUse):
        evaluate(keypoint_policy, EvalConfig(episodes=1, max_steps=4, videos=0),
                 out=tmp_path / "eval", progress=False)


# ---------------------------------------------------------------- resume from the checkpoint


def test_resume_reads_only_the_checkpoint(synthetic_data, tmp_path):
    out, data = tmp_path / "r", str(synthetic_data)
    flags = ["--out", str(out), "--data", data, "--no-progress"]
    assert main(["--preset", "tiny", "--epochs", "1", "--lr", "2e-3", *flags]) == 0
    (out / "config.json").write_text("{hand-edited, and broken")
    (out / "log.jsonl").unlink()
    assert main(["--resume", "--epochs", "2", *flags]) == 0  # no refusal over unread files
    assert json.loads((out / "config.json").read_text())["lr"] == 2e-3  # the run's own


def test_resume_on_other_data_is_refused_naming_both(synthetic_data, tmp_path, capsys):
    from synthetic import training_store

    other = training_store(tmp_path / "other")  # the same layout, other values
    arrays = tmp_path / "other" / "pusht_cchi_v7_replay.zarr" / "data" / "action"
    assert arrays.exists()
    import zarr

    root = zarr.open_group(str(tmp_path / "other" / "pusht_cchi_v7_replay.zarr"), mode="r+")
    root["data/action"][:5] = np.float32(1.0)
    out = str(tmp_path / "r")
    assert main(["--preset", "tiny", "--out", out, "--epochs", "1", "--data", str(synthetic_data),
                 "--no-progress"]) == 0
    assert main(["--out", out, "--resume", "--epochs", "2", "--data", str(other),
                 "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "holds other demonstrations" in err and str(other) in err
    assert str(synthetic_data) in err and err.count("\n") == 1


def _saved_run(synth_cfg):
    train(synth_cfg, progress=False)
    return Path(synth_cfg.out) / "last.pt"


@pytest.mark.parametrize(("edit", "message"), [
    (lambda c: c.update(format=1), "format 1; this version reads format 2"),
    (lambda c: c["config"].update(down_dims=[8, 16, 32]), "its weights do not fit its settings"),
    (lambda c: c["stats"]["obs"].update(min=[0.0] * 3), "statistics do not fit its settings"),
    (lambda c: c["config"].update(colour="red"), r"unknown policy settings \['colour'\]"),
])
def test_a_checkpoint_that_does_not_fit_is_one_line(synthetic_data, tmp_path, capsys, edit,
                                                    message):
    path = _saved_run(make_config("tiny", "keypoints", str(tmp_path / "r"), epochs=1,
                                  data=str(synthetic_data)))
    checkpoint = torch.load(path, weights_only=True)
    edit(checkpoint)
    torch.save(checkpoint, path)
    with pytest.raises(ValueError, match=message):
        DiffusionPolicy.load(path)
    assert main(["--out", str(path.parent), "--resume", "--epochs", "2", "--no-progress",
                 "--data", str(synthetic_data)]) == 1
    err = capsys.readouterr().err
    assert str(path) in err and err.count("\n") == 1


# ---------------------------------------------------------------- signals and kills, for real


@pytest.mark.slow
@pytest.mark.parametrize("how", ["SIGTERM", "kill -9"])
def test_a_killed_or_terminated_run_resumes_exactly(synthetic_data, tmp_path, how):
    base = ["--epochs", "4", "--data", str(synthetic_data), "--threads", "1"]
    subprocess.run(cli("--out", str(tmp_path / "ref"), *base), cwd=REPO, env=ENV, check=True,
                   capture_output=True, timeout=300)
    out = tmp_path / "run"
    proc = subprocess.Popen(cli("--out", str(out), *base), cwd=REPO, env=ENV,
                            stderr=subprocess.PIPE, text=True)
    wait_for(out / "last.pt", proc)  # the first checkpoint (each epoch's, in the tiny preset)
    proc.send_signal(signal.SIGTERM if how == "SIGTERM" else signal.SIGKILL)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode in ((130, 0) if how == "SIGTERM" else (-9,)), err
    if how == "SIGTERM" and proc.returncode == 130:
        assert "continue with --resume" in err
    done = subprocess.run(cli("--out", str(out), "--resume", *base), cwd=REPO, env=ENV,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert log_of(out) == log_of(tmp_path / "ref")  # bit for bit
    assert not list(out.glob(".*dp-tmp*"))


# ---------------------------------------------------------------- evaluation's files


def _frames(n=6):
    return [np.full((32, 32, 3), 10 * i, np.uint8) for i in range(n)]


def test_ctrl_c_while_writing_an_evaluation_says_what_was_written(tmp_path, monkeypatch):
    import dp_tutorial.evaluate as ev

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(ev, "write_gif", interrupted)
    with RunFolder(tmp_path / "eval", ev.EVAL_FILES, kind="evaluation") as folder, \
            pytest.raises(ev.EvaluationInterrupted) as caught:
        write_outputs(folder, {"success_rate": 0.5}, {100000: _frames()})
    message = str(caught.value)
    assert "metrics.json, episode_100000.mp4" in message and "1 of the 3 files" in message
    assert sorted(p.name for p in (tmp_path / "eval").iterdir()) == ["episode_100000.mp4",
                                                                    "metrics.json"]


def test_a_video_writer_that_stops_early_leaves_no_video(tmp_path, monkeypatch):
    import imageio_ffmpeg

    from dp_tutorial.video import write_mp4

    real = imageio_ffmpeg.count_frames_and_secs
    monkeypatch.setattr(imageio_ffmpeg, "count_frames_and_secs",
                        lambda path: (real(path)[0] - 2, 0.0))  # as if FFmpeg died early
    with pytest.raises(OSError, match="stopped early: the video holds 4 of 6 frames"):
        write_mp4(_frames(), tmp_path / "episode.mp4")
    assert list(tmp_path.iterdir()) == []
    temp = temp_path_for(tmp_path / "episode.mp4")
    assert temp.name.startswith(".episode.mp4.") and temp.suffix == ".mp4"


def test_a_cli_evaluation_interrupted_during_rollouts_writes_nothing(tmp_path, monkeypatch,
                                                                      capsys):
    from tiny_policies import TINY, low_dim_stats

    import dp_tutorial.evaluate as ev

    torch.manual_seed(0)
    path = DiffusionPolicy(PolicyConfig(obs_type="keypoints", **TINY),
                           low_dim_stats(20)).save(tmp_path / "p.pt")

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(ev, "rollout", interrupted)
    assert ev.main(["--ckpt", str(path), "--out", str(tmp_path / "eval"), "--no-progress"]) == 130
    assert "during the rollouts: nothing was written" in capsys.readouterr().err
    assert not (tmp_path / "eval" / "metrics.json").exists()
