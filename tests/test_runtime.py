"""vfe.runtime: bf16 'auto' only on CPUs whose flags say native bf16 (amx_bf16 / avx512_bf16), and the
per-layer check that runs in fp32 the convolutions whose bf16 kernels a CPU gets wrong."""

from __future__ import annotations

import pytest

from vfe import runtime

# abridged /proc/cpuinfo of the three CPU kinds this project has run on
AMX = "processor\t: 0\nmodel name\t: Intel Xeon\nflags\t\t: fpu avx2 avx512f avx512_bf16 amx_bf16 amx_tile\n"
AVX512_NO_BF16 = "processor\t: 0\nmodel name\t: Intel Xeon\nflags\t\t: fpu avx2 avx512f avx512bw avx512_vnni\n"
AMD = "processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu avx2 fma sha_ni\n"
# the fourth kind (session 26): native avx512_bf16, whose oneDNN bf16 weight gradients are wrong at 1-2³ outputs
AMD_BF16 = "processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu avx2 avx512f avx512_bf16 avx_vnni\n"


@pytest.mark.parametrize("text, native", [(AMX, True), (AVX512_NO_BF16, False), (AMD, False), (AMD_BF16, True),
                                          ("", False)])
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


def _tiny_vfe():
    import torch

    from vfe.model import VFE, VFEConfig
    from vfe.train import load_config

    torch.manual_seed(0)
    cfg = load_config(runtime.Path(__file__).resolve().parents[1] / "configs/vae/tiny.yaml", [])
    return VFE(VFEConfig.from_dict(cfg["model"]))


def test_guard_runs_flagged_layers_in_fp32_and_changes_no_state(monkeypatch):
    """CPU-independent: a layer the probe flags computes in fp32 under bf16 autocast, the others stay
    bf16; the check leaves the RNG, the BatchNorm statistics, the train/eval modes and the state_dict
    keys as they were."""
    import torch

    model = _tiny_vfe().train()
    x = (torch.rand(4, 1, 32, 32, 32, generator=torch.Generator().manual_seed(3)) < 0.1).float()
    seen = {}

    def fake_error(module, shape, channels_last=False):
        seen[id(module)] = tuple(shape)
        return float("inf") if tuple(shape)[-1] == 2 else 0.001  # "wrong" at 2³ inputs only

    monkeypatch.setattr(runtime, "bf16_grad_error", fake_error)
    keys = list(model.state_dict())
    stats = {k: v.clone() for k, v in model.state_dict().items() if "running" in k}
    rng = torch.get_rng_state()
    bad = runtime.guard_bf16_convs(model, lambda: model(x))
    assert torch.equal(torch.get_rng_state(), rng)
    assert all(torch.equal(model.state_dict()[k], v) for k, v in stats.items())
    assert all(m.training for m in model.modules()) and list(model.state_dict()) == keys
    convs = dict(model.named_modules())
    assert bad and all(seen[id(convs[n])][-1] == 2 for n in bad)
    assert len(seen) == sum(isinstance(m, torch.nn.modules.conv._ConvNd) for m in model.modules())
    flagged, kept = convs[bad[0]], convs["encoder.convs.0"]
    dtypes = {}

    def record(key):
        def hook(mod, args, out):  # None: the output passes unchanged
            dtypes.setdefault(key, out.dtype)
        return hook

    hooks = [m.register_forward_hook(record(k)) for k, m in (("flagged", flagged), ("kept", kept))]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        model(x)
    for h in hooks:
        h.remove()
    assert dtypes == {"flagged": torch.float32, "kept": torch.bfloat16}
    assert runtime.guard_bf16_convs(model, lambda: model(x)) == bad  # a second check patches nothing twice
    assert flagged.forward.func is runtime._fp32_forward


@pytest.mark.skipif(not runtime.bf16_supported(), reason="this CPU has no native bf16 (fp32 is used)")
def test_guarded_bf16_gradients_match_fp32():
    """On a CPU with native bf16: after the check, every parameter's bf16 gradient is within a few % of
    fp32. (On the session-26 AMD EPYC, unchecked, the last encoder layer's was inf.)"""
    import torch

    model = _tiny_vfe().train().to(memory_format=torch.channels_last_3d)
    x = (torch.rand(8, 1, 32, 32, 32, generator=torch.Generator().manual_seed(3)) < 0.1).float()
    x = x.contiguous(memory_format=torch.channels_last_3d)

    def grads(bf16):
        model.zero_grad(set_to_none=True)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(1)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                out = model(x)
            loss = out["logits"].float().pow(2).mean() + sum(out["mu"][f].float().pow(2).sum() for f in out["mu"])
            loss.backward()
        return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}

    runtime.guard_bf16_convs(model, lambda: model(x), channels_last=True)
    ref, got = grads(False), grads(True)
    errs = {n: runtime._rel_err(got[n], ref[n]) for n in ref}
    worst = max(errs, key=errs.get)
    assert errs[worst] < 0.15, f"{worst}: bf16 gradient off fp32 by {errs[worst]:.3g}"


def test_bf16_probe_measures_a_layer_without_changing_it():
    import torch

    conv = torch.nn.Conv3d(2, 3, 3, padding=1)
    before = {k: v.clone() for k, v in conv.state_dict().items()}
    err = runtime.bf16_grad_error(conv, (2, 2, 4, 4, 4))
    assert err >= 0.0 and all(torch.equal(conv.state_dict()[k], v) for k, v in before.items())
    if runtime.bf16_supported():
        assert err < 1.0  # a 4³ layer: bf16's usual ~0.003 on every CPU kind seen so far


def test_bf16_probe_is_cached_per_thread_count(monkeypatch):
    """One probe per layer, shape, layout and torch thread count: oneDNN may run another kernel at
    another thread count, so a result measured at one is not reused at the other."""
    import torch

    calls = []
    monkeypatch.setattr(runtime, "_BF16_PROBES", {})
    monkeypatch.setattr(runtime, "_probe_bf16_grads", lambda b, shape, cl: calls.append(shape) or 0.001)
    conv = torch.nn.Conv3d(2, 3, 3, padding=1)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        runtime.bf16_grad_error(conv, (2, 2, 4, 4, 4))
        runtime.bf16_grad_error(conv, (2, 2, 4, 4, 4))
        assert len(calls) == 1
        torch.set_num_threads(2)
        runtime.bf16_grad_error(conv, (2, 2, 4, 4, 4))
        assert len(calls) == 2
    finally:
        torch.set_num_threads(threads)
