r"""Track lifecycle: birth, observation counts, confirmation, merging and deletion of landmarks.

* **Birth** (:func:`births`): a detection whose birth weight (with ``birth_rule="unexplained"``,
  birth + clutter weight) is ≥ ``birth_weight`` starts a landmark at its world position, with its
  covariance rotated to the world; its weight moves to the new landmark's column.
* **Counts** (:func:`update_observation_counts`): a track's effective observations n_obs =
  Σ w over the window and the marginalised frames; ``confirm_min_obs`` of them make it confirmed.
* **Merging** (:func:`merge_duplicates`): EM cannot remove a duplicate by itself (each frame's
  detection is shared between the two and both stay), so pairs within ``merge_chi2`` of each other
  (Δᵀ(P_i + P_j)⁻¹Δ) merge, closest first, the younger into the older, where the mapper allows it.
* **Deletion** (:func:`prune`): younger than ``prune_age`` steps is a grace period, after it a
  landmark needs ``prune_min_obs`` effective observations, and (when the sensor's range/FOV is
  configured, :func:`count_expected`) at least ``prune_ratio`` observations per time it was in view.
  A removed track's weight in the window becomes clutter.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .config import EMConfig
from .covariance import prior_sqrt_info
from .evidence import class_evidence_array
from .geometry import robot_to_world, world_to_robot_rows
from .state import Frame, MapState, Track

#: ``compatible(a, b, class_evidence)``: whether tracks ``a`` and ``b`` (ids; geometry already
#: agrees) may be one object, given {id: class evidence} of the tracks in candidate pairs.
MergeRule = Callable[[int, int, dict], bool]


def births(state: MapState, cfg: EMConfig, frame: Frame) -> None:
    """Start a landmark for every detection of ``frame`` that its E-step left unexplained."""
    if len(frame.z) == 0:
        return
    new_mass = frame.w[:, -2] + (frame.w[:, -1] if cfg.birth_rule == "unexplained" else 0)
    born = np.flatnonzero(new_mass >= cfg.birth_weight)
    if len(born) == 0:
        return
    pose = state.poses[frame.t]
    world = robot_to_world(pose, frame.z[born])
    c, s = np.cos(pose[2]), np.sin(pose[2])
    r = np.array([[c, -s], [s, c]])
    new_ids = []
    for b, p in zip(born, world):
        tid = state.next_id
        state.next_id += 1
        state.tracks[tid] = Track(tid, p, r @ frame.cov[b] @ r.T, frame.t, frame.t)
        new_ids.append(tid)
    m = len(frame.ids)
    w = np.zeros((len(frame.z), m + len(born) + 2))
    w[:, :m] = frame.w[:, :m]
    w[:, -2:] = frame.w[:, -2:]
    w[born] = 0.0
    w[born, m + np.arange(len(born))] = 1.0
    frame.ids = np.concatenate([frame.ids, np.array(new_ids, dtype=np.int64)])
    frame.w = w


def update_observation_counts(state: MapState) -> None:
    """n_obs of every track: Σ w over the window's frames plus the marginalised ones."""
    tids = state.sorted_ids()
    cnt = np.zeros(len(tids))
    fr = [f for f in state.window if len(f.ids)]
    if fr and len(tids):
        fids = np.concatenate([f.ids for f in fr])
        rows = np.minimum(np.searchsorted(tids, fids), len(tids) - 1)
        ok = tids[rows] == fids
        np.add.at(cnt, rows[ok], np.concatenate([f.w[:, :len(f.ids)].sum(0) for f in fr])[ok])
    for tid, c in zip(tids.tolist(), cnt.tolist()):
        tr = state.tracks[tid]
        tr.n_obs = tr.out_w + c


def hard_assignment(state: MapState, frame: Frame) -> list[int]:
    """The most probable landmark id of each detection of ``frame`` (-1: birth/clutter); a track
    taking a detection with weight ≥ 0.5 counts as seen at the frame's step."""
    assign = []
    for k in range(len(frame.z)):
        j = int(np.argmax(frame.w[k]))
        if j < len(frame.ids):
            tid = int(frame.ids[j])
            assign.append(tid)
            if tid in state.tracks and frame.w[k, j] >= 0.5:
                state.tracks[tid].last_seen = frame.t
        else:
            assign.append(-1)
    return assign


def count_expected(state: MapState, cfg: EMConfig) -> None:
    """Add one expected observation to every track within the sensor's range and FOV of the
    current pose (nothing without ``sensor_range`` and ``sensor_fov``)."""
    ids = list(state.tracks)
    if cfg.sensor_range is None or cfg.sensor_fov is None or not ids:
        return
    pos = np.array([state.tracks[i].pos for i in ids])
    rel = world_to_robot_rows(np.broadcast_to(state.poses[-1], (len(ids), 3)), pos)
    # geometry.in_field_of_view on the robot-frame points (one transform for all)
    vis = ((rel[:, 0] ** 2 + rel[:, 1] ** 2 <= cfg.sensor_range ** 2)
           & (np.abs(np.arctan2(rel[:, 1], rel[:, 0])) <= 0.5 * cfg.sensor_fov))
    for i, v in zip(ids, vis):
        state.tracks[i].n_expected += int(v)


def prune(state: MapState, cfg: EMConfig) -> None:
    """Remove the tracks with too little evidence for their age or their times in view."""
    dead = []
    for tid, tr in state.tracks.items():
        age = state.t - tr.created
        if age >= cfg.prune_age and tr.n_obs < cfg.prune_min_obs:
            dead.append(tid)
        elif (tr.n_expected >= cfg.prune_min_expected
              and tr.n_obs / tr.n_expected < cfg.prune_ratio):
            dead.append(tid)
    if dead:
        remove_tracks(state, set(dead))


def merge_duplicates(state: MapState, cfg: EMConfig, compatible: MergeRule) -> None:
    """Merge pairs of tracks that are statistically the same point (``cfg.merge_chi2``) and that
    ``compatible`` allows, closest pair first."""
    ids = sorted(state.tracks)
    if len(ids) < 2:
        return
    pos, cov = state.track_arrays(ids)
    d = pos[:, None] - pos[None]
    sc = cov[:, None] + cov[None]
    det = sc[..., 0, 0] * sc[..., 1, 1] - sc[..., 0, 1] ** 2
    d2 = (sc[..., 1, 1] * d[..., 0] ** 2 - 2 * sc[..., 0, 1] * d[..., 0] * d[..., 1]
          + sc[..., 0, 0] * d[..., 1] ** 2) / det
    iu, ju = np.nonzero(d2 < cfg.merge_chi2)
    upper = iu < ju
    iu, ju = iu[upper], ju[upper]
    if len(iu) == 0:
        return
    # class evidence of the tracks in candidate pairs only (most steps have a pair that stays)
    involved = np.unique(np.concatenate([iu, ju]))
    sub = np.asarray(ids, dtype=np.int64)[involved]
    ev = class_evidence_array(state, sub)
    class_ev = {} if ev is None else {tid: ev[r] for r, tid in enumerate(sub.tolist())}
    gone: set = set()
    for i, j in sorted(zip(iu, ju), key=lambda p: d2[p[0], p[1]]):
        a, b = ids[i], ids[j]  # a is older (smaller id)
        if a in gone or b in gone or not compatible(a, b, class_ev):
            continue
        absorb(state, state.tracks[a], state.tracks[b])
        gone.add(b)
    for b in gone:
        del state.tracks[b]


def absorb(state: MapState, ta: Track, tb: Track) -> None:
    """Merge track ``tb`` into ``ta`` (information-weighted position, summed evidence); the
    window's columns of ``tb`` move to ``ta``. The caller removes ``tb`` from the tracks."""
    ia, ib = np.linalg.inv(ta.cov), np.linalg.inv(tb.cov)
    ta.cov = np.linalg.inv(ia + ib)
    ta.pos = ta.cov @ (ia @ ta.pos + ib @ tb.pos)
    pinfo = ta.prior_info + tb.prior_info
    if np.linalg.det(pinfo) > 1e-12:
        ta.prior_mean = np.linalg.solve(pinfo, ta.prior_info @ ta.prior_mean
                                        + tb.prior_info @ tb.prior_mean)
    ta.prior_info = pinfo
    ta.prior_sqrt = prior_sqrt_info(pinfo[None])[0]
    for attr in ("out_class", "out_feat"):
        va, vb = getattr(ta, attr), getattr(tb, attr)
        setattr(ta, attr, vb if va is None else (va if vb is None else va + vb))
    ta.out_feat_w += tb.out_feat_w
    ta.out_w += tb.out_w
    ta.n_obs += tb.n_obs
    ta.n_expected = max(ta.n_expected, tb.n_expected)
    ta.created = min(ta.created, tb.created)
    ta.last_seen = max(ta.last_seen, tb.last_seen)
    for f in state.window:
        hb = np.flatnonzero(f.ids == tb.id)
        if len(hb) == 0:
            continue
        ha = np.flatnonzero(f.ids == ta.id)
        if len(ha):
            f.w[:, ha[0]] += f.w[:, hb[0]]
            keep = np.ones(f.w.shape[1], dtype=bool)
            keep[hb[0]] = False
            f.w = f.w[:, keep]
            f.ids = np.delete(f.ids, hb[0])
        else:
            f.ids = f.ids.copy()
            f.ids[hb[0]] = ta.id


def remove_tracks(state: MapState, dead: set) -> None:
    """Delete the tracks ``dead``; their weight in the window's frames becomes clutter."""
    for tid in dead:
        del state.tracks[tid]
    for f in state.window:
        if len(f.ids) == 0:
            continue
        keep = np.array([int(i) not in dead for i in f.ids])
        if keep.all():
            continue
        lost = f.w[:, :len(f.ids)][:, ~keep].sum(1)
        w = np.concatenate([f.w[:, :len(f.ids)][:, keep], f.w[:, -2:]], axis=1)
        w[:, -1] += lost  # their mass becomes clutter
        f.ids = f.ids[keep]
        f.w = w
