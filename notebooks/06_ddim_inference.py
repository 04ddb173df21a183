# %% [markdown]
# # 06 · Acting: the denoising loop, DDIM and receding-horizon control
#
# A trained noise predictor becomes a policy by running diffusion backwards: start from Gaussian
# noise and denoise it, conditioned on the last two observations, into 16 actions; execute 8 of
# them; observe again; repeat. This notebook acts with the best trained policy you have and
# shows:
#
# 1. which policy it uses, and why;
# 2. the denoising loop written out with the scheduler's `step`, checked against
#    `predict_action`, and drawn step by step over the scene;
# 3. DDPM against DDIM: the update, why one trained network serves both, and steps against
#    latency;
# 4. multimodality: many plans drawn together at a state where two ways of pushing work;
# 5. how many actions to execute per plan (reacting against committing), from measurement;
# 6. a rollout in a plain gymnasium loop, one observation in and one action out, with its video;
# 7. the score on the paper's protocol.

# %%
# Install dp_tutorial when it is missing, and work from the repository's notebooks/ folder so that
# relative paths (../runs, ../docs) hold. Outside a checkout (Colab's /content) clone it first.
import importlib.util, os, pathlib, subprocess, sys
REPO_URL = "https://github.com/dp-tutorial/dp_tutorial"  # as in pyproject.toml [project.urls]
REPO_URL = os.environ.get("DP_TUTORIAL_REPO", REPO_URL)  # a fork or a local copy instead
here = pathlib.Path.cwd()
repo = next((p for p in (here, *here.parents) if (p / "pyproject.toml").exists() and (p / "dp_tutorial" / "__init__.py").exists()), here / "dp_tutorial")
if not (repo / "pyproject.toml").exists() and subprocess.call(["git", "clone", "-q", "--depth", "1", REPO_URL, str(repo)]) != 0:
    raise SystemExit(f"could not clone {REPO_URL} into {repo}: check the address (DP_TUTORIAL_REPO may name another copy), or clone the repository yourself and open this notebook from its notebooks/ folder")
os.chdir(repo / "notebooks")
if importlib.util.find_spec("dp_tutorial") is None:
    if subprocess.call([sys.executable, "-m", "pip", "install", "-q", "-e", str(repo)]) != 0:
        raise SystemExit(f"could not pip install {repo}: pip's message is above")
    sys.path.insert(0, str(repo))  # this kernel started before the install

# %%
import json
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import display
from matplotlib.patches import Patch

from dp_tutorial import smoke_mode
from dp_tutorial.machine import set_threads
from dp_tutorial.colab import trained_policy
from dp_tutorial.normalize import unnormalize_data
from dp_tutorial.env import PushTEnv, to_body_frame, to_world_frame
from dp_tutorial.evaluate import EvalConfig, evaluate
from dp_tutorial.policy import DiffusionPolicy, as_batch, stack_observations
from dp_tutorial.train import make_config, train
from dp_tutorial.video import show_video, write_mp4

SMOKE = smoke_mode()
THREADS = set_threads()  # fixed by the machine, not its load: reruns give the same numbers
ROOT = Path("..")  # the repository, seen from notebooks/
workdir = Path(tempfile.mkdtemp(prefix="dp_tutorial_06_"))
WORKSPACE = dict(extent=(0, 512, 512, 0))  # draw 512 x 512 frames in workspace pixels

# %% [markdown]
# ## 1. Which policy
#
# The best one at hand: your `cpu`-preset run (`runs/cpu/last.pt`, from
# `python -m dp_tutorial.train --preset cpu --obs keypoints --out runs/cpu`) if you have one;
# else the reference Colab's published state policy (a download, when you are online); else the
# short run of notebook 05. The cell prints which it found. (In the quick test mode it trains a
# tiny policy for a few seconds instead; its plans are noise-like.)

# %%
if SMOKE:
    train(make_config("tiny", "keypoints", str(workdir / "tiny")), progress=False)
    policy, source = DiffusionPolicy.load(workdir / "tiny" / "last.pt"), "a tiny test policy"
else:
    policy, source = trained_policy([ROOT / "runs/cpu/last.pt"], download_dir=ROOT / "data",
                                    fallbacks=[ROOT / "runs/notebook_05/last.pt"])
cfg = policy.config
print(f"acting with {source}:\n  {cfg.obs_type} observations, {cfg.network} "
      f"{cfg.down_dims if cfg.network == 'unet' else ''}, objective {cfg.objective}, "
      f"default sampler {cfg.sampler}-{cfg.num_inference_steps}")

# %% [markdown]
# ## 2. The denoising loop
#
# `predict_action` is this loop. The observation history (the reset observation twice, as
# `obs_horizon = 2` needs two frames) is normalized and encoded once; the sample starts as noise
# of the shape of an action sequence; each step asks the network for its prediction and lets the
# scheduler's `step` compute the next, less noisy sample. Then the sample is mapped back to
# pixels. The cell writes the loop out and checks that it gives exactly `predict_action`'s plan
# for the same random numbers. The observation is the paper's first test episode (seed 100000).

# %%
env = PushTEnv(obs_type=cfg.obs_type, legacy=True)
obs, info = env.reset(seed=100000)
history = as_batch(stack_observations([obs] * cfg.obs_horizon))  # (1, To, ...)

scheduler = policy.make_sampler()  # the policy's default sampler, set to its number of steps
with torch.inference_mode():
    cond = policy.encode_obs(policy.normalize_obs(history))  # (1, To * D), once per chunk
    generator = torch.Generator().manual_seed(0)
    sample = torch.randn((1, cfg.pred_horizon, cfg.action_dim), generator=generator)  # x_K
    steps = [sample]
    for t in scheduler.timesteps:
        prediction = policy.noise_pred_net(sample, t, global_cond=cond)  # (1, T, 2)
        sample = scheduler.step(prediction, t, sample, generator=generator).prev_sample
        steps.append(sample)
    if cfg.objective == "flow":  # Euler steps need the final clip that DDPM/DDIM do per step
        sample = steps[-1] = sample.clamp(-1, 1)
by_hand = unnormalize_data(sample, policy.stats["action"])  # (1, T, 2) in pixels
plan = policy.predict_action(history, generator=torch.Generator().manual_seed(0),
                             return_trajectory=True)
torch.testing.assert_close(by_hand, plan["action_pred"])
print(f"{len(scheduler.timesteps)} denoising steps; the hand-written loop equals predict_action")

# %% [markdown]
# Each panel below is one step of that loop over the scene, on the same workspace axes: the 16
# planned targets in red, the 8 that would be executed drawn thick (indices 1..8, from the
# current step on). Noise first; the plan's shape appears in the last few steps.

# %%
trajectory = plan["trajectory"][:, 0].numpy()  # (K+1, 16, 2) in pixels
frame = env.render(size=512)
shown = np.unique(np.linspace(0, len(trajectory) - 1, 6).round().astype(int))
start = cfg.obs_horizon - 1
fig, axes = plt.subplots(1, len(shown), figsize=(3 * len(shown), 3.3), sharex=True, sharey=True)
for ax, k in zip(axes, shown, strict=True):
    ax.imshow(frame, **WORKSPACE)
    ax.plot(trajectory[k, :, 0], trajectory[k, :, 1], "-o", ms=2, color="tab:red", alpha=0.6,
            label=f"{cfg.pred_horizon} planned")
    chunk = trajectory[k, start : start + cfg.action_horizon]
    ax.plot(chunk[:, 0], chunk[:, 1], "-", lw=3, color="tab:red",
            label=f"{cfg.action_horizon} executed")
    ax.set(title=f"step {k} of {len(trajectory) - 1}", xlim=(0, 512), ylim=(512, 0))
axes[0].set(xlabel="x (pixels)", ylabel="y (pixels)")
axes[0].legend(fontsize=7, loc="lower left")
fig.suptitle("One plan denoised from noise (thick: the executed actions)")
plt.show()
print("largest distance to the final plan (px) at these steps:",
      [round(float(np.abs(trajectory[k] - trajectory[-1]).max())) for k in shown])

# %% [markdown]
# ## 3. DDPM and DDIM
#
# Training fixes only the marginals $q(x_k \mid x_0) = \mathcal N(\sqrt{\bar\alpha_k}\,x_0,
# (1-\bar\alpha_k) I)$: the network learns $\varepsilon_\theta(x_k, k, o)$, the noise in a
# sample at noise level $k$. DDPM samples with all 100 training steps, each adding fresh noise.
# DDIM (Song et al., 2021) defines another, deterministic process with the *same* marginals,
# so the same trained network serves it, and it may jump from step $k$ straight to an earlier
# step $k'$:
#
# $$\hat x_0 = \frac{x_k - \sqrt{1-\bar\alpha_k}\;\varepsilon_\theta(x_k, k, o)}
#   {\sqrt{\bar\alpha_k}}, \qquad
#   x_{k'} = \sqrt{\bar\alpha_{k'}}\;\hat x_0 + \sqrt{1-\bar\alpha_{k'}}\;
#   \varepsilon_\theta(x_k, k, o).$$
#
# With 10 such jumps instead of 100 steps, acting takes a tenth of the network calls (the paper,
# Sec. III-D). A flow-matching policy (notebook 07) integrates its velocity with Euler steps
# instead. The cell times one plan at batch 1 for a few numbers of steps of this policy's kind.

# %%
if cfg.objective == "flow":
    settings = [("euler", k) for k in (20, 10, 5, 1)]
else:
    settings = [("ddpm", 100), ("ddim", 16), ("ddim", 10), ("ddim", 5)]
repeats = 1 if SMOKE else 5
for sampler, k in settings:
    policy.predict_action(history, sampler=sampler, num_inference_steps=k)  # warm-up
    started = time.perf_counter()
    for _ in range(repeats):
        policy.predict_action(history, sampler=sampler, num_inference_steps=k)
    ms = (time.perf_counter() - started) / repeats * 1e3
    print(f"{sampler.upper()}-{k:<4} {ms:8.1f} ms per plan (batch 1, this machine)")

# %% [markdown]
# Time grows with the number of network calls. Fewer calls are not free, though: on this
# small network trained for 42 epochs (the `cpu` preset at half its steps, not necessarily the
# policy loaded here) DDIM's deterministic jumps succeed less often than DDPM's 100 noisy steps (notebook 08 has the measurement, read here from `docs/ablations.json`).
# Which steps DDIM takes matters too: diffusers' default spacing, `leading`, makes DDIM-10 visit
# k = 90, 80, ..., 0, so it starts from a sample it treats as partly clean, and DDIM-1 takes only
# k = 0; `timestep_spacing="trailing"` counts down from the last step instead (99, 89, ..., 9).
# Notebook 08 prints both and a paired measurement of the two. For
# latency on small CPUs there is also an optional int8 copy of the network
# (`dp_tutorial.cpu_speed.to_int8`); `docs/benchmarks.md` has the figures.

# %%
ablations = ROOT / "docs" / "ablations.json"
measured = json.loads(ablations.read_text())["variants"] if ablations.exists() else {}
if not measured:
    print("docs/ablations.json is missing: run python benchmarks/ablate.py to measure it")
for name in ("baseline", "ddim_20", "ddim_10", "ddim_5"):
    if name in measured:
        ev = measured[name]["eval"]
        print(f"{ev['sampler'].upper()}-{ev['num_inference_steps']:<4} success "
              f"{100 * ev['success_rate']:5.1f}% ± {100 * ev['success_se']:.1f} over "
              f"{ev['episodes']} episodes (the 42-epoch UNet)")

# %% [markdown]
# ## 4. Multimodality: two ways to push
#
# Diffusion samples a distribution, not a mean. Below, the agent stands just beyond the tip of
# the T's stem. Pushing on either side of the stem turns the T, and demonstrators did both. We
# draw 64 plans at once from this one observation and colour each by where its last commanded
# position lies across the stem (in the T's own frame: left of it, right of it, or on its axis). A
# regressor would average the two into a push on the tip; the diffusion policy keeps both
# (the paper's Fig. 3 makes this point on Push-T).

# %%
block_pose = (200.0, 200.0, 5.1)  # a state where the trained policies plan both ways
agent_xy = to_world_frame([[0.0, 175.0]], block_pose)[0]  # 40 px beyond the stem's tip
two_way = PushTEnv(obs_type=cfg.obs_type)
obs2, info2 = two_way.reset(options={"reset_to_state": [*agent_xy, *block_pose]})
history2 = as_batch(stack_observations([obs2] * cfg.obs_horizon), copies=64)  # (64, To, ...)
plans = policy.predict_action(history2, generator=torch.Generator().manual_seed(1))
plans = plans["action_pred"].numpy()  # (64, 16, 2) pixels
across = to_body_frame(plans[:, -1], info2["block_pose"])[:, 0]  # x in the T's frame
sides = {"left of the stem": across < -25, "right of the stem": across > 25,
         "on its axis": np.abs(across) <= 25}
colours = {"left of the stem": "tab:blue", "right of the stem": "tab:orange",
           "on its axis": "tab:gray"}
fig, ax = plt.subplots(figsize=(5, 5))
ax.imshow(two_way.render(size=512), **WORKSPACE)
for name, chosen in sides.items():
    for i, p in enumerate(plans[chosen]):
        ax.plot(p[:, 0], p[:, 1], "-", color=colours[name], alpha=0.5,
                label=f"{name} ({chosen.sum()})" if i == 0 else None)
ax.set(title="64 plans from one observation", xlabel="x (pixels)", ylabel="y (pixels)",
       xlim=(0, 512), ylim=(512, 0))
ax.legend(loc="lower right", fontsize=8)
plt.show()
print({name: f"{chosen.mean():.0%}" for name, chosen in sides.items()})

# %% [markdown]
# ## 5. How many actions per plan
#
# Each plan is 16 actions long and the policy executes `action_horizon` of them before it looks
# again. Executing few reacts quickly to what happens but switches plans often (and a new plan
# may pick the other way round); executing many commits to a plan and reacts late. We measured
# it on one trained `cpu`-preset network, changing only how many actions it executes, over 200
# test episodes each (`benchmarks/ablate.py`; `docs/ablations.md`). The cell reads the
# committed results; the bars show each rate's standard error.

# %%
ablations = ROOT / "docs" / "ablations.json"
rows = json.loads(ablations.read_text())["variants"] if ablations.is_file() else {}
measured = [(rows[n]["eval"]["action_horizon"], rows[n]["eval"]) for n in
            ("action_horizon_4", "baseline", "action_horizon_12") if n in rows]
if measured:
    horizons_ = [h for h, _ in measured]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    axes[0].bar([str(h) for h in horizons_], [100 * e["success_rate"] for _, e in measured],
                yerr=[100 * e["success_se"] for _, e in measured], color="tab:green", capsize=4)
    axes[0].set(xlabel="actions executed per plan", ylabel="success (%)", ylim=(0, 100),
                title="success over 200 episodes (± 1 SE)")
    axes[1].bar([str(h) for h in horizons_], [e["chunk_jump"] for _, e in measured],
                color="tab:purple")
    axes[1].set(xlabel="actions executed per plan", ylabel="jump at a new plan (pixels)",
                title="where a new plan starts vs the old plan")
    plt.tight_layout()
    plt.show()
    for h, e in measured:
        print(f"Ta = {h:2d}: success {100 * e['success_rate']:.1f}% ± {100 * e['success_se']:.1f}, "
              f"jump at a new plan {e['chunk_jump']:.1f} px")
else:
    print("docs/ablations.json is missing: run python benchmarks/ablate.py")

# %% [markdown]
# ## 6. A rollout in a plain gymnasium loop
#
# `policy.reset()` starts an episode; `policy.select_action(obs)` takes one raw observation and
# returns one action. It keeps the last two observations and the rest of the current plan, and
# plans again when the plan's executed part runs out: the loop is the same as for any
# gymnasium policy. The environment is the registered `dp_tutorial/PushT-v0` (its time limit
# is the paper's 300 steps); the episode ends on success (coverage above 95%).

# %%
gym_env = gym.make("dp_tutorial/PushT-v0", obs_type=cfg.obs_type, legacy=True)
obs, info = gym_env.reset(seed=100000)
policy.reset()
generator = torch.Generator().manual_seed(0)
frames = [gym_env.unwrapped.render(size=256)]
best, steps_taken = 0.0, 0
for _ in range(40 if SMOKE else 300):
    obs, reward, terminated, truncated, info = gym_env.step(policy.select_action(obs, generator))
    frames.append(gym_env.unwrapped.render(size=256))
    best, steps_taken = max(best, reward), steps_taken + 1
    if terminated or truncated:
        break
print(f"{steps_taken} steps, best coverage reward {best:.3f}, success: {info['is_success']}")
display(show_video(write_mp4(frames, workdir / "rollout.mp4", fps=10)))

# %% [markdown]
# ## 7. The score
#
# The paper's protocol: 50 episodes from seed 100000, score = mean over episodes of the best
# coverage reward reached, success = coverage above 95% at some step within 300 steps.
# `evaluate` runs all 50 environments together, one network call per decision for all of them.
# From a shell: `python -m dp_tutorial.evaluate --ckpt runs/cpu/last.pt --out runs/cpu/eval`.

# %%
protocol = EvalConfig(episodes=2, max_steps=24, videos=0) if SMOKE else EvalConfig(videos=0)
metrics = evaluate(policy, protocol, progress=not SMOKE)
print(f"mean max reward {metrics['mean_max_reward']:.3f}, success rate "
      f"{metrics['success_rate']:.0%} over {protocol.episodes} episodes "
      f"({metrics['sampler']}-{metrics['num_inference_steps']}, {metrics['seconds']:.0f} s)")
episodes = metrics["episodes"]
fig, ax = plt.subplots(figsize=(7, 2.8))
ax.bar([e["seed"] - 100000 for e in episodes], [e["max_reward"] for e in episodes],
       color=["tab:green" if e["success"] else "tab:gray" for e in episodes])
ax.axhline(1.0, color="k", lw=0.5)
ax.set(xlabel="test episode (seed - 100000)", ylabel="best reward in the episode",
       ylim=(0, 1.05), title="The paper's protocol, episode by episode")
ax.legend(handles=[Patch(color="tab:green", label="success (coverage > 95%)"),
                   Patch(color="tab:gray", label="no success within 300 steps")],
          loc="lower right", fontsize=8)
plt.show()

# %% [markdown]
# ## What we learned
#
# - Acting is a short loop: encode the observations once, start from noise, and let the
#   scheduler's `step` turn the network's predictions into a less noisy plan, K times.
# - DDIM shares DDPM's marginals, so the network trained for DDPM samples with 10 steps instead
#   of 100; latency follows the number of network calls.
# - From one observation the policy can plan two different ways; sampling keeps both instead of
#   averaging them into one that works for neither.
# - Receding horizon: execute part of each plan (8 of 16 here), observe, plan again; how many to
#   execute trades reacting against committing, and it was measured, not guessed.
# - `reset()` and `select_action()` drop the policy into any gymnasium loop; `evaluate` batches
#   50 environments for the paper's protocol.
