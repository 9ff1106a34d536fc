"""vfe.runtime: bf16 'auto' only on CPUs whose flags say native bf16 (amx_bf16 / avx512_bf16)."""

from __future__ import annotations

import pytest

from vfe import runtime

# abridged /proc/cpuinfo of the three CPU kinds this project has run on
AMX = "processor\t: 0\nmodel name\t: Intel Xeon\nflags\t\t: fpu avx2 avx512f avx512_bf16 amx_bf16 amx_tile\n"
AVX512_NO_BF16 = "processor\t: 0\nmodel name\t: Intel Xeon\nflags\t\t: fpu avx2 avx512f avx512bw avx512_vnni\n"
AMD = "processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu avx2 fma sha_ni\n"


@pytest.mark.parametrize("text, native", [(AMX, True), (AVX512_NO_BF16, False), (AMD, False), ("", False)])
def test_native_bf16_reads_the_cpu_flags(tmp_path, text, native):
    info = tmp_path / "cpuinfo"
    info.write_text(text)
    assert runtime.native_bf16(runtime.cpu_flags(info)) is native


def test_unreadable_cpuinfo_means_no_bf16(tmp_path):
    assert runtime.cpu_flags(tmp_path / "missing") == frozenset()
    assert runtime.cpu_model(tmp_path / "missing")  # falls back to platform.processor() or "unknown"
    info = tmp_path / "cpuinfo"
    info.write_text(AMD)
    assert runtime.cpu_model(info) == "AMD EPYC"


def test_auto_never_picks_emulated_bf16(monkeypatch):
    runtime.bf16_supported.cache_clear()
    try:
        # an AVX-512 CPU without bf16 instructions: oneDNN may say yes, "auto" must say no
        monkeypatch.setattr(runtime, "native_bf16", lambda flags=None: False)
        assert runtime.bf16_supported() is False
        runtime.bf16_supported.cache_clear()
        monkeypatch.setattr(runtime, "native_bf16", lambda flags=None: True)
        monkeypatch.setenv("VFE_FORCE_FP32", "1")
        assert runtime.bf16_supported() is False
    finally:
        runtime.bf16_supported.cache_clear()


def test_resolve_bool():
    assert runtime.resolve_bool("auto", True, "x") is True
    assert runtime.resolve_bool(None, False, "x") is False
    assert runtime.resolve_bool(False, True, "x") is False
    with pytest.raises(ValueError, match="train.bf16 must be true, false or 'auto'"):
        runtime.resolve_bool("yes", True, "train.bf16")
