"""A learned landmark verifier: P(a landmark's object is of class c | what the map holds about it).

The frontier rule takes a landmark as the goal when its EM class belief b_j(target) passes a
threshold. That belief sums every associated view's log-likelihood log p(μ^{sC} | c), as if the views
were independent; views of one object from neighbouring poses repeat the same error (a table read as a
desk from view after view, ``docs/results/agents.md``, session 17), so the sum grows confident and
stays wrong, and a temperature cannot mend it. :class:`LandmarkVerifier` is learned from experience
instead: a multinomial logistic regression, fitted on landmark snapshots of **train-split** episodes,
from what the observation holds per landmark slot —

* the normalised class log-belief ``landmark_logbelief`` (C values),
* the landmark's mean class feature μ^c ``landmark_feature`` (the encoder's class latent, z values),
* the view count ``landmark_confidence`` = 1 − exp(−n_obs / 3),

to the class of the nearest placed object (ground truth while collecting, read by
:func:`agents.rollout.landmark_classes`), with one more output, "no object" (a landmark of a wall, or
one whose position is more than the radius off any object). At play time it needs nothing but the
observation: :meth:`LandmarkVerifier.target_probability` gives P(class = target) per slot, which
``FrontierAgent(goal_scorer=PATH)`` uses in place of ``landmark_target``.

Fitting: L2-regularised multinomial logistic regression by ``scipy.optimize.minimize`` (L-BFGS) on
standardised features. scikit-learn's ``LogisticRegression`` does the same job; it is not a
dependency of this project, and the model is 28 × 11 numbers, saved as JSON (atomic write).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy.optimize import minimize
from scipy.special import log_softmax

from vfe.config import ConfigError

FORMAT = "vfe-landmark-verifier-1"


def slot_features(obs: dict) -> np.ndarray:
    """(k, C + z + 1) features of every landmark slot of one observation (unbatched)."""
    lb = np.asarray(obs["landmark_logbelief"], np.float64)
    feat = np.asarray(obs["landmark_feature"], np.float64)
    conf = np.asarray(obs["landmark_confidence"], np.float64)
    if lb.ndim != 2 or feat.ndim != 2 or conf.ndim != 1 or not (len(lb) == len(feat) == len(conf)):
        raise ValueError(f"slot_features takes one (unbatched) observation: landmark_logbelief (k, C), "
                         f"landmark_feature (k, z), landmark_confidence (k,); got shapes {lb.shape}, "
                         f"{feat.shape}, {conf.shape}")
    return np.concatenate([lb, feat, conf[:, None]], axis=1)


class LandmarkVerifier:
    """Multinomial logistic regression from :func:`slot_features` to C classes + "no object".

    Args:
        weights: (d + 1, C + 1): the last row is the bias, the last column "no object".
        mean, std: (d,) feature standardisation.
        classes: the C class names (the env's order).
        meta: how it was fitted (command, episodes, snapshots, held-out scores).
    """

    def __init__(self, weights, mean, std, classes, meta: dict | None = None):
        self.weights = np.asarray(weights, np.float64)
        self.mean = np.asarray(mean, np.float64)
        self.std = np.asarray(std, np.float64)
        self.classes = list(classes)
        self.meta = dict(meta or {})
        d, c = len(self.mean), len(self.classes)
        if self.weights.shape != (d + 1, c + 1) or self.std.shape != (d,):
            raise ValueError(f"verifier weights must be ({d + 1}, {c + 1}) and std ({d},) for {d} features and "
                             f"{c} classes, got {self.weights.shape} and {self.std.shape}")

    @property
    def n_features(self) -> int:
        return len(self.mean)

    def log_proba(self, x: np.ndarray) -> np.ndarray:
        """(n, C + 1) log-probabilities of the classes and "no object" for features ``x`` (n, d)."""
        x = np.asarray(x, np.float64)
        if x.ndim != 2 or x.shape[1] != self.n_features:
            raise ValueError(f"the verifier takes (n, {self.n_features}) features, got {x.shape}: was the env "
                             f"built with another encoder (class latent size) or class list?")
        return log_softmax(_design(x, self.mean, self.std) @ self.weights, axis=1)

    def target_probability(self, obs: dict) -> np.ndarray:
        """(k,) P(the slot's object is of the target class) for one (unbatched) observation; 0 where
        ``landmark_mask`` is off."""
        onehot = np.asarray(obs["target"])
        if onehot.shape != (len(self.classes),):
            raise ValueError(f"the verifier was fitted for {len(self.classes)} classes ({self.classes}); this "
                             f"observation's target has shape {onehot.shape}")
        target = int(np.argmax(onehot))
        p = np.exp(self.log_proba(slot_features(obs))[:, target])
        return np.where(np.asarray(obs["landmark_mask"]) > 0.5, p, 0.0)

    # -- files ---------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"format": FORMAT, "classes": self.classes, "weights": self.weights.tolist(),
                "mean": self.mean.tolist(), "std": self.std.tolist(), "meta": self.meta}

    def save(self, path: str | Path) -> Path:
        from vfe.fileio import write_json

        write_json(path, self.to_dict())
        return Path(path)

    @classmethod
    def load(cls, path: str | Path) -> LandmarkVerifier:
        from vfe.fileio import read_json_artifact

        path = Path(path)
        d = read_json_artifact(path, FORMAT, "landmark verifier", "scripts/fit_verifier.py")
        try:
            return cls(d["weights"], d["mean"], d["std"], d["classes"], d.get("meta"))
        except (KeyError, TypeError, ValueError) as e:
            raise ConfigError(f"landmark verifier {path}: {e!r}") from e


def _design(x: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    return np.concatenate([(x - mean) / std, np.ones((len(x), 1))], axis=1)


def fit_verifier(x: np.ndarray, y: np.ndarray, classes, l2: float = 1e-3, meta: dict | None = None,
                 max_iter: int = 500) -> LandmarkVerifier:
    """Fit :class:`LandmarkVerifier` on features ``x`` (n, d) and labels ``y`` (n,): a class id in
    [0, C), or -1 for "no object". ``l2``: the penalty on the (non-bias) weights, per sample."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.int64)
    c = len(classes)
    if x.ndim != 2 or len(x) != len(y) or len(x) == 0:
        raise ValueError(f"fit_verifier needs (n, d) features and (n,) labels with n > 0, got {x.shape}, {y.shape}")
    if y.min() < -1 or y.max() >= c:
        raise ValueError(f"labels must be class ids in [0, {c}) or -1 (no object), got [{y.min()}, {y.max()}]")
    if not np.isfinite(x).all():
        raise ValueError("fit_verifier: non-finite features")
    mean, std = x.mean(0), x.std(0)
    std = np.where(std > 1e-8, std, 1.0)
    a = _design(x, mean, std)
    t = np.where(y < 0, c, y)
    onehot = np.eye(c + 1)[t]
    n, d1 = a.shape
    penal = np.ones((d1, 1))
    penal[-1] = 0.0  # no penalty on the bias

    def loss(w_flat):
        w = w_flat.reshape(d1, c + 1)
        lp = log_softmax(a @ w, axis=1)
        f = -float((onehot * lp).sum()) / n + 0.5 * l2 * float((penal * w * w).sum())
        g = a.T @ (np.exp(lp) - onehot) / n + l2 * penal * w
        return f, g.ravel()

    res = minimize(loss, np.zeros(d1 * (c + 1)), jac=True, method="L-BFGS-B", options={"maxiter": max_iter})
    if not np.isfinite(res.fun):
        raise RuntimeError(f"fit_verifier did not converge to a finite loss: {res.message}")
    m = {**(meta or {}), "train_nll": float(res.fun), "converged": bool(res.success), "l2": float(l2),
         "n_snapshots": int(n)}
    return LandmarkVerifier(res.x.reshape(d1, c + 1), mean, std, classes, m)


def decision_scores(log_p: np.ndarray, y: np.ndarray, target: np.ndarray, threshold: float) -> dict:
    """Precision and recall of "P(target) > threshold" against the labels (for the fit's report)."""
    idx = np.arange(len(y))
    passed = np.exp(log_p[idx, target]) > threshold
    is_t = y == target
    return {"threshold": float(threshold), "passed": int(passed.sum()),
            "precision": float(is_t[passed].mean()) if passed.any() else None,
            "recall": float((passed & is_t).sum() / max(1, is_t.sum())),
            "nll": float(-log_p[idx, np.where(y < 0, log_p.shape[1] - 1, y)].mean()),
            "accuracy": float((log_p.argmax(1) == np.where(y < 0, log_p.shape[1] - 1, y)).mean())}


def belief_log_proba(lb: np.ndarray) -> np.ndarray:
    """The EM belief as a (n, C + 1) log-probability with "no object" at -inf: the baseline a verifier
    is scored against (same columns as :meth:`LandmarkVerifier.log_proba`)."""
    lb = np.asarray(lb, np.float64)
    lb = lb - np.logaddexp.reduce(lb, axis=1, keepdims=True)
    return np.concatenate([lb, np.full((len(lb), 1), -math.inf)], axis=1)
