"""Training on the tiny preset with the real data: logs, checkpoints, exact resume, refusals."""

import json

import pytest
import torch

from dp_tutorial import train as train_mod
from dp_tutorial.policy import DiffusionPolicy, PolicyConfig
from dp_tutorial.train import TrainConfig, TrainingDiverged, main, make_config, train


@pytest.fixture
def tiny(data_root, tmp_path):
    def make(name="run", obs="keypoints", **overrides):
        return make_config("tiny", obs, str(tmp_path / name), data=str(data_root), **overrides)

    return make


def test_tiny_run_writes_log_curve_and_loadable_checkpoint(tiny):
    cfg = tiny()
    history = train(cfg, progress=False)
    assert [h["epoch"] for h in history] == [1, 2]
    assert all(h["train_loss"] > 0 and h["val_loss"] > 0 for h in history)
    out = train_mod.Path(cfg.out)
    lines = (out / "log.jsonl").read_text().splitlines()
    assert [json.loads(line)["train_loss"] for line in lines] == [h["train_loss"] for h in history]
    assert (out / "loss_curve.png").stat().st_size > 1000
    raw = torch.load(out / "last.pt", weights_only=True)
    assert raw["epoch"] == 2 and raw["step"] == history[-1]["step"]
    assert {"optimizer", "lr_scheduler", "ema", "rng", "ema_model", "model"} <= set(raw)
    ema_policy = DiffusionPolicy.load(out / "last.pt")
    raw_policy = DiffusionPolicy.load(out / "last.pt", use_ema=False)
    ema_w = next(iter(ema_policy.state_dict().values()))
    raw_w = next(iter(raw_policy.state_dict().values()))
    assert not torch.equal(ema_w, raw_w)  # the EMA really is a separate set of weights


def test_interrupted_and_resumed_run_repeats_the_uninterrupted_losses(tiny, monkeypatch):
    reference = train(tiny("full", epochs=3), progress=False)

    real_loss = DiffusionPolicy.compute_loss
    calls = {"n": 0}

    def interrupt_midway(self, batch):
        calls["n"] += self.training  # validation (EMA copy, eval mode) does not count
        # Two batches into the second epoch.
        if self.training and calls["n"] == reference[0]["step"] + 2:
            raise KeyboardInterrupt
        return real_loss(self, batch)

    cfg = tiny("interrupted", epochs=3)
    monkeypatch.setattr(DiffusionPolicy, "compute_loss", interrupt_midway)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, progress=False)
    monkeypatch.setattr(DiffusionPolicy, "compute_loss", real_loss)
    resumed = train(cfg, resume=True, progress=False)

    assert [h["epoch"] for h in resumed] == [1, 2, 3]
    for a, b in zip(reference, resumed, strict=True):
        assert a["train_loss"] == b["train_loss"] and a["val_loss"] == b["val_loss"]
        assert a["step"] == b["step"]


def test_existing_run_is_refused_unless_resume_or_overwrite(tiny):
    cfg = tiny(epochs=1)
    train(cfg, progress=False)
    with pytest.raises(FileExistsError, match="--resume.*--overwrite"):
        train(cfg, progress=False)
    assert train(cfg, overwrite=True, progress=False)[-1]["epoch"] == 1


def test_resume_with_another_observation_type_names_the_mismatch(tiny):
    cfg = tiny(epochs=1)
    train(cfg, progress=False)
    with pytest.raises(ValueError, match="obs_type: checkpoint 'keypoints' vs requested 'state'"):
        train(make_config("tiny", "state", cfg.out, data=cfg.data), resume=True, progress=False)


def test_resume_without_checkpoint_is_a_clear_error(tiny):
    with pytest.raises(FileNotFoundError, match="--resume: no checkpoint"):
        train(tiny("never"), resume=True, progress=False)


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tiny, monkeypatch):
    cfg = tiny(epochs=1)
    train(cfg, progress=False)
    before = torch.load(train_mod.Path(cfg.out) / "last.pt", weights_only=True)["model"]

    def nan_loss(self, batch):
        return torch.tensor(float("nan"), requires_grad=True)

    monkeypatch.setattr(DiffusionPolicy, "compute_loss", nan_loss)
    with pytest.raises(TrainingDiverged, match="loss is nan"):
        train(make_config("tiny", "keypoints", cfg.out, data=cfg.data, epochs=2), resume=True,
              progress=False)
    after = torch.load(train_mod.Path(cfg.out) / "last.pt", weights_only=True)["model"]
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_config_checks_and_cli(capsys, tmp_path):
    with pytest.raises(ValueError, match="batch_size=0"):
        TrainConfig(batch_size=0)
    with pytest.raises(ValueError, match="obs_type='state' but policy.obs_type='image'"):
        TrainConfig(obs_type="state", policy=PolicyConfig(obs_type="image"))
    with pytest.raises(ValueError, match="preset='huge'"):
        make_config("huge", "state", "x")
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "--preset" in capsys.readouterr().out
    assert main(["--preset", "tiny", "--out", str(tmp_path / "none"), "--resume"]) == 1
    assert "--resume: no checkpoint" in capsys.readouterr().err


def test_tiny_image_run_trains(tiny):
    history = train(tiny("image", obs="image", epochs=1), progress=False)
    assert history[-1]["train_loss"] > 0
