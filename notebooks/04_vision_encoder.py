# %% [markdown]
# # 04 · The vision encoder: from a Push-T frame to the policy's condition
#
# The image policy of Diffusion Policy (Chi et al., 2023, Sec. 3.3) turns each camera frame
# into a feature vector with a ResNet-18 trained from scratch, end to end with the noise
# network. This notebook uses `dp_tutorial.vision` to show:
#
# 1. the ResNet trunk layer by layer, and what removing `fc` and the pooling leaves;
# 2. why every BatchNorm becomes a GroupNorm when the policy is trained with an EMA of its
#    weights, and that the result is the reference Colab's 11,176,512-parameter network;
# 3. random and centre crops (96 -> 84, as the paper does for image Push-T);
# 4. spatial-softmax keypoints drawn over a real Push-T frame;
# 5. the feature vector that becomes the UNet's condition: image features and agent position
#    concatenated over `obs_horizon` (To = 2) frames.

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
import torch
from torch import nn

from dp_tutorial import smoke_mode
from dp_tutorial.dataset import get_data_path, open_pusht_zarr
from dp_tutorial.vision import (
    Crop,
    ImageEncoder,
    MultiCameraEncoder,
    get_resnet,
    replace_bn_with_gn,
)

SMOKE = smoke_mode()
torch.manual_seed(0)
obs_horizon = 2

# %% [markdown]
# ## A real frame
# The demonstrations store 96x96 RGB frames as floats from 0 to 255; the encoder wants
# `(B, 3, H, W)` floats in [0, 1].

# %%
root = open_pusht_zarr(get_data_path())
frame_index = 120
frames = np.asarray(root["data/img"][frame_index - 1 : frame_index + 1]) / 255.0  # (To, 96, 96, 3)
images = torch.as_tensor(frames, dtype=torch.float32).permute(0, 3, 1, 2)  # (To, 3, 96, 96)
agent_pos = torch.as_tensor(root["data/state"][frame_index - 1 : frame_index + 1, :2])  # (To, 2)
print("images", tuple(images.shape), "range", images.min().item(), "-", images.max().item())
plt.figure(figsize=(3, 3))
plt.imshow(frames[-1])
plt.title(f"frame {frame_index}")
plt.axis("off")
plt.show()

# %% [markdown]
# ## 1. The ResNet trunk, layer by layer
# `get_resnet` is torchvision's ResNet-18 with its ImageNet classifier `fc` replaced by an
# identity. Each stage halves the resolution while widening the channels.

# %%
resnet = get_resnet("resnet18").eval()
x = images[-1:]
print(f"{'input':<8} {tuple(x.shape)}")
with torch.no_grad():
    for name, layer in resnet.named_children():
        x = layer(x.flatten(1) if name == "fc" else x)  # ResNet.forward flattens before fc
        print(f"{name:<8} {tuple(x.shape)}")

# %% [markdown]
# A 96x96 frame ends as a **512 x 3 x 3** feature map after `layer4`. Global average pooling
# squeezes it to 512 numbers, the features the Colab uses; with `fc` gone they go straight to
# the policy. Averaging throws away *where* in the 3x3 grid things were: spatial softmax
# (section 4) keeps it.
#
# ## 2. BatchNorm -> GroupNorm
# Diffusion Policy keeps an exponential moving average (EMA) of the weights and runs the EMA
# copy at inference. BatchNorm does not fit that: its running mean and variance were
# collected for the *training* weights (and in training it normalizes with the statistics of
# the current batch), so the EMA weights would be paired with statistics that belong to
# other weights. GroupNorm normalizes each image on its own, over groups of 16 channels,
# with no running statistics: the same computation in training and evaluation.

# %%
bn_net = get_resnet("resnet18")
gn_net = replace_bn_with_gn(get_resnet("resnet18"))
bn_before = sum(isinstance(m, nn.BatchNorm2d) for m in bn_net.modules())
bn_after = sum(isinstance(m, nn.BatchNorm2d) for m in gn_net.modules())
gn_after = sum(isinstance(m, nn.GroupNorm) for m in gn_net.modules())
print(f"BatchNorm layers: {bn_before} -> {bn_after}; GroupNorm layers: {gn_after}")
print("e.g. layer4[1].bn2 is now", gn_net.layer4[1].bn2)
print(f"parameters: {sum(p.numel() for p in gn_net.parameters()):,}  (reference Colab: 11,176,512)")

# Same images, training mode vs evaluation mode: does the network compute the same thing?
with torch.no_grad():
    for name, net in (("BatchNorm", bn_net), ("GroupNorm", gn_net)):
        train_out, eval_out = net.train()(images), net.eval()(images)
        print(f"{name}: train vs eval features differ by {(train_out - eval_out).abs().max():.3g}")

# %% [markdown]
# With BatchNorm the features depend on the mode (batch statistics against running ones);
# with GroupNorm they do not. The new GroupNorm layers start from scratch, which is why
# `ImageEncoder` refuses pretrained ImageNet weights together with `group_norm=True`:

# %%
try:
    ImageEncoder(weights="IMAGENET1K_V1", group_norm=True)
except ValueError as error:
    print("ValueError:", error)

# %% [markdown]
# ## 3. Crops: random while training, centre at evaluation
# The paper crops Push-T's 96x96 frames to 84x84: a random window in training (a small shift
# augmentation), the centre window in evaluation so that inference is deterministic.

# %%
crop = Crop((84, 84))
batch = images[-1:].expand(4, -1, -1, -1)  # the same frame four times
with torch.no_grad():
    views = [*crop.train()(batch), crop.eval()(batch)[0]]  # 4 random crops, then the centre
fig, axes = plt.subplots(1, 5, figsize=(12, 2.6))
for ax, view, title in zip(axes, views, ["random"] * 4 + ["centre (eval)"], strict=True):
    ax.imshow(view.permute(1, 2, 0))
    ax.set_title(title)
    ax.axis("off")
plt.show()

# %% [markdown]
# ## 4. Spatial-softmax keypoints
# `ImageEncoder(pool="spatial_softmax")` keeps the trunk up to `layer4`, makes
# `num_keypoints` maps with a learned 1x1 convolution, and replaces each map by the expected
# `(x, y)` of its softmax over the grid, `linspace(-1, 1)` in each direction. Those
# `2 x num_keypoints` numbers go through a linear layer and ReLU. The keypoints of an
# **untrained** encoder, drawn over the frame:

# %%
kp_encoder = ImageEncoder(pool="spatial_softmax", num_keypoints=32).eval()
print("out_dim (found by a dry run):", kp_encoder.out_dim, " map:", kp_encoder.pool.input_shape)
with torch.no_grad():
    keypoints = kp_encoder.keypoints(images[-1:])[0]  # (32, 2), x and y in [-1, 1]
pixels = (keypoints + 1) / 2 * (96 - 1)  # [-1, 1] -> pixel centres 0 .. 95

fig, axes = plt.subplots(1, 2, figsize=(8, 4))
axes[0].imshow(frames[-1])
axes[0].scatter(pixels[:, 0], pixels[:, 1], c=np.arange(32), cmap="tab20", s=30, edgecolors="k")
axes[0].set_title("32 keypoints, untrained encoder")
grid = np.linspace(0, 95, 3)  # centres of the 3x3 feature cells, in pixels
axes[0].scatter(*np.meshgrid(grid, grid), marker="+", c="red", s=80)
axes[1].hist(keypoints.flatten().numpy(), bins=20)
axes[1].set_title("keypoint coordinates (x and y)")
axes[0].axis("off")
plt.tight_layout()
plt.show()

# %% [markdown]
# Untrained, the keypoints huddle around the centre: the random 1x1 projections give nearly
# flat softmax maps over only 3x3 cells (red crosses), whose mean is the middle. Training
# sharpens the maps so that keypoints follow what the actions depend on, the T block and the
# agent; that takes far longer than this notebook may run on a CPU, so we leave it to the
# training notebook. The coordinates are continuous, so even a 3x3 grid can place a keypoint
# anywhere in between.
#
# ## 5. The condition vector
# Each of the `obs_horizon` frames gives image features; each is concatenated with that
# frame's agent position, and the frames are flattened into one vector: the UNet's
# `global_cond`. With the Colab's encoder (average pooling, 512 features):

# %%
encoder = ImageEncoder().eval()  # the Colab's: ResNet-18 + GroupNorm, average pooling
with torch.no_grad():
    features = encoder(images)  # (To, 3, 96, 96) -> (To, 512)
# The policy scales agent_pos to [-1, 1] by the dataset's min/max; here the 512 px workspace.
agent_pos_normalized = agent_pos / 512 * 2 - 1
per_frame = torch.cat([features, agent_pos_normalized], dim=-1)  # (To, 512 + 2)
global_cond = per_frame.flatten()  # (To * 514,)
print("image features", tuple(features.shape), "+ agent_pos", tuple(agent_pos.shape))
print("per frame     ", tuple(per_frame.shape), "-> global_cond", tuple(global_cond.shape))
print("matches ConditionalUnet1D(global_cond_dim = 2 * (512 + 2) =", 2 * (512 + 2), ")")

fig, ax = plt.subplots(figsize=(12, 2))
ax.plot(global_cond.numpy(), lw=0.6)
ax.axvline(514, color="k", ls="--")
ax.set(title="global_cond: frame t-1 | frame t (agent_pos at the end of each)", xlabel="index")
plt.show()

# %% [markdown]
# The pooled features are non-negative (the trunk ends in a ReLU); the two agent
# coordinates sit at indices 512-513 and 1026-1027. With spatial softmax the same recipe
# gives `2 x (64 + 2) = 132` numbers. Several cameras each get their own encoder and their
# features are concatenated:

# %%
cameras = MultiCameraEncoder(["overhead", "wrist"], pool="spatial_softmax", num_keypoints=32)
print({name: enc.out_dim for name, enc in cameras.encoders.items()}, "->", cameras.out_dim)

# %% [markdown]
# ## What we learned
# - ResNet-18 shrinks a 96x96 frame to a 512 x 3 x 3 map; average pooling and no `fc` give
#   the Colab's 512 features per frame.
# - BatchNorm is swapped for GroupNorm (16 channels per group) because the policy runs an
#   EMA copy of its weights; GroupNorm computes the same in training and evaluation. This
#   rules out pretrained BatchNorm weights, and the encoder says so.
# - Random 84x84 crops in training and a centre crop in evaluation are an option of the
#   encoder.
# - Spatial softmax turns each learned map into an `(x, y)` keypoint; untrained, they sit in
#   the middle, training moves them to what matters.
# - The condition is `obs_horizon x (image features + agent_pos)` = 1028 numbers, exactly
#   what `ConditionalUnet1D(global_cond_dim=1028)` expects.
