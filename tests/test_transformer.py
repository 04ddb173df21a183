"""Tests of the diffusion transformer (DP-T): shapes, size, masks, conditioning, optim groups."""

from __future__ import annotations

import ast
import math
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

import dp_tutorial.transformer as transformer_module
from dp_tutorial.transformer import (
    TransformerForDiffusion,
    causal_self_attention_mask,
    condition_attention_mask,
)

# A small model: every test but the parameter count uses this size, to stay fast on one thread.
SMALL = {
    "input_dim": 3,
    "output_dim": 3,
    "horizon": 6,
    "n_obs_steps": 3,
    "cond_dim": 5,
    "n_layer": 2,
    "n_head": 2,
    "n_emb": 32,
}
BATCH = 4


def small_model(**overrides) -> TransformerForDiffusion:
    torch.manual_seed(0)
    return TransformerForDiffusion(**{**SMALL, **overrides})


def small_inputs(seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    sample = torch.randn(BATCH, SMALL["horizon"], SMALL["input_dim"], generator=g)
    global_cond = torch.randn(BATCH, SMALL["n_obs_steps"] * SMALL["cond_dim"], generator=g)
    return sample, global_cond


def with_large_weights(net: TransformerForDiffusion) -> TransformerForDiffusion:
    generator = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn(p.shape, generator=generator) * 0.3)
    return net


@pytest.fixture(scope="module")
def model() -> TransformerForDiffusion:
    """The small model in eval mode (dropout off), its parameters redrawn at a larger scale.

    At the GPT-style init (std 0.02) the condition moves the output by only ~1e-5, too close to
    float32 noise for "changed / unchanged" checks; std 0.3 makes every path clearly visible.
    """
    return with_large_weights(small_model().eval())


# ---- shapes and timesteps -------------------------------------------------------------------


@pytest.mark.parametrize(
    "timestep",
    [7, 7.0, 7.25, torch.tensor(7), torch.tensor([7]), torch.tensor([1, 2, 3, 4])],
    ids=["int", "float", "fractional", "0-d", "(1,)", "(B,)"],
)
@pytest.mark.parametrize("n_cond_layers", [0, 2])
def test_output_shape(timestep, n_cond_layers: int) -> None:
    net = small_model(n_cond_layers=n_cond_layers).eval()
    sample, global_cond = small_inputs()
    out = net(sample, timestep, global_cond)
    assert out.shape == (BATCH, SMALL["horizon"], SMALL["output_dim"])
    assert torch.isfinite(out).all()


def test_output_dim_may_differ_from_input_dim() -> None:
    net = small_model(output_dim=7).eval()
    sample, global_cond = small_inputs()
    assert net(sample, 3, global_cond).shape == (BATCH, SMALL["horizon"], 7)


def test_timestep_forms_agree(model: TransformerForDiffusion) -> None:
    sample, global_cond = small_inputs()
    reference = model(sample, 7, global_cond)
    for form in (7.0, torch.tensor(7), torch.tensor([7]), torch.full((BATCH,), 7)):
        torch.testing.assert_close(model(sample, form, global_cond), reference)


def test_per_sample_timesteps_match_single_runs(model: TransformerForDiffusion) -> None:
    sample, global_cond = small_inputs()
    steps = torch.tensor([0.0, 3.5, 50.0, 99.0])  # real-valued, as flow matching passes them
    batched = model(sample, steps, global_cond)
    for i, step in enumerate(steps):
        single = model(sample[i : i + 1], float(step), global_cond[i : i + 1])
        torch.testing.assert_close(batched[i : i + 1], single, atol=1e-5, rtol=1e-5)


def test_double_precision_runs() -> None:
    net = small_model().double().eval()
    sample, global_cond = small_inputs()
    out = net(sample.double(), 2.5, global_cond.double())
    assert out.dtype == torch.float64


# ---- size -----------------------------------------------------------------------------------

PUSHT_KEYPOINT_PARAMS = 8_965_122  # the default model for Push-T keypoints (checked below)


def test_default_parameter_count() -> None:
    torch.manual_seed(0)
    net = TransformerForDiffusion(input_dim=2, output_dim=2, horizon=16, n_obs_steps=2, cond_dim=20)
    count = sum(p.numel() for p in net.parameters())
    print(f"TransformerForDiffusion default (Push-T keypoints) parameters: {count:,}")

    # The same number from the layer sizes, by hand.
    E, ff, T, To, cond, layers = 256, 4 * 256, 16, 2, 20, 8  # noqa: N806

    def linear(n_in: int, n_out: int) -> int:
        return n_in * n_out + n_out  # weight and bias

    attention = linear(E, 3 * E) + linear(E, E)  # fused q, k, v in-projection + out_proj
    decoder_layer = 2 * attention + linear(E, ff) + linear(ff, E) + 3 * 2 * E  # 3 LayerNorms
    closed_form = (
        linear(2, E)  # input_emb
        + T * E  # pos_emb
        + linear(cond, E)  # cond_obs_emb
        + (1 + To) * E  # cond_pos_emb
        + linear(E, ff)
        + linear(ff, E)  # the MLP condition encoder
        + layers * decoder_layer
        + 2 * E  # ln_f
        + linear(E, 2)  # head
    )
    assert closed_form == PUSHT_KEYPOINT_PARAMS
    assert count == PUSHT_KEYPOINT_PARAMS
    # Masks are buffers, not parameters.
    assert {name for name, _ in net.named_buffers()} == {"mask", "memory_mask"}


# ---- masks and causality --------------------------------------------------------------------


def test_self_attention_mask_semantics() -> None:
    mask = causal_self_attention_mask(5)
    assert mask.shape == (5, 5) and mask.dtype == torch.float32
    for t in range(5):
        for u in range(5):
            expected = 0.0 if u <= t else -math.inf
            assert mask[t, u].item() == expected, (t, u)


def test_condition_mask_semantics() -> None:
    horizon, n_tokens = 4, 4  # tokens: step, frames 0..2
    mask = condition_attention_mask(horizon, n_tokens)
    assert mask.shape == (horizon, n_tokens)
    for t in range(horizon):
        for s in range(n_tokens):
            expected = 0.0 if t >= s - 1 else -math.inf
            assert mask[t, s].item() == expected, (t, s)
    assert (mask[:, 0] == 0).all()  # the step token is always visible: no all -inf row
    assert mask[0].tolist() == [0.0, 0.0, -math.inf, -math.inf]  # step 0: step token, frame 0


def test_masks_follow_torch_additive_convention() -> None:
    """Fed to nn.MultiheadAttention, -inf entries get exactly zero attention weight."""
    torch.manual_seed(0)
    attention = nn.MultiheadAttention(8, 1, batch_first=True)
    for mask, n_keys in ((causal_self_attention_mask(5), 5), (condition_attention_mask(5, 4), 4)):
        query, key = torch.randn(1, 5, 8), torch.randn(1, n_keys, 8)
        _, weights = attention(query, key, key, attn_mask=mask, need_weights=True)
        blocked = torch.isinf(mask)
        assert blocked.any()
        assert (weights[0][blocked] == 0).all()
        assert (weights[0][~blocked] > 0).all()


def test_model_holds_the_masks(model: TransformerForDiffusion) -> None:
    torch.testing.assert_close(model.mask, causal_self_attention_mask(SMALL["horizon"]))
    torch.testing.assert_close(
        model.memory_mask, condition_attention_mask(SMALL["horizon"], 1 + SMALL["n_obs_steps"])
    )
    assert small_model(causal_attn=False).mask is None


def _max_change_per_step(net, sample, global_cond, sample2, global_cond2) -> torch.Tensor:
    with torch.no_grad():
        a = net(sample, 5, global_cond)
        b = net(sample2, 5, global_cond2)
    return (a - b).abs().amax(dim=(0, 2))  # (B, T, D) -> (T,)


@pytest.mark.parametrize("changed_step", [1, 3, 5])
def test_action_causality(model: TransformerForDiffusion, changed_step: int) -> None:
    sample, global_cond = small_inputs()
    changed = sample.clone()
    changed[:, changed_step] += 1.0
    change = _max_change_per_step(model, sample, global_cond, changed, global_cond)
    assert (change[:changed_step] < 1e-6).all(), change
    assert (change[changed_step:] > 1e-3).all(), change


def test_without_causal_attn_earlier_steps_see_later_ones() -> None:
    """The counterpart of the causality test: it would fail if the masks did nothing."""
    net = with_large_weights(small_model(causal_attn=False).eval())
    sample, global_cond = small_inputs()
    changed = sample.clone()
    changed[:, -1] += 1.0
    change = _max_change_per_step(net, sample, global_cond, changed, global_cond)
    assert (change > 1e-3).all(), change


@pytest.mark.parametrize("frame", [0, 1, 2])
def test_observation_causality(model: TransformerForDiffusion, frame: int) -> None:
    """Obs frame f is condition token f + 1, visible to action steps >= f only."""
    sample, global_cond = small_inputs()
    changed = global_cond.clone()
    cond_dim = SMALL["cond_dim"]
    changed[:, frame * cond_dim : (frame + 1) * cond_dim] += 1.0  # frame-major layout
    change = _max_change_per_step(model, sample, global_cond, sample, changed)
    assert (change[:frame] < 1e-6).all(), change
    assert (change[frame:] > 1e-3).all(), change


# ---- conditioning ---------------------------------------------------------------------------


def test_timestep_changes_output(model: TransformerForDiffusion) -> None:
    sample, global_cond = small_inputs()
    base = model(sample, 10, global_cond)
    for other in (11, 10.5, 90):
        assert (model(sample, other, global_cond) - base).abs().max() > 1e-3, other


def test_global_cond_changes_output(model: TransformerForDiffusion) -> None:
    sample, global_cond = small_inputs()
    _, other_cond = small_inputs(seed=2)
    diff = model(sample, 10, global_cond) - model(sample, 10, other_cond)
    assert diff.abs().amax(dim=(1, 2)).min() > 1e-3  # every sample's prediction moved


# ---- initialization and optimizer groups ----------------------------------------------------


def test_initialization() -> None:
    net = small_model()
    in_proj = net.decoder.layers[0].self_attn.in_proj_weight
    assert 0.015 < in_proj.std().item() < 0.025  # torch's Xavier default would be ~0.125
    assert 0.015 < net.decoder.layers[1].linear1.weight.std().item() < 0.025
    assert 0.015 < net.pos_emb.std().item() < 0.025
    for module in net.modules():
        if isinstance(module, nn.Linear):
            assert (module.bias == 0).all()
        if isinstance(module, nn.LayerNorm):
            assert (module.weight == 1).all() and (module.bias == 0).all()
    assert (net.decoder.layers[0].multihead_attn.in_proj_bias == 0).all()


@pytest.mark.parametrize("n_cond_layers", [0, 1])
def test_optim_groups(n_cond_layers: int) -> None:
    net = small_model(n_cond_layers=n_cond_layers)
    decay_group, no_decay_group = net.get_optim_groups(weight_decay=0.25)
    assert decay_group["weight_decay"] == 0.25 and no_decay_group["weight_decay"] == 0.0
    decayed = {id(p) for p in decay_group["params"]}
    not_decayed = {id(p) for p in no_decay_group["params"]}
    every = {id(p) for p in net.parameters()}
    assert len(decayed) == len(decay_group["params"])  # no duplicates within a group
    assert len(not_decayed) == len(no_decay_group["params"])
    assert not decayed & not_decayed
    assert decayed | not_decayed == every

    names = {id(p): name for name, p in net.named_parameters()}
    for name, p in net.named_parameters():
        if name.endswith("bias") or name in ("pos_emb", "cond_pos_emb"):
            assert id(p) in not_decayed, name
        elif name.endswith("in_proj_weight"):
            assert id(p) in decayed, name
    for module_name, module in net.named_modules():
        if isinstance(module, nn.Linear):  # includes attention out_proj
            assert id(module.weight) in decayed, module_name
        if isinstance(module, nn.LayerNorm):
            assert id(module.weight) in not_decayed, module_name
    if n_cond_layers:
        assert id(net.encoder.layers[0].self_attn.in_proj_weight) in decayed
    assert "decoder.layers.0.self_attn.in_proj_weight" in {names[i] for i in decayed}
    torch.optim.AdamW(net.get_optim_groups(), lr=1e-4)  # accepted by the optimizer


def test_default_weight_decay_value() -> None:
    assert small_model().get_optim_groups()[0]["weight_decay"] == 0.1


# ---- gradients ------------------------------------------------------------------------------


@pytest.mark.parametrize("n_cond_layers", [0, 1])
def test_gradients_reach_every_parameter(n_cond_layers: int) -> None:
    net = small_model(n_cond_layers=n_cond_layers).train()
    sample, global_cond = small_inputs()
    net(sample, torch.tensor([1.0, 2.0, 3.0, 4.0]), global_cond).square().mean().backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        assert p.grad.abs().sum() > 0, name


# ---- bad inputs -----------------------------------------------------------------------------


def test_heads_must_divide_width() -> None:
    with pytest.raises(ValueError, match=r"n_emb=250 is not divisible by n_head=4"):
        TransformerForDiffusion(2, 2, 16, 2, 20, n_emb=250, n_head=4)


@pytest.mark.parametrize("name", ["input_dim", "horizon", "n_obs_steps", "cond_dim", "n_layer"])
def test_non_positive_sizes_rejected(name: str) -> None:
    with pytest.raises(ValueError, match=rf"{name}=0"):
        small_model(**{name: 0})


def test_bad_options_rejected() -> None:
    with pytest.raises(ValueError, match="n_cond_layers=-1"):
        small_model(n_cond_layers=-1)
    with pytest.raises(ValueError, match="p_drop_attn=1.5"):
        small_model(p_drop_attn=1.5)


def test_bad_steps_rejected(model: TransformerForDiffusion) -> None:
    """Shapes are checked where observations enter the policy; a step argument is coerced once
    (embeddings.steps_per_sample), here as in the UNet."""
    sample, global_cond = small_inputs()
    with pytest.raises(ValueError, match=r"\(B,\)=\(4,\), got shape \(3,\)"):
        model(sample, torch.tensor([1, 2, 3]), global_cond)
    with pytest.raises(ValueError, match=r"got shape \(4, 1\)"):
        model(sample, torch.ones(BATCH, 1), global_cond)
    with pytest.raises(TypeError, match="bool"):
        model(sample, True, global_cond)


def test_memory_norm_normalizes_the_condition_tokens() -> None:
    torch.manual_seed(0)
    plain, normed = small_model(), small_model(memory_norm=True)
    assert isinstance(normed.memory_ln, torch.nn.LayerNorm)
    assert not list(plain.memory_ln.parameters())
    sample, global_cond = small_inputs()
    assert normed(sample, 3, global_cond).shape == sample.shape


# ---- packaging ------------------------------------------------------------------------------


def test_module_is_a_leaf() -> None:
    """Only torch, the standard library and the embeddings leaf: copy it with embeddings.py."""
    tree = ast.parse(Path(transformer_module.__file__).read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"relative import from {node.module!r}"
            imported.add(node.module)
    ours = {name for name in imported if name.startswith("dp_tutorial")}
    assert ours == {"dp_tutorial.embeddings"}
    assert {n.split(".")[0] for n in imported - ours} - {"torch"} <= set(sys.stdlib_module_names)
