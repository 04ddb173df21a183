"""DiffusionPolicy: loss, sampling, shape checks, checkpoints and the Colab weights."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from dp_tutorial.policy import (
    DiffusionPolicy,
    PolicyConfig,
    colab_state_dict_to_policy,
    int8_available,
    load_colab_policy,
    quantize_int8,
    read_checkpoint,
)

MANIFEST = Path(__file__).resolve().parents[2] / "shared" / "reference" / "colab_state_dicts.json"
TINY = dict(down_dims=(16, 32, 64), diffusion_step_embed_dim=16, num_inference_steps=4)


def low_dim_stats(dim: int) -> dict:
    return {
        "obs": {"min": np.zeros(dim, np.float32), "max": np.full(dim, 512.0, np.float32)},
        "action": {"min": np.full(2, 10.0, np.float32), "max": np.full(2, 500.0, np.float32)},
    }


def image_stats() -> dict:
    stats = low_dim_stats(2)
    return {"agent_pos": stats["obs"], "action": stats["action"]}


@pytest.fixture(scope="module")
def keypoint_policy():
    torch.manual_seed(0)
    return DiffusionPolicy(PolicyConfig(obs_type="keypoints", **TINY), low_dim_stats(20)).eval()


def test_config_checks_name_the_bad_values():
    with pytest.raises(ValueError, match="obs_type='pixels'"):
        PolicyConfig(obs_type="pixels")
    with pytest.raises(ValueError, match="pred_horizon=8"):
        PolicyConfig(pred_horizon=8, action_horizon=8, obs_horizon=2)
    with pytest.raises(ValueError, match="num_inference_steps=0"):
        PolicyConfig(num_inference_steps=0)


def test_loss_is_a_finite_scalar_with_gradients(keypoint_policy):
    batch = {"obs": torch.rand(4, 2, 20) * 2 - 1, "action": torch.rand(4, 16, 2) * 2 - 1}
    keypoint_policy.train()
    loss = keypoint_policy.compute_loss(batch)
    keypoint_policy.eval()
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    grads = [p.grad for p in keypoint_policy.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    keypoint_policy.zero_grad()


def test_predict_action_shapes_range_and_executed_chunk(keypoint_policy):
    obs = np.random.default_rng(0).uniform(0, 512, size=(3, 2, 20)).astype(np.float32)
    gen = torch.Generator().manual_seed(1)
    out = keypoint_policy.predict_action(obs, generator=gen, return_trajectory=True)
    assert out["action_pred"].shape == (3, 16, 2)
    assert out["action"].shape == (3, 8, 2)
    # The executed chunk starts at the current step, obs_horizon - 1 into the prediction.
    torch.testing.assert_close(out["action"], out["action_pred"][:, 1:9])
    # clip_sample keeps normalized samples in [-1, 1], i.e. inside the action stats range.
    assert out["action_pred"].min() >= 10.0 - 1e-3 and out["action_pred"].max() <= 500.0 + 1e-3
    assert out["trajectory"].shape == (4 + 1, 3, 16, 2)
    torch.testing.assert_close(out["trajectory"][-1], out["action_pred"])


def test_ddpm_uses_all_training_steps(keypoint_policy):
    scheduler = keypoint_policy.make_sampler(sampler="ddpm")
    assert len(scheduler.timesteps) == 100
    assert len(keypoint_policy.make_sampler(num_inference_steps=5).timesteps) == 5
    with pytest.raises(ValueError, match="sampler='euler'"):
        keypoint_policy.make_sampler(sampler="euler")


def test_same_generator_same_actions(keypoint_policy):
    obs = np.full((2, 2, 20), 100.0, np.float32)
    a = keypoint_policy.predict_action(obs, generator=torch.Generator().manual_seed(7))["action"]
    b = keypoint_policy.predict_action(obs, generator=torch.Generator().manual_seed(7))["action"]
    torch.testing.assert_close(a, b)


def test_wrong_observation_shape_names_the_expected_shape(keypoint_policy):
    with pytest.raises(ValueError, match=r"shape \(1, 2, 5\); expected \(B, 2, 20\)"):
        keypoint_policy.predict_action(np.zeros((1, 2, 5), np.float32))
    with pytest.raises(ValueError, match=r"expected \(B, 2, 20\)"):
        keypoint_policy.predict_action(np.zeros((2, 20), np.float32))


def test_missing_stats_are_named():
    with pytest.raises(ValueError, match="lack \\['agent_pos'\\]"):
        DiffusionPolicy(PolicyConfig(obs_type="image", **TINY), low_dim_stats(2))


def test_image_policy_encodes_both_frames_and_agent_pos():
    torch.manual_seed(0)
    cfg = PolicyConfig(obs_type="image", crop_shape=(84, 84), **TINY)
    policy = DiffusionPolicy(cfg, image_stats()).eval()
    obs = {"image": torch.rand(2, 2, 3, 96, 96), "agent_pos": torch.rand(2, 2, 2) * 512}
    out = policy.predict_action(obs, generator=torch.Generator().manual_seed(0))
    assert out["action"].shape == (2, 8, 2)
    cond = policy.encode_obs(policy.normalize_obs(obs))
    assert cond.shape == (2, 2 * (policy.obs_encoder.out_dim + 2))
    with pytest.raises(ValueError, match="image"):
        policy.predict_action({"image": torch.rand(2, 2, 3, 64, 64), "agent_pos": obs["agent_pos"]})
    with pytest.raises(ValueError, match="need keys \\['agent_pos'\\]"):
        policy.predict_action({"image": obs["image"]})


def test_image_loss_is_the_same_for_uint8_and_float_frames():
    torch.manual_seed(0)
    policy = DiffusionPolicy(PolicyConfig(obs_type="image", **TINY), image_stats()).eval()
    frames = torch.randint(0, 256, (4, 2, 3, 96, 96), dtype=torch.uint8)
    batch = {"agent_pos": torch.rand(4, 2, 2) * 2 - 1, "action": torch.rand(4, 16, 2) * 2 - 1}
    losses = []
    for image in (frames, frames.float() / 255.0):
        torch.manual_seed(1)  # same noise and timesteps
        losses.append(policy.compute_loss({**batch, "image": image}))
    torch.testing.assert_close(losses[0], losses[1], rtol=0, atol=0)


def test_save_load_round_trip_is_safe_and_exact(keypoint_policy, tmp_path):
    path = keypoint_policy.save(tmp_path / "ckpt" / "policy.pt", epoch=3, step=42)
    assert sorted(p.name for p in path.parent.iterdir()) == ["policy.pt"]  # no temp file left
    raw = torch.load(path, weights_only=True)  # a checkpoint must not be able to run code
    assert raw["epoch"] == 3 and raw["step"] == 42
    assert json.dumps(raw["stats"]) and json.dumps(raw["config"])  # plain values, no pickles
    loaded = DiffusionPolicy.load(path)
    obs = np.full((1, 2, 20), 200.0, np.float32)
    a = keypoint_policy.predict_action(obs, generator=torch.Generator().manual_seed(3))["action"]
    b = loaded.predict_action(obs, generator=torch.Generator().manual_seed(3))["action"]
    torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_checkpoint_of_another_kind_is_refused_by_name(keypoint_policy, tmp_path):
    path = keypoint_policy.save(tmp_path / "policy.pt")
    with pytest.raises(ValueError, match="obs_type: checkpoint 'keypoints' vs requested 'state'"):
        DiffusionPolicy.load(path, expected=PolicyConfig(obs_type="state", **TINY))
    # The sampler is chosen when acting: it may differ.
    sampling = PolicyConfig(
        obs_type="keypoints", sampler="ddpm", **{**TINY, "num_inference_steps": 7}
    )
    DiffusionPolicy.load(path, expected=sampling)
    wider = {**TINY, "down_dims": (32, 64, 128)}
    with pytest.raises(ValueError, match="down_dims"):
        DiffusionPolicy.load(path, expected=PolicyConfig(obs_type="keypoints", **wider))
    torch.save({"weights": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a dp_tutorial checkpoint"):
        read_checkpoint(tmp_path / "other.pt")
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        read_checkpoint(tmp_path / "missing.pt")


def manifest_state_dict(section: str) -> dict[str, torch.Tensor]:
    shapes = json.loads(MANIFEST.read_text())[section]
    gen = torch.Generator().manual_seed(0)
    return {name: torch.randn(shape, generator=gen) * 0.01 for name, shape in shapes.items()}


@pytest.mark.skipif(not MANIFEST.is_file(), reason="shared/reference manifest not present")
@pytest.mark.parametrize(("obs_type", "section"),
                         [("state", "state_noise_pred_net"), ("image", "vision_nets")])
def test_colab_state_dicts_load_into_a_policy(obs_type, section, tmp_path):
    state_dict = manifest_state_dict(section)
    path = tmp_path / f"{obs_type}.ckpt"
    torch.save(state_dict, path)
    stats = image_stats() if obs_type == "image" else low_dim_stats(5)
    policy = load_colab_policy(obs_type, stats, path=path)
    renamed = colab_state_dict_to_policy(state_dict, obs_type)
    loaded = policy.state_dict()
    assert set(renamed) == set(loaded)
    name = next(iter(renamed))
    torch.testing.assert_close(loaded[name], renamed[name])
    if obs_type == "state":
        out = policy.predict_action(np.full((1, 2, 5), 256.0, np.float32), num_inference_steps=2)
        assert out["action"].shape == (1, 8, 2)


needs_int8 = pytest.mark.skipif(not int8_available(), reason="no fbgemm/x86 int8 kernels")


@needs_int8
@pytest.mark.parametrize("conv", [
    torch.nn.Conv1d(24, 40, kernel_size=5, padding=2),  # the blocks' convs
    torch.nn.Conv1d(40, 40, kernel_size=3, stride=2, padding=1),  # Downsample1d
    torch.nn.Conv1d(24, 2, kernel_size=1),  # the final projection
    torch.nn.ConvTranspose1d(40, 40, kernel_size=4, stride=2, padding=1),  # Upsample1d
], ids=["k5", "k3-stride2", "k1", "transposed"])
def test_int8_convs_compute_the_float_convolution(conv):
    torch.manual_seed(0)
    x = torch.randn(3, conv.in_channels, 16)
    int8 = quantize_int8(torch.nn.Sequential(conv))
    assert type(int8[0]).__name__.startswith("Int8")
    with torch.inference_mode():
        ref, out = conv(x), int8(x)
    assert out.shape == ref.shape
    # A wrong column order would give errors of order 1; int8 rounding gives about 1%.
    assert ((out - ref).norm() / ref.norm()).item() < 0.03


@needs_int8
@pytest.mark.parametrize("conv", [
    torch.nn.Conv2d(24, 40, kernel_size=3, padding=1),  # a ResNet block's convs
    torch.nn.Conv2d(24, 40, kernel_size=3, stride=2, padding=1),  # a stage's first conv
    torch.nn.Conv2d(24, 40, kernel_size=1, stride=2),  # its downsampling shortcut
], ids=["3x3", "3x3-stride2", "1x1-stride2"])
@pytest.mark.parametrize("layout", [torch.contiguous_format, torch.channels_last])
def test_int8_conv2d_computes_the_float_convolution(conv, layout):
    torch.manual_seed(0)
    x = torch.randn(2, 24, 7, 7).contiguous(memory_format=layout)
    int8 = quantize_int8(torch.nn.Sequential(conv), min_conv2d_weights=0)
    assert type(int8[0]).__name__ == "Int8Conv2d"
    assert type(quantize_int8(torch.nn.Sequential(conv))[0]) is torch.nn.Conv2d  # opt-in only
    with torch.inference_mode():
        ref, out = conv(x), int8(x)
    assert out.shape == ref.shape
    assert ((out - ref).norm() / ref.norm()).item() < 0.03


@needs_int8
def test_int8_policy_predicts_close_to_fp32_and_traces_per_shape(keypoint_policy):
    int8 = keypoint_policy.to_int8()
    assert int8.is_int8 and not keypoint_policy.is_int8
    assert isinstance(keypoint_policy.noise_pred_net.final_conv[1], torch.nn.Conv1d)  # untouched
    net = int8.noise_pred_net
    torch.manual_seed(0)
    for batch in (1, 3):  # one trace each
        sample, cond = torch.randn(batch, 16, 2), torch.rand(batch, 40) * 2 - 1
        with torch.inference_mode():
            ref = keypoint_policy.noise_pred_net(sample, 7, global_cond=cond)
            out = net(sample, 7, global_cond=cond)
            bound = net.bind(cond)(sample, torch.tensor(7))
            k = torch.full((batch,), 7)
            films = net.step_films[k] + net.obs_films(torch.nn.functional.mish(cond))
            eager = net.unet.module(sample, k, films)
        torch.testing.assert_close(bound, out)
        torch.testing.assert_close(out, eager)  # the trace replays the same ops
        assert ((out - ref).norm() / ref.norm()).item() < 0.1  # a layout bug gives ~1
    assert len(net.unet._traces) == 2
    obs = np.random.default_rng(0).uniform(0, 512, size=(3, 2, 20)).astype(np.float32)
    a = keypoint_policy.predict_action(obs, generator=torch.Generator().manual_seed(1))
    b = int8.predict_action(obs, generator=torch.Generator().manual_seed(1))
    c = keypoint_policy.predict_action(obs, generator=torch.Generator().manual_seed(2))
    int8_shift = (a["action_pred"] - b["action_pred"]).abs().mean().item()
    other_noise_shift = (a["action_pred"] - c["action_pred"]).abs().mean().item()
    print(f"int8 moves actions by {int8_shift:.1f} px, other noise by {other_noise_shift:.1f} px")
    assert int8_shift < 0.2 * other_noise_shift


@needs_int8
def test_int8_unet_names_bad_steps_and_shapes(keypoint_policy):
    net = keypoint_policy.to_int8().noise_pred_net
    sample, cond = torch.randn(2, 16, 2), torch.zeros(2, 40)
    with pytest.raises(ValueError, match=r"in \[0, 100\), got 100..100"):
        net(sample, 100, cond)
    with pytest.raises(ValueError, match="whole numbers"):
        net(sample, torch.tensor([3.5, 4.0]), cond)
    with pytest.raises(ValueError, match=r"\(B, 40\), got \(2, 39\)"):
        net(sample, 3, torch.zeros(2, 39))
    with pytest.raises(ValueError, match="B=2 as in global_cond"):
        net(torch.randn(3, 16, 2), 3, cond)
    torch.testing.assert_close(net(sample, 3.0, cond), net(sample, 3, cond))


@needs_int8
def test_int8_image_policy_encodes_close_to_fp32():
    torch.manual_seed(0)
    policy = DiffusionPolicy(PolicyConfig(obs_type="image", **TINY), image_stats()).eval()
    int8 = policy.to_int8()
    resnet = int8.obs_encoder.module.backbone
    assert type(resnet.layer4[1].conv2).__name__ == "Int8Conv2d"  # 3x3 maps at 96x96
    assert type(resnet.layer3[1].conv2) is torch.nn.Conv2d and type(resnet.conv1) is torch.nn.Conv2d
    obs = {"image": torch.rand(2, 2, 3, 96, 96), "agent_pos": torch.rand(2, 2, 2) * 512}
    with torch.inference_mode():
        ref = policy.encode_obs(policy.normalize_obs(obs))
        out = int8.encode_obs(int8.normalize_obs(obs))
    assert out.shape == ref.shape == (2, 2 * (512 + 2))
    assert ((out - ref).norm() / ref.norm()).item() < 0.05
    assert int8.predict_action(obs)["action"].shape == (2, 8, 2)


def test_samplers_are_built_once_per_setting(keypoint_policy):
    obs = np.full((1, 2, 20), 256.0, np.float32)
    for steps in (3, 5, 3):
        out = keypoint_policy.predict_action(obs, num_inference_steps=steps, return_trajectory=True)
        assert out["trajectory"].shape[0] == steps + 1
    cached = keypoint_policy._cached_sampler
    assert cached(3, None) is cached(3, None) and cached(3, "ddpm") is not cached(3, None)
    default = keypoint_policy.config.num_inference_steps
    keypoint_policy.predict_action(obs)  # caches the sampler for the current default
    try:  # a changed default is seen, not the sampler cached for the old one
        keypoint_policy.config.num_inference_steps = default + 1
        out = keypoint_policy.predict_action(obs, return_trajectory=True)
        assert out["trajectory"].shape[0] == default + 2
    finally:
        keypoint_policy.config.num_inference_steps = default


@needs_int8
def test_int8_copy_refuses_to_be_saved(keypoint_policy, tmp_path):
    with pytest.raises(ValueError, match="int8 inference copy"):
        keypoint_policy.to_int8().save(tmp_path / "int8.pt")
    assert not (tmp_path / "int8.pt").exists()
