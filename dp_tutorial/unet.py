"""The noise-prediction network of Diffusion Policy (Chi et al., 2023, Sec. III-A, CNN-based):
a 1-D temporal UNet over the action sequence, conditioned on the diffusion step and the
observation through FiLM (a leaf: torch and the ``embeddings`` leaf).

Read bottom-up: the two resampling layers, the Conv1d-GroupNorm-Mish block, the FiLM residual
block, then the UNet that stacks them (the sinusoidal step embedding is in ``embeddings.py``).
Class and attribute names follow the reference Colab and the official code (MIT-licensed, by the
Diffusion Policy authors), so the Colab's state dicts load with ``load_state_dict(strict=True)``.

Shapes: ``B`` batch, ``T`` sequence length (``pred_horizon``, 16 in the paper), ``C`` channels.
The UNet takes and returns ``(B, T, input_dim)``; inside, convolutions run on ``(B, C, T)``.
Shapes are checked where data enters the policy, not on every denoising step.
"""

from collections.abc import Sequence

import torch
from torch import nn

from dp_tutorial.embeddings import SinusoidalPosEmb, steps_per_sample


class Downsample1d(nn.Module):
    """Halve the sequence length with a strided convolution (learned, unlike pooling)."""

    def __init__(self, dim: int):
        super().__init__()
        self.conv = nn.Conv1d(dim, dim, kernel_size=3, stride=2, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, C, T) -> (B, C, ceil(T / 2))``."""
        return self.conv(x)


class Upsample1d(nn.Module):
    """Double the sequence length with a transposed convolution (the inverse of Downsample1d)."""

    def __init__(self, dim: int):
        super().__init__()
        self.conv = nn.ConvTranspose1d(dim, dim, kernel_size=4, stride=2, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, C, T) -> (B, C, 2 T)``."""
        return self.conv(x)


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish, keeping the length (odd kernel, ``kernel_size // 2`` padding).
    GroupNorm, not BatchNorm: per-sample statistics behave alike in training and inference, and
    the EMA copy of the weights needs no running statistics."""

    def __init__(self, inp: int, out: int, kernel_size: int, n_groups: int = 8):
        super().__init__()
        if out % n_groups:
            raise ValueError(f"out channels {out} must be divisible by n_groups={n_groups}")
        self.block = nn.Sequential(
            nn.Conv1d(inp, out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out),
            nn.Mish(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, inp, T) -> (B, out, T)``."""
        return self.block(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two Conv1dBlocks with FiLM between them, plus a residual path.

    FiLM (Perez et al., 2018): the condition (step embedding and observation features) becomes
    one scale and one shift per channel, and the first block's output ``scale * h + shift``, so
    the condition steers every channel at every step without joining the sequence. The linear
    layer's first ``out_channels`` outputs are the scales, the rest the shifts (as the reference).
    """

    def __init__(self, in_channels: int, out_channels: int, cond_dim: int, kernel_size: int = 3,
                 n_groups: int = 8):
        super().__init__()
        self.out_channels = out_channels
        self.blocks = nn.ModuleList([
            Conv1dBlock(in_channels, out_channels, kernel_size, n_groups),
            Conv1dBlock(out_channels, out_channels, kernel_size, n_groups),
        ])
        # Mish first, on the whole condition: its step half is the raw output of the step MLP.
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_channels))
        # A 1x1 convolution matches the channels of the residual only when they differ.
        same = in_channels == out_channels
        self.residual_conv = nn.Identity() if same else nn.Conv1d(in_channels, out_channels, 1)

    def film_layer(self) -> nn.Linear:
        """The layer that maps Mish of the condition to this block's FiLM numbers, ``(B,
        cond_dim) -> (B, 2 out_channels)``: scales first, then shifts (public seam)."""
        return self.cond_encoder[1]

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """``x (B, in_channels, T)``, ``cond (B, cond_dim)`` -> ``(B, out_channels, T)``."""
        h = self.blocks[0](x)  # (B, in, T) -> (B, out, T)
        film = self.cond_encoder(cond)  # (B, cond_dim) -> (B, 2 out)
        scale, shift = film[:, : self.out_channels, None], film[:, self.out_channels :, None]
        h = scale * h + shift  # (B, out, 1) broadcast over T
        h = self.blocks[1](h)
        return h + self.residual_conv(x)  # (B, in, T) -> (B, out, T) on the residual path


class ConditionalUnet1D(nn.Module):
    """The noise-prediction UNet: predicts the noise in a noisy action sequence.

    ``down_dims`` sets each level's channels; every level but the last halves the sequence, so
    ``T`` must be divisible by ``2 ** (len(down_dims) - 1)`` (4 by default; ``pred_horizon = 16``
    is). Every residual block sees the step embedding (``diffusion_step_embed_dim``) concatenated
    with ``global_cond`` (the observation features over ``obs_horizon`` frames).

    Reference sizes: ``input_dim=2`` with ``global_cond_dim = 2 * (512 + 2)`` (image features and
    agent position, 2 frames) has 79,947,266 parameters; with ``2 * 5`` (state) 65,353,218.
    """

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        diffusion_step_embed_dim: int = 256,
        down_dims: Sequence[int] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
    ):
        super().__init__()
        down_dims = tuple(down_dims)
        if input_dim < 1 or global_cond_dim < 0 or not down_dims:
            raise ValueError("need input_dim >= 1, global_cond_dim >= 0 and at least one level in "
                             f"down_dims, got input_dim={input_dim}, global_cond_dim="
                             f"{global_cond_dim}, down_dims={down_dims}")
        if kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd to keep the length, got {kernel_size}")
        self.input_dim, self.global_cond_dim = input_dim, global_cond_dim
        self.diffusion_step_embed_dim, self.down_dims = diffusion_step_embed_dim, down_dims

        dsed = diffusion_step_embed_dim  # widened 4x in between, as in a feed-forward layer
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed), nn.Linear(dsed, 4 * dsed), nn.Mish(), nn.Linear(4 * dsed, dsed)
        )
        cond_dim = dsed + global_cond_dim

        def res_block(c_in: int, c_out: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(c_in, c_out, cond_dim, kernel_size, n_groups)

        levels = list(zip((input_dim, *down_dims[:-1]), down_dims, strict=True))  # (c_in, c_out)
        self.down_modules = nn.ModuleList(
            nn.ModuleList([res_block(c_in, c_out), res_block(c_out, c_out),
                           Downsample1d(c_out) if i < len(levels) - 1 else nn.Identity()])
            for i, (c_in, c_out) in enumerate(levels)
        )
        mid = down_dims[-1]
        self.mid_modules = nn.ModuleList([res_block(mid, mid), res_block(mid, mid)])
        # Up levels mirror the down levels but the first; input = features + skip, hence 2 x.
        self.up_modules = nn.ModuleList(
            nn.ModuleList([res_block(2 * c_out, c_in), res_block(c_in, c_in), Upsample1d(c_in)])
            for c_in, c_out in reversed(levels[1:])
        )
        self.final_conv = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
            nn.Conv1d(down_dims[0], input_dim, 1),  # back to action dimensions
        )

    # --- the public seam (documented API): forward() = denoise(sample, condition(step, cond)).
    # Each block reads the condition only through its ``cond_encoder`` (Mish -> Linear to the
    # 2 x out_channels FiLM numbers), so code that precomputes FiLM (e.g. for fast inference) can
    # swap those modules and call ``denoise`` with what they expect.

    def step_embedding(self, timestep, batch: int, device: torch.device) -> torch.Tensor:
        """Diffusion step(s) (a number, a 0-d/``(1,)`` tensor, or ``(B,)``) -> their embedding
        ``(B, diffusion_step_embed_dim)``."""
        k = steps_per_sample(timestep, batch, device)  # (B,)
        return self.diffusion_step_encoder(k)  # (B,) -> (B, diffusion_step_embed_dim)

    def condition(self, timestep, global_cond: torch.Tensor) -> torch.Tensor:
        """The condition every residual block receives: ``[step embedding ; global_cond]``,
        ``(B, diffusion_step_embed_dim + global_cond_dim)``."""
        step = self.step_embedding(timestep, global_cond.shape[0], global_cond.device)
        return torch.cat([step, global_cond], dim=-1)  # (B, dsed + global_cond_dim)

    def denoise(self, sample: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """The UNet body: ``sample (B, T, input_dim)`` and the blocks' condition ``cond (B, C)``
        (as :meth:`condition` builds it) -> ``(B, T, input_dim)``."""
        x = sample.transpose(1, 2)  # (B, T, input_dim) -> (B, input_dim, T)
        skips = []
        for res1, res2, downsample in self.down_modules:
            x = res2(res1(x, cond), cond)  # (B, c_in, t) -> (B, c_out, t)
            skips.append(x)
            x = downsample(x)  # t -> t / 2, but at the last level
        for res in self.mid_modules:
            x = res(x, cond)
        # The first level's skip goes unused: the reference has one up level fewer than down.
        for res1, res2, upsample in self.up_modules:
            x = torch.cat([x, skips.pop()], dim=1)  # (B, c_out, t) -> (B, 2 c_out, t)
            x = res2(res1(x, cond), cond)  # (B, 2 c_out, t) -> (B, c_in, t)
            x = upsample(x)  # t -> 2 t
        x = self.final_conv(x)  # (B, down_dims[0], T) -> (B, input_dim, T)
        return x.transpose(1, 2)  # (B, input_dim, T) -> (B, T, input_dim)

    def forward(self, sample: torch.Tensor, timestep: int | float | torch.Tensor,
                global_cond: torch.Tensor) -> torch.Tensor:
        """Predict the objective's target (the noise, ``x_0`` or a velocity): ``sample (B, T,
        input_dim)``, ``timestep`` int, 0-d or ``(B,)``, ``global_cond (B, global_cond_dim)``
        -> ``(B, T, input_dim)``."""
        return self.denoise(sample, self.condition(timestep, global_cond))
