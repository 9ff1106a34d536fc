"""A class-conditional size likelihood p(size | c): the metric scale that a single-view grid drops.

A single view's voxel grid is scaled by the view's own extent (:func:`vfe.voxel.frame_from_points`),
so the encoder sees shape and never size: a night stand and a dresser, or a bed and a bathtub, differ
in the grid mostly by proportions, and in the world by a factor of two or more in size. The robot's
depth camera measures size directly. This module models it per class, the way object-level SLAM
systems use class size priors (e.g. CubeSLAM, QuadricSLAM):

    log p(s | c) = log[(1 - ε) N(log s; m_c, Σ_c) + ε / A]

with s = (visible height above the floor, visible horizontal span) of one view
(:func:`vfe.voxel.visible_size`), a 2-D Gaussian in log space per class fitted on views of the
training split, and an outlier floor ε / A (A: the area of the log-size box, :data:`LOG_SIZE_RANGE`)
that bounds what one odd view (a partial segmentation, a view along a long object) can cost a class.

Given the class, the grid's shape and its scale are taken as independent, so this term adds to the
encoder's log p_ψ(μ^{sC} | c) (``vfe_env``'s ``size_likelihood`` option): the observation model of
the EM data association becomes p(μ^{sC}, s | c) = p(μ^{sC} | c) p(s | c). The density is of log s;
its Jacobian 1 / (h w) is the same for every class and cancels wherever the likelihoods are compared
or normalised over classes, so it is left out.

Fit one with ``scripts/fit_size_likelihood.py`` (views of the env's training split); the fitted
models ship as JSON (:func:`load_size_likelihood`, :meth:`SizeLikelihood.save`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: sizes are clamped to this range (metres) before the log: a box of area A in log space
SIZE_RANGE = (0.02, 4.0)
LOG_SIZE_RANGE = (math.log(SIZE_RANGE[0]), math.log(SIZE_RANGE[1]))
#: the bundled models: name -> file in vfe/size_models/
BUNDLED = {"procedural": "procedural.json"}
_FORMAT = "vfe.size_likelihood/1"


@dataclass
class SizeLikelihood:
    """Per-class Gaussians over (log height, log span) with an outlier floor.

    Attributes:
        classes: class names, in the encoder's order.
        mean: (C, 2) means of log size.  cov: (C, 2, 2) covariances.
        outlier: ε, the weight of the uniform outlier component.
        counts: (C,) views each class was fitted on.
        meta: free-form provenance (data, command).
    """

    classes: tuple
    mean: np.ndarray
    cov: np.ndarray
    outlier: float = 0.05
    counts: np.ndarray | None = None
    meta: dict | None = None

    def __post_init__(self):
        if isinstance(self.classes, str) or not len(self.classes):
            raise ValueError(f"SizeLikelihood: classes must be a non-empty sequence of names, got {self.classes!r}")
        self.classes = tuple(str(c) for c in self.classes)
        c = len(self.classes)
        self.mean = np.asarray(self.mean, dtype=np.float64)
        self.cov = np.asarray(self.cov, dtype=np.float64)
        if c < 1 or self.mean.shape != (c, 2) or self.cov.shape != (c, 2, 2):
            raise ValueError(f"SizeLikelihood: mean must be (C, 2) and cov (C, 2, 2) for C = {c} classes, "
                             f"got {self.mean.shape} and {self.cov.shape}")
        if not (np.all(np.isfinite(self.mean)) and np.all(np.isfinite(self.cov))):
            raise ValueError("SizeLikelihood: mean and cov must be finite")
        if not np.allclose(self.cov, self.cov.swapaxes(1, 2)):
            raise ValueError("SizeLikelihood: every class covariance must be symmetric")
        try:
            self._chol = np.linalg.cholesky(self.cov)
        except np.linalg.LinAlgError as err:
            raise ValueError("SizeLikelihood: every class covariance must be positive definite") from err
        if not isinstance(self.outlier, (int, float)) or not 0.0 < float(self.outlier) < 1.0:
            raise ValueError(f"SizeLikelihood: outlier must be a number in (0, 1), got {self.outlier!r}")
        self.outlier = float(self.outlier)
        if self.counts is not None:
            counts = np.asarray(self.counts, dtype=np.int64)
            if counts.shape != (c,):
                raise ValueError(f"SizeLikelihood: counts must have one entry per class ({c}), "
                                 f"got shape {counts.shape}")
            self.counts = counts

    @classmethod
    def fit(cls, sizes, labels, classes, outlier: float = 0.05, min_std: float = 0.05,
            min_count: int = 5, meta: dict | None = None) -> SizeLikelihood:
        """Maximum-likelihood Gaussians of log size per class (plus ``min_std``² on the diagonal).

        Args:
            sizes: (N, 2) (height, span) in metres.  labels: (N,) class ids into ``classes``.
            min_count: every class needs at least this many views (a clear error names those short).
        """
        if isinstance(classes, str) or not len(classes):
            raise ValueError(f"SizeLikelihood.fit: classes must be a non-empty sequence of names, got {classes!r}")
        s = _log_sizes(sizes, "sizes")
        y = np.asarray(labels)
        if y.shape != (len(s),) or not np.issubdtype(y.dtype, np.integer):
            raise ValueError(f"SizeLikelihood.fit: labels must be ({len(s)},) integers, got {y.shape} {y.dtype}")
        c = len(classes)
        if len(y) and (y.min() < 0 or y.max() >= c):
            raise ValueError(f"SizeLikelihood.fit: labels must lie in [0, {c}), got [{y.min()}, {y.max()}]")
        counts = np.bincount(y, minlength=c)
        short = [f"{classes[k]} ({counts[k]})" for k in range(c) if counts[k] < min_count]
        if short:
            raise ValueError(f"SizeLikelihood.fit: fewer than {min_count} views of {', '.join(short)}; "
                             "collect more episodes")
        mean = np.stack([s[y == k].mean(axis=0) for k in range(c)])
        cov = np.stack([np.cov(s[y == k].T, bias=True) + min_std ** 2 * np.eye(2) for k in range(c)])
        return cls(classes=tuple(classes), mean=mean, cov=cov, outlier=outlier, counts=counts, meta=meta)

    def log_likelihood(self, sizes) -> np.ndarray:
        """(N, C) log p(s | c) of (N, 2) sizes (height, span) in metres."""
        s = _log_sizes(sizes, "sizes")
        d = s[:, None, :] - self.mean[None]  # (N, C, 2)
        # Mahalanobis via the Cholesky factor: solve L x = d for each class
        x = np.stack([np.linalg.solve(self._chol[k], d[:, k].T).T for k in range(len(self.classes))], axis=1)
        logdet = 2.0 * np.log(np.diagonal(self._chol, axis1=1, axis2=2)).sum(axis=1)
        gauss = -0.5 * (x ** 2).sum(axis=2) - math.log(2 * math.pi) - 0.5 * logdet[None]
        area = (LOG_SIZE_RANGE[1] - LOG_SIZE_RANGE[0]) ** 2
        return np.logaddexp(math.log1p(-self.outlier) + gauss, math.log(self.outlier / area))

    def to_dict(self) -> dict:
        return {"format": _FORMAT, "classes": list(self.classes), "mean": self.mean.tolist(),
                "cov": self.cov.tolist(), "outlier": self.outlier,
                "counts": None if self.counts is None else self.counts.tolist(), "meta": self.meta or {}}

    def save(self, path) -> None:
        """Write as JSON, atomically (:func:`vfe.fileio.write_json`: a temporary file, then renamed)."""
        from vfe.fileio import write_json

        write_json(path, self.to_dict(), indent=1)


def _log_sizes(sizes, name: str) -> np.ndarray:
    s = np.asarray(sizes, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 2:
        raise ValueError(f"{name} must be (N, 2) (height, span) in metres, got shape {s.shape}")
    if not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise ValueError(f"{name} must be finite and > 0 (metres)")
    return np.log(np.clip(s, *SIZE_RANGE))


def size_likelihood_path(name: str) -> Path:
    """The file of a bundled name, else ``name`` as a path."""
    return Path(__file__).parent / "size_models" / BUNDLED[name] if name in BUNDLED else Path(name)


def load_size_likelihood(spec) -> SizeLikelihood:
    """A bundled model by name (:data:`BUNDLED`) or a JSON file written by :meth:`SizeLikelihood.save`."""
    name = str(spec)
    path = size_likelihood_path(name)
    if not path.is_file():
        raise FileNotFoundError(f"size likelihood {name!r}: no such file {path} (a bundled name is one of "
                                f"{sorted(BUNDLED)}, or a JSON path written by scripts/fit_size_likelihood.py)")
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"size likelihood {path}: not valid JSON ({err})") from err
    if not isinstance(d, dict) or d.get("format") != _FORMAT:
        raise ValueError(f"size likelihood {path}: expected a JSON object with format {_FORMAT!r}")
    try:
        return SizeLikelihood(classes=d["classes"], mean=d["mean"], cov=d["cov"], outlier=d["outlier"],
                              counts=d.get("counts"), meta=d.get("meta"))
    except KeyError as err:
        raise ValueError(f"size likelihood {path}: missing key {err}") from err
