r"""Detections, landmarks and the Gaussian semantic observation model.

Notation of the paper (Sec. IV): a detection ``s_k = (s_k^p, s_k^f)`` from keyframe t has a position
``s_k^p`` (here planar, in the robot frame: x forward, y left) and a semantic part. The intractable
``p(s^f | l^c)`` is replaced by the Gaussian prior of the variational latent variables,

    p_ψ(μ^{sC} | l^c = c) = N(μ^{sC}; μ^c_ψ, I),

evaluated at the encoded feature ``μ^{sC}`` of the single view (σ^C = 1, Appendix I). A
:class:`Detection` carries that feature (optional) and the vector of class log-likelihoods
``class_loglik[c] = log p_ψ(μ^{sC} | c)``, shape (C,). The SLAM code consumes only these arrays; it
does not know the encoder. :func:`gaussian_class_loglik` is the one shared implementation of the
formula, used by the synthetic feature provider (and meant to match the encoder's
``class_log_likelihood``).

A :class:`Landmark` ``l_j = (l_j^p, l_j^c)`` is what the mappers report: world position, its
covariance ``P_j``, the class belief ``b_j(c) ∝ exp(Σ_{t,k} w^t_{kj} log p_ψ(μ_k | c))`` (stored as
normalised log-probabilities), the label ``l_j^c = argmax_c b_j(c)`` (= ``argmin_c Σ −w log p_ψ``),
the running weighted mean of the features assigned to it, its (weighted) observation count and
the step it was last seen.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LOG_2PI = float(np.log(2.0 * np.pi))


def gaussian_class_loglik(mu, prior_means, sigma: float = 1.0) -> np.ndarray:
    """``log N(μ; μ^c, σ² I)`` for every class: μ (n, D) or (D,), prior_means (C, D) -> (n, C)
    (or (C,) for a single μ). With σ = 1 this is the paper's ``log p_ψ(μ^{sC} | c)``."""
    mu = np.asarray(mu, dtype=float)
    single = mu.ndim == 1
    mu2 = np.atleast_2d(mu)
    pm = np.asarray(prior_means, dtype=float)
    if pm.ndim != 2:
        raise ValueError(f"prior_means must have shape (C, D), got {pm.shape}")
    if mu2.ndim != 2 or mu2.shape[1] != pm.shape[1]:
        raise ValueError(f"mu must have shape (n, {pm.shape[1]}) to match prior_means {pm.shape}, "
                         f"got {mu.shape}")
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    d = pm.shape[1]
    d2 = ((mu2[:, None, :] - pm[None, :, :]) ** 2).sum(-1)
    out = -0.5 * d2 / sigma**2 - d * np.log(sigma) - 0.5 * d * LOG_2PI
    return out[0] if single else out


def _vec(name: str, value, n: int | None = None, allow_none: bool = False) -> np.ndarray | None:
    if value is None:
        if allow_none:
            return None
        raise ValueError(f"{name} is required")
    a = np.asarray(value, dtype=float)
    if a.ndim != 1 or (n is not None and a.shape[0] != n):
        shape = f"({n},)" if n is not None else "(n,)"
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite (no NaN/inf), got {a}")
    return a.copy()


#: Bounds of a position covariance's eigenvalues (m²): σ from 1 µm to 1000 km. Outside them the
#: mappers' closed-form 2×2 inverses, Cholesky factors and information sums under- or overflow
#: (a covariance of 1e-200·I is positive definite, but its determinant is 0.0 in float64).
MIN_VARIANCE = 1e-12
MAX_VARIANCE = 1e12
#: Largest condition number λ_max / λ_min of a position covariance (float64 keeps ~6 digits).
MAX_CONDITION = 1e10


def _cov(name: str, value) -> np.ndarray:
    """A validated (2, 2) position covariance: finite, symmetric, positive definite with
    eigenvalues in [MIN_VARIANCE, MAX_VARIANCE] m² and condition number ≤ MAX_CONDITION; a
    ValueError naming ``name`` and the offending eigenvalues otherwise."""
    a = np.asarray(value, dtype=float)
    if a.shape != (2, 2):
        raise ValueError(f"{name} must have shape (2, 2), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite (no NaN/inf)")
    if not np.allclose(a, a.T, atol=1e-9 * max(1.0, np.abs(a).max())):
        raise ValueError(f"{name} must be symmetric, got {a.tolist()}")
    a = 0.5 * (a + a.T)
    lo, hi = np.linalg.eigvalsh(a)
    if lo <= 0:
        raise ValueError(f"{name} must be positive definite, got {a.tolist()} (eigenvalues {lo:.3g}, {hi:.3g})")
    if lo < MIN_VARIANCE or hi > MAX_VARIANCE:
        raise ValueError(f"{name} has eigenvalues {lo:.3g}, {hi:.3g} m²; each must lie in "
                         f"[{MIN_VARIANCE:g}, {MAX_VARIANCE:g}] m² (σ from 1 µm to 1000 km)")
    if hi / lo > MAX_CONDITION:
        raise ValueError(f"{name} is ill-conditioned: eigenvalues {lo:.3g}, {hi:.3g} m² (condition number "
                         f"{hi / lo:.3g} > {MAX_CONDITION:g})")
    return a


@dataclass
class Detection:
    """One object detection of a keyframe.

    position:     s^p, (2,) in the robot frame [x forward, y left], metres.
    covariance:   R, (2, 2) covariance of ``position``.
    class_loglik: (C,) ``log p_ψ(μ^{sC} | c)`` for every class c, or None (no semantics).
    feature:      μ^{sC}, (D,) optional; stored in the landmark's running feature mean.
    """

    position: np.ndarray
    covariance: np.ndarray
    class_loglik: np.ndarray | None = None
    feature: np.ndarray | None = None

    def __post_init__(self):
        self.position = _vec("Detection.position", self.position, 2)
        self.covariance = _cov("Detection.covariance", self.covariance)
        self.class_loglik = _vec("Detection.class_loglik", self.class_loglik, allow_none=True)
        self.feature = _vec("Detection.feature", self.feature, allow_none=True)
        if self.class_loglik is not None and self.class_loglik.shape[0] < 1:
            raise ValueError("Detection.class_loglik must have shape (C,) with C >= 1")


@dataclass
class Landmark:
    """A mapped object l_j = (l_j^p, l_j^c), as reported by a mapper (a snapshot, not live state).

    id:               unique, never reused within an episode.
    position:         l^p, (2,) world frame.
    covariance:       P, (2, 2).
    class_logbelief:  (C,) normalised log-probabilities log b(c), or None without semantics.
    feature_mean:     (D,) weighted running mean of the features μ^{sC} assigned to it, or None.
    n_obs:            Σ of association weights received (effective observation count).
    last_seen:        step index of the last frame with weight ≥ 0.5 on it.
    created:          step index of its birth.
    """

    id: int
    position: np.ndarray
    covariance: np.ndarray
    class_logbelief: np.ndarray | None = None
    feature_mean: np.ndarray | None = None
    n_obs: float = 0.0
    last_seen: int = 0
    created: int = 0

    def __post_init__(self):
        self.id = int(self.id)
        self.position = _vec("Landmark.position", self.position, 2)
        self.covariance = _cov("Landmark.covariance", self.covariance)
        if self.class_logbelief is not None:
            lb = np.asarray(self.class_logbelief, dtype=float)
            if lb.ndim != 1 or lb.shape[0] < 1:
                raise ValueError(f"Landmark.class_logbelief must have shape (C,), got {lb.shape}")
            if np.any(np.isnan(lb)) or np.all(np.isneginf(lb)):
                raise ValueError("Landmark.class_logbelief must be log-probabilities (no NaN)")
            self.class_logbelief = lb - np.logaddexp.reduce(lb)
        self.feature_mean = _vec("Landmark.feature_mean", self.feature_mean, allow_none=True)

    @classmethod
    def _trusted(cls, id, position, covariance, class_logbelief, feature_mean, n_obs, last_seen,
                 created) -> Landmark:
        """Construct without validation, from a mapper's own (already valid, normalised) arrays:
        the mappers build every landmark of the map once or twice per step."""
        lm = cls.__new__(cls)
        lm.id, lm.position, lm.covariance = int(id), position, covariance
        lm.class_logbelief, lm.feature_mean = class_logbelief, feature_mean
        lm.n_obs, lm.last_seen, lm.created = n_obs, last_seen, created
        return lm

    @property
    def class_belief(self) -> np.ndarray | None:
        """(C,) probabilities b(c)."""
        return None if self.class_logbelief is None else np.exp(self.class_logbelief)

    @property
    def label(self) -> int:
        """l^c = argmax_c b(c); -1 when the landmark has no semantic evidence."""
        return -1 if self.class_logbelief is None else int(np.argmax(self.class_logbelief))


def stack_detections(detections: list[Detection], n_classes: int | None = None,
                     feature_dim: int | None = None):
    """Arrays of one frame: positions (K, 2), covariances (K, 2, 2), class log-likelihoods (K, C)
    (rows of NaN where a detection has none; None if no detection has any) and features (K, D)
    (NaN rows likewise, or None). Checks that C and D agree across the frame (and with
    ``n_classes`` / ``feature_dim`` when given) and raises ValueError naming the field otherwise."""
    for i, d in enumerate(detections):
        if not isinstance(d, Detection):
            raise ValueError(f"detections[{i}] must be a Detection, got {type(d).__name__}")
    k = len(detections)
    pos = np.array([d.position for d in detections], dtype=float).reshape(k, 2)
    cov = np.array([d.covariance for d in detections], dtype=float).reshape(k, 2, 2)

    def _stack(attr, expected, what):
        vals = [getattr(d, attr) for d in detections]
        sizes = {v.shape[0] for v in vals if v is not None}
        if expected is not None:
            sizes_bad = sizes - {expected}
            if sizes_bad:
                raise ValueError(f"Detection.{attr} must have shape ({expected},) ({what}), "
                                 f"got sizes {sorted(sizes)}")
        if len(sizes) > 1:
            raise ValueError(f"Detection.{attr} sizes differ within a frame: {sorted(sizes)}")
        if not sizes:
            return None
        n = sizes.pop()
        out = np.full((k, n), np.nan)
        for i, v in enumerate(vals):
            if v is not None:
                out[i] = v
        return out

    ll = _stack("class_loglik", n_classes, "number of classes C")
    feat = _stack("feature", feature_dim, "feature dimension D")
    return pos, cov, ll, feat
