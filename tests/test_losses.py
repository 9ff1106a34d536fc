"""The loss terms against hand-computed values and a Monte-Carlo KL estimate."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from vfe.losses import (
    LossConfig,
    gaussian_class_loglik,
    instance_mixture_loglik,
    kl_diag_gauss,
    prior_separation_loss,
    prior_spread_loss,
    reconstruction_loss,
    vfe_loss,
)
from vfe.model import FACTORS


def test_kl_hand_case_and_zero():
    # log(σp/σq) + (σq² + (μq − μp)²)/(2σp²) − ½ with μq=1, σq=2, μp=0, σp=1
    kl = kl_diag_gauss(torch.tensor([[1.0]]), torch.tensor([[2.0]]), 0.0, 1.0)
    assert kl.item() == pytest.approx(math.log(0.5) + 2.5 - 0.5, abs=1e-6)
    mu, s = torch.randn(3, 5), torch.rand(3, 5) + 0.1
    assert torch.allclose(kl_diag_gauss(mu, s, mu, s), torch.zeros(3), atol=1e-6)


def test_kl_matches_monte_carlo():
    g = torch.Generator().manual_seed(0)
    mu_q, s_q = torch.tensor([0.3, -1.0, 2.0]), torch.tensor([0.5, 1.5, 0.8])
    mu_p, s_p = torch.tensor([0.0, 0.5, 1.0]), torch.tensor([1.0, 1.2, 0.6])
    z = mu_q + s_q * torch.randn(400_000, 3, generator=g, dtype=torch.float64)
    q = torch.distributions.Normal(mu_q.double(), s_q.double())
    p = torch.distributions.Normal(mu_p.double(), s_p.double())
    mc = (q.log_prob(z) - p.log_prob(z)).sum(1).mean().item()
    assert kl_diag_gauss(mu_q, s_q, mu_p, s_p).item() == pytest.approx(mc, abs=0.02)


def test_reconstruction_loss_hand_case():
    # p = sigmoid(0) = 1/2 with target 1: −2 log ½ + log ½ = log 2
    # p = sigmoid(ln 3) = 3/4 with target 0: log ¾ − 2 log ¼ = log 12
    logits = torch.tensor([[0.0, math.log(3.0)], [0.0, 0.0]])
    target = torch.tensor([[1, 0], [0, 0]])
    # sample 2: two empty voxels at p = ½: 2 (log ½ − 2 log ½) = 2 log 2
    expected = (math.log(2) + math.log(12) + 2 * math.log(2)) / 2  # mean over the batch
    assert reconstruction_loss(logits, target).item() == pytest.approx(expected, rel=1e-6)
    assert reconstruction_loss(logits, target.bool()).item() == pytest.approx(expected, rel=1e-6)


def test_reconstruction_loss_equals_bce_with_moved_targets():
    x = torch.randn(4, 1, 3, 3, 3)
    t = torch.rand(4, 1, 3, 3, 3) < 0.3
    t2 = 3.0 * t.float() - 1.0
    ref = -(t2 * torch.log(torch.sigmoid(x)) + (1 - t2) * torch.log(1 - torch.sigmoid(x)))
    assert reconstruction_loss(x, t).item() == pytest.approx(ref.flatten(1).sum(1).mean().item(), rel=1e-5)


def test_reconstruction_loss_clip_is_one_sided():
    x = torch.tensor([[10.0, -10.0, 10.0, -10.0]], requires_grad=True)
    t = torch.tensor([[1, 1, 0, 0]])
    loss = reconstruction_loss(x, t, logit_clip=7.0)
    clipped = torch.tensor([[7.0, -10.0, 10.0, -7.0]])
    assert loss.item() == pytest.approx(reconstruction_loss(clipped, t).item(), rel=1e-6)
    loss.backward()
    g = x.grad[0]
    assert g[0] == 0 and g[3] == 0  # confidently right: no more push
    assert g[1] < 0 and g[2] > 0    # confidently wrong: full gradient


def test_prior_separation_hand_case():
    m = torch.tensor([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]])  # distances 3, 4, 5
    # δ = 4: only the pair at 3 (< 4), (3 − 4)² = 1, counted for (0,1) and (1,0)
    assert prior_separation_loss(m, 4.0).item() == pytest.approx(2.0)
    # δ = 5.5: 2.5² + 1.5² + 0.5² = 8.75, ordered pairs: 17.5
    assert prior_separation_loss(m, 5.5).item() == pytest.approx(17.5)
    assert prior_separation_loss(m[:1], 5.5).item() == 0.0
    # coincident means: finite gradient
    mm = torch.zeros(2, 3, requires_grad=True)
    prior_separation_loss(mm, 1.0).backward()
    assert torch.isfinite(mm.grad).all()


def test_gaussian_class_loglik_matches_scipy():
    rng = np.random.default_rng(0)
    mu, pm = rng.normal(size=(5, 4)), rng.normal(size=(3, 4)) * 3
    got = gaussian_class_loglik(torch.tensor(mu), torch.tensor(pm)).numpy()
    ref = np.stack([multivariate_normal(pm[j], np.eye(4)).logpdf(mu) for j in range(3)], 1)
    np.testing.assert_allclose(got, ref, rtol=1e-5)
    with pytest.raises(ValueError, match="agree in D"):
        gaussian_class_loglik(torch.zeros(2, 4), torch.zeros(3, 5))


def test_instance_mixture_loglik_hand_case():
    # 1-d instances: class 0 = {0, 2}, class 1 = {10}; query at 0 (and one far away, chunked)
    means = torch.tensor([[0.0], [2.0], [10.0]])
    got = instance_mixture_loglik(torch.tensor([[0.0], [40.0]]), means, torch.tensor([0, 0, 1]), 2, chunk=1)
    c = -0.5 * math.log(2 * math.pi)
    assert got[0, 0].item() == pytest.approx(c + math.log((1 + math.exp(-2.0)) / 2), rel=1e-6)
    assert got[0, 1].item() == pytest.approx(c - 50.0, rel=1e-6)
    # far from everything: no underflow to -inf (log-sum-exp per class)
    assert got[1, 0].item() == pytest.approx(c - 0.5 * 38.0 ** 2 + math.log((1 + math.exp(-0.5 * (40**2 - 38**2))) / 2),
                                             rel=1e-5)
    assert torch.isfinite(got).all()
    with pytest.raises(ValueError, match="no instance"):
        instance_mixture_loglik(torch.zeros(1, 1), means, torch.tensor([0, 0, 0]), 2)
    with pytest.raises(ValueError, match="one class per instance"):
        instance_mixture_loglik(torch.zeros(1, 1), means, torch.tensor([0, 1]), 2)
    with pytest.raises(ValueError, match=r"in \[0, 2\)"):
        instance_mixture_loglik(torch.zeros(1, 1), means, torch.tensor([0, 1, 2]), 2)
    with pytest.raises(ValueError, match=r"in \[0, 2\)"):
        instance_mixture_loglik(torch.zeros(1, 1), means, torch.tensor([0, -1, 1]), 2)


def test_vfe_loss_terms_and_weights():
    sizes = {"class": 3, "instance": 2, "viewpoint": 2, "translation": 1}
    out = {"mu": {f: torch.randn(2, z) for f, z in sizes.items()},
           "sigma": {f: torch.rand(2, z) + 0.5 for f, z in sizes.items()},
           "prior_mu": {f: torch.randn(2, z) for f, z in sizes.items()},
           "logits": torch.randn(2, 1, 4, 4, 4)}
    target = torch.rand(2, 1, 4, 4, 4) < 0.5
    tables = {f: torch.randn(4, z) for f, z in sizes.items()}
    cfg = LossConfig(kl_weight=0.5, rc_weight=2.0, rg_weight=3.0)
    t = vfe_loss(out, target, tables, cfg)
    for f in FACTORS:
        assert f"kl_{f}" in t and f"rg_{f}" in t
    assert t["kl"].item() == pytest.approx(sum(t[f"kl_{f}"].item() for f in FACTORS), rel=1e-5)
    assert t["loss"].item() == pytest.approx(0.5 * t["kl"].item() + 2 * t["rc"].item() + 3 * t["rg"].item(),
                                             rel=1e-5)
    with pytest.raises(ValueError, match="unknown loss config keys"):
        LossConfig.from_dict({"kl_wieght": 1.0})


def test_prior_spread_hand_case_and_config():
    m = torch.tensor([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]])  # distances 3, 4, 5: mean 4, 6 ordered pairs
    assert prior_spread_loss(m, 4.0).item() == pytest.approx(0.0, abs=1e-6)  # mean at δ, none below δ/2
    assert prior_spread_loss(m, 5.0).item() == pytest.approx(6.0)            # 6·(4 − 5)²
    # floor 1: the hinge at δ = 5 adds (5 − 3)² + (5 − 4)², for both orders
    assert prior_spread_loss(m, 5.0, floor=1.0).item() == pytest.approx(6.0 + 10.0)
    assert prior_spread_loss(m[:1], 5.0).item() == 0.0
    with pytest.raises(ValueError, match="floor"):
        prior_spread_loss(m, 5.0, floor=1.5)
    cfg = LossConfig.from_dict({"rg_mode": {"class": "spread"}, "rg_floor": 0.25})
    assert cfg.rg_mode == {"class": "spread"} and cfg.rg_floor == 0.25
    # one loss, one form: "hinge" entries and a floor without a spread factor compare equal to the
    # default, so that a resume of an older run (no rg_mode key) is not refused
    assert LossConfig.from_dict({"rg_mode": {"class": "hinge"}, "rg_floor": 0.3}) == LossConfig()
    for bad, msg in (({"rg_mode": {"shape": "spread"}}, "unknown factors"),
                     ({"rg_mode": {"class": "pin"}}, "'hinge' or 'spread'"),
                     ({"rg_mode": "spread"}, "mapping"), ({"rg_floor": 2.0}, "rg_floor"),
                     ({"rg_mode": {"class": "spread"}, "delta": {"class": 0.0}}, "delta")):
        with pytest.raises(ValueError, match=msg):
            LossConfig.from_dict(bad)
    # vfe_loss uses the spread form for the factors rg_mode names, the hinge for the others
    torch.manual_seed(0)
    sizes = {"class": 3, "instance": 4, "viewpoint": 2, "translation": 1}
    out = {"mu": {f: torch.randn(4, z) for f, z in sizes.items()},
           "sigma": {f: torch.ones(4, z) for f, z in sizes.items()},
           "prior_mu": {f: torch.zeros(4, z) for f, z in sizes.items()}, "logits": torch.randn(4, 1, 4, 4, 4)}
    tables = {f: torch.randn(5, z) for f, z in sizes.items()}
    terms = vfe_loss(out, torch.rand(4, 1, 4, 4, 4) < 0.5, tables, cfg)
    d = LossConfig().delta
    assert terms["rg_class"].item() == pytest.approx(prior_spread_loss(tables["class"], d["class"], 0.25).item())
    assert terms["rg_viewpoint"].item() == pytest.approx(
        prior_separation_loss(tables["viewpoint"], d["viewpoint"]).item())
    assert terms["rg_class"].item() != pytest.approx(prior_separation_loss(tables["class"], d["class"]).item())


def test_prior_spread_lets_an_attracted_pair_come_closer_than_delta():
    """Under a pull between priors 0 and 1 (what the KL does for two classes whose views overlap), the
    paper's hinge pins that pair at δ, while the spread form lets it sit closer (down to the floor)
    with the mean distance still at δ: the distances then say which classes are alike."""
    delta = 6.0

    def fit(reg):
        torch.manual_seed(0)
        m = (torch.randn(5, 4) * 4).requires_grad_(True)
        opt = torch.optim.Adam([m], lr=0.05)
        for _ in range(800):
            opt.zero_grad()
            pull = 0.05 * (m[0] - m[1]).pow(2).sum() + 0.01 * m.pow(2).sum()  # a pair pulled, all shrunk
            (pull + reg(m)).backward()
            opt.step()
        m = m.detach()
        d = torch.cdist(m, m)
        return d[0, 1].item(), d[~torch.eye(5, dtype=torch.bool)].mean().item()

    d01_hinge, _ = fit(lambda m: prior_separation_loss(m, delta))
    d01_spread, mean_spread = fit(lambda m: prior_spread_loss(m, delta, floor=0.5))
    assert d01_hinge == pytest.approx(delta, abs=0.3)             # pinned at the hinge
    assert 0.5 * delta - 0.35 < d01_spread < delta - 1.0          # closer, held by the floor
    assert mean_spread == pytest.approx(delta, abs=0.5)


def test_loss_config_rc_detach_is_checked():
    from vfe.losses import LossConfig

    assert LossConfig().rc_detach == []
    assert LossConfig.from_dict({"rc_detach": ["class"]}).rc_detach == ["class"]
    with pytest.raises(ValueError, match="unknown factors"):
        LossConfig(rc_detach=["shape"])
    with pytest.raises(ValueError, match="list of factor names"):
        LossConfig(rc_detach="class")


def test_free_bits_floor_each_dimensions_batch_mean_kl():
    """``free_bits {ω: λ}``: the loss uses Σ_j max(λ, batch-mean KL_j) for factor ω (no gradient for a
    dimension below λ), the reported KL stays the true one, and λ = 0 is the paper's loss."""
    from vfe.losses import kl_diag_gauss_per_dim

    torch.manual_seed(0)
    sizes = {"class": 3, "instance": 4, "viewpoint": 2, "translation": 1}
    mu = {f: torch.randn(8, z, requires_grad=True) for f, z in sizes.items()}
    out = {"mu": mu, "sigma": {f: torch.rand(8, z) + 0.5 for f, z in sizes.items()},
           "prior_mu": {f: torch.zeros(8, z) for f, z in sizes.items()},
           "logits": torch.randn(8, 1, 4, 4, 4)}
    target = torch.rand(8, 1, 4, 4, 4) < 0.5
    tables = {f: torch.randn(4, z) * 10 for f, z in sizes.items()}
    base = vfe_loss(out, target, tables, LossConfig(rg_weight=0.0))
    per_dim = kl_diag_gauss_per_dim(mu["instance"], out["sigma"]["instance"]).mean(0).detach()
    lam = float(per_dim.median())
    fb = vfe_loss(out, target, tables, LossConfig(rg_weight=0.0, free_bits={"instance": lam}))
    assert torch.equal(fb["kl_instance"], base["kl_instance"]) and torch.equal(fb["kl"], base["kl"])
    assert fb["loss"].item() == pytest.approx(
        base["loss"].item() - per_dim.sum().item() + per_dim.clamp(min=lam).sum().item(), rel=1e-5)
    fb["loss"].backward()
    below = per_dim < lam
    assert below.any() and (~below).any()
    assert torch.count_nonzero(mu["instance"].grad[:, below]) == 0
    assert torch.count_nonzero(mu["instance"].grad[:, ~below]) > 0
    assert LossConfig.from_dict({"free_bits": {"instance": 0.5}}).free_bits == {"instance": 0.5}
    for bad, msg in (({"shape": 1.0}, "unknown factors"), ({"instance": -1}, ">= 0"), ([0.5], "mapping")):
        with pytest.raises(ValueError, match=msg):
            LossConfig(free_bits=bad)


def test_prior_geometry_probe_fits_the_priors_the_loss_asks_for():
    """scripts/prior_geometry.py (its fit is vfe.priors.fit_prior_means): with no regulariser the fit
    lands on the class centroids of μ^{sc}; with the paper's hinge it keeps every pair at ≥ δ (held
    near δ where the centroids are closer)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "prior_geometry.py"
    spec = importlib.util.spec_from_file_location("prior_geometry", path)
    pg = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(pg)
    rng = np.random.default_rng(0)
    cent = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 8.0]])            # classes 0 and 1 close
    labels = np.repeat(np.arange(3), 200)
    mu = cent[labels] + rng.normal(0, 0.3, (600, 2))
    init = rng.normal(0, 1, (3, 2))
    free = pg.fit_prior_means(mu, labels, 3, init, lambda m: m.sum() * 0.0, steps=1500, lr=0.05)
    np.testing.assert_allclose(free, np.stack([mu[labels == c].mean(0) for c in range(3)]), atol=1e-3)
    hinged = pg.fit_prior_means(mu, labels, 3, init, lambda m: prior_separation_loss(m, 4.0), steps=1500, lr=0.05)
    d = np.linalg.norm(hinged[:, None] - hinged[None], axis=-1)
    assert 3.5 < d[0, 1] < 4.0 and d[0, 2] > 7.0
    info = pg.describe(hinged, mu, labels, ["a", "b", "c"], 4.0)
    assert info["pairs"] == 3 and info["val_mle_accuracy"] > 0.9


def test_loss_config_rc_fraction_is_checked():
    assert LossConfig().rc_fraction == 1.0
    assert LossConfig.from_dict({"rc_fraction": 0.25}).rc_fraction == 0.25
    # a checkpoint written before the key existed resumes under the default
    assert LossConfig.from_dict({"rc_weight": 0.002}) == LossConfig(rc_weight=0.002, rc_fraction=1.0)
    for bad in (0, 0.0, 1.5, -0.1, True, "half", float("nan")):
        with pytest.raises(ValueError, match="rc_fraction"):
            LossConfig(rc_fraction=bad)
