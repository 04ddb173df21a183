"""The time-series diffusion transformer of Diffusion Policy (Chi et al., 2023, Sec. III-A, DP-T):
a noise-prediction network that can stand in for the 1-D conditional UNet (a leaf: torch and
the ``embeddings`` leaf).

Read bottom-up, one screen per piece, as in nanoGPT: the two attention masks (who may look at
whom), the condition encoders (``mlp_condition_encoder`` / ``transformer_condition_encoder``),
the ``transformer_decoder`` trunk, then ``TransformerForDiffusion``, which embeds the tokens,
runs the pieces and maps back to actions.

The noisy action sequence becomes ``T`` tokens (one per step); the diffusion step (its
sinusoidal code, ``embeddings.SinusoidalPosEmb``) and the ``To`` observation frames become
``1 + To`` condition tokens. A GPT-like decoder, causal over the actions, cross-attends to the
condition tokens and predicts the noise of every action step. Attention lacks the temporal
convolution's bias toward low frequencies, which the paper blames for the UNet's trouble with
sharp action changes; in exchange it finds DP-T more sensitive to hyperparameters.

Attribute names (``input_emb``, ``pos_emb``, ``cond_obs_emb``, ``cond_pos_emb``, ``encoder``,
``decoder``, ``ln_f``, ``head``, buffers ``mask`` and ``memory_mask``) follow the official code
(MIT-licensed, by the Diffusion Policy authors), so its state dicts should load here once its
empty ``_dummy_variable`` is dropped (not tried on a released checkpoint). The step and the
observations always enter as condition tokens, the configuration the paper uses for Push-T.

Shapes: ``B`` batch, ``T`` action steps (``horizon``), ``To`` observation steps (``n_obs_steps``),
``S = 1 + To`` condition tokens, ``E`` the token width (``n_emb``). Shapes are checked where data
enters the policy, not on every denoising step.
"""

from __future__ import annotations

import torch
from torch import nn

from dp_tutorial.embeddings import SinusoidalPosEmb, steps_per_sample


def causal_self_attention_mask(horizon: int) -> torch.Tensor:
    """``(T, T)`` additive mask: row ``t`` (query) may see column ``u`` (key) iff ``u <= t``.

    torch's float-mask convention: the mask is added to the attention logits, so 0 keeps a pair
    and ``-inf`` removes it. Action step ``t`` thus depends on steps ``<= t`` only, as in a GPT.
    """
    query, key = torch.arange(horizon)[:, None], torch.arange(horizon)[None, :]  # (T, 1), (1, T)
    allowed = key <= query  # (T, T)
    return torch.zeros(horizon, horizon).masked_fill(~allowed, float("-inf"))


def condition_attention_mask(horizon: int, n_cond_tokens: int) -> torch.Tensor:
    """``(T, S)`` additive mask: action step ``t`` may see condition token ``s`` iff ``t >= s - 1``.

    Token 0 is the diffusion step: every action sees it (so no row is all ``-inf``, no NaN).
    Token ``s >= 1`` is observation frame ``s - 1``, visible from action step ``s - 1`` on, so an
    action never reads a frame later than its own index.
    """
    action_step = torch.arange(horizon)[:, None]  # (T, 1)
    cond_token = torch.arange(n_cond_tokens)[None, :]  # (1, S)
    allowed = action_step >= cond_token - 1  # (T, S)
    return torch.zeros(horizon, n_cond_tokens).masked_fill(~allowed, float("-inf"))


def mlp_condition_encoder(n_emb: int) -> nn.Sequential:
    """``Linear(E, 4E) -> Mish -> Linear(4E, E)`` on each condition token alone (the default,
    ``n_cond_layers=0``): the tokens do not mix, so the memory mask's promise (an action sees only
    the frames it may) holds through the encoder too."""
    return nn.Sequential(nn.Linear(n_emb, 4 * n_emb), nn.Mish(), nn.Linear(4 * n_emb, n_emb))


def _layer_options(n_emb: int, n_head: int, p_drop_attn: float) -> dict:
    """The encoder's and decoder's layer settings: pre-norm (the official code marks it as
    important for stability), a 4x-wide GELU feed-forward, batch-first tensors."""
    return dict(d_model=n_emb, nhead=n_head, dim_feedforward=4 * n_emb, dropout=p_drop_attn,
                activation="gelu", batch_first=True, norm_first=True)


def transformer_condition_encoder(
    n_emb: int, n_head: int, n_layers: int, p_drop_attn: float
) -> nn.TransformerEncoder:
    """``n_layers`` pre-norm self-attention layers over the ``S`` condition tokens. Unmasked, as
    in the official code: every condition token sees every frame, so the memory mask then limits
    which token an action reads, not which frames it depends on."""
    layer = nn.TransformerEncoderLayer(**_layer_options(n_emb, n_head, p_drop_attn))
    # Nested tensors only pay off with padding masks, and torch disables them for pre-norm
    # anyway (with a warning); say so up front.
    return nn.TransformerEncoder(layer, num_layers=n_layers, enable_nested_tensor=False)


def transformer_decoder(
    n_emb: int, n_head: int, n_layers: int, p_drop_attn: float
) -> nn.TransformerDecoder:
    """``n_layers`` pre-norm decoder layers: self-attention over the action tokens, then
    cross-attention to the condition tokens (the memory), then the feed-forward. No final norm
    inside: the model applies its own ``ln_f`` after the stack."""
    layer = nn.TransformerDecoderLayer(**_layer_options(n_emb, n_head, p_drop_attn))
    return nn.TransformerDecoder(layer, num_layers=n_layers)


class TransformerForDiffusion(nn.Module):
    """DP-T: predict the noise of an action sequence from the step and the observation frames.

    Called like the project's UNet: ``model(sample, timestep, global_cond)``. ``global_cond`` is
    the ``To`` frames' features flattened frame-major, ``(B, To * cond_dim)``; here it is split
    back into one token per frame. Defaults are the official Push-T low-dimensional settings.

    ``causal_attn=False`` drops both masks (every action sees every action and condition token).
    ``memory_norm=True`` adds a LayerNorm on the condition tokens before the decoder reads them
    (the official model has none: its memory enters cross-attention at the small scale of its
    initialization).
    """

    def __init__(self, input_dim: int, output_dim: int, horizon: int, n_obs_steps: int,
                 cond_dim: int, n_layer: int = 8, n_head: int = 4, n_emb: int = 256,
                 p_drop_emb: float = 0.0, p_drop_attn: float = 0.01, causal_attn: bool = True,
                 n_cond_layers: int = 0, memory_norm: bool = False):
        super().__init__()
        sizes = dict(input_dim=input_dim, output_dim=output_dim, horizon=horizon,
                     n_obs_steps=n_obs_steps, cond_dim=cond_dim, n_layer=n_layer, n_head=n_head,
                     n_emb=n_emb)
        for name, value in sizes.items():
            if value < 1:
                raise ValueError(f"{name} must be a positive integer, got {name}={value}")
        if n_cond_layers < 0:
            raise ValueError(f"n_cond_layers must be >= 0, got n_cond_layers={n_cond_layers}")
        if n_emb % n_head:
            raise ValueError(f"n_emb={n_emb} is not divisible by n_head={n_head}")
        if n_emb < 4 or n_emb % 2:
            raise ValueError(f"n_emb={n_emb} must be even and >= 4 for the sinusoidal step code")
        for name, p in (("p_drop_emb", p_drop_emb), ("p_drop_attn", p_drop_attn)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {name}={p}")
        self.input_dim, self.output_dim, self.horizon = input_dim, output_dim, horizon
        self.n_obs_steps, self.cond_dim, self.n_emb = n_obs_steps, cond_dim, n_emb
        self.n_cond_tokens = 1 + n_obs_steps  # the step token, then one token per frame

        # Action tokens: positions are learned, so the model is tied to T = horizon.
        self.input_emb = nn.Linear(input_dim, n_emb)
        self.pos_emb = nn.Parameter(torch.zeros(1, horizon, n_emb))
        self.drop = nn.Dropout(p_drop_emb)  # shared by action and condition tokens
        # Condition tokens: the step code needs no weights; the encoder below refines it.
        self.time_emb = SinusoidalPosEmb(n_emb)
        self.cond_obs_emb = nn.Linear(cond_dim, n_emb)
        self.cond_pos_emb = nn.Parameter(torch.zeros(1, self.n_cond_tokens, n_emb))
        if n_cond_layers > 0:
            self.encoder = transformer_condition_encoder(n_emb, n_head, n_cond_layers, p_drop_attn)
        else:
            self.encoder = mlp_condition_encoder(n_emb)
        self.decoder = transformer_decoder(n_emb, n_head, n_layer, p_drop_attn)
        # Built once; buffers follow .to(device) and are saved with the weights, as upstream
        # (a None buffer, without causal_attn, is neither).
        self.register_buffer("mask", causal_self_attention_mask(horizon) if causal_attn else None)
        memory_mask = condition_attention_mask(horizon, self.n_cond_tokens) if causal_attn else None
        self.register_buffer("memory_mask", memory_mask)
        self.memory_ln = nn.LayerNorm(n_emb) if memory_norm else nn.Identity()
        self.ln_f = nn.LayerNorm(n_emb)
        self.head = nn.Linear(n_emb, output_dim)
        self._init_weights()

    def _init_weights(self) -> None:
        """GPT-2 style: weights normal(0, 0.02), biases 0, LayerNorm the identity. torch's own
        defaults differ (Kaiming-uniform Linear, Xavier in-projection); the official model uses
        this small normal scale everywhere, and so do we."""
        for module in self.modules():
            # Linear includes attention's out_proj; attention's own weights are its fused
            # in_proj or separate q/k/v projections (per layout), its biases in_proj/bias_k/v.
            if isinstance(module, nn.Linear | nn.MultiheadAttention):
                for name, param in module.named_parameters(recurse=False):
                    if name.endswith("weight"):
                        nn.init.normal_(param, mean=0.0, std=0.02)
                    else:
                        nn.init.zeros_(param)
            elif isinstance(module, nn.LayerNorm):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)
        nn.init.normal_(self.pos_emb, mean=0.0, std=0.02)
        nn.init.normal_(self.cond_pos_emb, mean=0.0, std=0.02)

    def get_optim_groups(self, weight_decay: float = 0.1) -> list[dict]:
        """Two AdamW groups: ``weight_decay`` on matrices that mix features, 0 on the rest.

        Decayed: the weights of every ``nn.Linear`` (attention's ``out_proj`` included) and the
        attention input projections. Not decayed: biases, LayerNorm weights (shrinking a gain
        toward 0 is no regularizer) and the position embeddings. Every parameter lands in
        exactly one group, in name order; an unknown parameter raises instead of being guessed.
        """
        decay, no_decay = {}, {}
        for module_name, module in self.named_modules():
            for param_name, param in module.named_parameters(recurse=False):
                full_name = f"{module_name}.{param_name}" if module_name else param_name
                bias = param_name.endswith("bias") or param_name.startswith("bias_")
                mixes = isinstance(module, nn.Linear | nn.MultiheadAttention)
                if mixes and param_name.endswith("weight"):  # Linear, in_proj or q/k/v_proj
                    decay[full_name] = param
                elif (bias or isinstance(module, nn.LayerNorm) and param_name == "weight"
                      or module is self and param_name in ("pos_emb", "cond_pos_emb")):
                    no_decay[full_name] = param
                else:
                    raise RuntimeError(f"no weight-decay rule for parameter {full_name!r}")
        return [
            {"params": [decay[name] for name in sorted(decay)], "weight_decay": weight_decay},
            {"params": [no_decay[name] for name in sorted(no_decay)], "weight_decay": 0.0},
        ]

    def forward(self, sample: torch.Tensor, timestep: int | float | torch.Tensor,
                global_cond: torch.Tensor) -> torch.Tensor:
        """Predict the objective's target (the noise, ``x_0`` or a velocity): ``sample (B, T,
        input_dim)`` noisy actions, ``timestep`` a number, 0-d, ``(1,)`` or ``(B,)`` tensor (may
        be real-valued), ``global_cond (B, To * cond_dim)`` frame-major observation features ->
        ``(B, T, output_dim)``."""
        batch = sample.shape[0]
        k = steps_per_sample(timestep, batch, sample.device)  # (B,)

        # Condition tokens: [step, frame 0, ..., frame To-1], then a per-token encoder.
        step_token = self.time_emb(k).to(self.pos_emb.dtype)[:, None, :]  # (B,) -> (B, 1, E)
        frames = global_cond.reshape(batch, self.n_obs_steps, self.cond_dim)  # -> (B, To, cond)
        frame_tokens = self.cond_obs_emb(frames)  # (B, To, cond_dim) -> (B, To, E)
        cond_tokens = torch.cat([step_token, frame_tokens], dim=1)  # -> (B, S, E)
        memory = self.memory_ln(self.encoder(self.drop(cond_tokens + self.cond_pos_emb)))

        # Action tokens through the decoder, attending to the memory.
        x = self.drop(self.input_emb(sample) + self.pos_emb)  # (B, T, input_dim) -> (B, T, E)
        x = self.decoder(tgt=x, memory=memory, tgt_mask=self.mask, memory_mask=self.memory_mask)
        return self.head(self.ln_f(x))  # (B, T, E) -> (B, T, output_dim)
