"""Opt-in CPU speed-ups for Diffusion Policy: a compiled training step for the UNet, an int8
inference copy of a policy, and a Mish with a faster backward (a composing module: the policy).

Nothing here changes what the policy computes beyond float or int8 rounding; it exists only for
speed on one kind of machine (CPUs; fbgemm's int8 kernels need x86). The core files
(``unet.py``, ``policy.py``) never import it. Three entry points:

- ``speed_up_training(policy)``: the UNet trains on time-major activations through one
  ``torch.compile`` graph, from one flat buffer of its weights (the ``cpu`` preset opts in
  with ``cpu_speed=True``); the state dict and the reference ``forward`` are unchanged.
- ``to_int8(policy)``: a copy for batch-1 CPU inference whose UNet runs int8 GEMMs from
  TorchScript traces, with its FiLM layers precomputed (``evaluate --int8`` and
  ``benchmarks/bench_inference.py``; the figures are in ``docs/benchmarks.md``).
- ``use_fast_mish(module)``: swap every ``nn.Mish`` for :class:`FastMish` in place (the eager
  path ``benchmarks/bench_train_step.py`` compares against). Mish has no parameters, so
  checkpoints are the same either way.

Why int8 helps at batch 1: every UNet convolution is then a GEMM with only 4-16 columns (the
sequence positions), bound by streaming its weights; int8 weights are 4x fewer bytes. The
quantized kernels are torch's dynamic ``torch.ao`` ones, which torch has deprecated in favour of
torchao and which exist only on x86 builds: ``int8_available()`` tells.

Read bottom-up: Mish from one exp, the compiled time-major training step, the int8 layers, the
swap that puts them in, the per-shape trace, the UNet with FiLM precomputed, and last the
inference policy that ``to_int8`` returns.
"""

from __future__ import annotations

import copy
import functools
import logging
import warnings

import torch
import torch.nn as nn
import torch.nn.functional as F

from dp_tutorial.policy import DiffusionPolicy
from dp_tutorial.unet import ConditionalResidualBlock1D, ConditionalUnet1D, Conv1dBlock

# -----------------------------------------------------------------------------------------------
# Mish from one exp.


def _mish_from_exp(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``e^x`` and ``t = tanh(softplus(x)) = n / (n + 2)`` with ``n = e^x (e^x + 2)``, and Mish."""
    e = torch.exp(x.clamp(max=20.0))  # above 20, t is 1 in float32 anyway
    n = e * (e + 2)
    t = n / (n + 2)
    return e, t, x * t


class _MishFunction(torch.autograd.Function):
    """Mish with its derivative written out: ``t + x * sigmoid(x) * (1 - t^2)``."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        e, t, y = _mish_from_exp(x)
        ctx.save_for_backward(x, e, t)
        return y

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        x, e, t = ctx.saved_tensors
        return grad * (t + x * (e / (e + 1)) * (1 - t * t))


class FastMish(nn.Mish):
    """``nn.Mish`` computed from one ``exp`` with a hand-written backward, on the CPU.

    Some torch CPU builds run ``mish`` with a scalar kernel, slow enough to be a large share of
    a small UNet's training step; a few vectorized ops beat it. Other devices get ``F.mish``.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Any shape -> the same shape."""
        if x.device.type != "cpu":
            return F.mish(x)
        if torch.is_grad_enabled() and x.requires_grad:
            return _MishFunction.apply(x)
        return _mish_from_exp(x)[2]  # plain ops: what a TorchScript trace can record


def use_fast_mish(module: nn.Module) -> nn.Module:
    """Swap, in place, every ``nn.Mish`` under ``module`` for :class:`FastMish`; return it."""
    for name, child in module.named_children():
        if type(child) is nn.Mish:
            setattr(module, name, FastMish())
        else:
            use_fast_mish(child)
    return module


# -----------------------------------------------------------------------------------------------
# Training: the UNet on time-major activations, compiled.
#
# At the cpu preset's sizes a training step is about a thousand small ops, so the framework's
# cost per op outweighs the arithmetic, and oneDNN's 1-D convolutions at these shapes run at half
# the speed of a plain matmul. So for training the same UNet runs on ``(B, T, C)`` activations:
# each convolution is its windows of ``K`` steps laid side by side and one matmul, and
# ``torch.compile`` fuses GroupNorm, Mish and FiLM into a few loops. The parameters are the
# reference modules' own, so checkpoints are unchanged.


def _conv(x: torch.Tensor, conv: nn.Conv1d) -> torch.Tensor:
    """``nn.Conv1d`` on time-major ``x (B, T, C_in) -> (B, T', C_out)``: one matmul."""
    weight = conv.weight  # (C_out, C_in, K)
    k, stride, pad = weight.shape[2], conv.stride[0], conv.padding[0]
    if k == 1:
        return F.linear(x, weight[:, :, 0], conv.bias)
    x = F.pad(x, (0, 0, pad, pad))  # (B, T + 2 pad, C_in)
    steps = (x.shape[1] - k) // stride + 1  # T'
    windows = torch.cat([x[:, i : i + stride * (steps - 1) + 1 : stride] for i in range(k)],
                        dim=2)  # (B, T', K * C_in): step t's window, step-major
    return F.linear(windows, weight.permute(0, 2, 1).flatten(1), conv.bias)  # (B, T', C_out)


def _conv_transpose(x: torch.Tensor, conv: nn.ConvTranspose1d) -> torch.Tensor:
    """``nn.ConvTranspose1d`` on time-major ``x (B, T, C_in) -> (B, T_out, C_out)``: spread the
    inputs ``stride`` apart with zeros between, then the flipped kernel as a plain convolution."""
    weight = conv.weight  # (C_in, C_out, K)
    k, stride, pad = weight.shape[2], conv.stride[0], conv.padding[0]
    batch, steps, channels = x.shape
    spread = x.new_zeros(batch, (steps - 1) * stride + 1, channels)
    spread[:, ::stride] = x  # (B, (T - 1) stride + 1, C_in)
    edge = k - 1 - pad
    spread = F.pad(spread, (0, 0, edge, edge + conv.output_padding[0]))
    windows = torch.cat([spread[:, i : spread.shape[1] - k + 1 + i] for i in range(k)], dim=2)
    flipped = weight.flip(2).permute(1, 2, 0).flatten(1)  # (C_out, K * C_in)
    return F.linear(windows, flipped, conv.bias)  # (B, T_out, C_out)


def _norm_mish(x: torch.Tensor, norm: nn.GroupNorm) -> torch.Tensor:
    """GroupNorm then Mish on time-major ``(B, T, C)``; a group is ``C / G`` adjacent channels
    over all steps, as in the reference's ``(B, C, T)``."""
    batch, steps, channels = x.shape
    grouped = x.view(batch, steps, norm.num_groups, channels // norm.num_groups)
    var, mean = torch.var_mean(grouped, dim=(1, 3), keepdim=True, correction=0)
    x = ((grouped - mean) * torch.rsqrt(var + norm.eps)).view(batch, steps, channels)
    return F.mish(x * norm.weight + norm.bias)


def _conv_block(x: torch.Tensor, block: Conv1dBlock) -> torch.Tensor:
    """``Conv1dBlock`` (conv -> GroupNorm -> Mish) time-major: ``(B, T, C_in) -> (B, T, C_out)``."""
    conv, norm, _ = block.block
    return _norm_mish(_conv(x, conv), norm)


def _residual_block(x: torch.Tensor, block: ConditionalResidualBlock1D,
                    film: torch.Tensor) -> torch.Tensor:
    """``ConditionalResidualBlock1D`` time-major, its FiLM numbers ``(B, 2 C)`` given."""
    width = block.out_channels
    h = _conv_block(x, block.blocks[0])  # (B, T, C_in) -> (B, T, C)
    h = h * film[:, None, :width] + film[:, None, width:]  # scale and shift, as the reference
    h = _conv_block(h, block.blocks[1])
    skip = block.residual_conv
    return h + (x if isinstance(skip, nn.Identity) else _conv(x, skip))


def unet_time_major(unet: ConditionalUnet1D, sample: torch.Tensor, timestep,
                    global_cond: torch.Tensor) -> torch.Tensor:
    """``unet(sample, timestep, global_cond)`` computed on time-major activations:
    ``(B, T, A), step, (B, G) -> (B, T, A)``. Every block's FiLM layer reads Mish of the same
    condition, so one matmul computes them all."""
    cond = F.mish(unet.condition(timestep, global_cond))  # (B, step_dim + G)
    blocks = [m for m in unet.modules() if isinstance(m, ConditionalResidualBlock1D)]
    films = [block.film_layer() for block in blocks]
    all_films = F.linear(cond, torch.cat([f.weight for f in films]),
                         torch.cat([f.bias for f in films]))  # (B, sum of 2 C)
    film = iter(all_films.split([f.out_features for f in films], dim=1))
    x, skips = sample, []  # (B, T, A): time-major already
    for first, second, downsample in unet.down_modules:
        x = _residual_block(_residual_block(x, first, next(film)), second, next(film))
        skips.append(x)
        if not isinstance(downsample, nn.Identity):
            x = _conv(x, downsample.conv)  # T -> T / 2
    for block in unet.mid_modules:
        x = _residual_block(x, block, next(film))
    for first, second, upsample in unet.up_modules:
        x = torch.cat([x, skips.pop()], dim=2)  # (B, t, 2 C)
        x = _residual_block(_residual_block(x, first, next(film)), second, next(film))
        x = _conv_transpose(x, upsample.conv)  # t -> 2 t
    x = _conv_block(x, unet.final_conv[0])
    return _conv(x, unet.final_conv[1])  # (B, T, A)


class _TimeMajor(nn.Module):
    """:func:`unet_time_major` as a module around the UNet, for ``functional_call``."""

    def __init__(self, unet: ConditionalUnet1D):
        super().__init__()
        self.unet = unet

    def forward(self, sample, timestep, global_cond):
        return unet_time_major(self.unet, sample, timestep, global_cond)


class _TrainingUnet(ConditionalUnet1D):
    """What :func:`speed_up_training` turns a UNet into (its class only: its modules and state
    dict stay as they are). Its parameters are views of one flat parameter (``_flat[0]``), which
    training optimizes: on the CPU with gradients on, the forward is the compiled
    :func:`unet_time_major` with the weights sliced from that buffer inside the compiled graph,
    so backward yields one flat gradient. Everything else runs the reference ``forward``."""

    def forward(self, sample, timestep, global_cond):
        """``(B, T, A), step, (B, G) -> (B, T, A)``, as ``ConditionalUnet1D``."""
        if self.training and torch.is_grad_enabled() and sample.device.type == "cpu":
            return _compiled_step()(_TimeMajor(self), self._flat[0], self._layout,
                                    sample, timestep, global_cond)
        return super().forward(sample, timestep, global_cond)


def _flat_forward(module, flat, layout, sample, timestep, global_cond):
    names, shapes, sizes = layout
    weights = {f"unet.{name}": piece.view(shape)
               for name, shape, piece in zip(names, shapes, flat.split(sizes), strict=True)}
    return torch.func.functional_call(module, weights, (sample, timestep, global_cond))


@functools.cache
def _compiled_step():
    # One static graph per batch shape (the training loop's batches all have one size); the C++
    # wrapper calls its kernels without Python in between.
    return torch.compile(_flat_forward, dynamic=False, options={"cpp_wrapper": True})


def speed_up_training(policy: nn.Module) -> list[nn.Parameter]:
    """Train ``policy``'s UNet time-major and compiled on the CPU (see :func:`unet_time_major`)
    from one flat buffer of its weights, so that AdamW and the EMA update it in one op each.

    The UNet's parameters become views of that buffer (frozen: it is what learns), so the state
    dict, the reference ``forward`` and the computed function are unchanged. Returns what to
    optimize: the flat buffer, then every other parameter of ``policy`` (an image encoder's),
    the same list for a frozen copy (the EMA's), so that the EMA can copy into it.
    """
    unets = [m for m in policy.modules() if type(m) is ConditionalUnet1D]
    in_unets = {id(p) for unet in unets for p in unet.parameters()}
    for unet in unets:
        names, params = zip(*unet.named_parameters(), strict=True)
        flat = nn.Parameter(torch.cat([p.detach().reshape(-1) for p in params]))
        for p, piece in zip(params, flat.detach().split([p.numel() for p in params]),
                            strict=True):
            p.data = piece.view_as(p)
            p.requires_grad_(False)
        unet.__class__ = _TrainingUnet  # as torch.nn.utils.parametrize does
        unet._flat = [flat]  # in a list: not registered, so the state dict keeps its keys
        unet._layout = (names, [p.shape for p in params], [p.numel() for p in params])
    rest = [p for p in policy.parameters() if id(p) not in in_unets]
    return [unet._flat[0] for unet in unets] + rest


def _probe(x: torch.Tensor) -> torch.Tensor:
    return F.mish(x) * 2


@functools.cache
def compiled_step_problem() -> str | None:
    """Why the compiled training step cannot run on this machine, or None when it can.

    inductor turns the step into C++ that it compiles with the machine's compiler; a Mac
    without the Xcode tools, Windows without MSVC or a slim container has none. So a C++
    compiler must be found, and a tiny function compiled with the step's options must run and
    give eager's numbers (gradient included). Asked once per process.
    """
    # A CUDA build compiling for the CPU warns that it found no CUDA runtime: true, and no
    # concern of a CPU step's, so a learner is not told it.
    logging.getLogger("torch.utils.cpp_extension").setLevel(logging.ERROR)
    try:
        from torch._inductor.cpp_builder import get_cpp_compiler

        compiler = get_cpp_compiler()
    except ImportError:  # another torch layout: the test compile below still decides
        compiler = "the C++ compiler"
    except Exception as error:  # InvalidCxxCompiler
        return f"no C++ compiler was found ({_first_line(error)})"
    x = torch.linspace(-3, 3, 16, requires_grad=True)
    try:
        compiled = torch.compile(_probe, dynamic=False, options={"cpp_wrapper": True})
        compiled(x).sum().backward()
    except Exception as error:  # a compiler that cannot build torch's code, missing headers, ...
        torch._dynamo.reset()
        return f"a test compile with {compiler} failed ({_first_line(error)})"
    eager_x = x.detach().requires_grad_()
    expected = torch.autograd.grad(_probe(eager_x).sum(), eager_x)[0]
    if not torch.allclose(x.grad, expected, rtol=1e-4, atol=1e-5):
        return f"a test compile with {compiler} gave wrong gradients"
    return None


def _first_line(error: BaseException) -> str:
    """The root cause's type and first line (dynamo wraps it in BackendCompilerFailed)."""
    while (inner := getattr(error, "inner_exception", None) or error.__cause__) is not None:
        error = inner
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    return f"{type(error).__name__}: {lines[0][:160]}" if lines else type(error).__name__


# -----------------------------------------------------------------------------------------------
# int8 layers: each float layer becomes one dynamically quantized int8 GEMM.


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
    bound by reading its 1-2M weights.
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


class _InferenceOnly(nn.Module):
    """A module of an int8 copy: it refuses to train and to be saved (its int8 weights are not
    the fp32 ones a checkpoint holds), saying what to do instead."""

    def train(self, mode: bool = True):
        if mode:
            raise ValueError("an int8 inference copy (to_int8()) cannot train; train the fp32 "
                             "policy")
        return super().train(False)

    def state_dict(self, *args, **kwargs):
        raise ValueError("this is an int8 inference copy (to_int8()); save the fp32 policy it "
                         "was made from")


class TracedPerShape(_InferenceOnly):
    """``module(*tensors)`` run through TorchScript, one frozen trace per input shape and dtype.

    A trace replays the graph without eager Python's per-op cost, which is a large share of
    a small int8 network's time at batch 1. (torch.compile breaks its graph at every quantized
    op, which made it slower.) The module's Python-side checks run once per shape, while it is
    traced.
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
    """Stands in for a residual block's ``cond_encoder``: with FiLM precomputed, the condition
    the UNet hands every block is all blocks' FiLM vectors side by side; this is its slice."""

    def __init__(self, start: int, width: int):
        super().__init__()
        self.start, self.width = start, width

    def forward(self, films: torch.Tensor) -> torch.Tensor:
        """``(B, F) -> (B, 2 C)``: this block's scales and shifts."""
        return films[:, self.start : self.start + self.width]


class _Denoise(nn.Module):
    """``ConditionalUnet1D.denoise`` as a module, to trace: ``(B, T, A), (B, F) -> (B, T, A)``."""

    def __init__(self, unet: ConditionalUnet1D):
        super().__init__()
        self.unet = unet

    def forward(self, sample: torch.Tensor, films: torch.Tensor) -> torch.Tensor:
        return self.unet.denoise(sample, films)


class Int8UNet(_InferenceOnly):
    """A ``ConditionalUnet1D`` for CPU inference: int8 convolutions, FiLM precomputed, traced.

    Each residual block's FiLM layer computes ``W [mish(step embedding); mish(global_cond)] + b``
    (its ``cond_encoder``, through the UNet's documented seam). Mish acts elementwise, so the
    product splits: the step's share is computed in fp32 once per distinct step and kept, the
    observation's share once per condition tensor (once per action chunk in ``predict_action``,
    which passes the same tensor to every denoising step; do not modify it in place between
    calls). The UNet then only reads slices of their sum: its FiLM GEMVs and the step MLP leave
    the hot loop. The rest runs as :func:`quantize_int8` makes it, replayed by
    :class:`TracedPerShape`. Same contract as the UNet: ``(B, T, A), step, (B, G) -> (B, T, A)``.

    ``whole_steps``: the policy's objective samples on whole steps in ``[0, num_train_timesteps)``
    (DDPM/DDIM); any other step is refused. Flow policies step through continuous times.
    """

    def __init__(self, unet: ConditionalUnet1D, num_train_timesteps: int, whole_steps: bool):
        super().__init__()
        self.global_cond_dim = unet.global_cond_dim
        self.num_train_timesteps, self.whole_steps = num_train_timesteps, whole_steps
        step_dim = unet.diffusion_step_embed_dim
        step_weights, step_biases, obs_weights, start = [], [], [], 0
        with torch.no_grad():
            for block in [m for m in unet.modules() if isinstance(m, ConditionalResidualBlock1D)]:
                linear = block.film_layer()  # Linear(step_dim + G, 2 C) after a Mish
                step_weights.append(linear.weight[:, :step_dim].clone())  # (2 C, step_dim)
                step_biases.append(linear.bias.clone())  # (2 C,)
                obs_weights.append(linear.weight[:, step_dim:].clone())  # (2 C, G)
                block.cond_encoder = _FiLMSlice(start, linear.out_features)
                start += linear.out_features
        self.register_buffer("step_weight", torch.cat(step_weights))  # (F, step_dim)
        self.register_buffer("step_bias", torch.cat(step_biases))  # (F,)
        self.obs_films = _int8_linear(torch.cat(obs_weights), None)  # (B, G) -> (B, F)
        for part in (unet.down_modules, unet.mid_modules, unet.up_modules, unet.final_conv):
            quantize_int8(part)  # the step MLP stays fp32: it runs once per distinct step
        self.unet = use_fast_mish(unet)
        self.body = TracedPerShape(_Denoise(unet))
        self._step_films: dict[float, torch.Tensor] = {}
        self._cond, self._cond_films = None, None

    def _steps_films(self, timestep, batch: int, device: torch.device) -> torch.Tensor:
        """The step's share of every FiLM layer, ``(B, F)`` (or ``(1, F)`` for one step)."""
        k = torch.as_tensor(timestep, device=device)
        if self.whole_steps:
            if k.is_floating_point() and not torch.equal(k, k.round()):
                raise ValueError(f"int8 UNet: timesteps must be whole numbers, got "
                                 f"{k.flatten().tolist()}")
            low, high = int(k.min()), int(k.max())
            if low < 0 or high >= self.num_train_timesteps:
                raise ValueError(f"int8 UNet: timesteps must be in [0, {self.num_train_timesteps})"
                                 f", got {low}..{high}")
        if k.ndim == 0 or k.shape == (1,):  # one step for the batch: computed once, then kept
            key = float(k)
            if key not in self._step_films:
                self._step_films[key] = self._films_of(k.reshape(1), device)  # (1, F)
            return self._step_films[key]
        return self._films_of(k, device, batch)  # (B,) steps

    @torch.no_grad()
    def _films_of(self, k: torch.Tensor, device, batch: int | None = None) -> torch.Tensor:
        embedding = self.unet.step_embedding(k, batch or 1, device)  # (B, step_dim)
        return F.mish(embedding) @ self.step_weight.T + self.step_bias  # (B, F)

    def forward(self, sample: torch.Tensor, timestep, global_cond: torch.Tensor) -> torch.Tensor:
        """``(B, T, A), step, (B, G) -> (B, T, A)``, as ``ConditionalUnet1D``."""
        if global_cond is not self._cond:  # a new chunk: its observation's share, once
            self._cond, self._cond_films = global_cond, self.obs_films(F.mish(global_cond))
        films = self._steps_films(timestep, sample.shape[0], sample.device)  # (B|1, F)
        return self.body(sample, (films + self._cond_films).contiguous())  # (B, F)


# -----------------------------------------------------------------------------------------------
# The inference entry point: the same policy with its networks swapped.


def to_int8(policy: DiffusionPolicy) -> DiffusionPolicy:
    """An int8 copy of ``policy`` for CPU inference (the original is untouched): the same
    ``DiffusionPolicy`` built with other modules.

    Its noise network is an :class:`Int8UNet` (int8 GEMMs with per-channel weight scales, FiLM
    precomputed, replayed from a TorchScript trace per input shape); an image policy's encoder
    runs channels-last with its last ResNet stage in int8. Actions move by int8 rounding only
    (``tests/test_cpu_speed.py`` bounds it). The copy refuses to train or to be saved.
    """
    if policy.device.type != "cpu":
        raise ValueError(f"int8 inference runs on the CPU; this policy is on {policy.device}")
    if policy.config.network != "unet":
        raise ValueError(f"to_int8() speeds up the UNet; this policy's network is "
                         f"{policy.config.network!r}")
    if not int8_available():
        raise RuntimeError(
            f"torch {torch.__version__} lacks the fbgemm/x86 int8 kernels (dynamic "
            f"quantization; engines here: {torch.backends.quantized.supported_engines})"
        )
    cfg = policy.config
    unet = Int8UNet(copy.deepcopy(policy.noise_pred_net).requires_grad_(False).eval(),
                    cfg.num_train_timesteps, whole_steps=cfg.objective != "flow")
    encoder = None
    if policy.obs_encoder is not None:  # ResNet-18's last stage (3x3 maps at 96x96) as int8
        encoder = copy.deepcopy(policy.obs_encoder).requires_grad_(False).eval()
        encoder = TracedPerShape(quantize_int8(encoder.to(memory_format=torch.channels_last),
                                               min_conv2d_weights=2**20))
    int8 = DiffusionPolicy(cfg, policy.stats, noise_net=unet, obs_encoder=encoder,
                           noise_scheduler=policy.noise_scheduler)
    return int8.requires_grad_(False).eval()
