# %% [markdown]
# # 08 · What matters, measured
#
# The paper and its walkthroughs leave a learner with questions: CNN or transformer? Predict the
# noise, the actions, or a flow? Should the loss cover the past action? EMA or raw weights? How
# many denoising steps, how many actions per plan? This notebook answers each from measurement:
# every variant is the `cpu` preset with one thing changed, trained from the same data and seed
# for the same number of optimizer steps, and evaluated on the same 200 test episodes
# (`benchmarks/ablate.py` made the numbers; `docs/ablations.md` has the table). It only reads
# and draws the committed results, so it runs in seconds.
#
# For each question: the measurement, the answer, and how sure it is.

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
from pathlib import Path

import matplotlib.pyplot as plt

from dp_tutorial.evaluate import compare_success

ROOT = Path("..")  # the repository, seen from notebooks/
ablations = ROOT / "docs" / "ablations.json"
if not ablations.exists():
    raise SystemExit(f"{ablations.resolve()} is missing: this notebook reads the measured "
                     "ablations; run python benchmarks/ablate.py, or open it from a checkout")
results = json.loads(ablations.read_text())
rows = results["variants"]
meta = results["meta"]
print(f"{len(rows)} variants, {meta['episodes']} episodes each, measured {meta['date']} on "
      f"{meta['machine']} ({meta['threads']} threads)")


def success(name):
    """(success rate in %, its standard error in %) of one variant."""
    ev = rows[name]["eval"]
    return 100 * ev["success_rate"], 100 * ev["success_se"]


def versus(name, reference="baseline"):
    """A line comparing a variant's success with the reference's."""
    a, b = rows[name]["eval"], rows[reference]["eval"]
    diff = compare_success(a["success_rate"], b["success_rate"], a["episodes"], b["episodes"])
    return (f"{name}: {100 * a['success_rate']:.1f}% vs {reference} "
            f"{100 * b['success_rate']:.1f}%: {diff['points']:+.1f} points "
            f"({diff['z']:+.1f} SE, {diff['verdict']})")


def bars(ax, names, labels, title, xlabel="variant"):
    """Success with ± 1 standard error for some variants, on a shared 0-100% axis."""
    values = [success(n) for n in names]
    ax.bar(labels, [v for v, _ in values], yerr=[e for _, e in values], capsize=4,
           color=["tab:gray" if n == "baseline" else "tab:blue" for n in names])
    ax.set(ylim=(0, 100), ylabel="success (%, ± 1 SE)", title=title, xlabel=xlabel)


# %% [markdown]
# ## How to read these numbers
#
# With 200 episodes a success rate $p$ has a standard error $\sqrt{p(1-p)/200}$, about 3.5
# points near 50%. The difference of two such rates has a standard error of about
# $\sqrt{2} \times 3.5 \approx 5$ points, and we call a gap beyond noise only when it exceeds two
# of those, about 10 points (what `compare_success` prints as its verdict). A gap of one to two
# standard errors is a lead worth a second run, not a finding. A second, larger uncertainty is not in these error
# bars: each variant is *one* training run. Training the same preset with another seed moves
# its success by several points (the `cpu` preset's three seeds are at the end of this
# notebook), so a single-run difference of a few points is a lead, not a result.

# %% [markdown]
# ## 1. The objective: noise, clean actions, or flow?

# %%
fig, ax = plt.subplots(figsize=(6, 3.2))
bars(ax, ["baseline", "sample", "flow"], ["epsilon (DDPM-100)", "sample (DDPM-100)",
                                          "flow (Euler-10)"], "Training objective")
plt.show()
for name in ("sample", "flow"):
    print(versus(name))
for name in ("baseline", "sample", "flow"):
    print(f"{name:>8}: score {rows[name]['eval']['mean_max_reward']:.3f}, "
          f"{rows[name]['eval']['latency_ms_batch1']:.0f} ms per plan at batch 1")

# %% [markdown]
# **Answer.** At the same number of steps, predicting the noise (the paper's choice, sampled with
# DDPM-100) and flow matching (Euler-10) succeed about equally often, and predicting the clean
# actions (`sample`) a little less; all within noise. The scores differ more than the success
# rates: flow's and sample's failures are worse. In some episodes the flow policy pushes the T
# into a corner and cannot get it out, which the epsilon policy did not do from the same starts
# (section 8 and `docs/results.md` have the full-budget runs). Flow's clear gain is speed: its
# 10 Euler steps match DDPM's 100 in success at a tenth of the latency. **How sure:** one
# training run per row, and the training seed alone moves success by several points (section
# 8): no objective wins on success here; the paper's epsilon is the most robust.
#
# ## 2. The network: UNet or transformer?

# %%
fig, ax = plt.subplots(figsize=(5, 3.2))
bars(ax, ["baseline", "transformer"], ["UNet (1.2M)", "transformer (1.2M)"], "Noise network")
plt.show()
print(versus("transformer"))
for name in ("baseline", "transformer"):
    train = rows[name]["train"]
    print(f"{name}: {rows[name]['eval']['parameters']:,} parameters, "
          f"{train['train_samples_per_s']:.0f} training samples/s, "
          f"{rows[name]['eval']['latency_ms_batch1']:.0f} ms per plan at batch 1")

# %% [markdown]
# **Answer.** With the official model's choices the transformer is far behind at this budget:
# a few percent of successes against about half, with the same number of parameters.
# Notebook 07 (section 1) found what slows its first epochs most: the causal masks, and the
# small scale at which its condition tokens enter. The cell below prints three variants
# trained for about the UNet's time (33 epochs: each of the transformer's steps costs more, as
# the cell above prints) and rolled out. Of the two that predict the noise, the one without
# masks has the lower loss and never succeeds; predicting the clean actions instead (the
# `sample` objective of section 1) made it act best, and that is what the `cpu` preset's
# transformer trains. Its loss is an error in the clean actions, not comparable with the noise
# losses. What tracks success is how much each relies on the observations: the cell prints
# how many times its loss at k = 10 grows when each sample gets another sample's
# observations. It is still far behind the UNet. **How sure:** the official row's gap is many
# standard errors; each variant below is one training run over 200 episodes, and the gaps
# between them are three to four standard errors of the difference.

# %%
longer_file = ROOT / "docs" / "transformer_levers_33.json"
if longer_file.is_file():
    longer = json.loads(longer_file.read_text())
    print(longer["command"])
    for name, row in longer["variants"].items():
        done = row["rollouts"]
        target = "clean actions" if name.endswith("sample") else "noise"
        reliance = row["loss_by_step_obs_swapped"]["10"] / row["loss_by_step"]["10"]
        print(f"{name:>12}: {row['epochs']} epochs, validation loss ({target}) "
              f"{row['val_loss'][-1]:.4f}; other observations x{reliance:.0f} the loss at "
              f"k = 10; success {100 * done['success_rate']:.1f}% ± "
              f"{100 * done['success_se']:.1f}, score {done['mean_max_reward']:.3f}")
        print(f"{'':>14}({row['change']})")
    reference = longer["reference"]
    print(f"{'the UNet':>12}: other observations x"
          f"{reference['loss_by_step_obs_swapped']['10'] / reference['loss_by_step']['10']:.0f}"
          " the loss at k = 10")

# %% [markdown]
# ## 3. Should the loss cover the past action?
#
# A training window starts one step in the past (`obs_horizon - 1 = 1`), so the reference
# code's loss also asks the network for the action already taken at the older observation, which is never
# executed. The variant leaves that step out of the loss.

# %%
print(versus("loss_from_current"))

# %% [markdown]
# **Answer.** Keeping the past action in the loss, as the reference code and the Colab do (the
# paper's text does not discuss it), helped: leaving it out lost about two standard errors of
# the difference, at the edge of noise, and made the actions rougher (section 7). A
# plausible reason: the past action ties each plan to what the robot has just done, so
# consecutive plans agree. **How sure:** a lead from one training run, just past the noise.
#
# ## 4. EMA or raw weights?

# %%
print(versus("raw_weights"))

# %% [markdown]
# **Answer.** The EMA's weights did a little better, within noise, with the same score. With a
# cosine schedule the learning rate ends near zero, so the raw weights settle at the end and the
# average has little left to smooth. The paper evaluates the EMA, and it costs nothing at
# inference: keep it. **How sure:** within noise.
#
# ## 5. How many denoising steps?
#
# One trained network per objective, sampled with different numbers of steps: DDIM for the
# noise-predicting baseline (and its default, DDPM with all 100 steps), Euler for flow. Each
# step is one network call, so latency grows with the steps (right).

# %%
ddim = [(int(n.split("_")[1]), n) for n in rows if n.startswith("ddim_")]
euler = [(int(n.split("_")[2]), n) for n in rows if n.startswith("flow_euler_")]
if "flow" in rows:
    euler.append((rows["flow"]["eval"]["num_inference_steps"], "flow"))
fig, axes = plt.subplots(1, 2, figsize=(10, 3.5), sharex=True)
for label, points, colour in (("epsilon, DDIM", sorted(ddim), "tab:blue"),
                              ("flow, Euler", sorted(euler), "tab:orange")):
    if not points:
        continue
    steps = [k for k, _ in points]
    axes[0].errorbar(steps, [success(n)[0] for _, n in points],
                     yerr=[success(n)[1] for _, n in points], marker="o", capsize=3,
                     label=label, color=colour)
    axes[1].plot(steps, [rows[n]["eval"]["latency_ms_batch1"] for _, n in points], "o-",
                 label=label, color=colour)
axes[0].axhline(success("baseline")[0], color="tab:gray", ls="--", label="epsilon, DDPM-100")
axes[1].axhline(rows["baseline"]["eval"]["latency_ms_batch1"], color="tab:gray", ls="--",
                label="epsilon, DDPM-100")
axes[0].set(xscale="log", xlabel="denoising steps", ylabel="success (%, ± 1 SE)", ylim=(0, 100),
            title="Success against denoising steps")
axes[1].set(xscale="log", yscale="log", xlabel="denoising steps",
            ylabel="ms per plan (batch 1)", title="Latency against denoising steps")
for ax in axes:
    ax.legend(fontsize=8)
plt.tight_layout()
plt.show()
for _, name in [(100, "baseline")] + sorted(ddim) + sorted(euler):
    print(f"{rows[name]['change'][:24]:>24}: {success(name)[0]:5.1f}% ± {success(name)[1]:.1f}, "
          f"{rows[name]['eval']['latency_ms_batch1']:6.1f} ms")

# %% [markdown]
# **Answer.** For the noise-predicting network, DDPM with all 100 steps is best. Deterministic DDIM
# loses a lot at 10 steps and does not catch up even at 100: on this briefly trained network the
# fresh noise DDPM adds at each step may help it recover from its own errors. For flow, 10 to 20
# Euler steps match DDPM-100; one Euler step loses most of it; 100 steps scored below 20, within noise. Latency
# grows with the steps: flow's 10 steps are about 10x faster than DDPM's 100.
# **How sure:** the DDPM-vs-DDIM-10 gap is several standard errors; neighbouring step counts
# are within noise of each other.
#
# **Which steps DDIM takes.** A DDIM row above is not only "fewer steps": diffusers picks the
# steps by a *spacing*, and its default, `leading`, counts up from 0: DDIM-10 visits
# k = 90, 80, ..., 0 and never starts from pure noise, and DDIM-1 evaluates only k = 0 (a
# network asked to denoise what it believes is already clean), so the table's DDIM-1 row is not
# a test of one step. `trailing` counts down from the last step, 99, 89, ..., 9, and starts
# from pure noise. The cell prints both and the signal each first step assumes is left, then a
# paired measurement on one 84-epoch network (the same network, test episodes and noise for
# every row). On it the two spacings succeed within noise of each other at every step count,
# one step fails with either, and DDIM needs about 20 steps to come near DDPM-100: the
# spacing explains DDIM-1's row, not DDIM-10's loss.

# %%
import numpy as np

from dp_tutorial.policy import DiffusionPolicy, PolicyConfig

pixels = {n: {"min": np.zeros(n, np.float32), "max": np.full(n, 512.0, np.float32)} for n in (20, 2)}
probe = DiffusionPolicy(PolicyConfig(obs_type="keypoints"),  # the samplers ignore the statistics
                        {"obs": pixels[20], "action": pixels[2]})
for spacing in ("leading", "trailing"):
    for k in (1, 5, 10):
        scheduler = probe.make_sampler(k, "ddim", spacing)
        first = int(scheduler.timesteps[0])
        left = float(scheduler.alphas_cumprod[first].sqrt())
        print(f"{spacing:>8} DDIM-{k:<2} steps {scheduler.timesteps.tolist()}; first step "
              f"assumes signal x {left:.2f}")
spacing_file = ROOT / "docs" / "ddim_spacing.json"
if spacing_file.exists():
    spacing_runs = json.loads(spacing_file.read_text())
    print(f"\n{spacing_runs['network']}, {spacing_runs['episodes']} test episodes each:")
    for row in spacing_runs["rows"]:
        print(f"  {row['sampler']:>4}-{row['steps']:<3} {row['spacing'] or '':>8}: "
              f"success {100 * row['success_rate']:5.1f}%, score {row['score']:.3f}")

# %% [markdown]
# ## 6. How many actions per plan?

# %%
names = [n for n in ("action_horizon_4", "baseline", "action_horizon_12") if n in rows]
fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
labels = [str(rows[n]["eval"]["action_horizon"]) for n in names]
bars(axes[0], names, labels, "Actions executed per plan")
axes[0].set_xlabel("action horizon Ta")
axes[1].bar(labels, [rows[n]["eval"]["chunk_jump"] for n in names], color="tab:purple")
axes[1].set(xlabel="action horizon Ta", ylabel="jump at a new plan (pixels)",
            title="Plan changes")
plt.tight_layout()
plt.show()
for name in names:
    if name != "baseline":
        print(versus(name))
for name in names:
    print(f"{name:>17}: jump at a new plan {rows[name]['eval']['chunk_jump']:.1f} px, jitter "
          f"{rows[name]['eval']['jitter']:.2f} px/step²")

# %% [markdown]
# **Answer.** Executing 8 of the 16 actions (the paper's choice) is best here. 4 is within noise
# but rougher; 12 is clearly worse: a plan followed that long reacts too late to how the T
# actually moved. On a later, 84-epoch network 6 actions per plan did as well as 8, within noise
# (`docs/results.md`).
# **How sure:** 12 against 8 is several standard errors; 4 against 8 is noise.
#
# ## 7. Which is smoother?
#
# Two measures of the executed actions, averaged over the episodes: **jitter**, the mean size
# of the second difference of consecutive actions (pixels per step squared; zero for motion at
# constant velocity), and the **jump** at a plan boundary, the distance between a new plan's
# first action and what the previous plan had planned for that step.

# %%
trained = [n for n in rows if rows[n]["train"] is not None] + \
    [n for n in ("raw_weights",) if n in rows]
fig, axes = plt.subplots(1, 2, figsize=(10, 3.2))
axes[0].bar(trained, [rows[n]["eval"]["jitter"] for n in trained], color="tab:green")
axes[0].set(ylabel="jitter (px / step²)", title="Jitter of the executed actions")
axes[1].bar(trained, [rows[n]["eval"]["chunk_jump"] for n in trained], color="tab:purple")
axes[1].set(ylabel="jump (pixels)", title="Jump at a new plan")
for ax in axes:
    ax.tick_params(axis="x", rotation=30)
    ax.set_xlabel("variant")
plt.tight_layout()
plt.show()
for name in trained:
    row = rows[name]["eval"]
    print(f"{name:>18}: jitter {row['jitter']:.2f} px/step², jump {row['chunk_jump']:.1f} px, "
          f"score {row['mean_max_reward']:.3f}")

# %% [markdown]
# **Answer.** Flow matching gives the smoothest actions (the lowest jitter and the smallest jumps
# between plans); leaving the past action out of the loss the roughest among the trained UNets;
# the transformer with the official choices, which has not learned the task at this budget, is
# the roughest of all.
# Smoothness does not decide success: flow is the smoothest and its score is lower.
#
# ## 8. The preset that came out of it
#
# Every answer above favoured the choices of the paper and its reference code: predict the
# noise and sample with DDPM's
# 100 steps, keep the past action in the loss, act with the EMA's weights, execute 8 of 16
# actions, use the UNet. What is left to spend is the time: the rows above trained 42 epochs,
# and 84 take 22 minutes alone on a 2-core CPU with the compiled training step
# (`docs/results.md`; with other work beside them here, 34 to 38). The last two
# rows measure what doubling the steps does for the two leading objectives.

# %%
labels = {"baseline": "epsilon, 42 epochs", "epochs_84": "epsilon, 84",
          "flow": "flow, 42", "flow_epochs_84": "flow, 84"}
names = [n for n in labels if n in rows]
fig, ax = plt.subplots(figsize=(7, 3.2))
bars(ax, names, [labels[n] for n in names], "Training steps")
plt.show()
for name, reference in (("epochs_84", "baseline"), ("flow_epochs_84", "flow"),
                        ("flow_epochs_84", "epochs_84")):
    if name in rows and reference in rows:
        print(versus(name, reference))
for name in names:
    print(f"{name:>15}: score {rows[name]['eval']['mean_max_reward']:.3f}")

# %% [markdown]
# **Answer.** Twice the steps helped both objectives, and by more than any other change in this
# notebook: about 7 points for epsilon and 10 for flow. At 84 epochs flow succeeds a little more
# often than epsilon, within noise, but its score falls to about 0.91: the episodes where it pins
# the T in a corner cost it dearly. The preset keeps the paper's epsilon objective, whose score
# stays above 0.95, and trains for 84 epochs. **How sure:** each gain is one to two standard
# errors from one training run; the direction agrees for both objectives.
#
# The preset is then confirmed the way `docs/results.md` reports results: three training
# seeds, 200 episodes each; then the same three seeds trained eagerly (before the compiled
# training step) and with flow matching.

# %%
# the preset as it trains now (compiled step), the same trained eagerly, then with flow
for name in ("cpu_preset.json", "cpu_preset_eager.json", "cpu_preset_flow.json"):
    preset_file = ROOT / "docs" / name
    if not preset_file.is_file():
        continue
    preset = json.loads(preset_file.read_text())
    print(f"{preset['change']}  ({preset['command']})")
    for run in preset["runs"]:
        print(f"  seed {run['seed']}: success {100 * run['success_rate']:.1f}% "
              f"± {100 * run['success_se']:.1f}, score {run['mean_max_reward']:.3f}")
    print(f"  mean: success {100 * preset['mean_success_rate']:.1f}%, score "
          f"{preset['mean_max_reward']:.3f}")

# %% [markdown]
# **Answer.** Over the six runs of the preset (three trained through the compiled step, three
# eagerly: the same function to float rounding, but float rounding alone sends training down
# another path) the seeds differ by up to 13 points of success, far more than the standard
# error of any one of them: the training seed is the largest source of noise in this notebook,
# which is why a single-run difference of a few points above is a lead, not a result.
# On average the preset succeeds in a little under 60% of the episodes, with a score above
# 0.95; LeRobot's image policy, after about 7 hours on a GPU, succeeds in 64%. Flow matching,
# over the same three seeds, succeeds as often on average but scores lower on every seed:
# what section 1 found at half the steps holds at the full budget.
#
# ## 9. Beyond these rows: what the paper shows on other tasks
#
# Some of the paper's lessons need other tasks, other robots or other baselines than one
# simulated Push-T on a CPU; they are worth knowing before you use Diffusion Policy elsewhere.
#
# - **Positions, not velocities.** Push-T's action is a position target (notebook 02, section
#   1). The paper (Sec. IV-B) finds that Diffusion Policy does consistently better with
#   position actions than with velocity actions, while most earlier behaviour-cloning
#   policies did worse with positions. It suggests two reasons: position actions are more
#   multimodal, which hurts policies that model modes poorly and Diffusion Policy less; and an
#   error in a position is corrected by the next target, while an error in a velocity is
#   carried into every later position (notebook 02 prints that drift on the demonstrations).
# - **A sequence holds one plan.** Predicting 16 actions at once and executing 8 commits the
#   policy to one way of pushing for 8 steps (section 7 measures the jumps between plans). The
#   paper's Push-T example: the T can be approached from the left or from the right, and a
#   policy that samples each step's action on its own can switch between the two at every step
#   and jitter. The same sequences make it robust to the operators' pauses (idle actions,
#   notebook 02, section 2), which the paper reports one-step policies getting stuck on.
# - **Actions conditioned on observations, not modelled with them.** Diffuser (Janner et al.,
#   2022) denoises states and actions together; Diffusion Policy denoises only the actions
#   given the observations (Sec. II-C), so the observation is encoded once per plan
#   (`DiffusionPolicy.predict_action` calls `encode_obs` once, then the network once per
#   denoising step) and never has to be predicted. That is what makes an image encoder
#   affordable.
# - **The action horizon is a trade-off.** The paper's ablation finds 8 best for most tasks it
#   tried: longer plans stay consistent but react late, shorter ones react fast but switch
#   plans more often. Section 6 sees the long side here (12 is worse); the short side only as
#   rougher motion.
# - **Limitations** (the paper's "Limitations and Future Work"). Diffusion Policy is behaviour
#   cloning: it needs enough demonstrations and imitates every one of them; the paper suggests
#   reinforcement learning to use suboptimal and failed ones. It costs more compute and
#   latency than simpler policies such as an LSTM with a Gaussian mixture; executing several
#   actions per plan hides part of that, not enough for control at high rates. The remedies it
#   names are new noise schedules, faster solvers and consistency models (it already acts with
#   DDIM); flow matching, measured in sections 1 and 5, is one more.
#
# ## What we learned
#
# - The paper's choices hold up at a small budget: predict the noise and sample with DDPM's
#   100 steps, keep the past action in the loss, act with the EMA, execute 8 of 16 actions, use
#   the CNN. (The transformer did better predicting the clean actions.)
# - Training steps matter most. Doubling them gave the largest gain of any change measured.
# - Flow matching succeeds as often, acts ten times faster (10 Euler steps) and more smoothly,
#   but fails worse when it fails: a lower score.
# - Fewer denoising steps are not free for a noise-predicting network: DDIM-10 loses nearly half
#   of the successes of DDPM-100 here. Latency is better bought with flow, or with the optional
#   int8 copy (`docs/benchmarks.md`).
# - With the official choices the 1.2M-parameter transformer did not learn the task at this
#   budget; without its masks and predicting the clean actions it acts, still well below the
#   UNet. A lower training loss did not mean a better transformer policy.
# - One run is not a result: with 200 episodes a success rate is known to about 3.5 points, and
#   another training seed moves it by more than that.
