"""Loss terms of the VFE (section IV-B).

* :func:`kl_diag_gauss` — KL(q‖p) of diagonal Gaussians in closed form, summed over dimensions.
* :func:`reconstruction_loss` — the paper's l^rc: Bernoulli cross-entropy with targets moved from
  {0, 1} to {-1, 2}.
* :func:`prior_separation_loss` — L^rg, pushing prior means of different labels ≥ δ apart.
* :func:`prior_spread_loss` — an alternative L^rg (``loss.rg_mode``) holding only their mean distance at δ.
* :func:`vfe_loss` — the total loss with config weights, every term returned separately.

:func:`gaussian_class_loglik` and :func:`instance_mixture_loglik` (the Gaussian likelihoods under the
prior nets, used by the MLE and the SLAM side) live beside the prior nets in :mod:`vfe.model`; they are
re-exported here, where callers have always imported them from.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from vfe.model import FACTORS, gaussian_class_loglik, instance_mixture_loglik

__all__ = ["LossConfig", "bce_loss", "gaussian_class_loglik", "instance_mixture_loglik",
           "kl_diag_gauss", "kl_diag_gauss_per_dim", "prior_separation_loss", "prior_spread_loss",
           "reconstruction_loss", "vfe_loss", "voxel_iou"]


def kl_diag_gauss(mu_q: torch.Tensor, sigma_q: torch.Tensor, mu_p: torch.Tensor | float = 0.0,
                  sigma_p: torch.Tensor | float = 1.0) -> torch.Tensor:
    """KL(N(μ_q, σ_q²) ‖ N(μ_p, σ_p²)) = Σ_j log(σ_p/σ_q) + (σ_q² + (μ_q − μ_p)²) / (2σ_p²) − ½.

    (…, D) inputs (broadcasting) -> (…,): summed over the last dimension.
    """
    return kl_diag_gauss_per_dim(mu_q, sigma_q, mu_p, sigma_p).sum(dim=-1)


def kl_diag_gauss_per_dim(mu_q: torch.Tensor, sigma_q: torch.Tensor, mu_p: torch.Tensor | float = 0.0,
                          sigma_p: torch.Tensor | float = 1.0) -> torch.Tensor:
    """The terms of :func:`kl_diag_gauss` before the sum: (…, D) -> (…, D)."""
    mu_p = torch.as_tensor(mu_p, dtype=mu_q.dtype, device=mu_q.device)
    sigma_p = torch.as_tensor(sigma_p, dtype=mu_q.dtype, device=mu_q.device)
    return (torch.log(sigma_p) - torch.log(sigma_q)
            + (sigma_q**2 + (mu_q - mu_p) ** 2) / (2.0 * sigma_p**2) - 0.5)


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
    gap = (delta - _pair_distances(prior_means)).clamp(min=0.0)         # > 0 iff d < δ
    return gap.pow(2).sum()


def _pair_distances(prior_means: torch.Tensor) -> torch.Tensor:
    """‖μ_i − μ_j‖ over the ordered pairs i ≠ j, (L·(L−1),) float32. The square root is taken of the
    squared distance clamped at 1e-12, so two coincident means give a finite (zero) gradient: nothing
    then pushes them apart, the one configuration neither regulariser can undo."""
    m = prior_means.float()
    d2 = (m[:, None, :] - m[None, :, :]).pow(2).sum(-1)                 # (L, L)
    off = ~torch.eye(m.shape[0], dtype=torch.bool, device=m.device)
    return torch.sqrt(d2[off].clamp(min=1e-12))


#: default floor of :func:`prior_spread_loss` (a pair may come down to half the mean distance)
RG_FLOOR = 0.5


def prior_spread_loss(prior_means: torch.Tensor, delta: float, floor: float = RG_FLOOR) -> torch.Tensor:
    """A prior regulariser that fixes the **scale** of one factor's prior means, not every pair.

    L = P·(d̄ − δ)² + Σ_{i≠j} (‖μ_i − μ_j‖ − f·δ)² over the pairs closer than f·δ, with d̄ the mean
    distance over the P ordered pairs (i ≠ j) and f = ``floor``. The paper's hinge
    (:func:`prior_separation_loss`) holds every pair at ≥ δ; as the KL term pulls the prior means
    together (a smaller configuration costs less KL for the views between classes) it pins every pair
    that wants to be closer at exactly δ, and the distances carry no class similarity. Here only the
    mean distance is held at δ, so the KL is free to place similar classes closer and dissimilar ones
    farther; the floor hinge at f·δ keeps two classes from merging. P·(...)² weighs the mean's
    constraint as the hinge would weigh P pairs each off by the same amount. Unlike the one-sided
    hinge it is two-sided: a configuration wider than δ on average is pulled in too. On the instance
    factor with ``rg_instance: batch`` the mean is that of each batch's instances (a noisy estimate).

    prior_means (L, Z) -> scalar.
    """
    if prior_means.dim() != 2:
        raise ValueError(f"prior_means must be (L, Z), got {tuple(prior_means.shape)}")
    if not 0.0 <= floor <= 1.0:
        raise ValueError(f"floor must be in [0, 1], got {floor!r}")
    if prior_means.shape[0] < 2:
        return prior_means.sum() * 0.0
    d = _pair_distances(prior_means)
    spread = d.numel() * (d.mean() - delta).pow(2)
    return spread + (floor * delta - d).clamp(min=0.0).pow(2).sum()


def _check_factor_mapping(key: str, value, what: str) -> None:
    """``LossConfig.<key>`` must be a mapping {factor: <what>} over known factors."""
    if not isinstance(value, dict):
        raise ValueError(f"LossConfig.{key} must be a mapping {{factor: {what}}}, got {value!r}")
    bad = sorted(set(value) - set(FACTORS))
    if bad:
        raise ValueError(f"LossConfig.{key} has unknown factors {bad}; valid: {list(FACTORS)}")


# ---------------------------------------------------------------------------------------------------
@dataclass
class LossConfig:
    """Weights of the total loss L = w_kl·KL + w_rc·L^rc + w_rg·L^rg and the thresholds δ^ω.

    ``rg_instance`` selects which instance priors enter L^rg: "batch" (the labels present in the
    batch: O(B²) per step instead of O(L_i²), and every pair of instances meets over an epoch) or
    "all". The small factors (class, viewpoint, translation) always use all their labels.

    ``rc_detach`` lists factors whose encoder heads L^rc does not train: their part of z enters the
    decoder detached (the decoder still reads it), so those heads learn from their KL to the
    label-conditioned prior alone. ``["class"]`` keeps the class factor a clean class code while the
    reconstruction weight is raised for the others (docs/results/modelnet10_study.md); ``[]`` is the
    paper's model, where every term trains every head.

    ``free_bits`` {ω: λ} (nats per latent dimension, default 0 = the paper's KL): the loss uses
    Σ_j max(λ, KL_j) with KL_j the batch mean of dimension j's KL (Kingma et al. 2016, "free bits"), so
    a factor may carry up to λ nats per dimension of information about s° without KL cost — room for
    L^rc to use the instance, viewpoint and translation factors while the class factor stays held by
    its prior. The reported ``kl_<ω>`` terms are the true KL. Meant for the factors the likelihoods do
    not use: a dimension under its floor sends no KL gradient to the prior net either, so on the class
    factor the prior means would stop following the posteriors. Under DDP the floor applies to each
    rank's batch mean (the mask can differ between world sizes at the same total batch).

    ``rg_mode`` {ω: "hinge" | "spread"} (default "hinge" for every factor, the paper's L^rg): "spread"
    uses :func:`prior_spread_loss` for that factor — the mean distance between its prior means held at
    δ^ω, single pairs free down to ``rg_floor``·δ^ω — so that the class priors can show which classes
    are alike instead of all sitting at δ.

    ``rc_fraction`` f ∈ (0, 1] (default 1, the paper's step): a training step decodes only a uniform
    random ⌈f·N⌉ (at least 2) of its N samples and takes L^rc (a per-sample mean) over those; every
    sample keeps its KL terms. Without BatchNorm that would be an unbiased estimate of the batch's
    L^rc; the decoder's BatchNorm layers normalise over the decoded subset, though, so the logits of
    a sample depend on which others are decoded with it, and their statistics come from ⌈f·N⌉
    samples. Why: the decoder is two thirds of a step's FLOPs, and on a CPU whose convolutions run
    near its GEMM rate fewer FLOPs are the remaining lever (``benchmarks/bench_encoder.py --loss
    "{rc_fraction: 0.25}" --versus-default``). Measured: 1.97× the step at 0.25, but reconstruction
    barely learns (docs/results/modelnet10_study.md), so every config keeps 1.
    """

    kl_weight: float = 1.0
    rc_weight: float = 1.0
    rg_weight: float = 1.0
    delta: dict = field(default_factory=lambda: {"class": 6.0, "instance": 3.0, "viewpoint": 3.0,
                                                 "translation": 3.0})
    recon_logit_clip: float | None = 7.0
    rg_instance: str = "batch"
    rc_detach: list = field(default_factory=list)
    free_bits: dict = field(default_factory=dict)
    rg_mode: dict = field(default_factory=dict)
    rg_floor: float = RG_FLOOR
    rc_fraction: float = 1.0

    def __post_init__(self) -> None:
        unknown = sorted(set(self.delta) - set(FACTORS))
        if unknown:
            raise ValueError(f"LossConfig.delta has unknown factors {unknown}; valid: {list(FACTORS)}")
        if not isinstance(self.rc_detach, (list, tuple)) or not all(isinstance(f, str) for f in self.rc_detach):
            raise ValueError(f"LossConfig.rc_detach must be a list of factor names, got {self.rc_detach!r}")
        bad = sorted(set(self.rc_detach) - set(FACTORS))
        if bad:
            raise ValueError(f"LossConfig.rc_detach has unknown factors {bad}; valid: {list(FACTORS)}")
        self.rc_detach = [f for f in FACTORS if f in set(self.rc_detach)]  # one order: resumes compare equal
        _check_factor_mapping("free_bits", self.free_bits, "nats per dimension")
        for f, v in self.free_bits.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"LossConfig.free_bits[{f!r}] must be a finite number >= 0, got {v!r}")
        self.free_bits = {f: float(v) for f, v in self.free_bits.items()}
        _check_factor_mapping("rg_mode", self.rg_mode, "'hinge' | 'spread'")
        for f, v in self.rg_mode.items():
            if v not in ("hinge", "spread"):
                raise ValueError(f"LossConfig.rg_mode[{f!r}] must be 'hinge' or 'spread', got {v!r}")
            if v == "spread" and not float(self.delta.get(f, 0.0)) > 0:
                raise ValueError(f"LossConfig.rg_mode[{f!r}] = 'spread' needs delta[{f!r}] > 0 (the mean "
                                 f"distance it holds), got {self.delta.get(f)!r}")
        if isinstance(self.rg_floor, bool) or not isinstance(self.rg_floor, (int, float)) \
                or not 0.0 <= self.rg_floor <= 1.0:
            raise ValueError(f"LossConfig.rg_floor must be a number in [0, 1], got {self.rg_floor!r}")
        # one form for one loss, so that a resume compares equal: "hinge" is the default, and the
        # floor means nothing without a spread factor
        self.rg_mode = {f: "spread" for f in FACTORS if self.rg_mode.get(f) == "spread"}
        self.rg_floor = float(self.rg_floor) if self.rg_mode else RG_FLOOR
        if isinstance(self.rc_fraction, bool) or not isinstance(self.rc_fraction, (int, float)) \
                or not 0.0 < self.rc_fraction <= 1.0:
            raise ValueError(f"LossConfig.rc_fraction must be a number in (0, 1] (the share of a batch "
                             f"that is decoded), got {self.rc_fraction!r}")
        self.rc_fraction = float(self.rc_fraction)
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
    target: (N', 1, G, G, G) full shapes s^f of the decoded samples (``out["logits"]`` holds N' ≤ N:
    ``rc_fraction``); prior_tables: {ω: (L'_ω, Z_ω)} the prior means entering
    L^rg. Returns scalars: ``loss``, ``kl`` and ``kl_<ω>``, ``rc``, ``rg`` and ``rg_<ω>``, ``bce``.
    """
    terms: dict[str, torch.Tensor] = {}
    kl, kl_loss = 0.0, 0.0
    for f in FACTORS:
        per_dim = kl_diag_gauss_per_dim(out["mu"][f], out["sigma"][f], out["prior_mu"][f].float()).mean(0)
        k = per_dim.sum()
        terms[f"kl_{f}"] = k
        kl = kl + k
        lam = cfg.free_bits.get(f, 0.0)
        kl_loss = kl_loss + (per_dim.clamp(min=lam).sum() if lam > 0 else k)
    terms["kl"] = kl
    terms["rc"] = reconstruction_loss(out["logits"], target, cfg.recon_logit_clip)
    rg = 0.0
    for f in FACTORS:
        if cfg.rg_mode.get(f, "hinge") == "spread":
            r = prior_spread_loss(prior_tables[f], float(cfg.delta.get(f, 0.0)), cfg.rg_floor)
        else:
            r = prior_separation_loss(prior_tables[f], float(cfg.delta.get(f, 0.0)))
        terms[f"rg_{f}"] = r
        rg = rg + r
    terms["rg"] = rg
    terms["loss"] = cfg.kl_weight * kl_loss + cfg.rc_weight * terms["rc"] + cfg.rg_weight * rg
    with torch.no_grad():
        terms["bce"] = bce_loss(out["logits"], target)
    return terms
