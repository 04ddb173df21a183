# %% [markdown]
# # 05 · Training a Diffusion Policy
#
# A diffusion policy learns one thing: given a noisy action sequence, the diffusion step and the
# observations, predict the noise that was added. This notebook shows every piece of that
# objective on real Push-T data, then trains a policy with `dp_tutorial.train`:
#
# 1. the forward (noising) process on a real demonstrated action sequence;
# 2. the `squaredcos_cap_v2` noise schedule against a linear one;
# 3. the loss, computed on a real batch;
# 4. a short training run and its loss curve (tiny in CI, a few real epochs when you run it);
# 5. the EMA of the weights, and why the policy we evaluate is the averaged one.

# %%
# Install dp_tutorial when it is missing (Colab, a fresh kernel): from this checkout if we are in one.
import importlib.util, pathlib, subprocess, sys
if importlib.util.find_spec("dp_tutorial") is None:
    repo = pathlib.Path.cwd().parent
    target = ["-e", str(repo)] if (repo / "pyproject.toml").exists() else ["git+https://github.com/dp-tutorial/dp_tutorial"]
    subprocess.check_call([sys.executable, "-m", "pip", "install", "-q", *target])

# %%
import json
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from diffusers import DDPMScheduler
from diffusers.training_utils import EMAModel

from dp_tutorial import smoke_mode
from dp_tutorial.dataset import PushTStateDataset, get_data_path, make_dataloader, unnormalize_data
from dp_tutorial.policy import DiffusionPolicy
from dp_tutorial.train import make_config, train

SMOKE = smoke_mode()
torch.manual_seed(0)
dataset = PushTStateDataset(get_data_path(), obs_type="keypoints", max_episodes=4 if SMOKE else None)
print(f"{len(dataset)} training windows; an item holds",
      {k: tuple(v.shape) for k, v in dataset[0].items()})

# %% [markdown]
# ## 1. The forward process: from a demonstration to noise
#
# Training never runs the reverse process. It takes a clean, normalized action sequence
# $x_0$ (16 actions, in $[-1, 1]$), draws a step $k$ and Gaussian noise $\varepsilon$, and
# forms $x_k = \sqrt{\bar\alpha_k}\,x_0 + \sqrt{1-\bar\alpha_k}\,\varepsilon$ in one shot
# (`scheduler.add_noise`). Below, one real window of the demonstrations at several $k$, drawn
# in workspace pixels: by $k = 99$ nothing of the demonstrated push is left.

# %%
scheduler = DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2",
                          clip_sample=True, prediction_type="epsilon")
clean = dataset[len(dataset) // 3]["action"][None]  # (1, 16, 2), normalized
noise = torch.randn(clean.shape, generator=torch.Generator().manual_seed(0))
steps = [0, 10, 30, 60, 99]
fig, axes = plt.subplots(1, len(steps), figsize=(3 * len(steps), 3), sharex=True, sharey=True)
for ax, k in zip(axes, steps, strict=True):
    noisy = scheduler.add_noise(clean, noise, torch.tensor([k]))
    xy = unnormalize_data(noisy[0].numpy(), dataset.stats["action"])
    ax.plot(xy[:, 0], xy[:, 1], "-o", ms=3, color="tab:red")
    ax.set(title=f"k = {k}", xlim=(0, 512), ylim=(512, 0), aspect="equal")
fig.suptitle("Forward process on a demonstrated action sequence (pixels)")
plt.show()

# %% [markdown]
# ## 2. The noise schedule
#
# $\bar\alpha_k$ says how much signal survives at step $k$. A linear schedule of $\beta_k$
# destroys the signal early: half the steps are spent on sequences that are already almost pure
# noise. The cosine schedule (`squaredcos_cap_v2`, Nichol & Dhariwal 2021) that Diffusion Policy
# uses removes signal gradually, so every step teaches the network something.

# %%
linear = DDPMScheduler(num_train_timesteps=100, beta_schedule="linear")
fig, ax = plt.subplots(figsize=(6, 3.5))
ax.plot(scheduler.alphas_cumprod.sqrt(), label="squaredcos_cap_v2 (Diffusion Policy)")
ax.plot(linear.alphas_cumprod.sqrt(), label="linear")
ax.set(xlabel="diffusion step k", ylabel=r"signal scale $\sqrt{\bar\alpha_k}$")
ax.legend()
plt.show()

# %% [markdown]
# ## 3. The loss
#
# `DiffusionPolicy.compute_loss` is the whole objective: noise a batch at random steps, ask the
# conditional UNet for the noise, take the mean squared error. An untrained network predicts
# roughly zero, so the loss starts near the noise's variance, 1.

# %%
preset = "tiny" if SMOKE else "cpu"
config = make_config(preset, "keypoints", "unused")
policy = DiffusionPolicy(config.policy, dataset.stats)
batch = next(iter(make_dataloader(dataset, batch_size=64, seed=0)))
print({k: tuple(v.shape) for k, v in batch.items()})
print(f"untrained loss: {policy.compute_loss(batch).item():.3f}")

# %% [markdown]
# ## 4. A short training run
#
# `dp_tutorial.train.train` adds what a real run needs around that loss: AdamW, a cosine LR
# schedule with warm-up, the EMA, a validation loss on held-out episodes, a per-epoch log, the
# loss curve and checkpoints. From a shell the same run is
# `python -m dp_tutorial.train --preset cpu --obs keypoints --out runs/cpu` (about 26 minutes
# on a 2-core CPU). Here: the tiny preset in CI, three epochs of the `cpu` preset otherwise.

# %%
out = Path(tempfile.mkdtemp(prefix="dp_tutorial_05_")) / "run"
run_config = make_config(preset, "keypoints", str(out), **({} if SMOKE else {"epochs": 3}))
history = train(run_config)
print(json.dumps(history[-1], indent=1))

# %%
fig, ax = plt.subplots(figsize=(6, 3.5))
epochs = [h["epoch"] for h in history]
ax.plot(epochs, [h["train_loss"] for h in history], "-o", label="train")
ax.plot(epochs, [h["val_loss"] for h in history], "-o", label="validation (EMA weights)")
ax.set(xlabel="epoch", ylabel="noise MSE", yscale="log")
ax.legend()
plt.show()
print("files of the run:", sorted(p.name for p in out.iterdir()))

# %% [markdown]
# ## 5. EMA: the weights we actually use
#
# The raw weights jump around with every noisy minibatch; their exponential moving average is a
# smoother, better policy (the paper evaluates the EMA weights, as do we). Diffusers' `EMAModel`
# warms the decay up so early, bad weights are forgotten quickly: with `use_ema_warmup=True` the
# decay at step $s$ is $1 - (1 + s)^{-0.75}$. The reference Colab passes `power=0.75` without
# `use_ema_warmup=True`, so current diffusers silently uses $(1+s)/(10+s)$ instead, which
# averages over far fewer steps.

# %%
params = [torch.nn.Parameter(torch.zeros(1))]
ours = EMAModel(params, power=0.75, use_ema_warmup=True)
colab = EMAModel(params, power=0.75)
step_axis = np.unique(np.logspace(0, 5, 200).astype(int))
fig, ax = plt.subplots(figsize=(6, 3.5))
ax.plot(step_axis, [1 - ours.get_decay(s) for s in step_axis], label="use_ema_warmup=True (ours)")
ax.plot(step_axis, [1 - colab.get_decay(s) for s in step_axis], label="Colab's call")
ax.set(xscale="log", yscale="log", xlabel="optimizer step", ylabel="1 - decay (weight of new)")
ax.legend()
plt.show()

# %% [markdown]
# ## What we learned
#
# - Training is regression: noise a clean demonstrated action sequence to a random step and
#   predict that noise; the forward process needs no network and no iteration.
# - The cosine schedule spreads the destruction of signal over all steps; a linear one wastes
#   half of them on near-pure noise.
# - The loss starts near 1 (the noise variance) and falls as the network learns the data.
# - A real run needs AdamW, warm-up + cosine LR, an EMA of the weights, validation on held-out
#   episodes and atomic checkpoints; `dp_tutorial.train` does all of it, and `--resume` continues
#   an interrupted run exactly.
# - The EMA's warm-up only works when asked for: the Colab's call loses it.
