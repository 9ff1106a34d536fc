r"""Front end: EM semantic SLAM with probabilistic data association (paper Sec. IV-A).

:class:`SemanticEMMapper` runs, for every keyframe t,

1. prediction  x_t = x_{t−1} ⊕ u_t   (odometry u_t = (dx, dy, dθ) in the frame of x_{t−1});
2. EM over the sliding window of the last W keyframes, ``em_iterations`` times (default once:
   ``incremental_em``, the iterations carry on from step to step):
   E-step  w^t_{kj} ∝ Σ_{D∈𝔻_t(k,j)} Π_k p(s^p_k | x_t, l^p_{β_k}) p_ψ(μ^{sC}_k | l^c_{β_k})
           (Eq. 9) for the new frame and the window frames whose weights may be stale;
   births  a detection whose birth weight is ≥ ``birth_weight`` starts a landmark at its position;
   M-step  𝒳, l^p = argmin Σ −w log p(s^p | x, l^p) over the window (Eq. 10),
           l^c_j = argmin_c Σ −w log p_ψ(μ | c);
3. track lifecycle: observation counts, merging of duplicates, pruning of landmarks with little
   evidence; the frame leaving the window is marginalised into landmark priors.

The semantic belief used in the E-step of frame t is the *cavity* belief: the class evidence of
the landmark without frame t's own contribution, so a detection does not vote for itself.

The stages live in their own modules, each a set of functions over the mapper's
:class:`~vfe.slam.state.MapState` (as Stone Soup keeps predictor, associator, initiator/deleter
and updater apart):

================================  ================================================================
:mod:`vfe.slam.config`            :class:`EMConfig`, its fields grouped by concern
:mod:`vfe.slam.state`             tracks, window frames, poses (:class:`~vfe.slam.state.MapState`)
:mod:`vfe.slam.estep`             which frames to associate, drift-inflated landmark covariances,
                                  association weights (frame by frame and batched)
:mod:`vfe.slam.association`       the weights themselves: permanents, subset DP, k-best, BP
:mod:`vfe.slam.evidence`          class evidence, cavity beliefs, feature means
:mod:`vfe.slam.lifecycle`         birth, observation counts, merging, pruning of landmarks
:mod:`vfe.slam.mstep`             window least squares, landmark covariances, marginalisation
:mod:`vfe.slam.optimise`          the least-squares solvers (scipy TRF, Levenberg–Marquardt)
:mod:`vfe.slam.covariance`,       closed-form 2×2 covariance algebra; SE(2) transforms
:mod:`vfe.slam.geometry`
================================  ================================================================

:class:`MapperBase` runs the stages in order and keeps the per-step timings; its subclasses
choose the association: :class:`SemanticEMMapper` here, the baselines of
:mod:`vfe.slam.baselines` override only :meth:`MapperBase._associate`. The per-step cost is
bounded by the window (W poses, the landmarks seen in it), not by the episode: ``timings`` reports
``solve_variables`` per step. The speed flags of :class:`EMConfig` and what they cost and gain are
in ``docs/results/association.md``.
"""

from __future__ import annotations

import time

import numpy as np

# The lines marked F401 re-export names that were importable from this module before it was
# split into the stage modules (``from vfe.slam.mapper import _rotate_cov`` and the like).
from . import estep, evidence, lifecycle, mstep
from .association import (  # noqa: F401
    association_weights,
    association_weights_grouped,
    frame_log_likelihoods,
    window_log_likelihoods,
)
from .config import EMConfig
from .covariance import inv2 as _inv2  # noqa: F401
from .covariance import prior_sqrt_info as _prior_sqrt_info  # noqa: F401
from .covariance import rotate_cov as _rotate_cov  # noqa: F401
from .covariance import sqrt_info2 as _sqrt_info2  # noqa: F401
from .geometry import robot_to_world, se2_compose, world_to_robot_rows  # noqa: F401
from .landmarks import Detection, Landmark, stack_detections
from .optimise import WindowProblem, accumulate_class_evidence, solve_window, solve_window_gn  # noqa: F401
from .state import Frame as _Frame
from .state import MapState, empty_frame, new_frame
from .state import Track as _Track  # noqa: F401
from .state import validate_pose as _validate_pose

__all__ = ["EMConfig", "MapperBase", "SemanticEMMapper"]



def _state_attr(name: str) -> property:
    """Read access ``mapper._<name>`` to ``mapper.state.<name>`` (the pre-split attribute names)."""
    return property(lambda self: getattr(self.state, name), doc=f"``self.state.{name}``")


class MapperBase:
    """Common machinery of every mapper; subclasses implement :meth:`_associate`.

    ``state`` (:class:`~vfe.slam.state.MapState`) holds the estimates; ``_t``, ``_poses``,
    ``_tracks``, ``_window``, ``_next_id``, ``_n_classes``, ``_feature_dim`` and
    ``_oldest_prior`` read its fields.
    """

    iterations_attr = "em_iterations"

    _t = _state_attr("t")
    _poses = _state_attr("poses")
    _tracks = _state_attr("tracks")
    _window = _state_attr("window")
    _next_id = _state_attr("next_id")
    _n_classes = _state_attr("n_classes")
    _feature_dim = _state_attr("feature_dim")
    _oldest_prior = _state_attr("oldest_prior")

    def __init__(self, config: EMConfig | None = None):
        self.config = config if config is not None else EMConfig()
        self.reset()

    # -- public interface -------------------------------------------------------------------------
    def reset(self, pose0=(0.0, 0.0, 0.0)) -> None:
        """Forget the map; the first pose is ``pose0`` = (x, y, yaw)."""
        pose0 = _validate_pose("pose0", pose0)
        self.state = MapState(
            poses=[pose0], window=[empty_frame(0)],
            oldest_prior=(pose0.copy(), np.diag(1.0 / np.asarray(self.config.pose0_sigma))))
        self._timings: list[dict] = []
        self._last_assignment: list[int] = []
        self._lm_cache = None
        self._odo_sqrt_info = np.diag(1.0 / np.asarray(self.config.odometry_sigma, dtype=float))

    def step(self, odometry, detections: list[Detection]) -> None:
        """Process one keyframe: odometry (dx, dy, dyaw) in the previous robot frame, detections."""
        t0 = time.perf_counter()
        st, cfg = self.state, self.config
        odometry = _validate_pose("odometry", odometry)
        if not isinstance(detections, (list, tuple)):
            raise ValueError(f"detections must be a list of Detection, got {type(detections).__name__}")
        z, cov, ll, feat = stack_detections(list(detections), st.n_classes, st.feature_dim)
        if ll is not None:
            st.n_classes = ll.shape[1]
        if feat is not None:
            st.feature_dim = feat.shape[1]
        st.t += 1
        st.poses.append(se2_compose(st.poses[-1], odometry))  # prediction
        frame = new_frame(st.t, odometry, z, cov, ll, feat)
        st.window.append(frame)
        self._lm_cache = None
        if len(st.window) > cfg.window:
            mstep.marginalise(st, cfg, st.window.pop(0))
        self._timing = {"e_step_ms": 0.0, "m_step_ms": 0.0, "solves": 0, "solve_variables": 0,
                        "solve_iterations": 0, "associated_frames": 0}
        if len(z) or not cfg.skip_empty_frames:
            self._process(frame)
        self._bookkeeping(frame)
        self._timing["total_ms"] = 1e3 * (time.perf_counter() - t0)
        self._timings.append(self._timing)

    @property
    def pose(self) -> np.ndarray:
        return self.state.poses[-1].copy()

    @property
    def poses(self) -> np.ndarray:
        """(T+1, 3) pose estimates of every step (those that left the window are frozen)."""
        return np.array(self.state.poses)

    @property
    def landmarks(self) -> list[Landmark]:
        """Snapshot of the map (fresh objects; the arrays are computed once per step)."""
        st = self.state
        if self._lm_cache is None:
            ids = np.array(list(st.tracks), dtype=np.int64)
            order = np.argsort(ids, kind="stable")
            sorted_ids = ids[order]
            lb = evidence.class_logbeliefs(st, self.config, sorted_ids)
            fm = evidence.feature_means(st, sorted_ids)
            rows = np.empty(len(ids), dtype=np.int64)
            rows[order] = np.arange(len(ids))
            self._lm_cache = (ids, rows, lb, fm)
        ids, rows, lb, fm = self._lm_cache
        out = []
        for tid, r in zip(ids.tolist(), rows.tolist()):
            tr = st.tracks[tid]
            out.append(Landmark._trusted(
                tid, tr.pos.copy(), tr.cov.copy(), None if lb is None else lb[r].copy(),
                None if fm is None or fm[1][r] <= 0 else fm[0][r] / fm[1][r], tr.n_obs,
                tr.last_seen, tr.created))
        return out

    def landmark_positions(self, confirmed_only: bool = False) -> dict[int, np.ndarray]:
        """{id: position (2,)}: a cheap view of the map (no belief/feature assembly)."""
        lim = self.config.confirm_min_obs if confirmed_only else -np.inf
        return {tid: tr.pos.copy() for tid, tr in self.state.tracks.items() if tr.n_obs >= lim}

    @property
    def confirmed_landmarks(self) -> list[Landmark]:
        """Landmarks with at least ``confirm_min_obs`` effective observations (the map proper;
        the others are tentative and may still be pruned)."""
        return [lm for lm in self.landmarks if lm.n_obs >= self.config.confirm_min_obs]

    @property
    def timings(self) -> list[dict]:
        """Per-step timings (ms): e_step_ms, m_step_ms, total_ms; and problem sizes: solves
        (M-steps run), solve_variables (variables of the last M-step's least squares, 0 if none),
        solve_iterations (linearisations / residual evaluations, summed), associated_frames
        (frames associated, summed over EM iterations)."""
        return list(self._timings)

    @property
    def last_assignment(self) -> list[int]:
        """Hard assignment of the last frame's detections: landmark id, or -1 (clutter/unassigned)."""
        return list(self._last_assignment)

    # -- hooks ------------------------------------------------------------------------------------
    def _associate(self, frame: _Frame, ids: np.ndarray, class_ev: dict):
        """Weights (K, M+2) of ``frame`` over the tracks ``ids`` (+ birth, clutter)."""
        raise NotImplementedError

    def _iterations(self) -> int:
        return 1

    def _reassociate(self) -> bool:
        return False

    def _merge_compatible(self, a: int, b: int, class_ev: dict) -> bool:
        """Whether tracks ``a`` and ``b`` may be one object (geometry already agrees)."""
        return True

    def _associate_frames(self, frames: list, ids: np.ndarray) -> None:
        """E-step of ``frames`` (all with detections) against the tracks ``ids``: sets f.ids, f.w.
        Default: :meth:`_associate` frame by frame, with the class evidence before any update."""
        class_ev = evidence.class_evidence(self.state)
        for f in frames:
            f.w = self._associate(f, ids, class_ev)
            f.ids = ids

    # -- EM loop ----------------------------------------------------------------------------------
    def _process(self, frame: _Frame) -> None:
        """The EM iterations of one step: E-step of the frames that need it, births, M-step."""
        st, cfg = self.state, self.config
        tol = cfg.reassociate_tol
        for it in range(self._iterations()):
            again = it > 0 or getattr(cfg, "incremental_em", False)
            targets = st.window if (again and self._reassociate()) else [frame]
            t0 = time.perf_counter()
            ids = st.sorted_ids()
            targets = [f for f in targets if len(f.z)]
            if tol is not None and len(targets) > 1:
                # the newest frame always: its first E-step saw the predicted pose and not the
                # landmarks its own detections started
                need = self._stale_frames(targets, tol)
                targets = [f for f, q in zip(targets, need) if q or f is frame]
            if targets:
                self._associate_frames(targets, ids)
                self._timing["associated_frames"] += len(targets)
            lifecycle.births(st, cfg, frame)
            if tol is not None and targets:
                estep.snapshot(st, cfg, targets)
            self._timing["e_step_ms"] += 1e3 * (time.perf_counter() - t0)
            t0 = time.perf_counter()
            solved = mstep.m_step(st, cfg, self._odo_sqrt_info)
            if solved is not None:
                self._timing["solves"] += 1
                self._timing["solve_variables"] = solved[0]
                self._timing["solve_iterations"] += solved[1]
            self._timing["m_step_ms"] += 1e3 * (time.perf_counter() - t0)

    def _bookkeeping(self, frame: _Frame) -> None:
        """Track lifecycle after the EM: counts, hard assignment, merging, times in view, pruning."""
        st, cfg = self.state, self.config
        lifecycle.update_observation_counts(st)
        self._last_assignment = lifecycle.hard_assignment(st, frame)
        if cfg.merge_chi2 is not None:
            lifecycle.merge_duplicates(st, cfg, self._merge_compatible)
        lifecycle.count_expected(st, cfg)
        lifecycle.prune(st, cfg)

    # -- views used by subclasses and tests -------------------------------------------------------
    def _track_arrays(self, ids, frame: _Frame | None = None):
        """:func:`vfe.slam.estep.predicted_track_arrays` of this mapper's state."""
        return estep.predicted_track_arrays(self.state, self.config, ids, frame)

    def _stale_frames(self, frames: list, tol: float) -> np.ndarray:
        """:func:`vfe.slam.estep.stale_frames` of this mapper's state."""
        return estep.stale_frames(self.state, self.config, frames, tol)

    _to_robot = staticmethod(world_to_robot_rows)


class SemanticEMMapper(MapperBase):
    """EM semantic SLAM with exact (permanent) / k-best probabilistic data association.

    ``EMConfig.use_semantics=False`` gives the geometry-only EM of Bowman et al. without labels in
    the E-step (labels are still accumulated for reporting)."""

    def _iterations(self) -> int:
        return int(self.config.em_iterations)

    def _reassociate(self) -> bool:
        return bool(self.config.reassociate_window)

    def _merge_compatible(self, a: int, b: int, class_ev: dict) -> bool:
        if not self.config.use_semantics or a not in class_ev or b not in class_ev:
            return True
        return int(np.argmax(class_ev[a])) == int(np.argmax(class_ev[b]))

    def _associate_frames(self, frames: list, ids: np.ndarray) -> None:
        if not self.config.batch_estep:
            return super()._associate_frames(frames, ids)
        estep.batched_weights(self.state, self.config, frames, ids)

    def _associate(self, frame: _Frame, ids: np.ndarray, class_ev: dict) -> np.ndarray:
        return estep.frame_weights(self.state, self.config, frame, ids, class_ev)
