r"""Class evidence: the semantic half of the landmarks, accumulated from weighted detections.

A landmark's class evidence is Σ_{t,k} w^t_{kj} log p_ψ(μ^{sC}_k | c) over the frames of the window
and the frames already marginalised (kept per track in ``Track.out_class``); its class belief is
that evidence plus the class log-prior, normalised (the M-step of l^c, paper Eq. 10, in its soft
form). The E-step of a frame uses the *cavity* belief, without that frame's own votes, so a
detection does not vote for itself. Feature means Σ w μ / Σ w are accumulated the same way.
"""

from __future__ import annotations

import numpy as np

from .config import EMConfig
from .optimise import accumulate_class_evidence
from .state import Frame, MapState, Track, columns


def class_log_prior(cfg: EMConfig, n_classes: int | None) -> np.ndarray:
    """log π(c) (C,): ``cfg.class_log_prior``, or uniform."""
    c = n_classes
    if cfg.class_log_prior is not None:
        return np.asarray(cfg.class_log_prior, dtype=float)
    return np.full(c, -np.log(c)) if c else np.zeros(0)


def frame_class_evidence(f: Frame) -> dict[int, np.ndarray]:
    """{track id: Σ_k w_kj log p_ψ(μ_k | c)} of one frame's columns."""
    out = {}
    if f.ll is None or len(f.ids) == 0:
        return out
    ev = accumulate_class_evidence(f.w[:, :len(f.ids)], f.ll)
    for j, tid in enumerate(f.ids):
        out[int(tid)] = ev[j]
    return out


def frame_votes(f: Frame) -> np.ndarray:
    """(len(f.ids), C) Σ_k w_kj log p_ψ(μ_k | c) of a frame's columns (f.ll0 must be set),
    cached until its weights change (every change of f.w / f.ids makes new arrays)."""
    c = f.votes_cache
    if c is not None and c[0] is f.w and c[1] is f.ids:
        return c[2]
    e = f.w[:, :len(f.ids)].T @ f.ll0
    f.votes_cache = (f.w, f.ids, e)
    return e


def class_evidence_array(state: MapState, ids: np.ndarray, skip: Frame | None = None) -> np.ndarray | None:
    """(M, C) class evidence of the tracks ``ids`` (sorted), marginalised + window frames
    (without ``skip``), or None before any class log-likelihood was seen."""
    if state.n_classes is None:
        return None
    ev = np.zeros((len(ids), state.n_classes))
    out = [(r, oc) for r, oc in enumerate(state.tracks[tid].out_class for tid in ids.tolist())
           if oc is not None]
    if out:
        ev[[r for r, _ in out]] = [oc for _, oc in out]
    fids = [f.ids for f in state.window if f is not skip and f.ll0 is not None and len(f.ids)]
    if fids and len(ids):
        votes = [frame_votes(f) for f in state.window
                 if f is not skip and f.ll0 is not None and len(f.ids)]
        fids = np.concatenate(fids)
        rows = np.minimum(np.searchsorted(ids, fids), len(ids) - 1)
        ok = ids[rows] == fids
        np.add.at(ev, rows[ok], np.concatenate(votes)[ok])
    return ev


def class_evidence(state: MapState) -> dict[int, np.ndarray]:
    """{track id: class evidence (C,)} of every track (marginalised + window frames)."""
    if state.n_classes is None:
        return {}
    ids = state.sorted_ids()
    ev = class_evidence_array(state, ids)
    return {tid: ev[r] for r, tid in enumerate(ids.tolist())}


def class_logbeliefs(state: MapState, cfg: EMConfig, ids: np.ndarray) -> np.ndarray | None:
    """(M, C) normalised log class beliefs of the tracks ``ids`` (sorted), or None without classes."""
    ev = class_evidence_array(state, ids)
    if ev is None:
        return None
    lb = ev + class_log_prior(cfg, state.n_classes)[None]
    return lb - np.logaddexp.reduce(lb, axis=1, keepdims=True)


def cavity_logbeliefs(state: MapState, frames: list[Frame], ids: np.ndarray,
                      prior: np.ndarray) -> np.ndarray:
    """(len(frames), M, C) log class beliefs of the tracks ``ids`` (sorted, M ≥ 1) as each frame's
    E-step sees them: the class evidence without that frame's own votes, plus ``prior``,
    normalised."""
    c = state.n_classes
    ev = class_evidence_array(state, ids)
    cav = np.broadcast_to(ev, (len(frames), len(ids), c)).copy()
    for i, f in enumerate(frames):  # cavity: remove this frame's own votes
        if f.ll0 is not None and len(f.ids):
            rows, ok = columns(ids, f)
            cav[i, rows[ok]] -= frame_votes(f)[ok]
    cav += prior
    cav -= np.logaddexp.reduce(cav, axis=2, keepdims=True)
    return cav


def frame_cavity_logbelief(state: MapState, cfg: EMConfig, frame: Frame, ids: np.ndarray,
                           class_ev: dict[int, np.ndarray]) -> np.ndarray:
    """(M, C) log class beliefs of the tracks ``ids`` for ``frame``'s E-step, from the class
    evidence ``class_ev`` (of :func:`class_evidence`) without the frame's own votes (the
    frame-by-frame reference of :func:`cavity_logbeliefs`)."""
    own = frame_class_evidence(frame)
    prior = class_log_prior(cfg, state.n_classes)
    belief = np.empty((len(ids), state.n_classes))
    for a, tid in enumerate(ids):
        e = class_ev.get(int(tid), np.zeros(state.n_classes)) - own.get(int(tid), 0.0)
        e = e + prior
        belief[a] = e - np.logaddexp.reduce(e)
    return belief


def feature_means(state: MapState, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(Σ w μ (M, D), Σ w (M,)) of the tracks ``ids`` (sorted), or None without features."""
    if state.feature_dim is None:
        return None
    fs = np.zeros((len(ids), state.feature_dim))
    fw = np.zeros(len(ids))
    for r, tid in enumerate(ids.tolist()):
        tr = state.tracks[tid]
        if tr.out_feat is not None:
            fs[r] = tr.out_feat
        fw[r] = tr.out_feat_w
    for f in state.window:
        if f.feat0 is None or len(f.ids) == 0:
            continue
        rows, ok = columns(ids, f)
        w = f.w[:, :len(f.ids)] * f.feat_ok[:, None]
        fs[rows[ok]] += (w.T @ f.feat0)[ok]
        fw[rows[ok]] += w.sum(0)[ok]
    return fs, fw


def feature_mean(state: MapState, tr: Track) -> np.ndarray | None:
    """The weighted mean feature of one track, or None without any."""
    fm = feature_means(state, np.array([tr.id], dtype=np.int64))
    if fm is None or fm[1][0] <= 0:
        return None
    return fm[0][0] / fm[1][0]
