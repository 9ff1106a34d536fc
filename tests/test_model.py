"""Shapes, config round trip, bad inputs, and overfitting a handful of samples."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch
import yaml

from vfe.losses import LossConfig, gaussian_class_loglik, vfe_loss, voxel_iou
from vfe.model import FACTORS, VFE, Encoder, VFEConfig, count_parameters

sys.path.insert(0, str(Path(__file__).parent))
from _synthetic import make_synthetic_dataset  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TINY = yaml.safe_load(open(REPO / "configs/vae/tiny.yaml"))["model"]


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # 2 OpenMP threads on a 2-core machine shared with other jobs can run 10x slower than 1
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _labels(n, cfg):
    return {f: torch.arange(n) % cfg.n_labels[f] for f in FACTORS}


def test_default_model_shapes_and_size():
    torch.manual_seed(0)
    cfg = VFEConfig(n_classes=10, n_instances=30, n_viewpoints=12, n_translations=5)
    model = VFE(cfg).eval()
    assert count_parameters(model) < 3_000_000
    out = model(torch.zeros(2, 1, 32, 32, 32), _labels(2, cfg))
    for f, z in cfg.latent_sizes.items():
        assert out["mu"][f].shape == (2, z) and out["sigma"][f].shape == (2, z)
        assert (out["sigma"][f] > 0).all()
        assert out["prior_mu"][f].shape == (2, z)
        assert model.prior_means(f).shape == (cfg.n_labels[f], z)
    assert out["z"].shape == (2, cfg.z_dim)
    assert out["logits"].shape == (2, 1, 32, 32, 32)
    assert model.class_log_likelihood(out["mu"]["class"]).shape == (2, 10)
    assert torch.equal(out["z"], torch.cat([out["mu"][f] for f in FACTORS], 1))  # eval: z = μ


def test_training_mode_samples_z():
    torch.manual_seed(0)
    model = VFE(VFEConfig(**TINY)).train()
    out = model(torch.zeros(3, 1, 32, 32, 32))
    mu = torch.cat([out["mu"][f] for f in FACTORS], 1)
    assert not torch.equal(out["z"], mu)


def test_config_round_trip_and_errors():
    cfg = VFEConfig(**TINY, n_instances=7)
    assert VFEConfig.from_dict(cfg.to_dict()) == cfg
    yaml.safe_dump(cfg.to_dict())  # plain types
    with pytest.raises(ValueError, match="unknown VFEConfig keys.*z_clas"):
        VFEConfig.from_dict({"z_clas": 3})
    with pytest.raises(ValueError, match="9 entries"):
        VFEConfig(enc_channels=(4, 4))
    with pytest.raises(ValueError, match="divisible"):
        VFEConfig(grid=24)
    with pytest.raises(ValueError, match="positive int"):
        VFEConfig(n_classes=0)


def test_prior_lookup_equals_one_hot_product():
    torch.manual_seed(0)
    model = VFE(VFEConfig(**TINY, n_instances=9))
    net = model.priors.nets["instance"]
    labels = torch.tensor([0, 4, 8, 4])
    one_hot = torch.nn.functional.one_hot(labels, 9).float()
    ref = net.fc2(torch.nn.functional.elu(net.fc1(one_hot)))
    assert torch.allclose(model.priors("instance", labels), ref, atol=1e-6)
    assert torch.allclose(model.prior_means("instance")[labels], ref, atol=1e-6)
    with pytest.raises(ValueError, match=r"labels must lie in \[0, 9\)"):
        model.priors("instance", torch.tensor([9]))
    mu = torch.randn(4, model.cfg.z_class)
    assert torch.allclose(model.class_log_likelihood(mu), gaussian_class_loglik(mu, model.prior_means("class")))


def test_bad_input_shapes():
    model = VFE(VFEConfig(**TINY)).eval()
    with pytest.raises(ValueError, match=r"\(N, 1, 32, 32, 32\)"):
        model(torch.zeros(2, 1, 16, 16, 16))
    with pytest.raises(ValueError, match=r"\(N, 1, 32, 32, 32\)"):
        model(torch.zeros(2, 32, 32, 32))
    with pytest.raises(ValueError, match="latents of shape"):
        model.decoder(torch.zeros(2, 5))
    out = model(torch.zeros(1, 1, 32, 32, 32, dtype=torch.bool))  # bool input is converted
    assert out["logits"].dtype == torch.float32


def test_overfits_a_handful_of_samples():
    torch.manual_seed(0)
    ds = make_synthetic_dataset(n_classes=2, models_per_class=2, test_per_class=0, views=2, noisy=False)
    idx = ds.indices("train")[:6]
    x = torch.from_numpy(ds.single_views(idx)).unsqueeze(1).float()
    target = torch.from_numpy(ds.full_shapes(idx)).unsqueeze(1)
    labels = {k: torch.from_numpy(v) for k, v in ds.labels(idx).items()}
    cfg = VFEConfig(**{**TINY, "n_classes": 2, "n_instances": 4, "n_viewpoints": 2, "n_translations": 3})
    model = VFE(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    lcfg = LossConfig(delta={"class": 3.0, "instance": 2.0, "viewpoint": 2.0, "translation": 2.0})
    losses = []
    for _ in range(150):
        out = model(x, labels)
        tables = {f: model.prior_means(f) for f in FACTORS}
        t = vfe_loss(out, target, tables, lcfg)
        opt.zero_grad()
        t["loss"].backward()
        opt.step()
        losses.append(t["bce"].item())
    model.eval()
    with torch.no_grad():
        out = model(x)
    iou = voxel_iou(out["logits"], target).item()
    assert losses[-1] < 0.05 * losses[0], losses[::10]
    assert iou > 0.8, iou
    acc = (model.class_log_likelihood(out["mu"]["class"]).argmax(1) == labels["class"]).float().mean()
    assert acc.item() == 1.0


def _bench_encoder_module():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_encoder.py"
    spec = importlib.util.spec_from_file_location("bench_encoder", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


def test_bench_encoder_model_override(capsys):
    import json

    bench = _bench_encoder_module()
    small = "{enc_channels: [4, 8, 8, 8, 8, 16, 16, 16, 32], enc_hidden: 32}"
    assert bench.main(["--model", small, "--skip-train", "--repeats", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    cfg = VFEConfig(n_classes=10, n_instances=1000, n_viewpoints=12, n_translations=5,
                    enc_channels=(4, 8, 8, 8, 8, 16, 16, 16, 32), enc_hidden=32)
    assert out["params"]["encoder"] == count_parameters(VFE(cfg).encoder)
    assert "enc_channels" in out["source"]
    assert set(out["encodings_per_s"]) >= {"fp32_b1", "fp32_b8", "fp32_b64"}


def test_bench_encoder_layers_and_reference(capsys):
    """--layers times every conv layer (the last one also as the plain transposed conv), and
    --reference-convt reports both training steps and their ratio: on a tiny model, one batch of 2."""
    import json

    bench = _bench_encoder_module()
    tiny = "{grid: 16, enc_strides: [2, 1, 1, 1, 2, 1, 1, 2, 1], dec_strides: [2, 1, 1, 1, 2, 1, 1, 1, 2]}"
    assert bench.main(["--model", tiny, "--repeats", "1", "--train-batch", "2", "--layers",
                       "--reference-convt"]) == 0
    out = json.loads(capsys.readouterr().out)
    layers = out["layers_fp32"]
    assert len(layers) == 9 + 9 + 1  # every conv, and the sub-pixel layer a second time as ConvTranspose3d
    assert layers[-1]["type"].startswith("ConvTranspose3d") and layers[-2]["type"] == "SubpixelConvTranspose3d"
    assert layers[-1]["out"] == [1, 16, 16, 16] and all(r["fwd_ms"] > 0 for r in layers)
    t = out["train_samples_per_s"]
    assert t["fp32_b2_speedup"] == pytest.approx(t["fp32_b2"] / t["fp32_b2_reference_convt"], rel=0.01)


@pytest.mark.parametrize("bad, match", [("[1, 2]", "dict"), ("{enc_width: 3}", "unknown VFEConfig keys"),
                                        ("{enc_channels: [8, 16]}", "9 entries")])
def test_bench_encoder_model_override_errors(bad, match, capsys):
    bench = _bench_encoder_module()
    with pytest.raises(SystemExit):
        bench.main(["--model", bad, "--skip-train"])
    assert match in capsys.readouterr().err


def test_detach_stops_the_decoders_gradient_into_those_encoder_heads():
    """``detach=("class",)`` (``loss.rc_detach``): the same logits, but a loss on them sends no
    gradient into the class rows of the encoder's output layer, while the other factors' rows get it."""
    torch.manual_seed(0)
    model = VFE(VFEConfig(**TINY)).train()
    g = model.cfg.grid
    x = (torch.rand(4, 1, g, g, g) > 0.7).float()
    zc, zi, z = model.cfg.latent_sizes["class"], model.cfg.latent_sizes["instance"], model.cfg.z_dim
    grads = {}
    for detach in ((), ("class",)):
        model.zero_grad()
        torch.manual_seed(1)
        out = model(x, detach=detach)
        out["logits"].sigmoid().sum().backward()
        grads[detach] = model.encoder.out.weight.grad.clone()
        grads[(detach, "logits")] = out["logits"].detach()
    assert torch.equal(grads[((), "logits")], grads[(("class",), "logits")])
    rows_c = list(range(zc)) + list(range(z, z + zc))          # μ^c and σ^c rows
    rows_i = list(range(zc, zc + zi)) + list(range(z + zc, z + zc + zi))
    assert grads[()][rows_c].abs().sum() > 0
    assert torch.count_nonzero(grads[("class",)][rows_c]) == 0
    assert grads[("class",)][rows_i].abs().sum() > 0
    with pytest.raises(ValueError, match="unknown factors"):
        model(x, detach=("colour",))


def test_decode_subset_gives_those_samples_logits():
    """``decode=idx``: the decoder runs on z[idx] only, and its logits are the full batch's rows idx."""
    torch.manual_seed(0)
    model = VFE(VFEConfig(**TINY)).eval()
    g = model.cfg.grid
    x = (torch.rand(6, 1, g, g, g) > 0.7).float()
    idx = torch.tensor([4, 1])
    full, sub = model(x), model(x, decode=idx)
    assert sub["logits"].shape == (2, 1, g, g, g)
    assert torch.allclose(sub["logits"], full["logits"][idx], atol=1e-6)
    assert sub["mu"]["class"].shape[0] == 6  # every sample is still encoded


def test_rc_fraction_decodes_a_random_subset_and_keeps_every_kl():
    """``loss.rc_fraction`` 0.25 on a batch of 8: L^rc is the paper's per-sample mean over 2 samples
    drawn by torch's RNG (so --resume repeats them), the KL terms are over all 8, gradients reach the
    decoder; in eval mode (no training step) the whole batch is decoded."""
    from vfe.losses import reconstruction_loss
    from vfe.train import TrainModule

    torch.manual_seed(0)
    model = VFE(VFEConfig(**TINY)).train()
    g, n = model.cfg.grid, 8
    x = (torch.rand(n, 1, g, g, g) > 0.7).float()
    target = torch.rand(n, 1, g, g, g) > 0.8
    labels = {f: torch.randint(0, model.cfg.n_labels[f], (n,)) for f in FACTORS}
    seen = []
    hook = model.decoder.register_forward_hook(lambda m, inp, out: seen.append(inp[0].shape[0]))
    net = TrainModule(model, LossConfig(rc_fraction=0.25))
    torch.manual_seed(5)
    terms = net(x, target, labels)
    assert seen == [2]
    torch.manual_seed(5)  # the same draws by hand: the subset, then the forward's noise
    idx = torch.randperm(n)[:2]
    out = model(x, decode=idx)
    assert torch.allclose(terms["rc"], reconstruction_loss(out["logits"], target[idx], LossConfig().recon_logit_clip))
    ref = TrainModule(model, LossConfig())
    torch.manual_seed(5)
    torch.randperm(n)  # keep the RNG stream aligned with the subsampled step
    full = ref(x, target, labels)
    for f in FACTORS:
        assert torch.allclose(terms[f"kl_{f}"], full[f"kl_{f}"])
    model.zero_grad()
    terms["loss"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.decoder.parameters())
    model.eval()
    net(x, target, labels)
    assert seen[-1] == n
    model.train()  # ⌈0.25 · 4⌉ = 1 would leave the decoder's BatchNorm one sample: 2 are decoded
    net(x[:4], target[:4], {f: v[:4] for f, v in labels.items()})
    assert seen[-1] == 2
    hook.remove()


@pytest.mark.parametrize("c_in, c_out, size, bias, channels_last", [
    (8, 1, (5, 6, 7), True, False), (8, 1, (4, 4, 4), True, True), (3, 2, (1, 2, 3), False, False)])
def test_subpixel_transposed_conv_is_the_transposed_conv(c_in, c_out, size, bias, channels_last):
    """The decoder's fast last layer gives ConvTranspose3d(4, 2, 1)'s output and gradients (float64)."""
    from vfe.model import SubpixelConvTranspose3d

    torch.manual_seed(0)
    fast = SubpixelConvTranspose3d(c_in, c_out, bias=bias).double()
    ref = torch.nn.ConvTranspose3d(c_in, c_out, 4, stride=2, padding=1, bias=bias).double()
    ref.load_state_dict(fast.state_dict())  # the same parameters, by name
    x = torch.randn(2, c_in, *size, dtype=torch.float64)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last_3d)
    x.requires_grad_()
    y_fast, y_ref = fast(x), ref(x)
    assert y_fast.shape == y_ref.shape == (2, c_out, *(2 * s for s in size))
    torch.testing.assert_close(y_fast, y_ref, rtol=1e-10, atol=1e-10)
    g = torch.randn_like(y_ref)
    grads = [torch.autograd.grad(y, [x, *m.parameters()], g) for y, m in ((y_fast, fast), (y_ref, ref))]
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


def test_subpixel_transposed_conv_in_fp32_channels_last():
    """Training's case: fp32, channels_last_3d input and weights, where oneDNN returns a channels_last
    convolution output (float64 above always comes back contiguous), so the strided view reads
    non-contiguous strides."""
    from vfe.model import SubpixelConvTranspose3d

    torch.manual_seed(1)
    fast = SubpixelConvTranspose3d(8, 1).to(memory_format=torch.channels_last_3d)
    ref = torch.nn.ConvTranspose3d(8, 1, 4, stride=2, padding=1).to(memory_format=torch.channels_last_3d)
    ref.load_state_dict(fast.state_dict())
    x = torch.randn(3, 8, 6, 5, 4).contiguous(memory_format=torch.channels_last_3d).requires_grad_()
    y_fast, y_ref = fast(x), ref(x)
    torch.testing.assert_close(y_fast, y_ref, rtol=1e-5, atol=1e-5)
    g = torch.randn_like(y_ref)
    for a, b in zip(torch.autograd.grad(y_fast, [x, *fast.parameters()], g),
                    torch.autograd.grad(y_ref, [x, *ref.parameters()], g)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="expects"):
        fast(torch.randn(8, 4, 4, 4))


def test_decoder_last_layer_is_subpixel_and_bundled_weights_load():
    from vfe.api import resolve_checkpoint
    from vfe.checkpoint import load_model
    from vfe.model import SubpixelConvTranspose3d

    assert isinstance(VFE(VFEConfig()).decoder.convs[-1], SubpixelConvTranspose3d)
    # saved before the layer existed: the state-dict keys are the same
    model, _ = load_model(resolve_checkpoint("procedural"))
    last = model.decoder.convs[-1]
    ref = torch.nn.ConvTranspose3d(last.in_channels, last.out_channels, 4, stride=2, padding=1)
    ref.load_state_dict(last.state_dict())
    x = torch.randn(2, last.in_channels, 16, 16, 16)
    with torch.no_grad():
        torch.testing.assert_close(last(x), ref(x), rtol=1e-5, atol=1e-5)


def test_occlusion_channel_marks_what_lies_behind_the_surface():
    from vfe.model import occlusion_channel

    g = torch.zeros(2, 1, 32, 32, 32)
    g[0, 0, 10, 5, 20] = 1                        # one voxel
    flat = occlusion_channel(g, 0.0)
    # horizontal rays: the voxel and everything behind it (larger x) in its row, nothing in front
    assert flat[0, 0, 10:, 5, 20].eq(1).all() and flat[0, 0, :10, 5, 20].eq(0).all()
    assert flat[0].sum() == 22 and flat[1].sum() == 0
    tilted = occlusion_channel(g, 15.0)
    assert tilted[0].sum() == 22
    xs, zs = torch.nonzero(tilted[0, 0, :, 5, :], as_tuple=True)
    assert xs.min() == 10 and zs.max() == 20 and zs.min() < 20        # the ray descends away from the camera
    assert torch.all(zs[1:] <= zs[:-1])
    # a wall at x = 4, z < 24, hides the voxels behind it whose descending ray crossed x = 4 below z = 24:
    # (x, z) with z + shift(x) − shift(4) < 24, shift(x) = round(tan 15° · x); the rays above pass over it
    w = torch.zeros(1, 1, 32, 32, 32)
    w[0, 0, 4, :, :24] = 1
    occ = occlusion_channel(w, 15.0)
    shift = [round(math.tan(math.radians(15.0)) * x) for x in range(32)]
    want = torch.tensor([[float(x >= 4 and z + shift[x] - shift[4] < 24) for z in range(32)] for x in range(32)])
    assert torch.equal(occ[0, 0, :, 7, :], want) and torch.equal(occ[0, 0, :, 0, :], want)
    assert set(occ.unique().tolist()) <= {0.0, 1.0}
    with pytest.raises(ValueError, match="expects"):
        occlusion_channel(torch.zeros(2, 32, 32, 32), 15.0)


def test_encoder_with_an_occlusion_channel():
    cfg = VFEConfig(occlusion_elevation_deg=15.0)
    assert VFEConfig.from_dict(cfg.to_dict()) == cfg
    assert VFEConfig().occlusion_elevation_deg is None  # bundled checkpoints: the occupancy grid alone
    torch.manual_seed(0)
    enc = Encoder(cfg).eval()
    assert enc.convs[0].in_channels == 2 and Encoder(VFEConfig()).convs[0].in_channels == 1
    x = (torch.rand(3, 1, 32, 32, 32) > 0.9).float()
    out = enc(x)
    assert out["mu"]["class"].shape == (3, cfg.z_class) and torch.isfinite(out["mu"]["class"]).all()
    for bad in (-1.0, 60.0, float("nan"), True, "15"):
        with pytest.raises(ValueError, match="occlusion_elevation_deg"):
            VFEConfig(occlusion_elevation_deg=bad)
