"""DiffusionPolicy: the observation encoder, the noise-prediction UNet and the diffusers noise
schedule put together (Chi et al., 2023, Sec. 3 and 4: the CNN-based policy).

Reading order: `PolicyConfig` (every size and why), the helpers that turn raw observations into a
condition vector, then `DiffusionPolicy` with its three jobs -- `compute_loss` for training,
`predict_action` for acting, `save`/`load` for checkpoints -- then the int8 copy of the UNet
for fast CPU inference (`to_int8`), and last the loader for the published Colab weights.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler

from dp_tutorial.dataset import normalize_data, unnormalize_data
from dp_tutorial.unet import ConditionalResidualBlock1D, ConditionalUnet1D
from dp_tutorial.vision import ImageEncoder

OBS_TYPES = ("state", "keypoints", "image")
LOW_DIM_SIZES = {"state": 5, "keypoints": 20}  # env/dataset observation widths
SAMPLERS = ("ddim", "ddpm")
CHECKPOINT_FORMAT = 1


@dataclass
class PolicyConfig:
    """Everything that fixes a policy's architecture and sampling; saved in every checkpoint."""

    obs_type: str = "keypoints"  # "state" (5), "keypoints" (20) or "image" (image + agent_pos)
    obs_horizon: int = 2  # To: two frames give velocity without a recurrent state
    action_horizon: int = 8  # Ta: actions executed before re-planning (paper: 8 for Push-T)
    pred_horizon: int = 16  # T: predicted actions; longer than Ta for temporal consistency
    action_dim: int = 2  # the agent's (x, y) target
    down_dims: tuple[int, ...] = (256, 512, 1024)  # the paper's UNet widths (80M parameters)
    diffusion_step_embed_dim: int = 256  # sinusoidal timestep embedding width (paper)
    kernel_size: int = 5  # temporal receptive field of each conv (paper)
    n_groups: int = 8  # GroupNorm groups (paper)
    num_train_timesteps: int = 100  # DDPM steps in training (paper: 100)
    num_inference_steps: int = 10  # DDIM steps when acting: 10x fewer network calls than DDPM
    sampler: str = "ddim"  # "ddim" (deterministic, few steps) or "ddpm" (stochastic, all steps)
    # Image policies only.
    vision_backbone: str = "resnet18"  # the paper's trunk
    vision_pool: str = "avg"  # "avg" matches the Colab weights; "spatial_softmax" the paper
    num_keypoints: int = 32  # spatial-softmax keypoints (paper's robomimic default)
    crop_shape: tuple[int, int] | None = None  # e.g. (84, 84): random crop in train, centre in eval
    image_shape: tuple[int, int, int] = (3, 96, 96)  # (C, H, W) of env and dataset frames
    image_scale: float = 1.0  # images reach the encoder as [0, 1] * image_scale

    def __post_init__(self):
        self.down_dims = tuple(int(d) for d in self.down_dims)
        self.image_shape = tuple(int(s) for s in self.image_shape)
        if self.crop_shape is not None:
            self.crop_shape = tuple(int(s) for s in self.crop_shape)
        if self.obs_type not in OBS_TYPES:
            raise ValueError(f"obs_type={self.obs_type!r}; expected one of {OBS_TYPES}")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"sampler={self.sampler!r}; expected one of {SAMPLERS}")
        if min(self.obs_horizon, self.action_horizon, self.pred_horizon) < 1:
            raise ValueError(
                f"horizons must be >= 1, got obs_horizon={self.obs_horizon}, "
                f"action_horizon={self.action_horizon}, pred_horizon={self.pred_horizon}"
            )
        if self.obs_horizon - 1 + self.action_horizon > self.pred_horizon:
            raise ValueError(
                f"the executed chunk [obs_horizon-1, obs_horizon-1+action_horizon) = "
                f"[{self.obs_horizon - 1}, {self.obs_horizon - 1 + self.action_horizon}) must fit "
                f"in pred_horizon={self.pred_horizon}"
            )
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError(
                f"num_inference_steps={self.num_inference_steps} must be in "
                f"[1, num_train_timesteps={self.num_train_timesteps}]"
            )

    @property
    def obs_feature_dim(self) -> int:
        """Width of one frame's features (image features are found by the encoder's dry run)."""
        return LOW_DIM_SIZES.get(self.obs_type, -1)

    def to_dict(self) -> dict[str, Any]:
        fields = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in fields.items()}


# -----------------------------------------------------------------------------------------------
# Observations: raw env/dataset arrays -> checked tensors.


def _as_tensor(x, device: torch.device) -> torch.Tensor:
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(np.ascontiguousarray(x))
    if not isinstance(x, torch.Tensor):
        x = torch.as_tensor(np.asarray(x))
    return x.to(device=device, dtype=torch.float32)


def _check_shape(name: str, x: torch.Tensor, expected: tuple[int, ...]) -> None:
    """``expected`` has -1 for the batch; raise naming the bad shape and the expected one."""
    same_rank = x.ndim == len(expected)
    if not same_rank or any(e not in (-1, s) for e, s in zip(expected, x.shape, strict=True)):
        want = "(" + ", ".join("B" if e == -1 else str(e) for e in expected) + ")"
        raise ValueError(f"observation {name!r} has shape {tuple(x.shape)}; expected {want}")


def _stats_to_arrays(stats: dict) -> dict[str, dict[str, np.ndarray]]:
    """Accept stats as arrays, lists or tensors; keep them as plain float32 numpy arrays."""
    return {
        key: {k: torch.as_tensor(v).cpu().numpy().astype(np.float32) for k, v in pair.items()}
        for key, pair in stats.items()
    }


# -----------------------------------------------------------------------------------------------
# The policy.


class DiffusionPolicy(nn.Module):
    """Observation encoder + ConditionalUnet1D + DDPM/DDIM schedules, with its normalization stats.

    ``stats`` holds the dataset's min/max per key: ``{"obs"|"agent_pos": .., "action": ..}``, each
    ``{"min": (D,), "max": (D,)}``.
    """

    is_int8 = False  # True on the inference copies that to_int8() makes

    def __init__(self, config: PolicyConfig, stats: dict):
        super().__init__()
        self.config = config
        self.stats = _stats_to_arrays(stats)
        needed = ("agent_pos", "action") if config.obs_type == "image" else ("obs", "action")
        missing = [k for k in needed if k not in self.stats]
        if missing:
            raise ValueError(
                f"stats for obs_type={config.obs_type!r} lack {missing}; got {sorted(self.stats)}"
            )

        if config.obs_type == "image":
            self.obs_encoder = ImageEncoder(
                name=config.vision_backbone,
                pool=config.vision_pool,
                num_keypoints=config.num_keypoints,
                crop_shape=config.crop_shape,
                input_shape=config.image_shape,
            )
            feature_dim = self.obs_encoder.out_dim + 2  # image features + agent (x, y)
        else:
            self.obs_encoder = None
            feature_dim = config.obs_feature_dim
        self.noise_pred_net = ConditionalUnet1D(
            input_dim=config.action_dim,
            global_cond_dim=config.obs_horizon * feature_dim,
            diffusion_step_embed_dim=config.diffusion_step_embed_dim,
            down_dims=config.down_dims,
            kernel_size=config.kernel_size,
            n_groups=config.n_groups,
        )
        # squaredcos_cap_v2 keeps more signal at high noise than a linear schedule (Nichol &
        # Dhariwal); clip_sample bounds each x0 estimate to the normalized action range [-1, 1].
        self.noise_scheduler = DDPMScheduler(
            num_train_timesteps=config.num_train_timesteps,
            beta_schedule="squaredcos_cap_v2",
            clip_sample=True,
            prediction_type="epsilon",
        )

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    # --- observations -> condition ------------------------------------------------------------

    def normalize_obs(self, obs) -> dict[str, torch.Tensor]:
        """Raw observations ``(B, To, ...)`` in env units -> normalized, shape-checked inputs."""
        cfg, device = self.config, self.device
        if not isinstance(obs, dict):
            obs = {"obs": obs}
        if cfg.obs_type == "image":
            missing = [k for k in ("image", "agent_pos") if k not in obs]
            if missing:
                raise ValueError(f"image observations need keys {missing}; got {sorted(obs)}")
            image = _as_tensor(obs["image"], device)
            agent_pos = _as_tensor(obs["agent_pos"], device)
            _check_shape("image", image, (-1, cfg.obs_horizon, *cfg.image_shape))
            _check_shape("agent_pos", agent_pos, (-1, cfg.obs_horizon, 2))
            return {"image": image, "agent_pos": normalize_data(agent_pos, self.stats["agent_pos"])}
        if "obs" not in obs:
            raise ValueError(f"{cfg.obs_type} observations need key 'obs'; got {sorted(obs)}")
        low_dim = _as_tensor(obs["obs"], device)
        _check_shape("obs", low_dim, (-1, cfg.obs_horizon, cfg.obs_feature_dim))
        return {"obs": normalize_data(low_dim, self.stats["obs"])}

    def encode_obs(self, nobs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Normalized observations -> global condition (B, To * D_feature)."""
        if self.config.obs_type != "image":
            return nobs["obs"].flatten(start_dim=1)  # (B, To, D) -> (B, To*D)
        image = nobs["image"]
        if image.dtype == torch.uint8:  # frames as stored (0..255): to [0, 1] on this device
            image = image.to(torch.float32).div_(255.0)
        batch, horizon = image.shape[:2]
        features = self.obs_encoder(image.flatten(0, 1) * self.config.image_scale)  # (B*To, F)
        features = features.reshape(batch, horizon, -1)  # (B, To, F)
        features = torch.cat([features, nobs["agent_pos"]], dim=-1)  # (B, To, F+2)
        return features.flatten(start_dim=1)  # (B, To*(F+2))

    # --- training -----------------------------------------------------------------------------

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Noise-prediction MSE on a dataset batch (already normalized, as the Datasets give it).

        batch: ``action (B, T, 2)`` and ``obs (B, To, D)`` or ``image (B, To, 3, H, W)`` +
        ``agent_pos (B, To, 2)``. Returns a scalar.
        """
        device = self.device
        action = batch["action"].to(device, non_blocking=True)
        nobs = {k: batch[k].to(device, non_blocking=True) for k in ("obs", "image", "agent_pos")
                if k in batch}
        nobs = {k: v[:, : self.config.obs_horizon] for k, v in nobs.items()}  # only To frames
        global_cond = self.encode_obs(nobs)
        noise = torch.randn(action.shape, device=device)
        timesteps = torch.randint(
            0, self.noise_scheduler.config.num_train_timesteps, (action.shape[0],), device=device
        )
        noisy_action = self.noise_scheduler.add_noise(action, noise, timesteps)  # forward process
        noise_pred = self.noise_pred_net(noisy_action, timesteps, global_cond=global_cond)
        return F.mse_loss(noise_pred, noise)

    # --- acting -------------------------------------------------------------------------------

    def make_sampler(self, num_inference_steps: int | None = None, sampler: str | None = None):
        """A diffusers scheduler set to ``num_inference_steps`` (DDIM) or all steps (DDPM)."""
        sampler = sampler or self.config.sampler
        if sampler not in SAMPLERS:
            raise ValueError(f"sampler={sampler!r}; expected one of {SAMPLERS}")
        train_steps = self.noise_scheduler.config.num_train_timesteps
        if sampler == "ddpm":
            scheduler = DDPMScheduler.from_config(self.noise_scheduler.config)
            steps = train_steps if num_inference_steps is None else num_inference_steps
        else:
            # Same betas; set_alpha_to_one makes the last step return the clean sample.
            scheduler = DDIMScheduler.from_config(
                self.noise_scheduler.config, set_alpha_to_one=True
            )
            steps = num_inference_steps or self.config.num_inference_steps
        if not 1 <= steps <= train_steps:
            raise ValueError(f"num_inference_steps={steps}; expected 1..{train_steps}")
        scheduler.set_timesteps(steps)
        return scheduler

    def _cached_sampler(self, num_inference_steps: int | None, sampler: str | None):
        # Building a scheduler costs 2 ms, as much as a tenth of a fast chunk; DDPM's and
        # DDIM's step() keep no state between calls, so one per setting serves every chunk.
        # The config's defaults are part of the key: None means whatever they are now.
        key = (sampler, num_inference_steps, self.config.sampler, self.config.num_inference_steps)
        cache = self.__dict__.setdefault("_samplers", {})
        if key not in cache:
            cache[key] = self.make_sampler(num_inference_steps, sampler)
        return cache[key]

    def noise_predictor(self, global_cond: torch.Tensor):
        """``(sample (B, T, 2), t) -> predicted noise (B, T, 2)`` for one chunk's condition
        ``(B, G)``. The int8 copy computes here, once per chunk, the observation's share of
        every FiLM layer (see :class:`Int8NoiseNet`)."""
        net = self.noise_pred_net
        if isinstance(net, Int8NoiseNet):
            return net.bind(global_cond)
        return lambda sample, t: net(sample, t, global_cond=global_cond)

    @torch.inference_mode()
    def predict_action(
        self,
        obs,
        num_inference_steps: int | None = None,
        sampler: str | None = None,
        generator: torch.Generator | None = None,
        return_trajectory: bool = False,
    ) -> dict[str, torch.Tensor]:
        """Denoise an action sequence for each observation history.

        obs: raw env observations stacked over the last ``To`` steps: ``(B, To, 5|20)`` (or
        ``{"obs": ...}``) for low-dim policies; ``{"image": (B, To, 3, 96, 96) in [0, 1],
        "agent_pos": (B, To, 2)}`` for image policies.
        Returns ``action_pred (B, T, 2)`` and the executed chunk ``action (B, Ta, 2)``, both in
        env units; with ``return_trajectory`` also ``trajectory (K+1, B, T, 2)``, each denoising
        step's (unnormalized) sample, for plotting.
        """
        cfg = self.config
        nobs = self.normalize_obs(obs)
        global_cond = self.encode_obs(nobs)  # once per chunk, reused by every denoising step
        scheduler = self._cached_sampler(num_inference_steps, sampler)
        predict_noise = self.noise_predictor(global_cond)
        batch = global_cond.shape[0]
        sample = torch.randn(
            (batch, cfg.pred_horizon, cfg.action_dim), device=self.device, generator=generator
        )
        trajectory = [sample] if return_trajectory else None
        for t in scheduler.timesteps:
            noise_pred = predict_noise(sample, t)  # the UNet, conditioned on this observation
            sample = scheduler.step(noise_pred, t, sample, generator=generator).prev_sample
            if return_trajectory:
                trajectory.append(sample)
        action_pred = unnormalize_data(sample, self.stats["action"])
        start = cfg.obs_horizon - 1  # the current step: the window starts To-1 steps in the past
        out = {
            "action_pred": action_pred,
            "action": action_pred[:, start : start + cfg.action_horizon],  # (B, Ta, 2)
        }
        if return_trajectory:
            stacked = torch.stack(trajectory)  # (K+1, B, T, 2)
            out["trajectory"] = unnormalize_data(stacked, self.stats["action"])
        return out

    def to_int8(self) -> DiffusionPolicy:
        """A copy for CPU inference whose UNet runs int8 GEMMs (see :class:`Int8NoiseNet`).

        About 5x faster at batch 1 for the paper-size image policy (DDIM-10: 680 -> 140 ms),
        little at batch 50 (README). On the trained cpu preset the predicted noise moves by
        2.4-2.8% (diffusion steps 0-99), and success over 200 episodes did not change beyond
        noise. An image policy's encoder runs channels-last, its last stage's convolutions as
        int8 GEMMs, from a trace per input shape.
        """
        if self.device.type != "cpu":
            raise ValueError(f"int8 inference runs on the CPU; this policy is on {self.device}")
        if not int8_available():
            raise RuntimeError(
                f"torch {torch.__version__} lacks the fbgemm/x86 int8 kernels (dynamic "
                f"quantization; engines here: {torch.backends.quantized.supported_engines})"
            )
        clone = frozen_copy(self)
        clone.noise_pred_net = Int8NoiseNet(clone.noise_pred_net, self.config.num_train_timesteps)
        if clone.obs_encoder is not None:
            encoder = clone.obs_encoder.to(memory_format=torch.channels_last)
            clone.obs_encoder = TracedPerShape(quantize_int8(encoder, min_conv2d_weights=2**20))
        clone.is_int8 = True
        return clone

    # --- checkpoints --------------------------------------------------------------------------

    def stats_to_lists(self) -> dict[str, dict[str, list[float]]]:
        return {k: {n: v.tolist() for n, v in s.items()} for k, s in self.stats.items()}

    def save(self, path: str | os.PathLike, ema_model: nn.Module | None = None, **extra) -> Path:
        """Write one checkpoint atomically: weights (raw, and EMA if given), stats, config and
        whatever training state ``extra`` holds (optimizer, lr_scheduler, ema, epoch, step, rng).
        Only tensors and plain Python values go in, so ``torch.load(weights_only=True)`` reads it.
        """
        if self.is_int8:
            raise ValueError("this is an int8 inference copy (to_int8()); save the fp32 policy")
        payload = {
            "format": CHECKPOINT_FORMAT,
            "config": self.config.to_dict(),
            "stats": self.stats_to_lists(),
            "model": self.state_dict(),
            "ema_model": ema_model.state_dict() if ema_model is not None else None,
            **extra,
        }
        return atomic_torch_save(payload, path)

    @classmethod
    def load(
        cls,
        path: str | os.PathLike,
        use_ema: bool = True,
        map_location="cpu",
        expected: PolicyConfig | None = None,
    ) -> DiffusionPolicy:
        """Rebuild a policy from :meth:`save`'s file (EMA weights by default, if present).

        With ``expected``, a checkpoint of another observation type or architecture is refused
        with an error naming every mismatching field.
        """
        checkpoint = read_checkpoint(path, map_location)
        if expected is not None:
            check_compatible(checkpoint, expected)
        policy = cls(PolicyConfig(**checkpoint["config"]), checkpoint["stats"])
        weights = checkpoint["ema_model"] if use_ema and checkpoint["ema_model"] else None
        policy.load_state_dict(weights or checkpoint["model"])
        return policy.eval()


def read_checkpoint(path: str | os.PathLike, map_location="cpu") -> dict:
    """Load a checkpoint safely (no code runs) and check it is one of ours."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(checkpoint, dict) or "config" not in checkpoint or "model" not in checkpoint:
        raise ValueError(
            f"{path} is not a dp_tutorial checkpoint (expected keys 'config', 'model', 'stats'); "
            "for the Colab's published weights use load_colab_policy()"
        )
    return checkpoint


INFERENCE_ONLY = ("sampler", "num_inference_steps")  # may differ: chosen when acting


def check_compatible(checkpoint: dict, config: PolicyConfig) -> None:
    """Raise naming every field where a checkpoint's config differs from ``config`` (observation
    type, horizons, architecture); the sampler and its number of steps may differ."""
    saved = checkpoint["config"]
    wanted = config.to_dict()
    diffs = [f"{k}: checkpoint {saved.get(k)!r} vs requested {v!r}"
             for k, v in wanted.items() if saved.get(k) != v and k not in INFERENCE_ONLY]
    if diffs:
        raise ValueError("checkpoint does not match the requested policy: " + "; ".join(diffs))


def atomic_torch_save(obj, path: str | os.PathLike) -> Path:
    """torch.save to a temporary file beside ``path``, then rename: never a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def frozen_copy(policy: DiffusionPolicy) -> DiffusionPolicy:
    """A copy in eval mode without gradients: the EMA's weights (training) or the int8 copy."""
    clone = copy.deepcopy(policy)
    clone.requires_grad_(False)
    return clone.eval()


# -----------------------------------------------------------------------------------------------
# int8 inference on the CPU.
#
# At batch 1 every UNet convolution is a GEMM with only 4-16 columns (the sequence positions),
# so it is bound by streaming the weights: the paper UNet reads 320 MB of fp32 weights per
# denoising step, and this machine's BLAS streams them at ~5 GB/s in that shape. Running each
# conv as one dynamically quantized int8 GEMM (torch's fbgemm/x86 kernels: int8 weights with a
# scale per output channel, activations quantized per call) reads 4x fewer bytes: 21 ms a call
# instead of 61, 13 ms once a TorchScript trace removes eager Python's per-op cost, and ~12 ms
# with FiLM precomputed (Int8NoiseNet). Read bottom-up: the int8 layers, the swap that puts them
# in, the per-shape trace, then the UNet wrapper that to_int8() uses.


def int8_available() -> bool:
    """Whether this torch build has the dynamic int8 kernels ``to_int8()`` uses."""
    try:
        from torch.ao.nn.quantized.dynamic import Linear  # noqa: F401
    except ImportError:
        return False
    return any(e in torch.backends.quantized.supported_engines for e in ("x86", "fbgemm"))


def _int8_linear(weight: torch.Tensor, bias: torch.Tensor | None) -> nn.Module:
    """A dynamically quantized ``y = x W^T + b`` with per-output-channel int8 weights."""
    from torch.ao.nn.quantized.dynamic import Linear as DynamicQuantizedLinear
    from torch.ao.quantization import per_channel_dynamic_qconfig

    linear = nn.Linear(weight.shape[1], weight.shape[0], bias=bias is not None)
    with torch.no_grad():
        linear.weight.copy_(weight)
        if bias is not None:
            linear.bias.copy_(bias)
    linear.qconfig = per_channel_dynamic_qconfig
    with warnings.catch_warnings():
        # torch announces the removal of quantized tensors (torchao is their successor); until
        # then these are the fbgemm kernels that run int8 GEMMs on x86 CPUs. int8_available()
        # tells whether a build still has them.
        warnings.filterwarnings("ignore", message=".*quantized tensor creation functions")
        return DynamicQuantizedLinear.from_float(linear)


class Int8Conv1d(nn.Module):
    """``nn.Conv1d`` (groups 1, dilation 1) as one int8 GEMM over windows of ``K`` time steps.

    Works time-major: the input is read as ``(B, T, C_in)``, and the output ``(B, C_out, T')``
    is a transposed view of ``(B, T', C_out)``. Two copies a conv remain: the padded input and
    its overlapping windows.
    """

    def __init__(self, conv: nn.Conv1d):
        super().__init__()
        self.kernel_size, self.stride = conv.kernel_size[0], conv.stride[0]
        self.padding, self.out_channels = conv.padding[0], conv.out_channels
        # (C_out, C_in, K) -> (C_out, K*C_in): a window of K time steps, each of C_in channels
        self.linear = _int8_linear(conv.weight.detach().permute(0, 2, 1).flatten(1), conv.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, C_in, T) -> (B, C_out, T')``, ``T' = (T + 2 pad - K) // stride + 1``."""
        # No arithmetic on shapes here: a trace would replay it as tensor ops on every call.
        x = x.transpose(1, 2)  # (B, T, C_in): a view, contiguous when time-major already
        if self.padding:
            x = F.pad(x, (0, 0, self.padding, self.padding))  # (B, T + 2 pad, C_in)
        windows = x.unfold(1, self.kernel_size, self.stride).transpose(2, 3)  # (B, T', K, C_in)
        y = self.linear(windows.flatten(2))  # (B, T', K*C_in) -> (B, T', C_out)
        return y.transpose(1, 2)  # (B, C_out, T')


class Int8ConvTranspose1d(nn.Module):
    """``nn.ConvTranspose1d`` as one int8 GEMM per input position, then overlap-add (fold).

    Also sidesteps torch's CPU kernel for 1-D transposed convs, which is slow at batch 1.
    """

    def __init__(self, conv: nn.ConvTranspose1d):
        super().__init__()
        self.kernel_size, self.stride = conv.kernel_size[0], conv.stride[0]
        self.padding, self.out_channels = conv.padding[0], conv.out_channels
        self.output_padding = conv.output_padding[0]
        weight = conv.weight.detach()  # (C_in, C_out, K)
        self.linear = _int8_linear(weight.flatten(1).T.contiguous(), None)  # (C_out*K, C_in)
        self.register_buffer("bias", conv.bias.detach().clone() if conv.bias is not None else None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, C_in, T) -> (B, C_out, (T - 1) stride - 2 pad + K + output_padding)``."""
        out_len = (x.shape[2] - 1) * self.stride - 2 * self.padding + self.kernel_size
        out_len += self.output_padding
        taps = self.linear(x.transpose(1, 2))  # (B, T, C_in) -> (B, T, C_out*K)
        taps = taps.transpose(1, 2)  # (B, C_out*K, T)
        y = F.fold(taps, output_size=(1, out_len), kernel_size=(1, self.kernel_size),
                   stride=(1, self.stride), padding=(0, self.padding))  # (B, C_out, 1, T_out)
        y = y.squeeze(2)  # (B, C_out, T_out)
        return y if self.bias is None else y + self.bias[:, None]


class Int8Conv2d(nn.Module):
    """``nn.Conv2d`` (groups 1, dilation 1, zero padding) as im2col + one int8 GEMM, channels-last.

    Worth it only where the feature map is small and the weights large: in a ResNet-18 on
    96x96 frames the last stage works on 3x3 maps, so each conv is a GEMM of 9 rows per image,
    bound by reading its 1-2M weights (11.4 -> 6.4 ms for the stage on two frames).
    """

    def __init__(self, conv: nn.Conv2d):
        super().__init__()
        self.kernel_size, self.stride = conv.kernel_size, conv.stride
        self.padding, self.out_channels = conv.padding, conv.out_channels
        # (C_out, C_in, kh, kw) -> (C_out, kh*kw*C_in): the column order of channels-last patches
        weight = conv.weight.detach().permute(0, 2, 3, 1).flatten(1)
        self.linear = _int8_linear(weight, conv.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, C_in, H, W) -> (B, C_out, H', W')``, the output laid out channels-last."""
        (kh, kw), (sh, sw), (ph, pw) = self.kernel_size, self.stride, self.padding
        x = x.permute(0, 2, 3, 1)  # (B, H, W, C_in): a view, as the encoder runs channels-last
        if ph or pw:
            x = F.pad(x, (0, 0, pw, pw, ph, ph))  # (B, H + 2 ph, W + 2 pw, C_in)
        patches = x.unfold(1, kh, sh).unfold(2, kw, sw)  # (B, H', W', C_in, kh, kw)
        patches = patches.permute(0, 1, 2, 4, 5, 3).flatten(3)  # (B, H', W', kh*kw*C_in)
        y = self.linear(patches)  # (B, H', W', C_out)
        return y.permute(0, 3, 1, 2)  # (B, C_out, H', W'), a view: no copy


def _plain(conv: nn.Module, ndim: int) -> bool:
    """Groups 1, dilation 1, numeric zero padding: what the int8 convs implement."""
    return (conv.groups == 1 and conv.dilation == (1,) * ndim and conv.padding_mode == "zeros"
            and not isinstance(conv.padding, str))


def quantize_int8(module: nn.Module, min_conv2d_weights: int | None = None) -> nn.Module:
    """Swap, in place, every Conv1d, ConvTranspose1d and Linear under ``module`` for its int8
    version (CPU only), and each Conv2d with at least ``min_conv2d_weights`` weights (None:
    no Conv2d). Returns ``module``."""
    for name, child in module.named_children():
        if type(child) is nn.Conv1d and _plain(child, 1):
            setattr(module, name, Int8Conv1d(child))
        elif type(child) is nn.ConvTranspose1d and _plain(child, 1):
            setattr(module, name, Int8ConvTranspose1d(child))
        elif type(child) is nn.Conv2d and _plain(child, 2) and min_conv2d_weights is not None \
                and child.weight.numel() >= min_conv2d_weights:
            setattr(module, name, Int8Conv2d(child))
        elif type(child) is nn.Linear:
            setattr(module, name, _int8_linear(child.weight.detach(), child.bias))
        else:
            quantize_int8(child, min_conv2d_weights)
    return module


class TracedPerShape(nn.Module):
    """``module(*tensors)`` run through TorchScript, one frozen trace per input shape and dtype.

    A trace replays the graph without eager Python's per-op cost, about 8 of the int8 paper
    UNet's 21 ms per call at batch 1. (torch.compile cannot trace the quantized ops and breaks
    its graph at every one of them, which made it slower.) The module's Python-side checks
    run once per shape, while it is traced.
    """

    def __init__(self, module: nn.Module):
        super().__init__()
        self.module = module
        self._traces: dict[tuple, torch.jit.ScriptModule] = {}

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        """Same contract as the wrapped module."""
        key = tuple((tuple(x.shape), x.dtype) for x in inputs)
        trace = self._traces.get(key)
        if trace is None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", FutureWarning)  # TorchScript is deprecated
                # Shape checks become constants: right, as each shape has its own trace.
                warnings.simplefilter("ignore", torch.jit.TracerWarning)
                traced = torch.jit.trace(self.module, inputs, check_trace=False)
                trace = self._traces[key] = torch.jit.freeze(traced.eval())
        return trace(*inputs)


class _FiLMSlice(nn.Module):
    """Stands in for a residual block's ``cond_encoder``: its precomputed FiLM vector is a slice
    of the condition that the UNet hands every block."""

    def __init__(self, start: int, width: int):
        super().__init__()
        self.start, self.width = start, width

    def forward(self, films: torch.Tensor) -> torch.Tensor:
        """``(B, F) -> (B, 2 C)``: this block's scales and shifts."""
        return films[:, self.start : self.start + self.width]


class _NoStepEmbedding(nn.Module):
    """Stands in for the step encoder once the step's share of FiLM is precomputed."""

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        """``(B,) -> (B, 0)``: concatenated with the FiLM vectors, it adds nothing."""
        return torch.zeros(k.shape[0], 0, device=k.device)


class Int8NoiseNet(nn.Module):
    """A ``ConditionalUnet1D`` for CPU inference: int8 convolutions, FiLM precomputed, traced.

    Each residual block's FiLM layer computes ``W [mish(step embedding); mish(global_cond)] +
    b``; Mish acts elementwise, so the product splits over the concatenation. The step's
    share is computed here, in fp32, for every training step (a ``(num_train_timesteps, F)``
    table), and the observation's share by :meth:`bind`, once per chunk. The UNet then only
    reads slices of ``table[k] + observation share``: its 12 FiLM GEMVs a call (23% of the paper
    UNet's weights) and the step MLP are gone. The rest runs as :func:`quantize_int8` makes
    it, replayed by :class:`TracedPerShape`.
    """

    def __init__(self, unet: ConditionalUnet1D, num_train_timesteps: int):
        super().__init__()
        self.global_cond_dim, self.num_train_timesteps = unet.global_cond_dim, num_train_timesteps
        blocks = [m for m in unet.modules() if isinstance(m, ConditionalResidualBlock1D)]
        step_dim = unet.diffusion_step_encoder[-1].out_features
        with torch.no_grad():
            steps = F.mish(unet.diffusion_step_encoder(torch.arange(num_train_timesteps)))
            step_films, obs_weights, start = [], [], 0
            for block in blocks:
                linear = block.cond_encoder[1]  # (2 C, step_dim + G)
                step_films.append(steps @ linear.weight[:, :step_dim].T + linear.bias)  # (S, 2C)
                obs_weights.append(linear.weight[:, step_dim:])  # (2 C, G)
                block.cond_encoder = _FiLMSlice(start, linear.out_features)
                start += linear.out_features
        self.register_buffer("step_films", torch.cat(step_films, dim=1))  # (S, F)
        self.obs_films = _int8_linear(torch.cat(obs_weights), None)  # (B, G) -> (B, F)
        unet.diffusion_step_encoder = _NoStepEmbedding()
        unet.global_cond_dim = start  # the condition the UNet gets is now the FiLM vectors
        self._step_tensor = unet._step_tensor
        self.unet = TracedPerShape(quantize_int8(unet))

    def bind(self, global_cond: torch.Tensor):
        """``(sample (B, T, A), timestep) -> noise (B, T, A)`` for the condition ``(B, G)``."""
        if global_cond.ndim != 2 or global_cond.shape[1] != self.global_cond_dim:
            raise ValueError(f"global_cond must be (B, global_cond_dim)=(B, "
                             f"{self.global_cond_dim}), got {tuple(global_cond.shape)}")
        obs_films = self.obs_films(F.mish(global_cond))  # (B, G) -> (B, F), once per chunk

        def predict_noise(sample: torch.Tensor, timestep) -> torch.Tensor:
            if sample.ndim != 3 or sample.shape[0] != global_cond.shape[0]:
                raise ValueError(f"sample must be (B, T, A) with B={global_cond.shape[0]} as in "
                                 f"global_cond, got {tuple(sample.shape)}")
            k = self._steps(timestep, sample.shape[0], sample.device)  # (B,)
            films = self.step_films.index_select(0, k) + obs_films  # (B, F)
            return self.unet(sample, k, films)

        return predict_noise

    def _steps(self, timestep, batch: int, device: torch.device) -> torch.Tensor:
        k = self._step_tensor(timestep, batch, device)  # (B,); checks the type and shape
        if k.is_floating_point():
            if not torch.equal(k, k.round()):
                raise ValueError(f"int8 UNet: timesteps must be whole numbers, got {k.tolist()}")
            k = k.long()
        low, high = int(k.min()), int(k.max())
        if low < 0 or high >= self.num_train_timesteps:
            raise ValueError(f"int8 UNet: timesteps must be in [0, {self.num_train_timesteps}), "
                             f"got {low}..{high}")
        return k

    def forward(self, sample: torch.Tensor, timestep, global_cond: torch.Tensor) -> torch.Tensor:
        """``ConditionalUnet1D``'s contract: ``(B, T, A), step, (B, G) -> (B, T, A)``."""
        return self.bind(global_cond)(sample, timestep)


# -----------------------------------------------------------------------------------------------
# The Colab's published weights.

COLAB_WEIGHTS = {
    # obs_type: (file name, Google Drive id)
    "image": ("pusht_vision_100ep.ckpt", "1XKpfNSlwYMGaF5CncoFaLKCDTWoLAHf1"),
    "state": ("pusht_state_100ep.ckpt", "1mHDr_DEZSdiGo9yecL50BBQYzR8Fjhl_"),
}


def colab_state_dict_to_policy(state_dict: dict[str, torch.Tensor], obs_type: str) -> dict:
    """Rename a Colab state dict to this policy's parameter names.

    image: ``vision_encoder.*`` -> ``obs_encoder.backbone.*``, ``noise_pred_net.*`` unchanged;
    state: the bare UNet dict -> ``noise_pred_net.*``.
    """
    if obs_type == "state":
        return {f"noise_pred_net.{k}": v for k, v in state_dict.items()}
    renamed = {}
    for key, value in state_dict.items():
        if key.startswith("vision_encoder."):
            renamed["obs_encoder.backbone." + key[len("vision_encoder."):]] = value
        elif key.startswith("noise_pred_net."):
            renamed[key] = value
        else:
            raise ValueError(
                f"unexpected key {key!r} in a Colab image checkpoint; expected 'vision_encoder.*' "
                "or 'noise_pred_net.*'"
            )
    return renamed


def download_colab_weights(obs_type: str, folder: str | os.PathLike) -> Path:
    """Fetch the Colab's ``.ckpt`` for ``obs_type`` into ``folder`` with gdown (atomic)."""
    name, file_id = COLAB_WEIGHTS[obs_type]
    target = Path(folder) / name
    if target.is_file():
        return target
    try:
        import gdown
    except ImportError as err:  # pragma: no cover - gdown is a dependency
        raise ImportError("downloading the Colab weights needs gdown: pip install gdown") from err
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{name}.part")
    try:
        result = gdown.download(id=file_id, output=str(tmp), quiet=False)
    except Exception as err:
        tmp.unlink(missing_ok=True)
        raise OSError(
            f"could not download {name} (Google Drive id {file_id}): {err}. Put the file at "
            f"{target} by hand."
        ) from err
    if result is None or not tmp.is_file():
        tmp.unlink(missing_ok=True)
        raise OSError(f"gdown could not fetch {name}; put the file at {target} by hand")
    os.replace(tmp, target)
    return target


def load_colab_policy(
    obs_type: str,
    stats: dict,
    path: str | os.PathLike | None = None,
    download_dir: str | os.PathLike = "data",
    image_scale: float = 1.0,
) -> DiffusionPolicy:
    """A DiffusionPolicy holding the Colab's published weights (downloaded when ``path`` is None).

    The Colab's files hold weights only: ``stats`` must come from the full dataset, as the Colab
    computed them (``PushTImageDataset(...).stats`` / ``PushTStateDataset(...).stats``).
    """
    if obs_type not in COLAB_WEIGHTS:
        raise ValueError(f"obs_type={obs_type!r}; the Colab published {sorted(COLAB_WEIGHTS)}")
    if path is None:
        path = download_colab_weights(obs_type, download_dir)
    state_dict = torch.load(Path(path), map_location="cpu", weights_only=True)
    config = PolicyConfig(obs_type=obs_type, num_inference_steps=10, image_scale=image_scale)
    policy = DiffusionPolicy(config, stats)
    policy.load_state_dict(colab_state_dict_to_policy(state_dict, obs_type), strict=True)
    return policy.eval()
