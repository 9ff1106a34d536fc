r"""E-step of the EM mappers: which frames to (re-)associate and their association weights.

For a frame t the weights are (paper Eq. 9, :mod:`vfe.slam.association`)

    w^t_{kj} ∝ Σ_{D∈𝔻_t(k,j)} Π_k p(s^p_k | x_t, l^p_{β_k}) p_ψ(μ^{sC}_k | l^c_{β_k}),

with the landmark covariances inflated by the odometry drift since each was last seen
(:func:`predicted_track_arrays`) and the cavity class beliefs of :mod:`vfe.slam.evidence`.
:func:`frame_weights` computes one frame (the reference); :func:`batched_weights` every frame of
an EM iteration in one vectorised pass (``EMConfig.batch_estep``, identical weights).

Re-association (``EMConfig.reassociate_tol``): :func:`snapshot` records what a frame's E-step saw
and :func:`stale_frames` tells which window frames may have stale weights since then.
"""

from __future__ import annotations

import numpy as np

from .association import (
    association_weights,
    association_weights_grouped,
    frame_log_likelihoods,
    window_log_likelihoods,
)
from .config import EMConfig
from .covariance import drift_variance
from .evidence import cavity_logbeliefs, class_log_prior, frame_cavity_logbelief
from .geometry import world_to_robot_rows
from .state import Frame, MapState


def track_drift_variance(cfg: EMConfig, pos: np.ndarray, last_seen: np.ndarray,
                         t, xy: np.ndarray) -> np.ndarray:
    """:func:`vfe.slam.covariance.drift_variance` with the config's odometry noise and cap."""
    return drift_variance(pos, last_seen, t, xy, cfg.odometry_sigma, cfg.drift_max_steps)


def predicted_track_arrays(state: MapState, cfg: EMConfig, ids,
                           frame: Frame | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Positions (M, 2) and covariances (M, 2, 2) of the tracks ``ids``. With ``frame`` (for
    association) and ``drift_inflation``, each covariance grows by the odometry drift
    accumulated since the landmark was last seen, n = t − last_seen steps:
    ``n (σ_x² + σ_y²)/2 + n (d σ_θ)²`` (isotropic, d = distance from the robot). The marginalised
    landmark priors ignore the pose–landmark correlation, so without this term a landmark met
    again after a loop looks far more certain relative to the robot than it is."""
    trs = [state.tracks[int(i)] for i in ids]
    pos, cov = state.track_arrays(ids)
    if frame is not None and cfg.drift_inflation and len(ids):
        last = np.array([t.last_seen for t in trs], dtype=float)
        var = track_drift_variance(cfg, pos, last, np.array([frame.t]),
                                   state.poses[frame.t][None, :2])[0]
        cov = cov + var[:, None, None] * np.eye(2)[None]
    return pos, cov


def frame_weights(state: MapState, cfg: EMConfig, frame: Frame, ids: np.ndarray,
                  class_ev: dict[int, np.ndarray]) -> np.ndarray:
    """Weights (K, M+2) of ``frame``'s detections over the tracks ``ids`` (+ birth, clutter),
    with the class evidence ``class_ev`` of every track (before this iteration's updates)."""
    pos, cov = predicted_track_arrays(state, cfg, ids, frame)
    belief = None
    if cfg.use_semantics and frame.ll is not None and len(ids):
        belief = frame_cavity_logbelief(state, cfg, frame, ids, class_ev)
    loglik, lb, lc = frame_log_likelihoods(
        state.poses[frame.t], frame.z, frame.cov, pos, cov, det_class_loglik=frame.ll,
        lm_class_logbelief=belief, birth_density=cfg.birth_density,
        clutter_density=cfg.clutter_density, gate_chi2=cfg.gate_chi2,
        use_semantics=cfg.use_semantics, semantic_mode=cfg.semantic_mode,
        semantic_temperature=cfg.semantic_temperature,
        class_log_prior=None if cfg.class_log_prior is None else class_log_prior(cfg, state.n_classes))
    res = association_weights(loglik, lb, lc, method=cfg.association_method,
                              exact_max_size=cfg.exact_max_size, k_best=cfg.k_best,
                              exact_max_detections=cfg.exact_max_detections,
                              kbest_max_detections=cfg.kbest_max_detections)
    return res.weights


def batched_weights(state: MapState, cfg: EMConfig, frames: list[Frame], ids: np.ndarray) -> None:
    """E-step of ``frames`` (all with detections) against the tracks ``ids`` in one pass: sets
    ``f.w`` and ``f.ids`` of each, the weights :func:`frame_weights` gives frame by frame."""
    m = len(ids)
    trs = [state.tracks[int(i)] for i in ids]
    pos = np.array([t.pos for t in trs]).reshape(m, 2)
    cov = np.array([t.cov for t in trs]).reshape(m, 2, 2)
    nk = [len(f.z) for f in frames]
    group = np.repeat(np.arange(len(frames)), nk)
    fposes = np.array([state.poses[f.t] for f in frames])
    z = np.concatenate([f.z for f in frames])
    dcov = np.concatenate([f.cov for f in frames])
    lm_var = None
    if cfg.drift_inflation and m:
        last = np.array([t.last_seen for t in trs], dtype=float)
        lm_var = track_drift_variance(cfg, pos, last, np.array([f.t for f in frames]),
                                      fposes[:, :2])[group]
    det_ll = belief = prior = None
    if cfg.use_semantics and state.n_classes is not None and any(
            f.ll is not None for f in frames):
        c = state.n_classes
        det_ll = np.concatenate([f.ll if f.ll is not None else np.full((len(f.z), c), np.nan)
                                 for f in frames])
        prior = class_log_prior(cfg, state.n_classes)
        if m:
            belief = cavity_logbeliefs(state, frames, ids, prior)[group]
    loglik, lb, lc = window_log_likelihoods(
        fposes[group], z, dcov, pos, cov, lm_var=lm_var, det_class_loglik=det_ll,
        lm_class_logbelief=belief, birth_density=cfg.birth_density,
        clutter_density=cfg.clutter_density, gate_chi2=cfg.gate_chi2,
        use_semantics=cfg.use_semantics, semantic_mode=cfg.semantic_mode,
        semantic_temperature=cfg.semantic_temperature,
        class_log_prior=None if cfg.class_log_prior is None else prior, kernels=cfg.kernels)
    w = association_weights_grouped(loglik, lb, lc, group, method=cfg.association_method,
                                    exact_max_size=cfg.exact_max_size, k_best=cfg.k_best,
                                    kernels=cfg.kernels,
                                    exact_max_detections=cfg.exact_max_detections,
                                    kbest_max_detections=cfg.kbest_max_detections)
    start = 0
    for f, k in zip(frames, nk):
        f.w = w[start:start + k]
        f.ids = ids
        start += k


# -- re-association ---------------------------------------------------------------------------------
def snapshot(state: MapState, cfg: EMConfig, frames: list[Frame]) -> None:
    """Remember what the E-step of ``frames`` saw (for :func:`stale_frames`)."""
    ids, trs, pos = state.track_state()
    mfw = cfg.min_factor_weight
    ptr_all = np.array([t.cov[0, 0] + t.cov[1, 1] for t in trs])
    wids = [f.ids[(f.w[:, :len(f.ids)] >= mfw).any(axis=0)] for f in frames]
    nw = [len(w) for w in wids]
    if sum(nw) == 0:
        for f, wid in zip(frames, wids):
            f.assoc_state = (f.ids, state.t, wid, np.zeros((0, 2)),
                             0.5 * float(np.min(f.cov[:, 0, 0] + f.cov[:, 1, 1])), np.zeros(0))
        return
    rows = np.searchsorted(ids, np.concatenate(wids))
    poses = np.repeat(np.array([state.poses[f.t] for f in frames]), nw, axis=0)
    h = world_to_robot_rows(poses, pos[rows])
    ptr = ptr_all[rows]
    start = 0
    for f, wid, k in zip(frames, wids, nw):
        sig2 = 0.5 * float(np.min(f.cov[:, 0, 0] + f.cov[:, 1, 1]))
        f.assoc_state = (f.ids, state.t, wid, h[start:start + k], sig2, ptr[start:start + k])
        start += k


def stale_frames(state: MapState, cfg: EMConfig, frames: list[Frame], tol: float) -> np.ndarray:
    """Which of ``frames`` may have stale cached weights (``EMConfig.reassociate_tol``)."""
    n = len(frames)
    need = np.zeros(n, dtype=bool)
    ids, trs, pos = state.track_state()
    fi, tids, hs, ptrs = [], [], [], []
    ptr_all = np.array([t.cov[0, 0] + t.cov[1, 1] for t in trs])
    thr, snap_t, rtr = np.zeros(n), np.zeros(n), np.zeros(n)
    for i, f in enumerate(frames):
        st = f.assoc_state
        if st is None or st[0] is not f.ids:
            need[i] = True
            continue
        fi.append(np.full(len(st[2]), i))
        tids.append(st[2])
        hs.append(st[3])
        ptrs.append(st[5])
        thr[i] = tol * tol * st[4]
        rtr[i] = 2.0 * st[4]
        snap_t[i] = st[1]
    if fi and len(ids):
        fi, tids, hs = np.concatenate(fi), np.concatenate(tids), np.concatenate(hs)
        ptrs = np.concatenate(ptrs)
        rows = np.minimum(np.searchsorted(ids, tids), len(ids) - 1)
        gone = ids[rows] != tids
        need[fi[gone]] = True
        poses = np.array([state.poses[f.t] for f in frames])
        d2 = np.sum((world_to_robot_rows(poses[fi], pos[rows]) - hs) ** 2, axis=1)
        need[fi[d2 > thr[fi]]] = True
        # the innovation covariance S = R + P_j changed (a young landmark's P shrinks fast)
        ptr_now = ptr_all[rows]
        need[fi[np.abs(ptr_now - ptrs) > tol * (rtr[fi] + ptrs)]] = True
    if len(ids):
        created = np.array([t.created for t in trs], dtype=float)
        newer = (created[None] > snap_t[:, None]) & ~need[:, None]  # (n, M)
        cand = np.flatnonzero(newer.any(axis=1))
        if len(cand):
            # conservative gate: d² ≤ χ² (tr R_k + tr P_j) ≥ d² S⁻¹ d for S = R_k + P_j
            sub = [frames[i] for i in cand]
            nk = [len(f.z) for f in sub]
            g = np.repeat(np.arange(len(sub)), nk)
            z = np.concatenate([f.z for f in sub])
            dtr = np.concatenate([f.cov[:, 0, 0] + f.cov[:, 1, 1] for f in sub])
            ntr = ptr_all
            poses = np.array([state.poses[f.t] for f in sub])[g]
            m = len(ids)
            h = world_to_robot_rows(np.repeat(poses, m, axis=0), np.tile(pos, (len(z), 1)))
            d2 = np.sum((z[:, None] - h.reshape(len(z), m, 2)) ** 2, axis=2)
            hit = (d2 <= cfg.gate_chi2 * (dtr[:, None] + ntr[None])) & newer[cand][g]
            need[cand[np.unique(g[hit.any(axis=1)])]] = True
    return need
