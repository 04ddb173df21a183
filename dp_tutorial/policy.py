"""DiffusionPolicy: an observation encoder, a noise network and a diffusers noise schedule put
together (Chi et al., 2023, Sec. III: the policy of III-A, its visual encoder III-B, the noise
schedule III-C and DDIM inference III-D).

Reading order: ``PolicyConfig``, the builders of the three parts the policy receives, the checks
of raw observations, then ``DiffusionPolicy``: ``compute_loss`` (training), ``predict_action``
(a batch of observation histories), ``reset``/``select_action`` (one environment), ``save``/
``load`` (training checkpoints) and ``save_pretrained``/``from_pretrained`` (the Hub's format).

Three training objectives share one network and one loop (``objective``):
- ``"epsilon"`` (the paper): predict the noise ``eps`` in ``x_k = sqrt(abar_k) x_0 +
  sqrt(1 - abar_k) eps`` (``abar_k``: the product of the schedule's ``1 - beta`` up to step
  ``k``); sample with DDPM or DDIM.
- ``"sample"``: predict the clean action sequence ``x_0`` itself, same schedules and samplers.
- ``"flow"`` (rectified flow / conditional flow matching): a straight path ``x_s = (1 - s) x_0 +
  s eps`` from the data (s = 0) to noise (s = 1); the network predicts its velocity
  ``dx_s/ds = eps - x_0``, and acting integrates ``dx/ds`` from s = 1 to 0 with Euler steps
  (diffusers' ``FlowMatchEulerDiscreteScheduler``: ``x <- x + (s_next - s) v``).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import os
import tempfile
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler, FlowMatchEulerDiscreteScheduler

from dp_tutorial.files import (
    CorruptFileError,
    atomic_path,
    atomic_torch_save,
    atomic_write_json,
    atomic_write_text,
    remove_own_temps,
    safe_torch_load,
)
from dp_tutorial.horizons import Horizons
from dp_tutorial.normalize import check_stats, normalize_data, unnormalize_data
from dp_tutorial.transformer import TransformerForDiffusion
from dp_tutorial.unet import ConditionalUnet1D
from dp_tutorial.vision import ImageEncoder

OBS_TYPES = ("state", "keypoints", "image")
LOW_DIM_SIZES = {"state": 5, "keypoints": 20}  # env/dataset observation widths
NETWORKS = ("unet", "transformer")
# Each objective and the samplers that fit it; the first is its default.
SAMPLERS = {"epsilon": ("ddim", "ddpm"), "sample": ("ddim", "ddpm"), "flow": ("euler",)}
OBJECTIVES = tuple(SAMPLERS)
SPACINGS = ("leading", "trailing", "linspace")  # diffusers' ways to pick DDIM's K steps
CHECKPOINT_FORMAT = 2  # of save(); read_checkpoint refuses any other


@dataclass
class PolicyConfig:
    """Everything that fixes a policy's architecture and sampling; saved in every checkpoint."""

    obs_type: str = "keypoints"  # "state" (5), "keypoints" (20) or "image" (image + agent_pos)
    obs_horizon: int = 2  # To: two frames give velocity without a recurrent state
    action_horizon: int = 8  # Ta: actions executed before re-planning (paper: 8 for Push-T)
    pred_horizon: int = 16  # T: predicted actions; longer than Ta for temporal consistency
    action_dim: int = 2  # the agent's (x, y) target
    network: str = "unet"  # "unet" (the paper's CNN) or "transformer" (its DP-T)
    objective: str = "epsilon"  # "epsilon" (paper), "sample" (predict x_0) or "flow"
    past_action_loss: bool = True  # the reference code's loss covers the To-1 past actions too
    num_train_timesteps: int = 100  # DDPM steps in training (paper: 100)
    # Acting (may differ from training; evaluate can override each).
    num_inference_steps: int = 10  # DDIM/Euler steps when acting: 10x fewer calls than DDPM
    sampler: str | None = None  # None: the objective's default ("ddim"; "euler" for flow)
    timestep_spacing: str = "leading"  # DDIM's steps: diffusers' default; "trailing" starts at
    # k = 99 (pure noise), "leading" at k = 90 for 10 steps
    ddim_eta: float = 0.0  # DDIM's added noise: 0 deterministic (the paper), 1 as DDPM's
    init_noise_scale: float = 1.0  # the first sample's standard deviation (1: pure noise)
    # The UNet (network="unet").
    down_dims: tuple[int, ...] = (256, 512, 1024)  # the paper's UNet widths (80M parameters)
    diffusion_step_embed_dim: int = 256  # sinusoidal timestep embedding width (paper)
    kernel_size: int = 5  # temporal receptive field of each conv (paper)
    n_groups: int = 8  # GroupNorm groups (paper)
    # The transformer (network="transformer"): the official Push-T low-dim settings.
    n_layer: int = 8
    n_head: int = 4
    n_emb: int = 256
    p_drop_attn: float = 0.01
    p_drop_emb: float = 0.0
    causal_attn: bool = True  # official: actions see only earlier actions and frames
    memory_norm: bool = False  # official: no LayerNorm on the condition tokens
    # Image policies only.
    vision_backbone: str = "resnet18"  # the paper's trunk
    vision_pool: str = "avg"  # "avg" matches the Colab weights; "spatial_softmax" the paper
    num_keypoints: int = 32  # spatial-softmax keypoints (paper's robomimic default)
    vision_stages: int = 4  # ResNet stages kept (4: the whole trunk; fewer need spatial softmax)
    vision_downsample: int = 1  # average n x n pixel blocks first (2: the trunk sees 48x48)
    crop_shape: tuple[int, int] | None = None  # e.g. (84, 84): random crop in train, centre in eval
    image_shape: tuple[int, int, int] = (3, 96, 96)  # (C, H, W) of env and dataset frames

    def __post_init__(self):
        self.down_dims = tuple(int(d) for d in self.down_dims)
        self.image_shape = tuple(int(s) for s in self.image_shape)
        if self.crop_shape is not None:
            self.crop_shape = tuple(int(s) for s in self.crop_shape)
        for name, choices in (("obs_type", OBS_TYPES), ("network", NETWORKS),
                              ("objective", OBJECTIVES), ("timestep_spacing", SPACINGS),
                              ("vision_pool", ("avg", "spatial_softmax"))):
            if getattr(self, name) not in choices:
                raise ValueError(f"{name}={getattr(self, name)!r}; expected one of {choices}")
        self.sampler = self.sampler or SAMPLERS[self.objective][0]
        check_sampler(self.sampler, self.objective)
        self.horizons  # noqa: B018 - checks the three horizons
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError(f"num_inference_steps={self.num_inference_steps} must be in "
                             f"[1, num_train_timesteps={self.num_train_timesteps}]")
        if not (0.0 <= self.ddim_eta <= 1.0 and self.init_noise_scale > 0):
            raise ValueError(f"ddim_eta={self.ddim_eta} (expected 0..1), init_noise_scale="
                             f"{self.init_noise_scale} (expected > 0)")
        if self.network == "transformer" and (self.n_emb < 1 or self.n_head < 1
                                                or self.n_emb % self.n_head):
            raise ValueError(f"transformer width n_emb={self.n_emb} must be a positive multiple "
                             f"of n_head={self.n_head}")
        if self.obs_type == "image" and not (
                self.vision_stages in (1, 2, 3, 4) and self.vision_downsample >= 1
                and (self.vision_stages == 4 or self.vision_pool == "spatial_softmax")):
            raise ValueError(f"vision_stages={self.vision_stages} (expected 1-4; below 4 only "
                             f"with vision_pool='spatial_softmax', got {self.vision_pool!r}), "
                             f"vision_downsample={self.vision_downsample} (expected >= 1)")
        halvings = len(self.down_dims) - 1
        if self.network == "unet" and self.pred_horizon % 2**halvings:
            raise ValueError(f"pred_horizon={self.pred_horizon} must be divisible by "
                             f"2**{halvings}={2**halvings} for a UNet with down_dims="
                             f"{self.down_dims} (each level but the last halves the sequence)")

    @property
    def horizons(self) -> Horizons:
        return Horizons(self.pred_horizon, self.obs_horizon, self.action_horizon)

    @property
    def stat_widths(self) -> dict[str, int]:
        """The normalized quantities of this policy and their widths."""
        observed = {"agent_pos": 2} if self.obs_type == "image" else {
            "obs": LOW_DIM_SIZES[self.obs_type]}
        return {**observed, "action": self.action_dim}

    def to_dict(self) -> dict[str, Any]:
        fields = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in fields.items()}

    @classmethod
    def from_dict(cls, values: dict, where: str = "config") -> PolicyConfig:
        """A config from saved values, with one-line errors naming the bad field."""
        if not isinstance(values, dict):
            raise ValueError(f"{where}: expected a dict of policy settings, got "
                             f"{type(values).__name__}")
        unknown = sorted(set(values) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"{where}: unknown policy settings {unknown}")
        try:
            return cls(**values)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{where}: {error}") from None


def check_sampler(sampler: str, objective: str) -> None:
    """Raise unless ``sampler`` can sample a network trained with ``objective``."""
    if sampler not in SAMPLERS[objective]:
        raise ValueError(f"sampler={sampler!r} does not fit a policy trained with "
                         f"objective={objective!r}; its samplers: {SAMPLERS[objective]}")


# -----------------------------------------------------------------------------------------------
# The three parts a policy receives, built from a config.


def build_obs_encoder(config: PolicyConfig) -> tuple[nn.Module | None, int]:
    """The encoder of one frame and the width of its features: a ResNet for images (plus the
    agent's 2 coordinates), none for low-dim observations (their numbers are the features)."""
    if config.obs_type != "image":
        return None, LOW_DIM_SIZES[config.obs_type]
    encoder = ImageEncoder(name=config.vision_backbone, pool=config.vision_pool,
                           num_keypoints=config.num_keypoints, crop_shape=config.crop_shape,
                           input_shape=config.image_shape, stages=config.vision_stages,
                           downsample=config.vision_downsample)
    return encoder, encoder.out_dim + 2  # image features + agent (x, y)


def build_noise_net(config: PolicyConfig, feature_dim: int) -> nn.Module:
    """The network that denoises ``(B, T, action_dim)`` given the step and ``(B, To * D)``."""
    if config.network == "transformer":
        return TransformerForDiffusion(
            input_dim=config.action_dim, output_dim=config.action_dim,
            horizon=config.pred_horizon, n_obs_steps=config.obs_horizon, cond_dim=feature_dim,
            n_layer=config.n_layer, n_head=config.n_head, n_emb=config.n_emb,
            p_drop_emb=config.p_drop_emb, p_drop_attn=config.p_drop_attn,
            causal_attn=config.causal_attn, memory_norm=config.memory_norm,
        )
    return ConditionalUnet1D(
        input_dim=config.action_dim, global_cond_dim=config.obs_horizon * feature_dim,
        diffusion_step_embed_dim=config.diffusion_step_embed_dim, down_dims=config.down_dims,
        kernel_size=config.kernel_size, n_groups=config.n_groups,
    )


def build_noise_scheduler(config: PolicyConfig):
    """The training noise schedule: flow's straight path, or DDPM's cosine schedule (the paper's
    ``squaredcos_cap_v2``; ``clip_sample`` bounds each ``x_0`` estimate to [-1, 1])."""
    if config.objective == "flow":
        return FlowMatchEulerDiscreteScheduler(num_train_timesteps=config.num_train_timesteps)
    return DDPMScheduler(num_train_timesteps=config.num_train_timesteps,
                         beta_schedule="squaredcos_cap_v2", clip_sample=True,
                         prediction_type=config.objective)


# -----------------------------------------------------------------------------------------------
# Raw observations: checked where they enter.


def _as_tensor(name: str, x, device: torch.device, keep_uint8: bool = False) -> torch.Tensor:
    """Any array as a finite float32 tensor on ``device`` (uint8 frames kept as such if asked)."""
    if not isinstance(x, torch.Tensor):
        array = np.asarray(x)
        if array.dtype.kind not in "biuf":
            raise ValueError(f"observation {name!r} is not an array of numbers "
                             f"(dtype {array.dtype})")
        x = torch.from_numpy(np.ascontiguousarray(array))
    if keep_uint8 and x.dtype == torch.uint8:
        return x.to(device)
    x = x.to(device=device, dtype=torch.float32)
    if not torch.isfinite(x).all():
        raise ValueError(f"observation {name!r} holds NaN or infinite values")
    return x


def _check_shape(name: str, x: torch.Tensor, expected: tuple[int, ...]) -> None:
    """``expected`` has -1 for the batch; raise naming the bad shape and the expected one."""
    same_rank = x.ndim == len(expected)
    if not same_rank or any(e not in (-1, s) for e, s in zip(expected, x.shape, strict=True)):
        want = "(" + ", ".join("B" if e == -1 else str(e) for e in expected) + ")"
        raise ValueError(f"observation {name!r} has shape {tuple(x.shape)}; expected {want}")


def stack_observations(history) -> np.ndarray | dict[str, np.ndarray]:
    """The last To env observations (a list) -> one history ``(To, ...)``, per key for dicts."""
    if isinstance(history[0], dict):
        return {key: np.stack([o[key] for o in history]) for key in history[0]}
    return np.stack(history)


def as_batch(history, copies: int = 1):
    """One observation history ``(To, ...)`` (per key for dicts) -> a batch of ``copies`` of it,
    ``(copies, To, ...)``, as ``predict_action`` takes it."""
    if isinstance(history, dict):
        return {key: np.repeat(np.asarray(v)[None], copies, axis=0) for key, v in history.items()}
    return np.repeat(np.asarray(history)[None], copies, axis=0)


# -----------------------------------------------------------------------------------------------
# The policy.


class DiffusionPolicy(nn.Module):
    """Observation encoder + noise network + noise schedule, with its normalization stats.

    ``stats`` holds the dataset's min/max per key: ``{"obs"|"agent_pos": .., "action": ..}``, each
    ``{"min": (D,), "max": (D,)}``. The three parts are built from ``config`` unless given:
    ``noise_net`` maps ``(B, T, A), step, (B, To * D) -> (B, T, A)`` (the UNet, the transformer,
    or a faster copy of either), ``obs_encoder`` maps frames ``(N, 3, H, W) -> (N, F)`` (image
    policies), ``noise_scheduler`` is the diffusers scheduler of training.
    """

    def __init__(self, config: PolicyConfig, stats: dict, noise_net: nn.Module | None = None,
                 obs_encoder: nn.Module | None = None, noise_scheduler=None):
        super().__init__()
        self.config = config
        self.stats = check_stats(stats, config.stat_widths)
        if obs_encoder is None:
            obs_encoder, feature_dim = build_obs_encoder(config)
        elif noise_net is None:
            feature_dim = obs_encoder.out_dim + 2  # image features + agent (x, y)
        self.obs_encoder = obs_encoder
        self.noise_pred_net = noise_net if noise_net is not None else \
            build_noise_net(config, feature_dim)
        self.noise_scheduler = noise_scheduler or build_noise_scheduler(config)
        self.reset()

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    # --- observations -> condition ------------------------------------------------------------

    def normalize_obs(self, obs) -> dict[str, torch.Tensor]:
        """Raw observations ``(B, To, ...)`` in env units -> normalized inputs; refuses missing
        keys, wrong shapes and non-finite values, naming them.

        Images are float in [0, 1] (as the env renders them) or uint8 in 0..255 (as stored)."""
        cfg, device = self.config, self.device
        if not isinstance(obs, dict):
            obs = {"obs": obs}
        needed = ("image", "agent_pos") if cfg.obs_type == "image" else ("obs",)
        missing = [k for k in needed if k not in obs]
        if missing:
            raise ValueError(f"{cfg.obs_type} observations need keys {list(needed)}; got "
                             f"{sorted(obs)}")
        if cfg.obs_type == "image":
            image = _as_tensor("image", obs["image"], device, keep_uint8=True)  # 0..255 too
            agent_pos = _as_tensor("agent_pos", obs["agent_pos"], device)
            _check_shape("image", image, (-1, cfg.obs_horizon, *cfg.image_shape))
            _check_shape("agent_pos", agent_pos, (-1, cfg.obs_horizon, 2))
            if len(image) != len(agent_pos):
                raise ValueError(f"{len(image)} image histories but {len(agent_pos)} agent_pos")
            return {"image": image, "agent_pos": normalize_data(agent_pos, self.stats["agent_pos"])}
        low_dim = _as_tensor("obs", obs["obs"], device)
        _check_shape("obs", low_dim, (-1, cfg.obs_horizon, LOW_DIM_SIZES[cfg.obs_type]))
        return {"obs": normalize_data(low_dim, self.stats["obs"])}

    def encode_obs(self, nobs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Normalized observations -> global condition (B, To * D_feature)."""
        if self.config.obs_type != "image":
            return nobs["obs"].flatten(start_dim=1)  # (B, To, D) -> (B, To*D)
        image = nobs["image"]
        if image.dtype == torch.uint8:  # frames as stored (0..255): to [0, 1] on this device
            image = image.to(torch.float32).div_(255.0)
        batch, horizon = image.shape[:2]
        features = self.obs_encoder(image.flatten(0, 1))  # (B*To, 3, H, W) -> (B*To, F)
        features = features.reshape(batch, horizon, -1)  # (B, To, F)
        features = torch.cat([features, nobs["agent_pos"]], dim=-1)  # (B, To, F+2)
        return features.flatten(start_dim=1)  # (B, To*(F+2))

    # --- training -----------------------------------------------------------------------------

    def draw_noise(self, batch_size: int, generator=None) -> tuple[torch.Tensor, torch.Tensor]:
        """The randomness of one training step: Gaussian noise ``(B, T, A)`` and, per sample, a
        diffusion step ``k`` in ``[0, num_train_timesteps)`` (or a flow time ``s`` in [0, 1))."""
        cfg, device = self.config, self.device
        shape = (batch_size, cfg.pred_horizon, cfg.action_dim)
        noise = torch.randn(shape, device=device, generator=generator)
        if cfg.objective == "flow":
            return noise, torch.rand(batch_size, device=device, generator=generator)
        steps = torch.randint(0, cfg.num_train_timesteps, (batch_size,), device=device,
                              generator=generator)
        return noise, steps

    def compute_loss(self, batch: dict[str, torch.Tensor], generator=None,
                     noise: torch.Tensor | None = None,
                     t: torch.Tensor | None = None) -> torch.Tensor:
        """The objective's MSE on a dataset batch (already normalized, as the Datasets give it).

        batch: ``action (B, T, 2)`` and ``obs (B, To, D)`` or ``image (B, To, 3, H, W)`` +
        ``agent_pos (B, To, 2)``. The noise and steps come from :meth:`draw_noise` with
        ``generator`` (default: torch's global RNG) unless given as ``noise (B, T, 2)`` and
        ``t (B,)``. Returns a scalar.
        """
        cfg, device = self.config, self.device
        action = batch["action"].to(device, non_blocking=True)  # x_0: (B, T, 2)
        nobs = {k: batch[k].to(device, non_blocking=True)[:, : cfg.obs_horizon]  # only To frames
                for k in ("obs", "image", "agent_pos") if k in batch}
        global_cond = self.encode_obs(nobs)  # (B, To * D)
        if (noise is None) != (t is None):
            raise ValueError("pass both noise and t (the draws of draw_noise), or neither")
        if noise is None:
            noise, t = self.draw_noise(action.shape[0], generator)
        if cfg.objective == "flow":
            s = t[:, None, None]  # (B,) -> (B, 1, 1)
            noisy = (1 - s) * action + s * noise  # the straight path from x_0 to noise
            pred = self.noise_pred_net(noisy, t * cfg.num_train_timesteps, global_cond=global_cond)
            target = noise - action  # its velocity dx/ds
        else:
            noisy = self.noise_scheduler.add_noise(action, noise, t)  # the forward process
            pred = self.noise_pred_net(noisy, t, global_cond=global_cond)
            target = noise if cfg.objective == "epsilon" else action
        if not cfg.past_action_loss:  # only from the current step (obs_horizon - 1) on
            pred, target = pred[:, cfg.obs_horizon - 1 :], target[:, cfg.obs_horizon - 1 :]
        return F.mse_loss(pred, target)

    def forward(self, batch: dict[str, torch.Tensor], **randomness) -> torch.Tensor:
        """:meth:`compute_loss`, for wrappers that call the module (DistributedDataParallel)."""
        return self.compute_loss(batch, **randomness)

    # --- acting -------------------------------------------------------------------------------

    def make_sampler(self, num_inference_steps: int | None = None, sampler: str | None = None,
                     timestep_spacing: str | None = None):
        """A diffusers scheduler set to its number of steps: ``num_inference_steps``; by default
        the config's, or every training step when DDPM is asked for instead of the config's
        sampler (DDPM is meant to take them all). DDIM picks its steps by ``timestep_spacing``
        (default: the config's)."""
        cfg = self.config
        sampler = sampler or cfg.sampler
        check_sampler(sampler, cfg.objective)
        spacing = timestep_spacing or cfg.timestep_spacing
        if spacing not in SPACINGS:
            raise ValueError(f"timestep_spacing={spacing!r}; expected one of {SPACINGS}")
        steps = num_inference_steps
        if steps is None:  # DDPM, asked for instead of the config's sampler, takes every step
            steps = cfg.num_train_timesteps if sampler == "ddpm" != cfg.sampler else \
                cfg.num_inference_steps
        if isinstance(steps, bool) or not isinstance(steps, int) \
                or not 1 <= steps <= cfg.num_train_timesteps:
            raise ValueError(f"num_inference_steps={steps!r}; expected an int in "
                             f"1..{cfg.num_train_timesteps}")
        if sampler == "ddpm":
            scheduler = DDPMScheduler.from_config(self.noise_scheduler.config)
        elif sampler == "ddim":  # same betas; set_alpha_to_one: the last step returns x_0
            scheduler = DDIMScheduler.from_config(self.noise_scheduler.config,
                                                  set_alpha_to_one=True, timestep_spacing=spacing)
        else:  # Euler on s = 1, ..., 1/N (diffusers' grid: N - 1 equal steps, then a small last)
            scheduler = FlowMatchEulerDiscreteScheduler.from_config(self.noise_scheduler.config)
        scheduler.set_timesteps(steps)
        return scheduler

    @torch.inference_mode()
    def predict_action(self, obs, num_inference_steps: int | None = None,
                       sampler: str | None = None, generator: torch.Generator | None = None,
                       return_trajectory: bool = False, timestep_spacing: str | None = None,
                       ddim_eta: float | None = None,
                       init_noise_scale: float | None = None) -> dict[str, torch.Tensor]:
        """Denoise an action sequence for each observation history.

        obs: raw env observations stacked over the last ``To`` steps: ``(B, To, 5|20)`` (or
        ``{"obs": ...}``) for low-dim policies; ``{"image": (B, To, 3, 96, 96) in [0, 1],
        "agent_pos": (B, To, 2)}`` for image policies. The sampling settings default to the
        config's. Returns ``action_pred (B, T, 2)`` and the executed chunk ``action (B, Ta, 2)``,
        both in env units; with ``return_trajectory`` also ``trajectory (K+1, B, T, 2)``, each
        denoising step's (unnormalized) sample, for plotting.
        """
        cfg = self.config
        eta = cfg.ddim_eta if ddim_eta is None else ddim_eta
        scale = cfg.init_noise_scale if init_noise_scale is None else init_noise_scale
        if not (0.0 <= eta <= 1.0 and scale > 0):
            raise ValueError(f"ddim_eta={eta} (expected 0..1), init_noise_scale={scale} "
                             "(expected > 0)")
        scheduler = self.make_sampler(num_inference_steps, sampler, timestep_spacing)
        global_cond = self.encode_obs(self.normalize_obs(obs))  # once per chunk: (B, To * D)
        shape = (global_cond.shape[0], cfg.pred_horizon, cfg.action_dim)
        sample = torch.randn(shape, device=self.device, generator=generator) * scale
        step_options = {"eta": eta} if isinstance(scheduler, DDIMScheduler) else {}
        trajectory = [sample]
        for t in scheduler.timesteps:
            model_output = self.noise_pred_net(sample, t, global_cond=global_cond)
            sample = scheduler.step(model_output, t, sample, generator=generator,
                                    **step_options).prev_sample
            trajectory.append(sample)
        if cfg.objective == "flow":  # DDPM/DDIM clip every x_0 estimate; Euler needs it at the end
            sample = sample.clamp(-1.0, 1.0)
            trajectory[-1] = sample
        action_pred = unnormalize_data(sample, self.stats["action"])  # (B, T, 2) in pixels
        out = {"action_pred": action_pred,
               "action": action_pred[:, cfg.horizons.executed]}  # (B, Ta, 2)
        if return_trajectory:
            out["trajectory"] = unnormalize_data(torch.stack(trajectory), self.stats["action"])
        return out

    def reset(self) -> None:
        """Forget the observation history and the planned actions: call at each episode start."""
        self._obs_history: deque = deque(maxlen=self.config.obs_horizon)
        self._action_queue: deque = deque()

    def select_action(self, obs, generator: torch.Generator | None = None,
                      **sampling) -> np.ndarray:
        """One raw env observation in, one action ``(2,)`` out: for any gymnasium-style loop.

        Keeps the last ``obs_horizon`` observations (the first one repeated at an episode's
        start) and the rest of the executed chunk; plans a new chunk when that runs out. A
        refused observation (wrong keys, shape or a non-finite value) leaves the history as it
        was. ``sampling``: the sampling settings of :meth:`predict_action`.
        """
        obs = copy.deepcopy(obs)  # an env may reuse its observation buffers
        self.normalize_obs(as_batch(stack_observations([obs] * self.config.obs_horizon)))
        if not self._obs_history:
            self._obs_history.extend([obs] * self.config.obs_horizon)
        else:
            self._obs_history.append(obs)
        if not self._action_queue:
            history = stack_observations(list(self._obs_history))  # (To, ...)
            chunk = self.predict_action(as_batch(history), generator=generator,
                                        **sampling)["action"][0]  # (Ta, 2)
            self._action_queue.extend(chunk.cpu().numpy())  # Ta actions of (2,)
        return self._action_queue.popleft()

    # --- training checkpoints -----------------------------------------------------------------

    def save(self, path: str | os.PathLike, ema_model: nn.Module | None = None, **extra) -> Path:
        """Write one checkpoint atomically: weights (raw, and EMA if given), stats, config and
        whatever training state ``extra`` holds. Only tensors and plain Python values go in, so
        ``torch.load(weights_only=True)`` reads it."""
        return atomic_torch_save({
            "format": CHECKPOINT_FORMAT, "config": self.config.to_dict(), "stats": self._stats(),
            "model": self.state_dict(),
            "ema_model": ema_model.state_dict() if ema_model is not None else None, **extra,
        }, path)

    def _stats(self) -> dict:
        return {k: {n: v.tolist() for n, v in s.items()} for k, s in self.stats.items()}

    @classmethod
    def load(cls, path: str | os.PathLike, use_ema: bool = True, map_location="cpu",
             expected: PolicyConfig | None = None) -> DiffusionPolicy:
        """Rebuild a policy from :meth:`save`'s file (EMA weights by default, if present).

        With ``expected``, a checkpoint of another observation type, network, objective or
        architecture is refused with an error naming every mismatching field.
        """
        checkpoint = read_checkpoint(path, map_location)
        if expected is not None:
            check_compatible(checkpoint, expected)
        policy = cls(PolicyConfig.from_dict(checkpoint["config"], str(path)), checkpoint["stats"])
        weights = checkpoint.get("ema_model") if use_ema else None
        load_weights(policy, weights or checkpoint["model"], path)
        return policy.eval()

    # --- the Hugging Face Hub's format --------------------------------------------------------

    def save_pretrained(self, folder: str | os.PathLike, *, score: dict | None = None,
                        train_command: str | None = None, eval_command: str | None = None,
                        data: str | None = None, repo_id: str | None = None,
                        card: bool = True) -> Path:
        """Write the Hub's layout into ``folder`` and return it: ``model.safetensors`` (these
        weights), ``README.md`` (a model card; ``card=False`` writes none and removes an earlier
        save's) and, last, ``config.json`` (the config, the stats and the weights' sha256).

        Each file is written atomically and config.json goes last, naming the weights it belongs
        to: a save killed part-way leaves a folder that :meth:`from_pretrained` refuses, never a
        mixed pair it would load. A file of these names that an earlier ``save_pretrained`` did
        not write (a training run's config.json, your own README.md) is refused, not replaced.

        The card states what the config knows, plus what is passed: ``score`` (a dict such as
        :func:`dp_tutorial.evaluate.evaluate`'s metrics: ``success_rate``, ``mean_max_reward``,
        ``episodes``), the commands that trained and evaluated the policy, ``data`` (what it was
        trained on, if not the Push-T demonstrations) and ``repo_id`` (for its loading example).
        """
        from safetensors.torch import save_file

        folder = Path(folder)
        if folder.exists() and not folder.is_dir():
            raise NotADirectoryError(f"{folder} is a file; save_pretrained writes a folder")
        for name in (WEIGHTS_NAME, CONFIG_NAME) + ((CARD_NAME,) if card else ()):
            _check_replaceable(folder, name)
        text = model_card(self, score=score, train_command=train_command,
                          eval_command=eval_command, data=data, repo_id=repo_id) if card else None
        state = self.state_dict()
        if (bad := _first_non_finite(state)) is not None:
            raise ValueError(f"weight {bad!r} holds NaN or infinite values: refusing to save a "
                             "policy that cannot act (did training diverge?)")
        weights = {k: v.detach().contiguous().cpu() for k, v in state.items()}
        remove_own_temps(folder, (WEIGHTS_NAME, CARD_NAME, CONFIG_NAME))  # a killed save's
        with atomic_path(folder / WEIGHTS_NAME) as tmp:
            save_file(weights, str(tmp), metadata={"format": "pt",
                                                   FORMAT_KEY: str(CHECKPOINT_FORMAT)})
            digest = _sha256(tmp)
        if text is not None:
            atomic_write_text(folder / CARD_NAME, text)
        elif _is_own_file(folder / CARD_NAME):  # an earlier save's card describes other weights
            (folder / CARD_NAME).unlink()
        # Last: only now do the three files belong together.
        atomic_write_json(folder / CONFIG_NAME, {
            FORMAT_KEY: CHECKPOINT_FORMAT, "weights_sha256": digest,
            "config": self.config.to_dict(), "stats": self._stats()})
        return folder

    @classmethod
    def from_pretrained(cls, name_or_folder: str | os.PathLike, *, revision: str | None = None,
                        cache_dir: str | os.PathLike | None = None, token: str | bool | None = None,
                        local_files_only: bool = False, force_download: bool = False,
                        map_location: str | torch.device = "cpu") -> DiffusionPolicy:
        """A policy, in eval mode on ``map_location``, from :meth:`save_pretrained`'s folder or
        from a Hub repository id (``"owner/name"``, fetched with ``huggingface_hub``'s
        ``snapshot_download``, which gets ``revision``, ``cache_dir``, ``token``,
        ``local_files_only`` and ``force_download``).

        Checked before trusted: config.json must be of this format and hold its keys, the
        weights must be a readable safetensors file, the very one config.json was saved with
        (its sha256), fit the config's network and be finite. Each failure is one line naming
        the file.
        """
        device = _device(map_location)
        folder, source = _pretrained_folder(
            name_or_folder, revision=revision, cache_dir=cache_dir, token=token,
            local_files_only=local_files_only, force_download=force_download)
        config_path, weights_path = folder / CONFIG_NAME, folder / WEIGHTS_NAME
        meta = _read_pretrained_config(config_path, source)
        weights = _read_safetensors(weights_path, source)
        if _sha256(weights_path) != meta["weights_sha256"]:
            raise CorruptFileError(
                f"{weights_path} is not the weights file {config_path} was saved with (their "
                "sha256 differ): a save was interrupted, files of two saves were mixed or one "
                "was damaged; save the policy again")
        config = PolicyConfig.from_dict(meta["config"], str(config_path))
        try:
            check_stats(meta["stats"], config.stat_widths)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{config_path}: its statistics do not fit its settings "
                             f"({error})") from None
        policy = cls(config, meta["stats"])
        load_weights(policy, weights, weights_path)
        if (bad := _first_non_finite(weights, order=policy.state_dict())) is not None:
            raise ValueError(f"{weights_path}: tensor {bad!r} holds NaN or infinite values "
                             "(training diverged, or the file was altered); refusing a policy "
                             "that cannot act")
        return policy.to(device).eval()

    def push_to_hub(self, repo_id: str, *, private: bool = False, token: str | None = None,
                    commit_message: str = "Upload a dp_tutorial Diffusion Policy",
                    score: dict | None = None, train_command: str | None = None,
                    eval_command: str | None = None, data: str | None = None) -> str:
        """Publish this policy to the Hub repository ``repo_id`` (``"owner/name"``; created,
        ``private`` if asked, when missing) as one commit of :meth:`save_pretrained`'s files,
        its model card included (``score`` and the rest go into it); returns the commit's URL.

        The login is ``token``, else the one ``hf auth login`` stored or ``HF_TOKEN``. An
        existing repository keeps its visibility.
        """
        import huggingface_hub

        _check_repo_id(repo_id)
        token = token or huggingface_hub.get_token()
        if not token:
            raise PermissionError(f"no Hugging Face login to push {repo_id!r} with: run "
                                  "`hf auth login` (`huggingface-cli login` before "
                                  "huggingface_hub 1.0), set HF_TOKEN, or pass token=... "
                                  "(a token with write access)")
        api = huggingface_hub.HfApi(token=token)
        with tempfile.TemporaryDirectory(prefix="dp_tutorial_push_") as tmp:
            folder = self.save_pretrained(Path(tmp) / "policy", score=score, data=data,
                                          train_command=train_command, card=True,
                                          eval_command=eval_command, repo_id=repo_id)
            try:
                url = api.create_repo(repo_id, private=private, exist_ok=True)
                commit = api.upload_folder(repo_id=repo_id, folder_path=folder,
                                           commit_message=commit_message)
            except Exception as error:  # each library/transport error -> one line, what to do
                raise _push_error(error, repo_id) from None
        return getattr(commit, "commit_url", None) or str(url)


# -----------------------------------------------------------------------------------------------
# The Hub format's files, checks and model card.

CONFIG_NAME, WEIGHTS_NAME, CARD_NAME = "config.json", "model.safetensors", "README.md"
FORMAT_KEY = "dp_tutorial_format"  # in config.json and in model.safetensors' metadata
# Marks a README.md as save_pretrained's, and tells its readers that a new save rewrites it.
CARD_MARK = ("<!-- dp_tutorial: written by DiffusionPolicy.save_pretrained; a new save "
             "rewrites it -->")
OBS_WORDS = {"state": "the agent's (x, y) and the block's (x, y, angle): 5 numbers",
             "keypoints": "the block's 9 keypoints and the agent's (x, y): 20 numbers"}
OBJECTIVE_WORDS = {"epsilon": "predicts the noise (the paper's objective)",
                   "sample": "predicts the clean action sequence",
                   "flow": "flow matching: predicts the velocity from noise to actions"}


def _sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _first_non_finite(weights: dict, order=None) -> str | None:
    """The name of the first floating-point tensor (in ``order``'s key order, else the dict's)
    holding a NaN or an infinity; None when all are finite."""
    for name in order or weights:
        value = weights[name]
        if value.is_floating_point() and not torch.isfinite(value).all():
            return name
    return None


def _check_replaceable(folder: Path, name: str) -> None:
    """Raise unless ``folder / name`` is absent or written by an earlier save_pretrained (by its
    mark: the format key in config.json or model.safetensors' metadata, CARD_MARK in README.md;
    weights beside our config.json count too, as the first version wrote them unmarked)."""
    path = folder / name
    if not path.exists():
        return
    if not path.is_file():
        raise FileExistsError(f"{path} is a folder; save_pretrained would replace it with a file")
    if name == WEIGHTS_NAME and _is_own_file(folder / CONFIG_NAME):
        return
    if not _is_own_file(path):
        raise FileExistsError(f"{path} was not written by save_pretrained: refusing to replace "
                              "it; save into a new or empty folder, or remove that file")


def _is_own_file(path: Path) -> bool:
    """Whether ``path`` carries save_pretrained's mark; False when absent or unreadable."""
    try:
        if path.name == CONFIG_NAME:
            meta = json.loads(path.read_text(encoding="utf-8"))
            return isinstance(meta, dict) and FORMAT_KEY in meta
        if path.name == WEIGHTS_NAME:
            from safetensors import safe_open

            with safe_open(str(path), "pt") as f:
                return FORMAT_KEY in (f.metadata() or {})
        with open(path, encoding="utf-8") as f:
            return CARD_MARK in f.read(4096)
    except Exception:  # unreadable, not JSON, not safetensors: not ours either way
        return False


def _device(map_location) -> torch.device:
    """``map_location`` as a device this machine has, else a one-line error."""
    try:
        device = torch.device(map_location)
    except (RuntimeError, TypeError):
        raise ValueError(f"map_location={map_location!r}: expected a device such as 'cpu', "
                         "'cuda' or 'cuda:1'") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            why = "this torch build has no CUDA" if torch.version.cuda is None else \
                "no CUDA device is visible"
            raise ValueError(f"map_location={map_location!r}, but CUDA is not available on this "
                             f"machine ({why}); use map_location='cpu'")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"map_location={map_location!r}, but this machine has "
                             f"{torch.cuda.device_count()} CUDA device(s)")
    elif device.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"map_location={map_location!r}, but MPS is not available on this "
                         "machine; use map_location='cpu'")
    return device


def _check_repo_id(repo_id) -> None:
    if not isinstance(repo_id, str) or repo_id.count("/") != 1 or not all(repo_id.split("/")):
        raise ValueError(f"repo_id={repo_id!r}: expected 'owner/name' (your Hub user or "
                         "organization, then the model's name)")


def _pretrained_folder(name_or_folder, **hub_options) -> tuple[Path, str]:
    """The local folder to read and how to name it in errors: ``name_or_folder`` itself when
    it is a folder, else the snapshot of that Hub repository (downloaded or from the cache)."""
    path = Path(name_or_folder).expanduser()
    if path.is_dir():
        return path, str(path)
    if path.is_file():
        raise FileNotFoundError(f"{path} is a file; from_pretrained takes a folder written by "
                                "save_pretrained or a Hub repository id (a training checkpoint "
                                "loads with DiffusionPolicy.load)")
    import huggingface_hub
    from huggingface_hub.utils import HFValidationError, validate_repo_id

    repo_id = str(name_or_folder)
    try:
        validate_repo_id(repo_id)
    except HFValidationError:
        raise FileNotFoundError(f"{repo_id!r} is neither a folder nor a reachable Hub "
                                "repository: no folder is there, and it is no repository id "
                                "('owner/name')") from None
    try:
        snapshot = huggingface_hub.snapshot_download(
            repo_id, allow_patterns=[CONFIG_NAME, WEIGHTS_NAME], **hub_options)
    except Exception as error:  # each library/transport error -> one line, what to do
        raise _fetch_error(error, repo_id, hub_options) from None
    return Path(snapshot), f"Hub repository {repo_id!r}"


def _read_pretrained_config(path: Path, source: str) -> dict:
    """save_pretrained's config.json, checked: of this format, with every key it must hold."""
    if not path.is_file():
        raise FileNotFoundError(f"{source} has no {CONFIG_NAME} ({path}): it is no folder of "
                                f"save_pretrained, which holds {CONFIG_NAME} and {WEIGHTS_NAME}")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise CorruptFileError(f"cannot read {path}: it is not JSON ({error})") from None
    except OSError as error:
        raise CorruptFileError(f"cannot read {path}: {error.strerror or error}") from None
    if not isinstance(meta, dict) or FORMAT_KEY not in meta:
        raise ValueError(f"{path} is not of this version's format ({CHECKPOINT_FORMAT}): it has "
                         f"no {FORMAT_KEY!r} key, so save_pretrained did not write it (a "
                         "training run's checkpoint loads with DiffusionPolicy.load)")
    if meta[FORMAT_KEY] != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not of this version's format ({CHECKPOINT_FORMAT}): it is of "
                         f"format {meta[FORMAT_KEY]!r}; load it with the dp_tutorial version "
                         "that wrote it")
    for key in ("config", "stats", "weights_sha256"):
        if key not in meta:
            later = " (saves record it since the weights' checksum was added: save the policy " \
                "again)" if key == "weights_sha256" else ""
            raise ValueError(f"{path} lacks the key {key!r}{later}")
    if not isinstance(meta["weights_sha256"], str) or len(meta["weights_sha256"]) != 64:
        raise ValueError(f"{path}: 'weights_sha256' is {meta['weights_sha256']!r}; expected 64 "
                         "hex digits")
    return meta


def _read_safetensors(path: Path, source: str) -> dict[str, torch.Tensor]:
    """The tensors of ``path`` on the CPU, or a one-line error naming it."""
    from safetensors.torch import load_file

    if not path.is_file():
        raise FileNotFoundError(f"{source} has no {WEIGHTS_NAME} ({path}): it is no folder of "
                                f"save_pretrained, which holds {CONFIG_NAME} and {WEIGHTS_NAME}")
    try:
        return load_file(str(path), device="cpu")
    except Exception as error:  # SafetensorError is neither an OSError nor a ValueError
        size = path.stat().st_size
        what = "it is empty (0 bytes)" if size == 0 else \
            f"it is no readable safetensors file ({size:,} bytes: {_first_line(error)})"
        raise CorruptFileError(f"cannot read {path}: {what}") from None


def _first_line(error: Exception) -> str:
    text = str(error).strip()
    return text.splitlines()[0][:200] if text else type(error).__name__


def _fetch_error(error: Exception, repo_id: str, options: dict) -> OSError:
    """What a failed ``snapshot_download`` of ``repo_id`` means, and what to do, in one line."""
    from huggingface_hub import constants
    from huggingface_hub.utils import (
        GatedRepoError,
        HfHubHTTPError,
        LocalEntryNotFoundError,
        OfflineModeIsEnabled,
        RepositoryNotFoundError,
        RevisionNotFoundError,
    )

    revision = f" at revision {options['revision']!r}" if options.get("revision") else ""
    if isinstance(error, RevisionNotFoundError):
        return FileNotFoundError(f"Hub repository {repo_id!r} has no revision "
                                 f"{options.get('revision')!r}: pass an existing branch, tag or "
                                 "commit")
    if isinstance(error, GatedRepoError):
        return PermissionError(f"Hub repository {repo_id!r} is gated: accept its terms on its "
                               "page, then log in (`hf auth login`, HF_TOKEN or token=...)")
    here = f"{repo_id!r} is no folder here, and"
    if isinstance(error, RepositoryNotFoundError):
        return FileNotFoundError(f"{here} the Hub has no repository of that id that this login "
                                 "can see: check the id, or log in (`hf auth login`, HF_TOKEN or "
                                 "token=...) if it is private")
    if isinstance(error, (LocalEntryNotFoundError, OfflineModeIsEnabled)):
        cached = (f"{here} as a Hub repository{revision} it is not in the local cache"
                  + (f" ({options['cache_dir']})" if options.get("cache_dir") else ""))
        if options.get("local_files_only"):
            return FileNotFoundError(f"{cached}; local_files_only=True forbids downloading it: "
                                     "pass local_files_only=False (with network access), or a "
                                     "folder of save_pretrained")
        if constants.HF_HUB_OFFLINE:
            return FileNotFoundError(f"{cached}; the Hub's offline mode (HF_HUB_OFFLINE=1) "
                                     "forbids downloading it: unset HF_HUB_OFFLINE (with network "
                                     "access), or pass a folder of save_pretrained")
        return ConnectionError(f"{cached}, and the Hugging Face Hub cannot be reached to "
                               "download it: check the network connection (and HF_ENDPOINT), "
                               "then try again")
    if isinstance(error, HfHubHTTPError):
        return OSError(f"the Hub refused to send {repo_id!r}{revision}: {_first_line(error)}")
    return OSError(f"cannot download {repo_id!r}{revision} from the Hub "
                   f"({type(error).__name__}: {_first_line(error)})")


def _push_error(error: Exception, repo_id: str) -> OSError:
    """What a failed ``create_repo``/``upload_folder`` means, and what to do, in one line."""
    from huggingface_hub.utils import HfHubHTTPError, OfflineModeIsEnabled

    if isinstance(error, OfflineModeIsEnabled):
        return ConnectionError(f"cannot push to {repo_id!r}: the Hub's offline mode is on "
                               "(HF_HUB_OFFLINE=1); unset HF_HUB_OFFLINE, with network access, "
                               "and push again")
    status = getattr(getattr(error, "response", None), "status_code", None)
    if isinstance(error, HfHubHTTPError) and status in (401, 403):
        why = "the token is invalid or expired" if status == 401 else \
            f"the token may not write to {repo_id.split('/')[0]!r}"
        return PermissionError(f"the Hub refused to let this login push to {repo_id!r} ({why}): "
                               "run `hf auth login` with a token that has write access, set "
                               "HF_TOKEN, or pass token=...")
    if isinstance(error, HfHubHTTPError):
        return OSError(f"the Hub refused the push to {repo_id!r}: {_first_line(error)}")
    return ConnectionError(f"cannot push to {repo_id!r} ({type(error).__name__}: "
                           f"{_first_line(error)}): check the network connection, then push "
                           "again")


def model_card(policy: DiffusionPolicy, *, score: dict | None = None,
               train_command: str | None = None, eval_command: str | None = None,
               data: str | None = None, repo_id: str | None = None) -> str:
    """The README.md that :meth:`DiffusionPolicy.save_pretrained` writes: the Hub's front matter,
    then what the policy is (from its config), what it was trained on, its measured score and
    the commands that made it (when given) and how to load it. Bad inputs are refused, named."""
    from huggingface_hub import ModelCard, ModelCardData

    cfg = policy.config
    measured = _card_score(score)
    commands = [(what, _card_command(what, value)) for what, value in
                (("train_command", train_command), ("eval_command", eval_command))]
    for what, value in (("data", data), ("repo_id", repo_id)):
        if value is not None and (not isinstance(value, str) or not value.strip()):
            raise ValueError(f"{what}={value!r}: expected a non-empty string")
    if cfg.obs_type == "image":
        observed = (f"{cfg.image_shape[1]}x{cfg.image_shape[2]} RGB frames (a "
                    f"{cfg.vision_backbone} encoder, {cfg.vision_pool} pooling) and the agent's "
                    "(x, y)")
    else:
        observed = OBS_WORDS[cfg.obs_type]
    network = (f"1-D temporal UNet, widths {list(cfg.down_dims)}" if cfg.network == "unet" else
               f"transformer, {cfg.n_layer} layers of width {cfg.n_emb}, {cfg.n_head} heads")
    steps = "" if cfg.objective == "flow" else f", {cfg.num_train_timesteps} diffusion steps"
    parameters = sum(p.numel() for p in policy.parameters())
    rows = [("Observations", f"{cfg.obs_type}: {observed}"),
            ("Network", f"{network}; {parameters:,} parameters"),
            ("Objective", f"{cfg.objective}: {OBJECTIVE_WORDS[cfg.objective]}{steps}"),
            ("Acting", f"{cfg.sampler} sampler, {cfg.num_inference_steps} steps by default"),
            ("Horizons", f"sees {cfg.obs_horizon} observations, predicts {cfg.pred_horizon} "
                         f"actions, executes {cfg.action_horizon}"),
            ("Data", data or "the Push-T demonstrations of Chi et al. (2023); the full set "
                             "holds 206")]
    lines = [CARD_MARK, "", f"# Diffusion Policy for Push-T ({cfg.obs_type}, {cfg.network})", "",
             "A [Diffusion Policy](https://arxiv.org/abs/2303.04137) (Chi et al., 2023) for the "
             "Push-T task, saved by dp_tutorial.", "", "| | |", "|---|---|",
             *(f"| {k} | {v} |" for k, v in rows)]
    if measured:
        lines += ["", "## Evaluation", "", measured]
    if any(value for _, value in commands):
        lines += ["", "## How it was made", "", "```bash",
                  *(value for _, value in commands if value), "```"]
    lines += ["", "## Use", "", "```python", "from dp_tutorial.policy import DiffusionPolicy", "",
              f'policy = DiffusionPolicy.from_pretrained("{repo_id or "OWNER/NAME"}")',
              "policy.reset()  # at each episode's start",
              "action = policy.select_action(obs)  # one env observation in, one (x, y) out",
              "```", ""]
    front = ModelCardData(library_name="dp_tutorial", pipeline_tag="robotics",
                          tags=["diffusion-policy", "robotics", "push-t", "imitation-learning"])
    return str(ModelCard(f"---\n{front.to_yaml()}\n---\n" + "\n".join(lines)))


def _card_score(score) -> str:
    """``score`` (evaluate's metrics, or a dict of some of them) as the card's sentence."""
    if score is None:
        return ""
    if not isinstance(score, dict):
        raise ValueError(f"score={score!r}: expected a dict such as evaluate()'s metrics "
                         "(success_rate, mean_max_reward, episodes)")
    for key in ("success_rate", "mean_max_reward"):
        value = score.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)
                                  or not 0.0 <= value <= 1.0):
            raise ValueError(f"score[{key!r}]={value!r}: expected a number in [0, 1]")
    if score.get("success_rate") is None and score.get("mean_max_reward") is None:
        raise ValueError(f"score has neither 'success_rate' nor 'mean_max_reward' (its keys: "
                         f"{sorted(score)})")
    episodes = score.get("episodes")
    episodes = len(episodes) if isinstance(episodes, list) else episodes
    if episodes is not None and (isinstance(episodes, bool) or not isinstance(episodes, int)
                                 or episodes < 1):
        raise ValueError(f"score['episodes']={score['episodes']!r}: expected a positive count "
                         "(or evaluate()'s list of episodes)")
    parts = []
    if score.get("success_rate") is not None:
        parts.append(f"success rate {score['success_rate']:.1%}")
    if score.get("mean_max_reward") is not None:
        parts.append(f"mean of each episode's best target coverage {score['mean_max_reward']:.3f}")
    over = f" over {episodes} episodes" if episodes else ""
    how = [f"{score[k]}" for k in ("sampler",) if score.get(k)]
    if score.get("num_inference_steps"):
        how.append(f"{score['num_inference_steps']} steps")
    acting = f" (acting with {', '.join(how)})" if how else ""
    return f"Measured{over}{acting}: {'; '.join(parts)}."


def _card_command(what: str, command) -> str | None:
    if command is None:
        return None
    if not isinstance(command, str) or not command.strip() or "```" in command:
        raise ValueError(f"{what}={command!r}: expected the shell command as a non-empty string")
    return command.strip()


def load_weights(policy: nn.Module, weights: dict, source) -> None:
    """``load_state_dict(strict=True)``, with a one-line error naming ``source`` and the first
    mismatch between its weights and the policy its settings build."""
    try:
        policy.load_state_dict(weights)
    except RuntimeError as error:
        detail = next((line.strip() for line in str(error).splitlines()[1:] if line.strip()),
                      str(error))
        raise ValueError(f"{source}: its weights do not fit its settings "
                         f"({detail[:200]})") from None


def read_checkpoint(path: str | os.PathLike, map_location="cpu") -> dict:
    """Load a checkpoint safely (no code runs) and check it is one of ours, of this format."""
    checkpoint = safe_torch_load(path, map_location)
    if not isinstance(checkpoint, dict) or not {"config", "model", "stats"} <= set(checkpoint):
        raise ValueError(
            f"{path} is not a dp_tutorial checkpoint (expected keys 'config', 'model', 'stats'); "
            "for the Colab's published weights use dp_tutorial.colab.load_colab_policy()"
        )
    if checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is a checkpoint of format {checkpoint.get('format')!r}; this "
                         f"version reads format {CHECKPOINT_FORMAT}: retrain, or use the version "
                         "that wrote it")
    config = PolicyConfig.from_dict(checkpoint["config"], str(path))
    try:
        check_stats(checkpoint["stats"], config.stat_widths)
    except ValueError as error:
        raise ValueError(f"{path}: its statistics do not fit its settings ({error})") from None
    return checkpoint


INFERENCE_ONLY = ("sampler", "num_inference_steps", "timestep_spacing", "ddim_eta",
                  "init_noise_scale")  # may differ: chosen when acting


def check_compatible(checkpoint: dict, config: PolicyConfig) -> None:
    """Raise naming every field where a checkpoint's config differs from ``config`` (observation
    type, network, objective, horizons, sizes); the sampling settings may differ."""
    saved = PolicyConfig(**checkpoint["config"]).to_dict()
    diffs = [f"{k}: checkpoint {saved[k]!r} vs requested {v!r}"
             for k, v in config.to_dict().items() if saved[k] != v and k not in INFERENCE_ONLY]
    if diffs:
        raise ValueError("checkpoint does not match the requested policy: " + "; ".join(diffs))


def frozen_copy(policy: nn.Module) -> nn.Module:
    """A copy in eval mode without gradients (e.g. the EMA's weights while training)."""
    clone = copy.deepcopy(policy)
    clone.requires_grad_(False)
    return clone.eval()
