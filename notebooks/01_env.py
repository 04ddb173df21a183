# %% [markdown]
# # 01 · The Push-T environment
#
# Diffusion Policy (Chi et al., 2023) is first shown on **Push-T**: push a grey T-shaped block
# with a blue disc until it covers the green target T. This notebook takes the task apart:
#
# 1. the workspace and its coordinates,
# 2. observation and action spaces,
# 3. how an action moves the agent (PD control, 10 physics steps per action),
# 4. the reward: how much of the goal the block covers,
# 5. a random-action rollout,
# 6. a replay of a real human demonstration, with its video, against the recorded trajectory,
# 7. how close the demonstrators came to the success threshold.
#
# Everything runs from `dp_tutorial.env` (pymunk physics, shapely geometry, OpenCV drawing).

# %%
# Install dp_tutorial when it is missing (Colab, a fresh kernel): from this checkout if we are in one.
import importlib.util, pathlib, subprocess, sys
if importlib.util.find_spec("dp_tutorial") is None:
    repo = pathlib.Path.cwd().parent
    target = ["-e", str(repo)] if (repo / "pyproject.toml").exists() else ["git+https://github.com/dp-tutorial/dp_tutorial"]
    subprocess.check_call([sys.executable, "-m", "pip", "install", "-q", *target])

# %%
import math
import tempfile
from pathlib import Path

import gymnasium as gym
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import display

from dp_tutorial import env as pusht
from dp_tutorial import smoke_mode
from dp_tutorial.dataset import get_data_path, open_pusht_zarr
from dp_tutorial.video import show_video, write_mp4

SMOKE = smoke_mode()
OUT = Path(tempfile.mkdtemp(prefix="dp_tutorial_01_"))  # videos of this notebook
print("smoke mode:", SMOKE)

# %% [markdown]
# ## 1. Workspace and coordinates
#
# The world is a 512 x 512 pixel square with walls just inside its border. Coordinates are
# image coordinates: **x to the right, y down**, origin at the top-left corner. The state is
# five numbers: `[agent_x, agent_y, block_x, block_y, block_angle]`. The block's (x, y) is its
# body origin, the middle of the top edge of the T's bar, not its centre of gravity.

# %%
state = np.array([120.0, 400.0, 330.0, 170.0, 0.6])
frame = pusht.render_frame(state, size=512)

fig, ax = plt.subplots(figsize=(5, 5))
ax.imshow(frame)
ax.plot(*state[:2], "k+", ms=12)
ax.annotate("agent (x, y)", state[:2], (20, 20), textcoords="offset points")
ax.plot(*state[2:4], "ko", ms=5)
ax.annotate("block origin", state[2:4], (15, -10), textcoords="offset points")
ax.plot(*pusht.GOAL_POSE[:2], "go", ms=5)
ax.annotate("goal (256, 256, pi/4)", pusht.GOAL_POSE[:2], (-130, -25), textcoords="offset points")
ax.set_xlabel("x (pixels)")
ax.set_ylabel("y (pixels, downwards)")
ax.set_title("Push-T workspace")
plt.show()
print("T body-frame boxes (bar, stem):", pusht.TEE_BAR, pusht.TEE_STEM)
print("agent radius", pusht.AGENT_RADIUS, "| mass", pusht.TEE_MASS, "| moment", pusht.TEE_MOMENT,
      "| centre of gravity", pusht.TEE_CENTER_OF_GRAVITY)

# %% [markdown]
# ## 2. Observation and action spaces
#
# The action is where the agent should go: a target (x, y) in pixels. Three observation types
# are used in the paper's experiments: the raw state, 9 keypoints on the block plus the agent
# position (20 numbers), or a 96 x 96 image plus the agent position.

# %%
for obs_type in ("state", "keypoints", "image"):
    env = gym.make("dp_tutorial/PushT-v0", obs_type=obs_type)
    obs, info = env.reset(seed=100000)  # the first of the paper's 50 test seeds
    print(f"{obs_type:>9}: observation_space = {env.observation_space}")
print("   action_space =", env.action_space)
print("info keys:", sorted(info))

# %%
fig, axes = plt.subplots(1, 2, figsize=(8, 4))
axes[0].imshow(np.moveaxis(obs["image"], 0, -1))  # (3, 96, 96) -> (96, 96, 3)
axes[0].set_title("image observation, 96 x 96")
keypoints_env = pusht.PushTEnv(obs_type="keypoints")
kp_obs, _ = keypoints_env.reset(seed=100000)
axes[1].imshow(keypoints_env.render(size=512))
axes[1].scatter(kp_obs[:18:2], kp_obs[1:18:2], c="crimson", s=18, label="9 block keypoints")
axes[1].scatter(kp_obs[18], kp_obs[19], c="k", marker="x", s=40, label="agent")
axes[1].legend(loc="lower left", fontsize=8)
axes[1].set_title("keypoint observation")
plt.show()

# %% [markdown]
# ## 3. One action = 10 physics steps of PD control
#
# Physics runs at 100 Hz, the policy at 10 Hz. For each action the agent's velocity is updated
# 10 times by a PD controller, `v += (k_p (target - p) - k_v v) dt` with `k_p = 100`,
# `k_v = 20`, `dt = 0.01`, each followed by one pymunk step. With these gains the controller is
# critically damped (`k_v = 2 sqrt(k_p)`): the agent glides to the target without overshoot,
# and one action only moves it part of the way. Below, the same update written out at 100 Hz
# beside what the environment reports at 10 Hz for a constant target.

# %%
env = pusht.PushTEnv()
env.reset(options={"reset_to_state": [100.0, 450.0, 400.0, 100.0, 0.0]})
target = np.array([300.0, 450.0])
env_x = [100.0] + [env.step(target)[0][0] for _ in range(15)]

p, v, fine_x = 100.0, 0.0, [100.0]
for _ in range(150):  # the controller, 100 Hz, x only
    v += (pusht.K_P * (target[0] - p) - pusht.K_V * v) * pusht.DT
    p += v * pusht.DT
    fine_x.append(p)

plt.figure(figsize=(6, 3))
plt.plot(np.arange(151) * pusht.DT, fine_x, label="PD update, 100 Hz")
plt.plot(np.arange(16) / pusht.CONTROL_HZ, env_x, "o", label="env.step, 10 Hz")
plt.axhline(target[0], color="gray", ls="--", label="target")
plt.xlabel("time (s)")
plt.ylabel("agent x (px)")
plt.legend()
plt.show()

# %% [markdown]
# ## 4. Reward = coverage of the goal
#
# Coverage is the area of the block inside the goal T divided by the goal's area. The reward is
# `clip(coverage / 0.95, 0, 1)` and the episode ends (success) once coverage exceeds 0.95.

# %%
block_pose = (280.0, 240.0, math.pi / 4 + 0.35)
goal_shape, block_shape = pusht.tee_shape(pusht.GOAL_POSE), pusht.tee_shape(block_pose)
overlap = goal_shape.intersection(block_shape)
cover = pusht.coverage(block_pose)

fig, ax = plt.subplots(figsize=(4.5, 4.5))
ax.fill(*goal_shape.exterior.xy, color="lightgreen", label="goal")
ax.fill(*block_shape.exterior.xy, color="lightslategray", alpha=0.6, label="block")
ax.fill(*overlap.exterior.xy, color="none", hatch="///", edgecolor="k", label="intersection")
ax.set_xlim(100, 420)
ax.set_ylim(420, 100)  # y down, as in the images
ax.set_aspect("equal")
ax.legend(loc="upper right", fontsize=8)
ax.set_title(f"coverage {cover:.3f} -> reward {min(cover / 0.95, 1):.3f}")
plt.show()

# %% [markdown]
# ## 5. A random-action rollout
#
# Random targets scatter the agent about; it rarely touches the block, so the reward stays near
# zero. (A good policy must move with purpose: that is what the rest of the tutorial learns.)

# %%
n_steps = 20 if SMOKE else 100
env = gym.make("dp_tutorial/PushT-v0", obs_type="state")
obs, _ = env.reset(seed=1)
rng = np.random.default_rng(0)
frames, rewards = [env.unwrapped.render(size=256)], []
for _ in range(n_steps):
    obs, reward, terminated, truncated, info = env.step(rng.uniform(50, 462, size=2))
    frames.append(env.unwrapped.render(size=256))
    rewards.append(reward)
    if terminated or truncated:
        break
print(f"{len(rewards)} steps, max reward {max(rewards):.3f}, last contacts {info['n_contacts']}")
display(show_video(write_mp4(frames, OUT / "random.mp4", fps=10), width=256))

# %% [markdown]
# ## 6. Replaying a real demonstration
#
# The released data holds 206 human demonstrations: states, the commanded actions, images and
# keypoints. Feeding an episode's recorded actions to the environment from its recorded first
# state reproduces the recording: for 204 of the 206 episodes to within 0.01 pixel over the
# whole episode. (That precision needs the original's exact, quirky mass properties and zero
# friction; `dp_tutorial/env.py` explains how they were measured.)

# %%
root = open_pusht_zarr(get_data_path())
episode_ends = root["meta/episode_ends"][:]
episode = 0
start, end = 0, int(episode_ends[episode])
recorded = root["data/state"][start:end]  # (T, 5)
actions = root["data/action"][start : end - 1]  # (T - 1, 2)
if SMOKE:
    recorded, actions = recorded[:60], actions[:59]

replayed, frames = pusht.replay(recorded[0], actions, video_size=256)
error = np.abs(replayed[:, :4] - recorded[:, :4]).max()
print(f"episode {episode}: {len(actions)} actions, largest deviation from record {error:.1e} px")
display(show_video(write_mp4(frames, OUT / "replay.mp4", fps=10), width=256))

# %%
fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
axes[0].plot(recorded[:, 2], recorded[:, 3], lw=4, alpha=0.4, label="recorded block")
axes[0].plot(replayed[:, 2], replayed[:, 3], "k--", lw=1, label="replayed block")
axes[0].plot(recorded[:, 0], recorded[:, 1], lw=1, alpha=0.6, label="recorded agent")
axes[0].invert_yaxis()
axes[0].set_aspect("equal")
axes[0].set_xlabel("x (px)")
axes[0].set_ylabel("y (px)")
axes[0].legend(fontsize=8)
axes[1].semilogy(np.abs(replayed[:, 2:4] - recorded[:, 2:4]).max(axis=1) + 1e-9)  # 1e-9: exact
axes[1].set_xlabel("step")
axes[1].set_ylabel("block position error (px)")
axes[1].set_title("replayed vs recorded")
plt.tight_layout()
plt.show()

# %% [markdown]
# ## 7. How close did the demonstrators get?
#
# Success in the paper's protocol means coverage above 0.95. Replaying every demonstration to
# its last action shows where the humans stopped: a median of about 0.90 coverage, and only 7 of
# the 206 episodes pass 0.95 (the test suite checks both figures). So the data teaches a
# policy to reach "almost"; the last five percent is never shown. A policy with a high success
# rate has to do better than its teachers, by continuing to nudge the T where they let go.

# %%
all_states, all_actions = root["data/state"][:], root["data/action"][:]
starts = np.r_[0, episode_ends[:-1]]
n_demos = 20 if SMOKE else len(episode_ends)
final_coverage = np.array([
    pusht.coverage(pusht.replay(all_states[s], all_actions[s:e])[0][-1, 2:5])
    for s, e in zip(starts[:n_demos], episode_ends[:n_demos], strict=True)
])  # (n_demos,): coverage after each demonstration's last action
print(f"{n_demos} demonstrations: median final coverage {np.median(final_coverage):.3f}, "
      f"{np.sum(final_coverage > pusht.SUCCESS_COVERAGE)} above {pusht.SUCCESS_COVERAGE}")
fig, ax = plt.subplots(figsize=(6, 3))
ax.hist(final_coverage, bins=20, color="gray")
ax.axvline(pusht.SUCCESS_COVERAGE, color="red", ls="--", label="success threshold")
ax.set(xlabel="coverage after the last action", ylabel="demonstrations")
ax.legend()
plt.tight_layout()
plt.show()

# %% [markdown]
# ## What we learned
#
# - Push-T is a 512 x 512 world (x right, y down) with a kinematic disc and a T-shaped block;
#   the state is `[agent_x, agent_y, block_x, block_y, block_angle]`.
# - An action is a target position. A critically damped PD controller chases it for 10 physics
#   steps (100 Hz physics, 10 Hz control), so the agent moves smoothly and only part-way.
# - The reward is the fraction of the goal T the block covers (via polygon intersection),
#   scaled so 95 % coverage is full reward and ends the episode.
# - Observations come as the raw state, 20 keypoint numbers, or a 96 x 96 image plus agent
#   position: the inputs the policies of the next notebooks consume.
# - The environment reproduces the human demonstrations almost exactly when it replays their
#   actions, so what a policy learns from the data transfers to this simulator.
# - The demonstrations stop at about 0.90 coverage; only 7 of 206 reach the 0.95 of success.
