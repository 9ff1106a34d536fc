"""vfe.priors: refitting the class prior means with the encoder fixed, and writing them into the model."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch
from _synthetic import make_synthetic_dataset

from vfe.losses import prior_separation_loss, prior_spread_loss
from vfe.model import VFE, VFEConfig
from vfe.priors import fit_prior_means, refit_class_priors, set_prior_means

REPO = Path(__file__).resolve().parents[1]


def _tiny_model():
    torch.manual_seed(0)
    cfg = VFEConfig(z_class=4, z_instance=4, z_viewpoint=2, z_translation=2, n_classes=5, n_instances=3,
                    n_viewpoints=4, n_translations=9, enc_channels=(4, 4, 8, 8, 8, 8, 8, 8, 16), enc_hidden=32,
                    dec_hidden=32, dec_start_channels=16, dec_channels=(8, 8, 8, 8, 8, 8, 4, 4, 1), dropout=0.0,
                    prior_hidden=16)
    return VFE(cfg).eval()


def test_set_prior_means_is_exact_and_touches_only_that_factor():
    model = _tiny_model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    target = np.random.default_rng(1).normal(size=(5, 4)) * 3
    residual = set_prior_means(model, "class", target)
    assert residual < 1e-5
    np.testing.assert_allclose(model.priors.prior_means("class").detach().numpy(), target, atol=1e-5)
    changed = {k for k, v in model.state_dict().items() if not torch.equal(v, before[k])}
    assert changed == {"priors.nets.class.fc2.weight", "priors.nets.class.fc2.bias"}
    with pytest.raises(ValueError, match=r"must be \(5, 4\)"):
        set_prior_means(model, "class", np.zeros((4, 4)))
    with pytest.raises(ValueError, match="factor must be one of"):
        set_prior_means(model, "colour", target)


def test_set_prior_means_refuses_what_the_net_cannot_give_and_changes_nothing():
    model = _tiny_model()
    net = model.priors.nets["class"]
    net.fc1 = torch.nn.Linear(5, 2)  # 2 hidden units cannot give 5 arbitrary means
    net.fc2 = torch.nn.Linear(2, 4)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(ValueError, match="2 hidden units for 5 labels"):
        set_prior_means(model, "class", np.random.default_rng(2).normal(size=(5, 4)))
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())


def test_fit_prior_means_centroids_hinge_pins_spread_does_not():
    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 8.0], [8.0, 8.0]])  # classes 0 and 1 alike
    labels = np.repeat(np.arange(4), 50)
    mu = centres[labels] + rng.normal(scale=0.1, size=(200, 2))
    init = centres + 0.5
    free = fit_prior_means(mu, labels, 4, init, lambda m: m.sum() * 0.0)
    np.testing.assert_allclose(free, np.stack([mu[labels == c].mean(0) for c in range(4)]), atol=1e-3)
    hinge = fit_prior_means(mu, labels, 4, init, lambda m: 10.0 * prior_separation_loss(m, 6.0))
    spread = fit_prior_means(mu, labels, 4, init, lambda m: 10.0 * prior_spread_loss(m, 6.0, 0.5))
    d_hinge = np.linalg.norm(hinge[0] - hinge[1])
    d_spread = np.linalg.norm(spread[0] - spread[1])
    assert 5.0 < d_hinge < 6.0          # held near δ: the pair is pinned
    assert 2.9 < d_spread < 4.0         # free down to the floor 0.5·δ = 3
    with pytest.raises(ValueError, match=r"classes \[3\] have no views"):
        fit_prior_means(mu[labels < 3], labels[labels < 3], 4, init, lambda m: m.sum() * 0.0)
    with pytest.raises(ValueError, match=r"labels must be integers in \[0, 4\)"):
        fit_prior_means(mu, labels + 1, 4, init, lambda m: m.sum() * 0.0)


def test_refit_class_priors_and_the_bundled_checkpoint_carries_them(tmp_path):
    from vfe.api import load_encoder
    from vfe.checkpoint import load_checkpoint
    from vfe.train import load_config, train

    data = tmp_path / "syn.npz"
    make_synthetic_dataset(n_classes=3, models_per_class=4, test_per_class=1, views=4).save(data)
    out = tmp_path / "run"
    cfg = load_config(REPO / "configs/vae/tiny.yaml", [f"data.path={data}", f"train.out_dir={out}",
                                                       "train.num_threads=1", "train.epochs=1", "data.val=val",
                                                       "data.val_fraction=0.25"])
    train(cfg)
    means, report = refit_class_priors(out / "last.pt", str(data), mode="spread", train_samples=20)
    assert means.shape == (3, 4) and np.isfinite(means).all()
    assert report["mode"] == "spread" and report["delta_class"] == 3.0 and report["train_views"] == 20
    assert report["val_fraction"] == 0.25 and report["val_views"] == 3 * 1 * 4
    assert report["precision"] == "fp32" and report["data"] == str(data)
    # "before" scores the checkpoint's own priors: the same as the encoder's MLE on those views
    from vfe.dataset import VoxelDataset
    from vfe.protocol import centre_translation, test_samples

    ds = VoxelDataset.load(data)
    va = test_samples(ds, "val", val_fraction=0.25, val_seed=0)
    enc0 = load_encoder(out / "last.pt", precision="fp32")
    pred = enc0.classify(ds.single_views(va, translation=np.full(len(va), centre_translation(ds))))
    assert report["before"]["val_mle_accuracy"] == pytest.approx(float((pred == ds.label_class[va]).mean()), abs=1e-4)
    # the bundler (its default of 6,000 train views: here all 36 clean ones) writes the means into the
    # prior net and records the report; the fit is deterministic
    means, report = refit_class_priors(out / "last.pt", str(data), mode="spread")
    assert report["train_views"] == 3 * 3 * 4
    spec = importlib.util.spec_from_file_location("bundle_checkpoint", REPO / "scripts" / "bundle_checkpoint.py")
    bundle = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bundle)
    state = load_checkpoint(out / "last.pt")
    new = bundle.refit_priors(out / "last.pt", {k: state[k] for k in ("model", "model_config", "config", "meta")},
                              "spread", str(data))
    from vfe.checkpoint import save_checkpoint

    save_checkpoint(tmp_path / "bundled.pt", new)
    enc = load_encoder(tmp_path / "bundled.pt")
    np.testing.assert_allclose(enc.prior_means("class"), means, atol=1e-4)
    assert load_checkpoint(tmp_path / "bundled.pt")["meta"]["class_priors_refit"]["after"] == report["after"]
    with pytest.raises(ValueError, match="mode must be"):
        refit_class_priors(out / "last.pt", str(data), mode="centroids")
    # a run that held nothing out (data.val: test) has no validation split to judge a refit on
    state["config"]["data"]["val"] = "test"
    save_checkpoint(tmp_path / "no_val.pt", state)
    with pytest.raises(ValueError, match="data.val: test"):
        refit_class_priors(tmp_path / "no_val.pt", str(data))
