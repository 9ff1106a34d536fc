"""Loss terms of the VFE (section IV-B) and the Gaussian class log-likelihood of the MLE (III-B).

* :func:`kl_diag_gauss` — KL(q‖p) of diagonal Gaussians in closed form, summed over dimensions.
* :func:`reconstruction_loss` — the paper's l^rc: Bernoulli cross-entropy with targets moved from
  {0, 1} to {-1, 2}.
* :func:`prior_separation_loss` — L^rg, pushing prior means of different labels ≥ δ apart.
* :func:`vfe_loss` — the total loss with config weights, every term returned separately.
* :func:`gaussian_class_loglik` — log N(μ; μ_l, I) for every label l (used by the MLE and the SLAM
  side).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from vfe.model import FACTORS

_LOG_2PI = math.log(2.0 * math.pi)


def kl_diag_gauss(mu_q: torch.Tensor, sigma_q: torch.Tensor, mu_p: torch.Tensor | float = 0.0,
                  sigma_p: torch.Tensor | float = 1.0) -> torch.Tensor:
    """KL(N(μ_q, σ_q²) ‖ N(μ_p, σ_p²)) = Σ_j log(σ_p/σ_q) + (σ_q² + (μ_q − μ_p)²) / (2σ_p²) − ½.

    (…, D) inputs (broadcasting) -> (…,): summed over the last dimension.
    """
    mu_p = torch.as_tensor(mu_p, dtype=mu_q.dtype, device=mu_q.device)
    sigma_p = torch.as_tensor(sigma_p, dtype=mu_q.dtype, device=mu_q.device)
    kl = (torch.log(sigma_p) - torch.log(sigma_q)
          + (sigma_q**2 + (mu_q - mu_p) ** 2) / (2.0 * sigma_p**2) - 0.5)
    return kl.sum(dim=-1)


def reconstruction_loss(logits: torch.Tensor, target: torch.Tensor,
                        logit_clip: float | None = None) -> torch.Tensor:
    """The paper's L^rc = Σ_j l^rc_j, averaged over the batch.

    l^rc_j = −2 log p_j + log(1 − p_j) if s^t_j = 1, and log p_j − 2 log(1 − p_j) if s^t_j = 0, with
    p = sigmoid(logits). This is the Bernoulli cross-entropy −(t' log p + (1 − t') log(1 − p)) with the
    target moved to t' = 3t − 1 ∈ {−1, 2}; it is computed with log-sigmoid (log p = logsigmoid(x),
    log(1 − p) = logsigmoid(−x)) for stability.

    The paper's loss is unbounded below: for t = 1 its gradient in the logit is p − 2 < −1, so it
    keeps pushing a correct voxel's logit up forever (a Keras/TF implementation stops that by clipping
    p to [ε, 1 − ε]). ``logit_clip = c`` does the same, one-sided: an occupied voxel's logit is used as
    min(x, c) and an empty voxel's as max(x, −c), so confidently correct voxels stop contributing
    gradient while wrong ones keep theirs. ``None`` gives the exact formula.

    logits (N, …) float, target (N, …) {0, 1} (bool/int/float) -> scalar: sum over voxels, mean over N.
    """
    if logits.shape != target.shape:
        raise ValueError(f"logits {tuple(logits.shape)} and target {tuple(target.shape)} differ in shape")
    x = logits.float()
    occupied = target.bool() if target.dtype == torch.bool else target > 0.5
    if logit_clip is not None:
        c = float(logit_clip)
        lo = torch.where(occupied, -math.inf, -c)
        hi = torch.where(occupied, c, math.inf)
        x = torch.clamp(x, lo, hi)
    # −(t' ls(x) + (1 − t') ls(−x)) with ls(−x) = ls(x) − x, t' = 3t − 1:  (2 − 3t)·x − ls(x)
    w = torch.where(occupied, -1.0, 2.0)
    per_voxel = w * x - F.logsigmoid(x)
    return per_voxel.flatten(1).sum(dim=1).mean()


def bce_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Plain Bernoulli negative log-likelihood −log p_θ(s^f|z) (sum over voxels, mean over batch); a
    bounded monitoring metric beside :func:`reconstruction_loss`."""
    x = logits.float()
    t = target.to(torch.float32)
    return F.binary_cross_entropy_with_logits(x, t, reduction="none").flatten(1).sum(1).mean()


def voxel_iou(logits: torch.Tensor, target: torch.Tensor, threshold: float = 0.5) -> torch.Tensor:
    """Mean intersection-over-union of sigmoid(logits) > threshold with target, per sample -> scalar."""
    pred = (logits.float() > math.log(threshold / (1.0 - threshold))).flatten(1)
    t = target.bool().flatten(1)
    inter = (pred & t).sum(1).float()
    union = (pred | t).sum(1).float()
    return torch.where(union > 0, inter / union.clamp(min=1), torch.ones_like(inter)).mean()


def prior_separation_loss(prior_means: torch.Tensor, delta: float) -> torch.Tensor:
    """L^rg for one factor: Σ_{i≠j} (‖μ_i − μ_j‖ − δ)² over the pairs with ‖μ_i − μ_j‖ < δ.

    The sum runs over **ordered** pairs (i, j), i ≠ j, as the paper's Σ_{l_i, l_j} ∀ i, j does, so each
    unordered pair counts twice; i = j is left out (it would add the constant δ² with no gradient).

    prior_means (L, Z) -> scalar.
    """
    if prior_means.dim() != 2:
        raise ValueError(f"prior_means must be (L, Z), got {tuple(prior_means.shape)}")
    n = prior_means.shape[0]
    if n < 2:
        return prior_means.sum() * 0.0
    m = prior_means.float()
    d2 = (m[:, None, :] - m[None, :, :]).pow(2).sum(-1)                 # (L, L)
    off = ~torch.eye(n, dtype=torch.bool, device=m.device)
    d = torch.sqrt(d2[off].clamp(min=1e-12))                             # safe gradient at d = 0
    gap = (delta - d).clamp(min=0.0)                                     # > 0 iff d < δ
    return gap.pow(2).sum()


def gaussian_class_loglik(mu: torch.Tensor, prior_means: torch.Tensor) -> torch.Tensor:
    """log N(μ; μ_l, I) for every label l: mu (N, D), prior_means (L, D) -> (N, L).

    = −½‖μ − μ_l‖² − (D/2) log 2π. The MLE label is the argmax over L (eq. argmax_approximated); for
    μ^{sC} = (μ^{sc}, μ^{si}) pass the concatenated means of both factors.
    """
    if mu.dim() != 2 or prior_means.dim() != 2 or mu.shape[1] != prior_means.shape[1]:
        raise ValueError(f"mu (N, D) and prior_means (L, D) must agree in D, got {tuple(mu.shape)} and "
                         f"{tuple(prior_means.shape)}")
    mu = mu.float()
    pm = prior_means.float()
    d2 = (mu.pow(2).sum(1, keepdim=True) - 2.0 * mu @ pm.t() + pm.pow(2).sum(1)[None, :]).clamp(min=0)
    return -0.5 * d2 - 0.5 * mu.shape[1] * _LOG_2PI


def instance_mixture_loglik(mu_i: torch.Tensor, instance_means: torch.Tensor, instance_class: torch.Tensor,
                            n_classes: int, chunk: int = 1024) -> torch.Tensor:
    """log p_ψ(μ^{si} | l^c) = log (1/|I_c|) Σ_{i ∈ I_c} N(μ^{si}; μ^i, I) for every class: (N, C).

    The instance part of the paper's p_ψ(z | l^c) = p_ψ(z | l^c) p_ψ(z | l^i) for an object whose
    instance is unknown: the generative model's p(l^i | l^c) is uniform over the class's (training)
    instances I_c, so the instance factor enters the class likelihood as that mixture. Adding it to
    :func:`gaussian_class_loglik` of μ^{sc} gives log p_ψ(μ^{sC} | l^c), μ^{sC} = (μ^{sc}, μ^{si}).

    mu_i (N, Z_i); instance_means (L_i, Z_i); instance_class (L_i,) int class of each instance, every
    class in [0, n_classes) with at least one instance. Queries go ``chunk`` at a time (N × L_i).
    """
    ic = torch.as_tensor(instance_class, dtype=torch.long)
    if ic.dim() != 1 or len(ic) != instance_means.shape[0]:
        raise ValueError(f"instance_class must have one class per instance ({instance_means.shape[0]}), "
                         f"got shape {tuple(ic.shape)}")
    if len(ic) and (ic.min() < 0 or ic.max() >= n_classes):  # before bincount, which rejects negatives
        raise ValueError(f"instance_class values must be in [0, {n_classes}), got {ic.min()}..{ic.max()}")
    counts = torch.bincount(ic, minlength=n_classes)
    if (counts == 0).any():
        raise ValueError(f"classes {torch.nonzero(counts == 0).flatten().tolist()} have no instance")
    out = []
    for s in range(0, mu_i.shape[0], chunk):
        ll = gaussian_class_loglik(mu_i[s:s + chunk], instance_means)          # (n, L_i)
        out.append(torch.stack([ll[:, ic == c].logsumexp(1) for c in range(n_classes)], 1)
                   - counts.to(ll.dtype).log()[None])
    return torch.cat(out) if out else torch.zeros(0, n_classes)


# ---------------------------------------------------------------------------------------------------
@dataclass
class LossConfig:
    """Weights of the total loss L = w_kl·KL + w_rc·L^rc + w_rg·L^rg and the thresholds δ^ω.

    ``rg_instance`` selects which instance priors enter L^rg: "batch" (the labels present in the
    batch: O(B²) per step instead of O(L_i²), and every pair of instances meets over an epoch) or
    "all". The small factors (class, viewpoint, translation) always use all their labels.
    """

    kl_weight: float = 1.0
    rc_weight: float = 1.0
    rg_weight: float = 1.0
    delta: dict = field(default_factory=lambda: {"class": 6.0, "instance": 3.0, "viewpoint": 3.0,
                                                 "translation": 3.0})
    recon_logit_clip: float | None = 7.0
    rg_instance: str = "batch"

    def __post_init__(self) -> None:
        unknown = sorted(set(self.delta) - set(FACTORS))
        if unknown:
            raise ValueError(f"LossConfig.delta has unknown factors {unknown}; valid: {list(FACTORS)}")
        if self.rg_instance not in ("batch", "all"):
            raise ValueError(f"LossConfig.rg_instance must be 'batch' or 'all', got {self.rg_instance!r}")

    @classmethod
    def from_dict(cls, d: dict) -> LossConfig:
        import dataclasses

        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown loss config keys {unknown}; valid keys are {sorted(names)}")
        d = dict(d)
        if "delta" in d:
            d["delta"] = {**cls().delta, **d["delta"]}
        return cls(**d)


def vfe_loss(out: dict, target: torch.Tensor, prior_tables: dict[str, torch.Tensor],
             cfg: LossConfig) -> dict[str, torch.Tensor]:
    """Total loss and every term.

    out: the :class:`vfe.model.VFE` forward output with ``prior_mu`` for every factor;
    target: (N, 1, G, G, G) full shapes s^f; prior_tables: {ω: (L'_ω, Z_ω)} the prior means entering
    L^rg. Returns scalars: ``loss``, ``kl`` and ``kl_<ω>``, ``rc``, ``rg`` and ``rg_<ω>``, ``bce``.
    """
    terms: dict[str, torch.Tensor] = {}
    kl = 0.0
    for f in FACTORS:
        k = kl_diag_gauss(out["mu"][f], out["sigma"][f], out["prior_mu"][f].float()).mean()
        terms[f"kl_{f}"] = k
        kl = kl + k
    terms["kl"] = kl
    terms["rc"] = reconstruction_loss(out["logits"], target, cfg.recon_logit_clip)
    rg = 0.0
    for f in FACTORS:
        r = prior_separation_loss(prior_tables[f], float(cfg.delta.get(f, 0.0)))
        terms[f"rg_{f}"] = r
        rg = rg + r
    terms["rg"] = rg
    terms["loss"] = cfg.kl_weight * kl + cfg.rc_weight * terms["rc"] + cfg.rg_weight * rg
    with torch.no_grad():
        terms["bce"] = bce_loss(out["logits"], target)
    return terms
