"""Batched receding-horizon evaluation: protocol, metrics file, videos, CLI."""

import json

import numpy as np
import pytest
import torch

import dp_tutorial.policy
from dp_tutorial.env import DEMO_END_COVERAGE, GOAL_POSE, SUCCESS_COVERAGE, PushTEnv
from dp_tutorial.evaluate import EvalConfig, evaluate, main, stack_history
from dp_tutorial.policy import DiffusionPolicy, PolicyConfig, int8_available

TINY = dict(down_dims=(16, 32, 64), diffusion_step_embed_dim=16, num_inference_steps=3)


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    stats = {
        "obs": {"min": np.zeros(20, np.float32), "max": np.full(20, 512.0, np.float32)},
        "action": {"min": np.full(2, 20.0, np.float32), "max": np.full(2, 490.0, np.float32)},
    }
    return DiffusionPolicy(PolicyConfig(obs_type="keypoints", **TINY), stats).eval()


def test_metrics_follow_the_protocol_and_files_are_written(policy, tmp_path):
    cfg = EvalConfig(episodes=3, max_steps=20, videos=1)
    metrics = evaluate(policy, cfg, out=tmp_path, progress=False)
    episodes = metrics["episodes"]
    assert [e["seed"] for e in episodes] == [100000, 100001, 100002]
    assert all(0 < e["steps"] <= 20 for e in episodes)
    # Actions come in chunks of action_horizon = 8 unless an episode ends first.
    assert all(e["steps"] == 20 or e["success"] for e in episodes)
    assert all(0.0 <= e["max_reward"] <= 1.0 for e in episodes)
    assert metrics["mean_max_reward"] == pytest.approx(np.mean([e["max_reward"] for e in episodes]))
    assert metrics["success_rate"] == pytest.approx(np.mean([e["success"] for e in episodes]))
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["episodes"] == episodes and saved["num_inference_steps"] == 3
    assert (tmp_path / "episode_100000.mp4").stat().st_size > 0
    assert (tmp_path / "episode_100000.gif").stat().st_size > 0
    assert not (tmp_path / "episode_100001.mp4").exists()


def test_reruns_repeat_and_sequential_mode_runs_the_same_protocol(policy):
    cfg = EvalConfig(episodes=2, max_steps=16, videos=0)
    first = evaluate(policy, cfg, progress=False)
    again = evaluate(policy, cfg, progress=False)
    assert first["episodes"] == again["episodes"]  # seeded diffusion noise
    sequential = evaluate(policy, EvalConfig(episodes=2, max_steps=16, videos=0, batched=False),
                          progress=False)
    assert [e["seed"] for e in sequential["episodes"]] == [100000, 100001]
    assert all(e["steps"] == 16 or e["success"] for e in sequential["episodes"])


def test_stack_history_shapes():
    from collections import deque

    low = [deque([np.zeros(20), np.ones(20)]) for _ in range(3)]
    assert stack_history(low, "keypoints").shape == (3, 2, 20)
    images = [deque([{"image": np.zeros((3, 96, 96)), "agent_pos": np.zeros(2)}] * 2)]
    stacked = stack_history(images, "image")
    assert stacked["image"].shape == (1, 2, 3, 96, 96) and stacked["agent_pos"].shape == (1, 2, 2)


def test_config_and_cli_errors(policy, tmp_path, capsys):
    with pytest.raises(ValueError, match="episodes=0"):
        EvalConfig(episodes=0)
    with pytest.raises(ValueError, match="videos=5"):
        EvalConfig(episodes=2, videos=5)
    assert main(["--ckpt", str(tmp_path / "missing.pt"), "--out", str(tmp_path)]) == 1
    assert "no checkpoint" in capsys.readouterr().err
    path = policy.save(tmp_path / "policy.pt")
    assert main(["--ckpt", str(path), "--out", str(tmp_path / "eval"), "--episodes", "1",
                 "--max-steps", "8", "--videos", "0", "--no-progress"]) == 0
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert len(metrics["episodes"]) == 1 and metrics["episodes"][0]["steps"] == 8
    assert metrics["int8"] is False


@pytest.mark.skipif(not int8_available(), reason="no fbgemm/x86 int8 kernels")
def test_cli_int8_runs_the_quantized_copy(policy, tmp_path):
    path = policy.save(tmp_path / "policy.pt")
    assert main(["--ckpt", str(path), "--out", str(tmp_path / "eval"), "--episodes", "2",
                 "--max-steps", "8", "--videos", "0", "--no-progress", "--int8"]) == 0
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert metrics["int8"] is True and [e["steps"] for e in metrics["episodes"]] == [8, 8]


def test_cli_int8_without_the_kernels_is_a_one_line_error(policy, tmp_path, monkeypatch, capsys):
    path = policy.save(tmp_path / "policy.pt")
    monkeypatch.setattr(dp_tutorial.policy, "int8_available", lambda: False)
    assert main(["--ckpt", str(path), "--out", str(tmp_path / "e"), "--int8"]) == 1
    assert "lacks the fbgemm/x86 int8 kernels" in capsys.readouterr().err
    assert not (tmp_path / "e").exists()  # nothing written


def test_steps_to_demo_coverage_marks_the_first_step_at_the_demonstrations_level(
    policy, monkeypatch
):
    """An untrained policy never reaches 0.90 coverage (None); a block started on the goal
    reaches it, and succeeds, on the first step."""
    far = evaluate(policy, EvalConfig(episodes=2, max_steps=8, videos=0), progress=False)
    below = DEMO_END_COVERAGE / SUCCESS_COVERAGE  # the reward at the demonstrations' level
    assert all(e["max_reward"] < below for e in far["episodes"])  # the premise
    assert [e["steps_to_demo_coverage"] for e in far["episodes"]] == [None, None]
    assert far["demo_coverage_rate"] == 0.0

    on_goal = np.array([60.0, 60.0, *GOAL_POSE])  # agent in a corner, block on the goal
    monkeypatch.setattr(PushTEnv, "_draw_start_state", lambda self, seed: on_goal)
    # legacy=False: the legacy order would rotate the block about its CoG, off the goal.
    near = evaluate(policy, EvalConfig(episodes=2, max_steps=8, videos=0, legacy=False),
                    progress=False)
    assert [(e["steps_to_demo_coverage"], e["success"], e["steps"]) for e in near["episodes"]] \
        == [(1, True, 1), (1, True, 1)]
    assert near["demo_coverage_rate"] == 1.0
