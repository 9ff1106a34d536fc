"""The mapper's state: landmark tracks, the frames of the sliding window, the pose estimates.

:class:`MapState` is what every stage of the mapper reads and writes (E-step, births, M-step,
marginalisation, track lifecycle); each stage is a set of functions over it in its own module,
and :class:`vfe.slam.mapper.MapperBase` runs them in order. A :class:`Frame` caches what the
stages derive from its detections (R⁻¹, square-root informations, NaN-free class
log-likelihoods / features, factor blocks, class votes) so that they are computed once.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .covariance import inv2, sqrt_info2


@dataclass
class Track:
    """One landmark hypothesis: its estimate and the evidence folded in from marginalised frames."""

    id: int
    pos: np.ndarray
    cov: np.ndarray
    created: int
    last_seen: int
    prior_info: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))
    prior_mean: np.ndarray = field(default_factory=lambda: np.zeros(2))
    prior_sqrt: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))  # Lᵀ, LᵀL = prior_info
    out_class: np.ndarray | None = None  # class evidence of marginalised frames
    out_feat: np.ndarray | None = None  # Σ w μ of marginalised frames
    out_feat_w: float = 0.0
    out_w: float = 0.0
    n_expected: int = 0
    n_obs: float = 0.0


@dataclass
class Frame:
    """One keyframe of the window: its detections, their weights over ``ids`` (+ birth, clutter)."""

    t: int
    odom: np.ndarray | None
    z: np.ndarray  # (K, 2)
    cov: np.ndarray  # (K, 2, 2)
    sqrt_info: np.ndarray  # (K, 2, 2)
    ll: np.ndarray | None  # (K, C), NaN rows = none
    feat: np.ndarray | None  # (K, D)
    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    w: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    rinv: np.ndarray | None = None  # (K, 2, 2) R_k⁻¹
    ll0: np.ndarray | None = None  # (K, C) class log-likelihoods with NaN rows -> 0
    feat0: np.ndarray | None = None  # (K, D) features with NaN rows -> 0
    feat_ok: np.ndarray | None = None  # (K,) bool, the detection has a feature
    factor_cache: tuple | None = None  # (w, ids, factors) of mstep.frame_factors
    votes_cache: tuple | None = None  # (w, ids, votes) of evidence.frame_votes
    # state at the last E-step (EMConfig.reassociate_tol): (ids object, step, weighted track ids,
    # their predicted robot-frame positions, σ² of the frame's detections, their tr P_j)
    assoc_state: tuple | None = None


def new_frame(t: int, odom: np.ndarray | None, z: np.ndarray, cov: np.ndarray,
              ll: np.ndarray | None, feat: np.ndarray | None) -> Frame:
    """A frame of stacked detections, all its weight on birth until its E-step, caches filled."""
    k = len(z)
    frame = Frame(t, odom, z, cov, sqrt_info2(cov) if k else cov.copy(), ll,
                  feat, np.zeros(0, dtype=np.int64), np.tile([[0.0, 1.0]], (k, 1)))
    if k:
        frame.rinv = inv2(cov)
        if ll is not None:
            frame.ll0 = np.where(np.isnan(ll), 0.0, ll)
        if feat is not None:
            frame.feat_ok = ~np.any(np.isnan(feat), axis=1)
            frame.feat0 = np.where(frame.feat_ok[:, None], feat, 0.0)
    return frame


def empty_frame(t: int) -> Frame:
    """A frame without odometry or detections (the first pose of an episode)."""
    return Frame(t, None, np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2, 2)), None, None)


@dataclass
class MapState:
    """Everything the mapper estimates: poses of every step (those that left the window are
    frozen), the tracks by id, the window's frames and the prior on its oldest pose."""

    poses: list[np.ndarray]
    window: list[Frame]
    oldest_prior: tuple[np.ndarray, np.ndarray]  # (mean (3,), sqrt information (3, 3))
    t: int = 0
    tracks: dict[int, Track] = field(default_factory=dict)
    next_id: int = 0
    n_classes: int | None = None
    feature_dim: int | None = None

    def sorted_ids(self) -> np.ndarray:
        """Track ids, sorted (the column order of every E-step)."""
        return np.array(sorted(self.tracks), dtype=np.int64)

    def track_state(self) -> tuple[np.ndarray, list[Track], np.ndarray]:
        """(sorted ids (M,), their tracks, positions (M, 2))."""
        ids = self.sorted_ids()
        trs = [self.tracks[int(i)] for i in ids]
        pos = np.array([t.pos for t in trs]).reshape(-1, 2)
        return ids, trs, pos

    def track_arrays(self, ids) -> tuple[np.ndarray, np.ndarray]:
        """Positions (M, 2) and covariances (M, 2, 2) of the tracks ``ids``."""
        trs = [self.tracks[int(i)] for i in ids]
        return (np.array([t.pos for t in trs]).reshape(-1, 2),
                np.array([t.cov for t in trs]).reshape(-1, 2, 2))


def validate_pose(name: str, v) -> np.ndarray:
    """``v`` as a finite float array (3,) = (x, y, yaw), or a ValueError naming ``name``."""
    a = np.asarray(v, dtype=float)
    if a.shape != (3,):
        raise ValueError(f"{name} must have shape (3,) = (x, y, yaw), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite (no NaN/inf), got {a}")
    return a.copy()


def columns(ids: np.ndarray, f: Frame) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``f.ids`` in the sorted track ids ``ids`` and a mask of those present."""
    if len(ids) == 0:
        return np.zeros(len(f.ids), dtype=np.int64), np.zeros(len(f.ids), dtype=bool)
    rows = np.minimum(np.searchsorted(ids, f.ids), len(ids) - 1)
    return rows, ids[rows] == f.ids
