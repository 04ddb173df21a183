# %% [markdown]
# # 02 · The Push-T demonstrations: from a zarr store to training windows
#
# Diffusion Policy (Chi et al., 2023) learns from 206 human demonstrations of pushing a T-shaped
# block onto a target. Before any diffusion happens, those recordings have to become training
# examples: short windows of observations paired with the actions that followed. This notebook
# walks through `dp_tutorial.dataset`, the module that does it:
#
# 1. the zarr store: which arrays it holds and what they mean;
# 2. the episodes and their lengths;
# 3. the three horizons as a timeline, and why the predicted actions start one step in the past;
# 4. padding: how a window at an episode's start or end is filled, shown on a real episode;
# 5. normalization to [-1, 1], before and after;
# 6. a training batch: frames with the action sequence the policy must learn drawn over them.

# %%
# Install dp_tutorial when it is missing (Colab, a fresh kernel): from this checkout if we are in one.
import importlib.util, pathlib, subprocess, sys
if importlib.util.find_spec("dp_tutorial") is None:
    repo = pathlib.Path.cwd().parent
    target = ["-e", str(repo)] if (repo / "pyproject.toml").exists() else ["git+https://github.com/dp-tutorial/dp_tutorial"]
    subprocess.check_call([sys.executable, "-m", "pip", "install", "-q", *target])

# %%
import matplotlib.pyplot as plt
import numpy as np

from dp_tutorial import smoke_mode
from dp_tutorial.dataset import (
    EXPECTED_LAYOUT,
    Horizons,
    PushTImageDataset,
    PushTStateDataset,
    create_sample_indices,
    episode_lengths,
    get_data_path,
    horizon_timeline,
    make_dataloader,
    open_pusht_zarr,
    sample_sequence,
    unnormalize_data,
    window_frame_indices,
)

SMOKE = smoke_mode()
path = get_data_path()  # argument, then $DP_TUTORIAL_DATA, then data/, else download (31 MB)
root = open_pusht_zarr(path)  # a directory store or the .zip, read-only
print(path)

# %% [markdown]
# ## 1. The store
#
# The data is one zarr group. `meta/episode_ends` cuts the frame axis into episodes; every
# array under `data/` has one row per recorded frame (10 Hz). `state` and `action` are in
# pixels of the 512 x 512 workspace; the image is a 96 x 96 rendering of the same scene.

# %%
print(root.tree())
for key, meaning in EXPECTED_LAYOUT.items():
    print(f"{key:18s} {str(root[key].dtype):8s} {str(root[key].shape):18s} {meaning}")

# %% [markdown]
# The **action** is not a velocity: it is where the operator's mouse was, the target that a
# PD controller pulls the round agent towards. So an action and the agent's position a step
# later are close but not equal. And the frames are stored as floats **0..255**; the
# environment renders 0..1, so the dataset divides by 255 (the reference Colab did not).

# %%
ends = root["meta/episode_ends"][:]
state, action = root["data/state"][:], root["data/action"][:]
print("frame 0 state  [agent x, agent y, block x, block y, angle]:", state[0].round(2))
print("frame 0 action [target x, target y]:                       ", action[0].round(2))
print("image value range:", root["data/img"][0].min(), "..", root["data/img"][0].max())

# %% [markdown]
# ## 2. Episodes
#
# Episode `i` spans frames `ends[i-1]:ends[i]`. Lengths vary by a factor of five: some
# pushes take 5 seconds, some 25.

# %%
lengths = episode_lengths(ends)
print(f"{len(lengths)} episodes, {ends[-1]} frames; length min {lengths.min()}, "
      f"median {int(np.median(lengths))}, max {lengths.max()} frames")
fig, ax = plt.subplots(figsize=(6, 2.5))
ax.hist(lengths, bins=30, color="tab:blue")
ax.set(xlabel="episode length (frames at 10 Hz)", ylabel="episodes", title="Episode lengths")
plt.show()

# %% [markdown]
# ## 3. Three horizons
#
# At time step 0 the policy sees the last `obs_horizon` (To = 2) observations, predicts
# `pred_horizon` (T = 16) actions, and executes the first `action_horizon` (Ta = 8) of those that
# lie in the future, then looks again (receding horizon).

# %%
horizons = Horizons()  # pred_horizon=16, obs_horizon=2, action_horizon=8
print(horizon_timeline(horizons))

# %% [markdown]
# Why does the predicted window start at step -1, one step *in the past*? Because a training
# window is one contiguous slice of the recording: T frames, whose first To frames are the
# observations and whose T actions are the target. So the prediction also covers the action
# taken at the older observation. It is never executed (the executed chunk is
# `actions[To - 1 : To - 1 + Ta]`), but asking for it costs nothing and keeps the predicted
# sequence anchored to what the robot just did, which makes consecutive chunks agree.
#
# ## 4. Windows and padding
#
# `create_sample_indices` lists every window that stays inside one episode. It lets a window
# start `obs_horizon - 1` frames before the episode (so the very first frame can be "now") and
# end up to `action_horizon - 1` frames after it (so the last frames are "now" in some window
# too, with a target that ends by holding still).
# Positions outside the episode repeat its first or last frame: at the start, the robot
# "waited" before moving; at the end, it holds still.

# %%
T, pad_before, pad_after = horizons.pred_horizon, horizons.pad_before, horizons.pad_after
indices = create_sample_indices(ends, T, pad_before, pad_after)
closed_form = np.maximum(lengths - T + pad_before + pad_after + 1, 0)  # windows per episode
print(f"{len(indices)} windows (closed form per episode: L - T + pad_before + pad_after + 1, "
      f"summed: {closed_form.sum()})")
print("row = [buffer_start, buffer_end, sample_start, sample_end]")
print("first window of episode 0:", indices[0], " frames", window_frame_indices(indices[:1], 16)[0])
last_of_episode_0 = closed_form[0] - 1
print("last window of episode 0: ", indices[last_of_episode_0],
      " frames", window_frame_indices(indices[last_of_episode_0:last_of_episode_0 + 1], 16)[0])

# %%
episode_0 = {"action": action[: ends[0]]}
fig, axes = plt.subplots(1, 2, figsize=(10, 3), sharey=True)
for ax, row, title in ((axes[0], indices[0], "first window: padded before"),
                       (axes[1], indices[last_of_episode_0], "last window: padded after")):
    window = sample_sequence(episode_0, horizons.pred_horizon, *row)["action"]
    steps = np.arange(horizons.pred_horizon) - (horizons.obs_horizon - 1)
    real = np.arange(horizons.pred_horizon)
    padded = (real < row[2]) | (real >= row[3])
    ax.plot(steps, window[:, 0], "-", color="gray", lw=1)
    ax.plot(steps[~padded], window[~padded, 0], "o", label="recorded frame")
    ax.plot(steps[padded], window[padded, 0], "s", color="tab:red", label="repeated edge frame")
    ax.axvspan(-0.5, horizons.action_horizon - 0.5, color="tab:green", alpha=0.1, label="executed")
    ax.set(title=title, xlabel="time step in window (0 = now)")
axes[0].set_ylabel("action x (pixels)")
axes[1].legend(loc="best", fontsize=8)
plt.suptitle("Episode 0, target x of the action")
plt.tight_layout()
plt.show()

# %% [markdown]
# ## 5. Normalization
#
# Every low-dimensional quantity is scaled per dimension to [-1, 1] from its min and max over
# the training data. Diffusion adds unit-variance noise, so the data should live on a
# comparable scale; and a bounded range lets the sampler clip its outputs. The statistics
# (`.stats`) are plain float32 arrays that travel with a checkpoint, so the policy can undo the
# scaling at run time. A constant dimension maps to 0 instead of dividing by zero.

# %%
state_data = PushTStateDataset(path, max_episodes=20 if SMOKE else None)
print("stats:", {key: {k: v.round(1) for k, v in s.items()} for key, s in state_data.stats.items()})
print(f"{len(state_data)} windows; item shapes:",
      {key: tuple(value.shape) for key, value in state_data[0].items()})
fig, axes = plt.subplots(1, 2, figsize=(10, 2.8))
raw = action[: state_data.episode_ends[-1]]
axes[0].hist(raw, bins=40, label=["x", "y"])
axes[0].set(title="action, pixels", xlabel="value")
axes[1].hist(state_data.action, bins=40, label=["x", "y"])
axes[1].set(title="action, normalized", xlabel="value")
axes[1].legend()
plt.tight_layout()
plt.show()

# %% [markdown]
# ## 6. A batch
#
# The image dataset keeps the frames as uint8 in memory (0.7 GB for the whole set; 2.8 GB as
# float32) and converts each batch to float in [0, 1]. `make_dataloader` fetches a whole batch
# with one `__getitems__` call: one gather over precomputed frame indices, several times
# faster than assembling 64 samples one by one. With `image_dtype=torch.uint8` the batch keeps
# the stored 0..255 bytes and the policy converts them on its own device, as `train.py` does:
# a quarter of the bytes to copy to a GPU, where the conversion costs nothing.
#
# Below, each panel is the newest observed frame of one window. Drawn over it: the 16 predicted
# actions (targets of the agent, scaled from the 512-pixel workspace to the 96-pixel image),
# green for the 8 that would be executed, gray for the rest.

# %%
image_data = PushTImageDataset(path, max_episodes=4 if SMOKE else None)
batch = next(iter(make_dataloader(image_data, batch_size=8, seed=0)))
print({key: (tuple(value.shape), str(value.dtype)) for key, value in batch.items()})
print("image range:", float(batch["image"].min()), "..", float(batch["image"].max()))

actions_px = unnormalize_data(batch["action"], image_data.stats["action"]).numpy()  # (B, T, 2)
agent_px = unnormalize_data(batch["agent_pos"], image_data.stats["agent_pos"]).numpy()
to_image = 96 / 512  # workspace pixels -> image pixels
executed = slice(horizons.obs_horizon - 1, horizons.obs_horizon - 1 + horizons.action_horizon)
fig, axes = plt.subplots(2, 4, figsize=(10, 5.4))
for ax, frame, acts, agent in zip(axes.flat, batch["image"], actions_px, agent_px, strict=True):
    ax.imshow(frame[-1].permute(1, 2, 0).numpy())  # newest observation, CHW -> HWC
    xy = acts * to_image - 0.5  # pixel centres sit at integer coordinates
    ax.plot(xy[:, 0], xy[:, 1], ".-", color="gray", lw=1, ms=3)
    ax.plot(xy[executed, 0], xy[executed, 1], ".-", color="tab:green", lw=2, ms=4)
    ax.plot(*(agent[-1] * to_image - 0.5), "x", color="tab:red", ms=8, mew=2)
    ax.set_axis_off()
fig.suptitle("Batch: newest frame, agent (x), predicted actions (gray), executed (green)")
plt.tight_layout()
plt.show()

# %% [markdown]
# ## What we learned
#
# - The Push-T store holds 206 episodes, 25,650 frames: states, actions (agent targets in
#   pixels), 96 x 96 frames (0..255 on disk) and block keypoints; `meta/episode_ends` cuts it.
# - A training example is one window of `pred_horizon` frames: the first `obs_horizon` give the
#   observation, all of them give the action target, so the prediction starts at the oldest
#   observation, one step in the past; only `action_horizon` future actions are executed.
# - Windows never cross episodes; padding repeats an episode's first and last frames, which
#   yields 24,208 windows for T = 16, To = 2, Ta = 8.
# - Low-dimensional data is min-max scaled to [-1, 1] with statistics stored as plain arrays;
#   images are float in [0, 1], the environment's scale, converted from uint8 per batch.
# - Gathering a batch at once keeps the data pipeline far from being the bottleneck.
