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
