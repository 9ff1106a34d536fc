r"""Seeded synthetic sequences for the semantic data-association benchmark.

A robot drives ``loops`` times around an ellipse through a 10 m × 8 m room. Objects of
``n_classes`` classes stand in the room, including hard cases for geometry:

* same-class clusters (two chairs 0.6 m apart, twice): semantics cannot help, geometry must;
* different-class neighbours 0.45–0.7 m apart (a bin beside a lamp, a table beside chairs, a lamp
  beside a sofa): geometry is ambiguous at the benchmark's noise levels, the classes are not.

Each frame, every object within ``sensor_range`` and the forward ``sensor_fov`` is detected with
probability ``p_detect``, at its true robot-frame position plus N(0, σ² I) noise (σ =
``position_sigma``, reported as the detection covariance); Poisson(``clutter_rate``) clutter
detections fall uniformly in the sensed sector, with the features of a random class (a false
positive of the detector looks like *some* object). Odometry is the true relative motion plus
N(0, diag(odometry_sigma²)).

Semantic features come from a pluggable ``feature_provider(class_ids, rng) -> (mu (n, D),
class_loglik (n, C))``. The default :class:`SyntheticFeatureProvider` draws class prior means
μ^c ~ N(0, prior_scale² I) once per sequence and ``μ = μ^c + feature_noise · N(0, I)``, with
``class_loglik = gaussian_class_loglik(μ, μ^c)`` = log N(μ; μ^c, I), the paper's p_ψ(μ^{sC} | c).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .geometry import in_field_of_view, se2_between, world_to_robot
from .landmarks import Detection, gaussian_class_loglik


class SyntheticFeatureProvider:
    """μ = μ^c + noise · ε, class_loglik = log N(μ; μ^c, I) (σ^C = 1 as in the paper)."""

    def __init__(self, prior_means, noise: float = 1.0):
        self.prior_means = np.asarray(prior_means, dtype=float)
        self.noise = float(noise)

    def __call__(self, class_ids, rng: np.random.Generator):
        class_ids = np.asarray(class_ids, dtype=np.int64)
        mu = self.prior_means[class_ids] + self.noise * rng.standard_normal(
            (len(class_ids), self.prior_means.shape[1]))
        return mu, gaussian_class_loglik(mu, self.prior_means)


@dataclass
class SimConfig:
    n_classes: int = 5
    feature_dim: int = 8
    prior_scale: float = 1.0  # μ^c ~ N(0, prior_scale² I)
    feature_noise: float = 1.0
    steps: int = 120
    loops: float = 1.25
    ellipse: tuple = (5.0, 4.0, 3.2, 2.3)  # centre x, y, semi-axes a, b
    odometry_sigma: tuple = (0.02, 0.02, 0.01)
    position_sigma: float = 0.15
    p_detect: float = 0.9
    clutter_rate: float = 1.0
    sensor_range: float = 4.0
    sensor_fov: float = float(np.deg2rad(120.0))
    object_jitter: float = 0.1


# class ids: 0 chair, 1 table, 2 sofa, 3 lamp, 4 bin (cycled for other n_classes)
_LAYOUT = [
    (4.7, 3.6, 0), (5.3, 3.6, 0), (5.0, 4.3, 1),  # two chairs 0.6 m apart + table
    (1.2, 1.0, 3), (1.6, 1.2, 4),  # lamp + bin 0.45 m apart
    (8.8, 4.0, 2), (8.8, 4.6, 3),  # sofa + lamp 0.6 m apart
    (2.0, 6.9, 0), (2.6, 6.9, 0), (2.3, 7.5, 1),  # two chairs 0.6 m apart + table
    (8.6, 1.2, 4), (5.0, 0.8, 2), (5.0, 7.3, 3), (0.8, 4.0, 1),
]


@dataclass
class Sequence:
    poses: np.ndarray  # (T+1, 3) true poses
    odometry: np.ndarray  # (T, 3) measured
    detections: list  # T lists of Detection
    true_ids: list  # T arrays: object index per detection, -1 for clutter
    object_positions: np.ndarray  # (N, 2)
    object_classes: np.ndarray  # (N,)
    prior_means: np.ndarray | None
    config: SimConfig = field(default_factory=SimConfig)


def true_path(cfg: SimConfig) -> np.ndarray:
    """(T+1, 3) poses along the ellipse, heading along the tangent."""
    cx, cy, a, b = cfg.ellipse
    phi = np.linspace(0.0, 2 * np.pi * cfg.loops, cfg.steps + 1) - np.pi / 2
    x, y = cx + a * np.cos(phi), cy + b * np.sin(phi)
    th = np.arctan2(b * np.cos(phi), -a * np.sin(phi))
    return np.stack([x, y, th], axis=1)


def simulate_sequence(seed: int, config: SimConfig | None = None, feature_provider=None) -> Sequence:
    """One seeded sequence. ``feature_provider`` defaults to :class:`SyntheticFeatureProvider`
    with prior means drawn from the same seed."""
    cfg = config if config is not None else SimConfig()
    rng = np.random.default_rng(seed)
    prior_means = None
    if feature_provider is None:
        prior_means = cfg.prior_scale * rng.standard_normal((cfg.n_classes, cfg.feature_dim))
        feature_provider = SyntheticFeatureProvider(prior_means, cfg.feature_noise)
    lay = np.array(_LAYOUT, dtype=float)
    objects = lay[:, :2] + cfg.object_jitter * rng.uniform(-1, 1, (len(lay), 2))
    classes = lay[:, 2].astype(np.int64) % cfg.n_classes
    poses = true_path(cfg)
    sig_o = np.asarray(cfg.odometry_sigma, dtype=float)
    odometry = np.array([se2_between(poses[t], poses[t + 1]) + sig_o * rng.standard_normal(3)
                         for t in range(cfg.steps)])
    cov = cfg.position_sigma**2 * np.eye(2)
    dets_all, ids_all = [], []
    for t in range(1, cfg.steps + 1):
        pose = poses[t]
        vis = np.flatnonzero(in_field_of_view(pose, objects, cfg.sensor_range, cfg.sensor_fov))
        seen = vis[rng.random(len(vis)) < cfg.p_detect]
        rel = world_to_robot(pose, objects[seen]) + cfg.position_sigma * rng.standard_normal(
            (len(seen), 2))
        n_cl = rng.poisson(cfg.clutter_rate)
        r = cfg.sensor_range * np.sqrt(rng.random(n_cl))
        bearing = cfg.sensor_fov * (rng.random(n_cl) - 0.5)
        clutter = np.stack([r * np.cos(bearing), r * np.sin(bearing)], axis=1).reshape(-1, 2)
        cls = np.concatenate([classes[seen], rng.integers(0, cfg.n_classes, n_cl)])
        pos = np.concatenate([rel, clutter])
        tid = np.concatenate([seen, -np.ones(n_cl, dtype=np.int64)])
        order = rng.permutation(len(pos))  # detector output order carries no information
        pos, cls, tid = pos[order], cls[order], tid[order]
        mu, ll = feature_provider(cls, rng) if len(cls) else (None, None)
        dets = [Detection(pos[i], cov, ll[i], mu[i]) for i in range(len(pos))]
        dets_all.append(dets)
        ids_all.append(tid.astype(np.int64))
    return Sequence(poses, odometry, dets_all, ids_all, objects, classes, prior_means, cfg)
