"""Runtime probing: which arithmetic this CPU runs natively, and the choice "auto" makes from it.

bf16 autocast is only worth it (and only safe) where the hardware has bf16 instructions: AMX
(``amx_bf16``) or AVX-512 BF16 (``avx512_bf16``). oneDNN also *reports* bf16 support on AVX-512 CPUs
without them and then emulates it; there, the emulated kernels were both slower and numerically
different from run to run, and tiny trainings reached NaN. So "auto" reads the CPU's own feature
flags (``/proc/cpuinfo`` on Linux) and never picks bf16 on an emulating CPU; an explicit request
for bf16 on such a CPU falls back to fp32 with a warning.

``VFE_FORCE_FP32=1`` in the environment makes "auto" pick fp32 whatever the CPU (tests, comparisons).
"""

from __future__ import annotations

import functools
import os
import platform
from pathlib import Path

NATIVE_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


def cpu_flags(cpuinfo: str | os.PathLike = "/proc/cpuinfo") -> frozenset[str]:
    """The CPU feature flags of the first processor listed in ``cpuinfo`` (empty where unreadable)."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            return frozenset(value.split())
    return frozenset()


def cpu_model(cpuinfo: str | os.PathLike = "/proc/cpuinfo") -> str:
    """The CPU's model name (``platform.processor()`` where ``cpuinfo`` is unreadable)."""
    try:
        for line in Path(cpuinfo).read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                return value.strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def native_bf16(flags: frozenset[str] | None = None) -> bool:
    """Whether the CPU executes bf16 natively (AMX or AVX-512 BF16 in its feature flags)."""
    flags = cpu_flags() if flags is None else flags
    return any(f in flags for f in NATIVE_BF16_FLAGS)


@functools.lru_cache(maxsize=1)
def bf16_supported() -> bool:
    """Whether "auto" should use bf16 autocast on this CPU: native bf16 hardware, oneDNN bf16 kernels
    present, a bf16 Conv3d forward/backward that runs, and ``VFE_FORCE_FP32`` unset."""
    if os.environ.get("VFE_FORCE_FP32", "").strip() not in ("", "0"):
        return False
    if not native_bf16():
        return False
    try:
        import torch
        from torch import nn

        if not torch.ops.mkldnn._is_mkldnn_bf16_supported():
            return False
        with torch.random.fork_rng(devices=[]):  # the probe's weight init must not move the seeded RNG
            conv = nn.Conv3d(1, 2, 3, padding=1)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                y = conv(torch.zeros(1, 1, 4, 4, 4))
            y.float().sum().backward()
        return True
    except Exception:
        return False


def resolve_bool(value, auto: bool, name: str) -> bool:
    """A config switch that is true / false / "auto" (or None = auto) -> bool; other values refused."""
    if value == "auto" or value is None:
        return auto
    if isinstance(value, bool):
        return value
    raise ValueError(f"{name} must be true, false or 'auto', got {value!r}")


def resolve_device(value: str | None, local_rank: int = 0):
    """``train.device`` -> a ``torch.device``: "cpu"; "cuda" (``cuda:LOCAL_RANK`` under torchrun),
    refused with a ValueError when this torch sees no CUDA device; "auto": cuda where available."""
    import torch

    value = "cpu" if value is None else str(value)
    if value not in ("cpu", "cuda", "auto"):
        raise ValueError(f"train.device must be 'cpu', 'cuda' or 'auto', got {value!r}")
    if value == "auto":
        value = "cuda" if torch.cuda.is_available() else "cpu"
    if value == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        build = "a CPU-only build" if torch.version.cuda is None else f"built for CUDA {torch.version.cuda}"
        raise ValueError(f"train.device=cuda, but torch {torch.__version__} ({build}) sees no CUDA device; "
                         f"use train.device=cpu or auto")
    n = torch.cuda.device_count()
    if local_rank >= n:
        raise ValueError(f"train.device=cuda: local rank {local_rank} has no GPU ({n} visible)")
    return torch.device("cuda", local_rank)


def bf16_supported_on(device) -> bool:
    """bf16 autocast for "auto" on ``device``: :func:`bf16_supported` on CPU, the GPU's own bf16
    support on CUDA (``torch.cuda.is_bf16_supported``: Ampere and newer)."""
    import torch

    if getattr(device, "type", str(device)) == "cuda":
        return os.environ.get("VFE_FORCE_FP32", "").strip() in ("", "0") and torch.cuda.is_bf16_supported()
    return bf16_supported()


# ---------------------------------------------------------------------------------------------------
# Layers whose bf16 gradients this CPU computes wrongly
#
# On a 2-core AMD EPYC with avx512_bf16 (Zen 4 class; session 26), oneDNN's bf16 weight-gradient kernels
# of Conv3d / ConvTranspose3d returned wrong values (relative error ~1, or inf / NaN) for layers whose
# output is 1³ or 2³ voxels, while the same layers' forward and input gradients were right (relative
# error ~0.003, bf16's usual). The bundled networks end their encoders at 2³, so every bf16 training step
# there had a corrupt gradient in the layers at those sizes (in the bundled configuration one, the last
# encoder convolution `encoder.convs.23`), and the tests' tiny trainings reached NaN. Native bf16 flags
# therefore do not make every bf16 kernel right: a training run under bf16 checks each of its convolutions
# once, on the shape it really sees, against fp32, and runs the few that fail in fp32 (they are the
# smallest layers: a negligible share of a step's FLOPs).
# ---------------------------------------------------------------------------------------------------

#: a layer's bf16 output / weight gradient / input gradient may differ from fp32 by this relative L2
#: error at most (bf16 with fp32 accumulation: ~0.003; the broken kernels: ~1, inf or NaN)
BF16_GRAD_RTOL = 0.05


def _rel_err(a, b) -> float:
    import torch

    den = float(torch.linalg.vector_norm(b.float()))
    num = float(torch.linalg.vector_norm(a.float() - b.float()))
    return num / den if den > 0 else (0.0 if num == 0 else float("inf"))


def _probe_bf16_grads(module_bytes: bytes, input_shape: tuple, channels_last: bool) -> float:
    """The largest relative error of a bf16-autocast forward / weight gradient / input gradient against
    fp32 for the pickled module ``module_bytes`` on a random input of ``input_shape``; inf where anything
    is not finite."""
    import io

    import torch

    with torch.random.fork_rng(devices=[]):  # the probe must not move the seeded RNG of a run
        torch.manual_seed(0)
        mod = torch.load(io.BytesIO(module_bytes), weights_only=False).float().train()
        x = torch.randn(input_shape)
        if channels_last and x.dim() == 5:
            mod = mod.to(memory_format=torch.channels_last_3d)
            x = x.contiguous(memory_format=torch.channels_last_3d)
        results = []
        for bf16 in (False, True):
            xin = x.clone().requires_grad_(True)
            mod.zero_grad(set_to_none=True)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                y = mod(xin)
            y = y.float()
            g = torch.randn(y.shape, generator=torch.Generator().manual_seed(1))
            (y * g).sum().backward()
            results.append([y.detach(), xin.grad] + [p.grad for p in mod.parameters() if p.grad is not None])
    errs = []
    for a, b in zip(results[1], results[0]):
        if not bool(torch.isfinite(a).all()):
            return float("inf")
        errs.append(_rel_err(a, b))
    return max(errs, default=0.0)


# (class, repr, input shape, layout, torch threads) -> error: kernels, not weights, decide, and oneDNN may
# pick another kernel for another thread count
_BF16_PROBES: dict[tuple, float] = {}


def bf16_grad_error(module, input_shape: tuple, channels_last: bool = False) -> float:
    """:func:`_probe_bf16_grads` for a live module (its weights are copied, not changed), once per
    process for each layer type, configuration, input shape, layout and torch thread count."""
    import io

    import torch

    shape = tuple(int(s) for s in input_shape)
    key = (f"{type(module).__module__}.{type(module).__qualname__}", repr(module), shape, bool(channels_last),
           torch.get_num_threads())
    if key not in _BF16_PROBES:
        buf = io.BytesIO()
        torch.save(module, buf)
        _BF16_PROBES[key] = _probe_bf16_grads(buf.getvalue(), shape, bool(channels_last))
    return _BF16_PROBES[key]


def _fp32_forward(forward, *args, **kwargs):
    import torch

    try:
        on = torch.is_autocast_enabled("cpu")
    except TypeError:  # torch < 2.4 takes no device argument
        on = torch.is_autocast_cpu_enabled()
    if not on:
        return forward(*args, **kwargs)
    with torch.autocast("cpu", enabled=False):
        args = tuple(a.float() if isinstance(a, torch.Tensor) and a.is_floating_point() else a for a in args)
        return forward(*args, **kwargs)


def run_in_fp32(module) -> None:
    """Make ``module`` compute in fp32 under CPU bf16 autocast (its input cast up, autocast off inside).
    Only the instance's ``forward`` changes: its parameters and ``state_dict`` are untouched."""
    if getattr(module, "_vfe_fp32", False):
        return
    module.forward = functools.partial(_fp32_forward, module.forward)
    module._vfe_fp32 = True


def guard_bf16_convs(model, forward, channels_last: bool = False, rtol: float = BF16_GRAD_RTOL) -> list[str]:
    """Check every convolution of ``model`` under bf16 autocast on the input shape it sees in
    ``forward()`` (a callable running one forward pass of ``model``; run here once without gradients,
    in eval mode and with the RNG restored, so that it changes no state), and make those whose bf16
    output or gradients differ from fp32 by more than ``rtol`` (or are not finite) run in fp32
    (:func:`run_in_fp32`). Returns their names (empty on a CPU whose kernels are right)."""
    import torch
    from torch import nn

    convs = {name: m for name, m in model.named_modules() if isinstance(m, nn.modules.conv._ConvNd)}
    shapes: dict[str, tuple] = {}

    def record(name):
        def hook(mod, args):  # returns None: the inputs pass unchanged
            shapes.setdefault(name, tuple(args[0].shape))
        return hook

    hooks = [m.register_forward_pre_hook(record(name)) for name, m in convs.items()]
    modes = {m: m.training for m in model.modules()}
    try:
        model.eval()
        with torch.random.fork_rng(devices=[]), torch.no_grad():
            forward()
    finally:
        for h in hooks:
            h.remove()
        for m, mode in modes.items():
            m.training = mode
    # a layer made fp32 by an earlier check stays so (probing it again would measure its fp32 path)
    bad = [name for name, m in convs.items() if name in shapes
           and (getattr(m, "_vfe_fp32", False) or not bf16_grad_error(m, shapes[name], channels_last) <= rtol)]
    for name in bad:
        run_in_fp32(convs[name])
    return bad
