"""Refitting the class prior means p_ψ(z^c | l^c) of a trained model, with its encoder held fixed.

The paper's prior regulariser L^rg = Σ_{i≠j} (‖μ_i − μ_j‖ − δ)² over the pairs closer than δ only
pushes apart, while the class KL pulls each prior mean toward its class's posteriors μ^{sc}; where two
classes' posteriors sit closer than δ the pair comes to rest at δ, and the prior distances no longer
say which classes are alike (the paper's Fig. 5 finding). :func:`vfe.losses.prior_spread_loss` holds
only the mean pairwise distance at δ. Trained with it from the start it cost validation accuracy
(``docs/results/modelnet10_study.md``, "A prior regulariser that does not pin"); applied *after*
training, with the encoder fixed, it moves only the C class prior means:

* :func:`fit_prior_means` minimises the terms of the training loss that depend on the class prior
  means, kl_weight · mean_s ½‖μ^{sc}_s − m_{c(s)}‖² (the class KL's μ-term, Σ^c = I) + the regulariser,
  over the means as free parameters. The mean runs over clean, centred train views (training also
  saw noisy and translated copies), so it is this objective on the views the protocol scores, not
  the training loss exactly;
* :func:`set_prior_means` makes the prior network output those means exactly, by the minimum-norm
  change of its last layer;
* :func:`refit_class_priors` does both for a checkpoint and a dataset file, and scores the old and the
  new means by MLE accuracy on the validation split (where the choice to keep them is made).

The class log-likelihood log p_ψ(μ^{sC} | l^c) then uses the refitted means everywhere (MLE, the
EM association's class evidence); retrieval (L2 on μ^{sC}), the encoder, the decoder and the other
factors' priors are unchanged.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F

#: Residual above which :func:`set_prior_means` refuses (the prior network cannot represent the means).
SET_TOLERANCE = 1e-4


def fit_prior_means(mu: np.ndarray, labels: np.ndarray, n_classes: int, init: np.ndarray,
                    reg: Callable[[torch.Tensor], torch.Tensor], steps: int = 3000, lr: float = 0.02,
                    kl_weight: float = 1.0) -> np.ndarray:
    """argmin_m kl_weight·mean_s ½‖μ_s − m_{c(s)}‖² + reg(m), by Adam from ``init`` (L, Z).

    The class KL's μ-term is quadratic in m, so the mean over samples is Σ_c (n_c / N)·½‖m_c − centroid_c‖²
    plus a constant: only the class centroids of ``mu`` (N, Z) and the class shares enter."""
    mu = np.asarray(mu, dtype=np.float64)
    labels = np.asarray(labels)
    if mu.ndim != 2 or labels.shape != (len(mu),):
        raise ValueError(f"mu must be (N, Z) and labels (N,), got shapes {mu.shape} and {labels.shape}")
    if not np.issubdtype(labels.dtype, np.integer) or (len(labels) and (labels.min() < 0 or labels.max() >= n_classes)):
        raise ValueError(f"labels must be integers in [0, {n_classes}), got dtype {labels.dtype} and range "
                         f"[{labels.min() if len(labels) else None}, {labels.max() if len(labels) else None}]")
    init = np.asarray(init, dtype=np.float64)
    if init.shape != (n_classes, mu.shape[1]):
        raise ValueError(f"init must be ({n_classes}, {mu.shape[1]}), got {init.shape}")
    missing = sorted(set(range(n_classes)) - set(np.unique(labels).tolist()))
    if missing:
        raise ValueError(f"classes {missing} have no views to fit their priors on")
    cent = np.stack([mu[labels == c].mean(0) for c in range(n_classes)])
    w = torch.tensor(np.bincount(labels, minlength=n_classes) / len(labels), dtype=torch.float64)
    cent_t = torch.tensor(cent, dtype=torch.float64)
    m = torch.tensor(init, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([m], lr=lr)
    for _ in range(steps):
        opt.zero_grad()
        loss = kl_weight * (w * 0.5 * (m - cent_t).pow(2).sum(1)).sum() + reg(m)
        loss.backward()
        opt.step()
    return m.detach().numpy()


@torch.no_grad()
def set_prior_means(model, factor: str, means) -> float:
    """Make ``model.priors`` (a :class:`vfe.model.VFE`) give ``means`` (L, Z) for ``factor``'s L labels.

    The prior network is one-hot → fc1 → ELU → fc2; its hidden codes h (L, H) stay, and fc2's weight and
    bias take the minimum-norm change Δ that solves [h, 1] Δ = means − current (least squares: L equations,
    H + 1 unknowns per output, exact when h has full row rank). Returns the largest absolute residual;
    raises ValueError above :data:`SET_TOLERANCE` (nothing is changed then)."""
    if factor not in model.priors.nets:
        raise ValueError(f"factor must be one of {list(model.priors.nets)}, got {factor!r}")
    net = model.priors.nets[factor]
    target = torch.as_tensor(np.asarray(means), dtype=torch.float64)
    current = net().double()
    if target.shape != current.shape:
        raise ValueError(f"means for {factor!r} must be {tuple(current.shape)}, got {tuple(target.shape)}")
    h = F.elu(net.fc1.weight.t() + net.fc1.bias).double()                 # (L, H)
    a = torch.cat([h, torch.ones(len(h), 1, dtype=torch.float64)], 1)      # (L, H + 1)
    delta = torch.linalg.pinv(a) @ (target - current)                       # (H + 1, Z), minimum norm
    new_w = net.fc2.weight.double() + delta[:-1].t()
    new_b = net.fc2.bias.double() + delta[-1]
    residual = float((h @ new_w.t() + new_b - target).abs().max())
    if residual > SET_TOLERANCE:
        why = (f"{a.shape[1] - 1} hidden units for {len(a)} labels" if a.shape[1] < len(a)
               else "its hidden codes are rank-deficient")
        raise ValueError(f"the {factor!r} prior network cannot give these means (residual {residual:.2e}; {why})")
    net.fc2.weight.copy_(new_w.to(net.fc2.weight.dtype))
    net.fc2.bias.copy_(new_b.to(net.fc2.bias.dtype))
    return residual


def score_prior_means(means: np.ndarray, mu_val: np.ndarray, y_val: np.ndarray, delta: float) -> dict:
    """How class prior means (C, Z) do: MLE accuracy of the validation posteriors ``mu_val`` (N, Z) with
    labels ``y_val``, the number of class pairs within 0.1 of ``delta`` (pinned at the hinge) and the
    min / median / max pair distance."""
    from vfe.evaluate import prior_distances
    from vfe.model import gaussian_class_loglik

    ll = gaussian_class_loglik(torch.from_numpy(np.asarray(mu_val, np.float64)),
                               torch.from_numpy(np.asarray(means, np.float64))).numpy()
    d = np.asarray(prior_distances(means)["euclidean"])
    iu = np.triu_indices(len(means), 1)
    return {"val_mle_accuracy": round(float((ll.argmax(1) == y_val).mean()), 5),
            "pairs_within_0.1_of_delta": int((np.abs(d[iu] - delta) < 0.1).sum()),
            "distance_min_median_max": [round(float(x), 3) for x in (d[iu].min(), np.median(d[iu]), d[iu].max())]}


def class_posteriors(enc, ds, split: dict, train_samples: int, seed: int = 0,
                     names: tuple[str, str] = ("train", "val")):
    """μ^{sc} of clean, centred views: ((idx, μ, labels) of a seeded sample of ``train_samples`` train
    views, (idx, μ, labels) of every validation view), for the split ``split`` ({val_fraction,
    val_seed}) of :class:`vfe.dataset.VoxelDataset` ``ds``, the two sides named by ``names`` (a
    checkpoint trained on ``data.val: val_shift`` fits on "train_shift" and scores on "val_shift");
    ValueError naming the classes when either side lacks one (nothing to fit or score a prior on)."""
    from vfe.protocol import centre_translation, test_samples

    rng = np.random.default_rng(seed)
    tr = test_samples(ds, names[0], **split)
    tr = np.sort(rng.choice(tr, min(train_samples, len(tr)), replace=False))
    va = test_samples(ds, names[1], **split)
    for name, idx in (("sampled train", tr), ("validation", va)):
        absent = sorted(set(range(len(ds.classes))) - set(np.unique(ds.label_class[idx]).tolist()))
        if absent:
            raise ValueError(f"the {len(idx)} {name} views (split {split}) hold no view of class(es) "
                             f"{[ds.classes[c] for c in absent]}; raise the train sample or check the data file")

    def mu_of(idx):
        views = ds.single_views(idx, translation=np.full(len(idx), centre_translation(ds)))
        return enc.encode(views).mu["class"].astype(np.float64)

    return ((tr, mu_of(tr), ds.label_class[tr].astype(np.int64)),
            (va, mu_of(va), ds.label_class[va].astype(np.int64)))


def refit_class_priors(checkpoint, data, mode: str = "spread", train_samples: int = 6000, seed: int = 0,
                       floor: float | None = None, delta: float | None = None) -> tuple[np.ndarray, dict]:
    """Refit the class prior means of ``checkpoint`` on clean, centred train views of ``data`` (a
    dataset file or :class:`vfe.dataset.VoxelDataset`), the train/validation split of the checkpoint's
    own training config (a run trained with ``data.val: test`` held nothing out, so there is no
    validation split to judge the refit on: ValueError). The encoder runs in fp32, so the fit does not
    depend on the CPU's bf16 support. ``mode``: "spread" (:func:`vfe.losses.prior_spread_loss`, ``floor`` default the
    checkpoint's ``loss.rg_floor``) or "hinge" (the paper's L^rg); δ^c and the weights are the
    checkpoint's. Returns (means (C, Z_c), report): the report has the setting and, for the checkpoint's
    means and the new ones, the MLE accuracy on the validation split's clean views and the distances."""
    from vfe.api import load_encoder
    from vfe.dataset import VoxelDataset
    from vfe.losses import LossConfig, prior_separation_loss, prior_spread_loss
    from vfe.splits import split_names, split_settings

    if mode not in ("spread", "hinge"):
        raise ValueError(f"mode must be 'spread' or 'hinge', got {mode!r}")
    if not (isinstance(train_samples, int) and train_samples > 0):
        raise ValueError(f"train_samples must be a positive integer, got {train_samples!r}")
    enc = load_encoder(checkpoint, precision="fp32")
    ds = data if isinstance(data, VoxelDataset) else VoxelDataset.load(data)
    if ds.classes != enc.classes:
        raise ValueError(f"checkpoint {checkpoint} has classes {enc.classes}, the data {ds.classes}")
    cfg = enc.train_config
    loss_cfg = LossConfig.from_dict(cfg.get("loss") or {})
    dcfg = cfg.get("data") or {}
    if dcfg.get("val", "val") == "test":
        raise ValueError(f"checkpoint {checkpoint} was trained with data.val: test (the whole train split, "
                         f"nothing held out): there is no validation split to judge a refit of its priors on")
    if (loss_cfg.free_bits or {}).get("class"):
        raise ValueError(f"checkpoint {checkpoint} was trained with free bits on the class factor; the refit "
                         f"objective (the full class KL's μ-term) would not be its training objective")
    split = split_settings(dcfg)
    d_c = float(loss_cfg.delta["class"]) if delta is None else float(delta)
    f = float(loss_cfg.rg_floor) if floor is None else float(floor)
    names = split_names(dcfg)  # the split the checkpoint trained on, and the one it held out
    (tr, mu_tr, y_tr), (va, mu_va, y_va) = class_posteriors(enc, ds, split, train_samples, seed, names)
    old = enc.prior_means("class").astype(np.float64)
    if mode == "spread":
        def reg(m):
            return loss_cfg.rg_weight * prior_spread_loss(m, d_c, f)
    else:
        def reg(m):
            return loss_cfg.rg_weight * prior_separation_loss(m, d_c)
    new = fit_prior_means(mu_tr, y_tr, len(ds.classes), old, reg, kl_weight=loss_cfg.kl_weight)

    report = {"checkpoint": str(enc.source), "data": None if isinstance(data, VoxelDataset) else str(data),
              "precision": enc.precision, "mode": mode, "delta_class": d_c, "floor": f if mode == "spread" else None,
              "rg_weight": float(loss_cfg.rg_weight), "kl_weight": float(loss_cfg.kl_weight),
              "train_views": int(len(tr)), "val_views": int(len(va)), "seed": int(seed), **split,
              "before": score_prior_means(old, mu_va, y_va, d_c),
              "after": score_prior_means(new, mu_va, y_va, d_c)}
    return new, report
