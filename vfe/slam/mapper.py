r"""Front end: EM semantic SLAM with probabilistic data association (paper Sec. IV-A).

:class:`SemanticEMMapper` runs, for every keyframe t,

1. prediction  x_t = x_{t−1} ⊕ u_t   (odometry u_t = (dx, dy, dθ) in the frame of x_{t−1});
2. EM over the sliding window of the last W keyframes, ``em_iterations`` times (default once:
   ``incremental_em``, the iterations carry on from step to step):
   E-step  w^t_{kj} ∝ Σ_{D∈𝔻_t(k,j)} Π_k p(s^p_k | x_t, l^p_{β_k}) p_ψ(μ^{sC}_k | l^c_{β_k})
           (Eq. 9, :mod:`vfe.slam.association`), for the new frame and every frame of the window
           (``reassociate_window``; only the frames whose weights may be stale,
           ``reassociate_tol``, and the new frame; without ``incremental_em`` the first
           iteration sees only the new frame);
   births  a detection whose birth weight is ≥ ``birth_weight`` starts a landmark at its position;
   M-step  𝒳, l^p = argmin Σ −w log p(s^p | x, l^p) over the window (Eq. 10,
           :mod:`vfe.slam.optimise`), l^c_j = argmin_c Σ −w log p_ψ(μ | c);
3. pruning of landmarks with little evidence: younger than ``prune_age`` steps is a grace period,
   after it a landmark needs ``prune_min_obs`` effective observations, and (when the sensor's
   range/FOV is configured) at least ``prune_ratio`` observations per time it was in view.

The semantic belief used in the E-step of frame t is the *cavity* belief: the class evidence of
the landmark without frame t's own contribution, so a detection does not vote for itself.

:class:`MapperBase` holds everything that is not association (prediction, window bookkeeping,
M-step, births, label/feature accumulation, marginalisation, pruning, timings); the baselines in
:mod:`vfe.slam.baselines` only override :meth:`MapperBase._associate`.

Per-step cost (the environment calls :meth:`MapperBase.step` once per frame, ≤ 10 landmarks,
0–4 detections). Where the time went before (cProfile, env replay): ~55 % in
``scipy.optimize.least_squares`` (≈1 ms fixed overhead per call, 2 calls per step), ~35 % in the
E-step (one ``association_weights`` call per window frame and EM iteration, each with scipy's
``connected_components`` and a Ryser permanent even for one-detection components), the rest in
per-factor / per-landmark Python loops and 2×2 ``np.linalg`` calls. What it does now, each behind
an :class:`EMConfig` flag whose default the benchmark shows is as good:

* ``solver="gn"``: dense Levenberg–Marquardt on the normal equations with the analytic Jacobian,
  warm-started (:func:`vfe.slam.optimise.solve_window_gn`; same optimum as scipy to ~1e-7);
* ``batch_estep=True``: one vectorised likelihood pass over every detection of the frames being
  associated, closed-form weights for one-detection components, the other exact components
  batched through a subset DP (:func:`vfe.slam.association.association_weights_grouped`;
  identical weights to the frame loop);
* ``skip_empty_frames=True``: a frame without detections is prediction + window slide only;
* ``reassociate_tol=0.5`` (approximate): the re-association pass keeps the cached weights of a
  window frame whose predicted landmark positions h(x_t, l_j) moved by < 0.5 σ since its last
  E-step (and whose R + P_j changed by < 50 %) and that no new landmark can reach; the new
  frame is always re-associated. 10×5 benchmark: 11 → ~5 frames associated per step; default
  benchmark accuracy within 0.002 of re-associating every frame (0.1 σ: same; 0.25 σ alike);
* ``solver_step_tol_abs=1e-3`` (approximate): GN stops after an accepted step ≤ 1e-3 m/rad and
  forms the Jacobian at a trial point only once it is accepted (10×5: 5.1 → 2.9 linearisations
  per step, with the tolerance above; estimates within 2e-4 of the tight optimum);
* ``em_iterations=1, incremental_em=True`` (a schedule, not an approximation of one step's EM):
  each step runs one E-step over the new and the stale window frames and one M-step, so the
  window's EM iterations continue across steps instead of being repeated twice within each.
  Synthetic sweep of `benchmarks/bench_association.py` (5 seeds), association accuracy vs the
  two-iteration schedule: σ 0.1: 0.971 vs 0.970, σ 0.2: 0.947 vs 0.942, σ 0.3: 0.902 vs 0.880,
  no clutter: 0.979 vs 0.971, clutter 2.5: 0.919 vs 0.937; per-step time 1.6–2.2× lower;
* always on (exact): cached per-frame factor blocks, class votes and R⁻¹, closed-form 2×2
  inverses / Cholesky factors, vectorised marginalisation / class evidence / feature means /
  staleness snapshots, and :attr:`MapperBase.landmarks` built once per step;
* ``kernels="auto"`` (exact): with all of the above the step was still ~2,000 NumPy calls on
  arrays of 5–500 elements, their overhead the cost; the E-step weights, the window likelihoods
  and the LM solve run as Numba kernels (:mod:`vfe.slam._kernels`, same results to ~1e-12 as the
  NumPy code, which stays as the reference). 10×5 benchmark: 2.1–2.8 → 1.1–1.2 ms a step;
* ``exact_max_detections=6`` (exact, replaces an approximation): a component of ≤ 6 detections
  is solved exactly by the subset DP whatever its number of landmarks, instead of by k-best
  above ``exact_max_size``; at clutter 2.5 / frame this was a third of the step.

The per-step cost is bounded by the window (W poses, the landmarks seen in it), not by the
episode: ``timings`` reports ``solve_variables`` per step (the benchmark's long-episode check).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from . import _kernels
from .association import (
    association_weights,
    association_weights_grouped,
    frame_log_likelihoods,
    window_log_likelihoods,
)
from .geometry import robot_to_world, se2_compose
from .landmarks import Detection, Landmark, stack_detections
from .optimise import (
    WindowProblem,
    accumulate_class_evidence,
    solve_window,
    solve_window_gn,
)


@dataclass
class EMConfig:
    """All thresholds and noise models of the mappers (the baselines use the same config)."""

    # noise models
    odometry_sigma: tuple = (0.05, 0.05, 0.02)  # std of (dx, dy, dθ) per step
    pose0_sigma: tuple = (1e-4, 1e-4, 1e-4)  # prior on the first pose (fixes the gauge)
    window_prior_sigma: tuple = (0.05, 0.05, 0.02)  # prior on the oldest pose once the window slides
    # association
    gate_chi2: float = 13.82  # χ²(2) 99.9 %: pairs beyond are impossible
    birth_density: float = 0.05  # λ_birth, 1/m² in the robot frame
    clutter_density: float = 0.02  # λ_clutter, 1/m²
    use_semantics: bool = True
    semantic_mode: str = "belief"  # "belief": Σ_c b_j(c) p(μ|c); "label": p(μ | argmax b_j)
    semantic_temperature: float = 1.0  # scales log p_ψ(μ|c) (1 = the paper's model)
    class_log_prior: tuple | None = None  # log π(c); None = uniform
    association_method: str = "auto"  # "auto" | "exact" | "kbest" | "brute"
    exact_max_size: int = 12  # exact permanent when M_c + K_c ≤ this, else k-best
    # ... or exact (subset DP, O(M_c K_c 2^K_c)) when K_c ≤ this, whatever M_c: in clutter a few
    # detections gated to many tentative landmarks stay exact, and cheaper than k-best (0: off)
    exact_max_detections: int = 6
    k_best: int = 50
    # components of more detections than this use belief propagation instead of k-best
    # (association._bp_component): a frame of 200 mutually gated detections costs milliseconds,
    # not seconds (None: always k-best, unbounded)
    kbest_max_detections: int | None = 16
    # EM / window
    em_iterations: int = 1
    reassociate_window: bool = True
    # incremental_em: the first E-step of a step also re-associates the window's frames (those
    # that reassociate_tol finds stale), with the estimates of the previous step's M-step, so
    # each step is one full window EM iteration and the iterations continue across steps
    # (incremental EM over the sliding window, Neal & Hinton 1998). With em_iterations = 1 this
    # halves the cost; `benchmarks/bench_association.py` compares it with the two-iteration
    # schedule (False: the first E-step sees only the new frame).
    incremental_em: bool = True
    window: int = 10  # keyframes in the optimisation window
    birth_weight: float = 0.5
    # "unexplained": a landmark starts when w_birth + w_clutter ≥ birth_weight (tentative until
    # confirmed, pruned if not re-observed); "birth": when w_birth ≥ birth_weight alone
    birth_rule: str = "unexplained"
    min_factor_weight: float = 1e-3  # detection factors with smaller weight are dropped
    max_nfev: int = 20  # most residual evaluations (scipy) / linearisations (gn) per M-step
    # speed (the environment calls step() once per frame; see docs of each flag)
    # solver: "gn" = Levenberg–Marquardt on the dense normal equations, warm-started
    # (optimise.solve_window_gn, same optimum as "scipy" to ~1e-7, ~10-50× cheaper per call);
    # "scipy" = scipy.optimize.least_squares TRF (optimise.solve_window), the reference
    solver: str = "gn"
    # kernels: "auto" = the compiled (Numba) E-step weights, window likelihoods and "gn" solve
    # when numba imports (and $VFE_DISABLE_NUMBA is not set), else NumPy; "numba" = require them;
    # "numpy" = the NumPy reference code (same results to ~1e-12, see vfe/slam/_kernels.py)
    kernels: str = "auto"
    solver_tol: float = 1e-8  # relative step / cost-decrease tolerance of either solver
    # skip_empty_frames: a frame without detections only predicts the pose (x_t = x_{t-1} ⊕ u_t)
    # and slides the window; no E-step and no M-step (which would only re-fit the window after
    # the marginalisation of its oldest frame: a small shift, caught up at the next detection).
    # False: run the full EM on every frame.
    skip_empty_frames: bool = True
    # batch_estep: associate all frames of an EM iteration in one vectorised pass (likelihoods
    # of every window detection against every landmark at once, closed-form weights for
    # one-detection components); exactly the per-frame E-step, only faster. False: frame loop.
    batch_estep: bool = True
    # reassociate_tol (in detection σ = sqrt(min_k tr R_k / 2) of the frame; None = off): in the
    # re-association pass (EM iteration ≥ 1 with reassociate_window) a window frame keeps its
    # cached weights unless, since its last E-step, the predicted robot-frame position
    # h(x_t, l_j) of a landmark it weights (w ≥ min_factor_weight) moved by more than this
    # (relative pose-landmark motion: a common shift of the window does not count), or the
    # trace of its innovation covariance R + P_j changed by more than this fraction, a landmark
    # it weighted was removed/merged, or a landmark unknown to it was born within a
    # conservative gate of one of its detections; the newest frame is always re-associated
    # (letting it keep its first E-step too, a fixed-point stop, lost 0.012 accuracy at clutter
    # 2.5/frame in the default benchmark).
    # A shift of tol·σ changes a log-likelihood by ≤ tol·(r/σ) nats. None: every window frame,
    # every iteration. (The cavity class belief of an old frame also changes by the new
    # frame's votes; that alone does not trigger a re-association.)
    reassociate_tol: float | None = 0.5
    # solver_step_tol_abs (metres / radians; 0 = off): the "gn" solver stops after an accepted
    # step whose largest component is ≤ this (quadratic convergence: what is left is far below
    # it), tied to the measurement noise (σ ≥ 0.05 m, odometry ≥ 0.005 per step). Not for scipy.
    solver_step_tol_abs: float = 1e-3
    drift_inflation: bool = True  # inflate P_j by the odometry drift since l_j was last seen
    drift_max_steps: int = 100
    # landmark management
    prune_age: int = 10
    prune_min_obs: float = 2.0
    sensor_range: float | None = None
    sensor_fov: float | None = None  # full angle, radians
    prune_min_expected: int = 6
    prune_ratio: float = 0.3
    confirm_min_obs: float = 3.0  # landmarks with fewer effective observations are tentative
    merge_chi2: float | None = 9.21  # merge two landmarks if Δᵀ(P_i + P_j)⁻¹Δ < this (None: never)

    def __post_init__(self):
        for name in ("odometry_sigma", "pose0_sigma", "window_prior_sigma"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (3,) or not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise ValueError(f"EMConfig.{name} must be 3 positive numbers, got {v}")
            if np.any(v < 1e-9) or np.any(v > 1e6):  # 1/σ² must stay far from float64 overflow
                raise ValueError(f"EMConfig.{name} must lie in [1e-9, 1e6] (metres / radians), got {v}")
        for name in ("gate_chi2", "birth_density", "clutter_density", "semantic_temperature"):
            if not getattr(self, name) > 0:
                raise ValueError(f"EMConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.semantic_mode not in ("belief", "label"):
            raise ValueError(f"EMConfig.semantic_mode must be 'belief' or 'label', "
                             f"got {self.semantic_mode!r}")
        if self.association_method not in ("auto", "exact", "kbest", "brute"):
            raise ValueError(f"EMConfig.association_method invalid: {self.association_method!r}")
        if self.kernels not in ("auto", "numba", "numpy"):
            raise ValueError(f"EMConfig.kernels must be 'auto', 'numba' or 'numpy', got {self.kernels!r}")
        if self.solver not in ("gn", "scipy"):
            raise ValueError(f"EMConfig.solver must be 'gn' or 'scipy', got {self.solver!r}")
        if self.reassociate_tol is not None and not self.reassociate_tol >= 0:
            raise ValueError(f"EMConfig.reassociate_tol must be >= 0 or None, "
                             f"got {self.reassociate_tol}")
        if not self.solver_step_tol_abs >= 0:
            raise ValueError(f"EMConfig.solver_step_tol_abs must be >= 0, "
                             f"got {self.solver_step_tol_abs}")
        if not self.solver_tol > 0:
            raise ValueError(f"EMConfig.solver_tol must be > 0, got {self.solver_tol}")
        if self.kbest_max_detections is not None and not int(self.kbest_max_detections) >= 1:
            raise ValueError(f"EMConfig.kbest_max_detections must be >= 1 or None, "
                             f"got {self.kbest_max_detections}")
        if int(self.exact_max_detections) < 0:
            raise ValueError(f"EMConfig.exact_max_detections must be >= 0, got {self.exact_max_detections}")
        for name in ("em_iterations", "window", "exact_max_size", "k_best", "max_nfev"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"EMConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.birth_rule not in ("unexplained", "birth"):
            raise ValueError(f"EMConfig.birth_rule must be 'unexplained' or 'birth', "
                             f"got {self.birth_rule!r}")
        if not 0 < self.birth_weight <= 1:
            raise ValueError(f"EMConfig.birth_weight must be in (0, 1], got {self.birth_weight}")


@dataclass
class _Track:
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
class _Frame:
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
    factor_cache: tuple | None = None  # (w, ids, factors) of MapperBase._frame_factors
    votes_cache: tuple | None = None  # (w, ids, votes) of MapperBase._frame_votes
    # state at the last E-step (EMConfig.reassociate_tol): (ids object, all track ids (sorted),
    # detections in the world (K, 2), weighted track ids, their positions)
    assoc_state: tuple | None = None


def _inv2(a: np.ndarray) -> np.ndarray:
    """Inverse of a stack (..., 2, 2) of 2×2 matrices in closed form."""
    det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    out = np.empty_like(a)
    out[..., 0, 0] = a[..., 1, 1]
    out[..., 1, 1] = a[..., 0, 0]
    out[..., 0, 1] = -a[..., 0, 1]
    out[..., 1, 0] = -a[..., 1, 0]
    return out / det[..., None, None]


def _sqrt_info2(cov: np.ndarray) -> np.ndarray:
    """W = L⁻¹ (cov = L Lᵀ, L lower triangular) of a stack (n, 2, 2) of SPD matrices in closed
    form: optimise.sqrt_information for 2×2 (Cholesky + inverse), without LAPACK calls."""
    l00 = np.sqrt(cov[:, 0, 0])
    l10 = cov[:, 1, 0] / l00
    l11 = np.sqrt(cov[:, 1, 1] - l10 * l10)
    out = np.zeros_like(cov)
    out[:, 0, 0] = 1.0 / l00
    out[:, 1, 0] = -l10 / (l00 * l11)
    out[:, 1, 1] = 1.0 / l11
    return out


def _rotate_cov(theta, a: np.ndarray) -> np.ndarray:
    """R(θ) a R(θ)ᵀ for a stack (n, 2, 2) and angles θ (n,) or a scalar."""
    if _kernels.HAVE_NUMBA:
        a = np.ascontiguousarray(a, dtype=float)
        return _kernels.rotate_cov(np.broadcast_to(np.asarray(theta, float), (len(a),)).copy(), a)
    c, s = np.cos(theta), np.sin(theta)
    r = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    return r @ a @ np.swapaxes(r, -1, -2)


def _prior_sqrt_info(info: np.ndarray) -> np.ndarray:
    """Upper Cholesky factors Lᵀ (Lᵀ L = Λ) of a stack (n, 2, 2) of landmark prior informations,
    in closed form; zeros where Λ has zero trace (no prior)."""
    a = info[:, 0, 0] + 1e-12
    b = info[:, 0, 1]
    d = info[:, 1, 1] + 1e-12
    has = (info[:, 0, 0] + info[:, 1, 1]) > 0
    l00 = np.sqrt(np.where(has, a, 1.0))
    l10 = b / l00
    l11 = np.sqrt(np.maximum(d - l10 * l10, 0.0))
    out = np.zeros_like(info)
    out[:, 0, 0] = np.where(has, l00, 0.0)
    out[:, 0, 1] = np.where(has, l10, 0.0)
    out[:, 1, 1] = np.where(has, l11, 0.0)
    return out


def _validate_pose(name, v):
    a = np.asarray(v, dtype=float)
    if a.shape != (3,):
        raise ValueError(f"{name} must have shape (3,) = (x, y, yaw), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite (no NaN/inf), got {a}")
    return a.copy()


class MapperBase:
    """Common machinery of every mapper; subclasses implement :meth:`_associate`."""

    iterations_attr = "em_iterations"

    def __init__(self, config: EMConfig | None = None):
        self.config = config if config is not None else EMConfig()
        self.reset()

    # -- public interface -------------------------------------------------------------------------
    def reset(self, pose0=(0.0, 0.0, 0.0)) -> None:
        pose0 = _validate_pose("pose0", pose0)
        self._t = 0
        self._poses = [pose0]
        self._tracks: dict[int, _Track] = {}
        self._next_id = 0
        self._n_classes: int | None = None
        self._feature_dim: int | None = None
        empty = np.zeros((0, 2))
        self._window: list[_Frame] = [_Frame(0, None, empty, np.zeros((0, 2, 2)),
                                             np.zeros((0, 2, 2)), None, None)]
        self._oldest_prior = (pose0.copy(), np.diag(1.0 / np.asarray(self.config.pose0_sigma)))
        self._timings: list[dict] = []
        self._last_assignment: list[int] = []
        self._lm_cache = None
        self._odo_sqrt_info = np.diag(1.0 / np.asarray(self.config.odometry_sigma, dtype=float))

    def step(self, odometry, detections: list[Detection]) -> None:
        """Process one keyframe: odometry (dx, dy, dyaw) in the previous robot frame, detections."""
        t0 = time.perf_counter()
        odometry = _validate_pose("odometry", odometry)
        if not isinstance(detections, (list, tuple)):
            raise ValueError(f"detections must be a list of Detection, got {type(detections).__name__}")
        z, cov, ll, feat = stack_detections(list(detections), self._n_classes, self._feature_dim)
        if ll is not None:
            self._n_classes = ll.shape[1]
        if feat is not None:
            self._feature_dim = feat.shape[1]
        self._t += 1
        self._poses.append(se2_compose(self._poses[-1], odometry))
        k = len(z)
        frame = _Frame(self._t, odometry, z, cov, _sqrt_info2(cov) if k else cov.copy(), ll,
                       feat, np.zeros(0, dtype=np.int64), np.tile([[0.0, 1.0]], (k, 1)))
        if k:
            frame.rinv = _inv2(cov)
            if ll is not None:
                frame.ll0 = np.where(np.isnan(ll), 0.0, ll)
            if feat is not None:
                frame.feat_ok = ~np.any(np.isnan(feat), axis=1)
                frame.feat0 = np.where(frame.feat_ok[:, None], feat, 0.0)
        self._window.append(frame)
        self._lm_cache = None
        if len(self._window) > self.config.window:
            self._marginalise(self._window.pop(0))
        self._timing = {"e_step_ms": 0.0, "m_step_ms": 0.0, "solves": 0, "solve_variables": 0,
                        "solve_iterations": 0, "associated_frames": 0}
        if k or not self.config.skip_empty_frames:
            self._process(frame)
        self._bookkeeping(frame)
        self._timing["total_ms"] = 1e3 * (time.perf_counter() - t0)
        self._timings.append(self._timing)

    @property
    def pose(self) -> np.ndarray:
        return self._poses[-1].copy()

    @property
    def poses(self) -> np.ndarray:
        """(T+1, 3) pose estimates of every step (those that left the window are frozen)."""
        return np.array(self._poses)

    @property
    def landmarks(self) -> list[Landmark]:
        """Snapshot of the map (fresh objects; the arrays are computed once per step)."""
        if self._lm_cache is None:
            ids = np.array(list(self._tracks), dtype=np.int64)
            order = np.argsort(ids, kind="stable")
            sorted_ids = ids[order]
            ev = self._class_evidence_array(sorted_ids)
            lb = None
            if ev is not None:
                lb = ev + self._class_log_prior()[None]
                lb = lb - np.logaddexp.reduce(lb, axis=1, keepdims=True)
            fm = self._feature_means(sorted_ids)
            rows = np.empty(len(ids), dtype=np.int64)
            rows[order] = np.arange(len(ids))
            self._lm_cache = (ids, rows, lb, fm)
        ids, rows, lb, fm = self._lm_cache
        out = []
        for tid, r in zip(ids.tolist(), rows.tolist()):
            tr = self._tracks[tid]
            out.append(Landmark._trusted(
                tid, tr.pos.copy(), tr.cov.copy(), None if lb is None else lb[r].copy(),
                None if fm is None or fm[1][r] <= 0 else fm[0][r] / fm[1][r], tr.n_obs,
                tr.last_seen, tr.created))
        return out

    def landmark_positions(self, confirmed_only: bool = False) -> dict[int, np.ndarray]:
        """{id: position (2,)}: a cheap view of the map (no belief/feature assembly)."""
        lim = self.config.confirm_min_obs if confirmed_only else -np.inf
        return {tid: tr.pos.copy() for tid, tr in self._tracks.items() if tr.n_obs >= lim}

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

    # -- EM loop ----------------------------------------------------------------------------------
    def _associate_frames(self, frames: list, ids: np.ndarray) -> None:
        """E-step of ``frames`` (all with detections) against the tracks ``ids``: sets f.ids, f.w.
        Default: :meth:`_associate` frame by frame, with the class evidence before any update."""
        class_ev = self._class_evidence()
        for f in frames:
            f.w = self._associate(f, ids, class_ev)
            f.ids = ids

    def _process(self, frame: _Frame) -> None:
        tol = self.config.reassociate_tol
        for it in range(self._iterations()):
            again = it > 0 or getattr(self.config, "incremental_em", False)
            targets = self._window if (again and self._reassociate()) else [frame]
            t0 = time.perf_counter()
            ids = np.array(sorted(self._tracks), dtype=np.int64)
            targets = [f for f in targets if len(f.z)]
            if tol is not None and len(targets) > 1:
                # the newest frame always: its first E-step saw the predicted pose and not the
                # landmarks its own detections started (measured: skipping it costs accuracy)
                need = self._stale_frames(targets, tol)
                targets = [f for f, q in zip(targets, need) if q or f is frame]
            if targets:
                self._associate_frames(targets, ids)
                self._timing["associated_frames"] += len(targets)
            self._births(frame)
            if tol is not None and targets:
                self._snapshot(targets)
            self._timing["e_step_ms"] += 1e3 * (time.perf_counter() - t0)
            t0 = time.perf_counter()
            self._m_step()
            self._timing["m_step_ms"] += 1e3 * (time.perf_counter() - t0)

    def _track_state(self):
        ids = np.array(sorted(self._tracks), dtype=np.int64)
        trs = [self._tracks[int(i)] for i in ids]
        pos = np.array([t.pos for t in trs]).reshape(-1, 2)
        return ids, trs, pos

    @staticmethod
    def _to_robot(poses, pts):
        """h(x_n, l_n) for rows of poses (n, 3) and points (n, 2)."""
        if _kernels.HAVE_NUMBA:
            return _kernels.to_robot(np.ascontiguousarray(poses, dtype=float),
                                     np.ascontiguousarray(pts, dtype=float))
        c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        dx, dy = pts[:, 0] - poses[:, 0], pts[:, 1] - poses[:, 1]
        return np.stack([c * dx + s * dy, c * dy - s * dx], axis=1)

    def _snapshot(self, frames: list) -> None:
        """Remember what the E-step of ``frames`` saw (for :meth:`_stale_frames`)."""
        ids, trs, pos = self._track_state()
        mfw = self.config.min_factor_weight
        ptr_all = np.array([t.cov[0, 0] + t.cov[1, 1] for t in trs])
        wids = [f.ids[(f.w[:, :len(f.ids)] >= mfw).any(axis=0)] for f in frames]
        nw = [len(w) for w in wids]
        if sum(nw) == 0:
            for f, wid in zip(frames, wids):
                f.assoc_state = (f.ids, self._t, wid, np.zeros((0, 2)),
                                 0.5 * float(np.min(f.cov[:, 0, 0] + f.cov[:, 1, 1])), np.zeros(0))
            return
        rows = np.searchsorted(ids, np.concatenate(wids))
        poses = np.repeat(np.array([self._poses[f.t] for f in frames]), nw, axis=0)
        h = self._to_robot(poses, pos[rows])
        ptr = ptr_all[rows]
        start = 0
        for f, wid, k in zip(frames, wids, nw):
            sig2 = 0.5 * float(np.min(f.cov[:, 0, 0] + f.cov[:, 1, 1]))
            f.assoc_state = (f.ids, self._t, wid, h[start:start + k], sig2, ptr[start:start + k])
            start += k

    def _stale_frames(self, frames: list, tol: float) -> np.ndarray:
        """Which of ``frames`` may have stale cached weights (``EMConfig.reassociate_tol``)."""
        n = len(frames)
        need = np.zeros(n, dtype=bool)
        ids, trs, pos = self._track_state()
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
            poses = np.array([self._poses[f.t] for f in frames])
            d2 = np.sum((self._to_robot(poses[fi], pos[rows]) - hs) ** 2, axis=1)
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
                poses = np.array([self._poses[f.t] for f in sub])[g]
                m = len(ids)
                h = self._to_robot(np.repeat(poses, m, axis=0), np.tile(pos, (len(z), 1)))
                d2 = np.sum((z[:, None] - h.reshape(len(z), m, 2)) ** 2, axis=2)
                hit = (d2 <= self.config.gate_chi2 * (dtr[:, None] + ntr[None])) & newer[cand][g]
                need[cand[np.unique(g[hit.any(axis=1)])]] = True
        return need

    def _track_arrays(self, ids, frame: _Frame | None = None):
        """Positions (M, 2) and covariances (M, 2, 2) of the tracks ``ids``. With ``frame`` (for
        association) and ``drift_inflation``, each covariance grows by the odometry drift
        accumulated since the landmark was last seen, n = t − last_seen steps:
        ``n (σ_x² + σ_y²)/2 + n (d σ_θ)²`` (isotropic, d = distance from the robot). The marginalised
        landmark priors ignore the pose–landmark correlation, so without this term a landmark met
        again after a loop looks far more certain relative to the robot than it is."""
        trs = [self._tracks[int(i)] for i in ids]
        pos = np.array([t.pos for t in trs]).reshape(-1, 2)
        cov = np.array([t.cov for t in trs]).reshape(-1, 2, 2)
        if frame is not None and self.config.drift_inflation and len(ids):
            last = np.array([t.last_seen for t in trs], dtype=float)
            var = self._drift_variance(pos, last, np.array([frame.t]),
                                       self._poses[frame.t][None, :2])[0]
            cov = cov + var[:, None, None] * np.eye(2)[None]
        return pos, cov

    def _drift_variance(self, pos, last_seen, t, xy) -> np.ndarray:
        """Drift variance (R, M) of the tracks at ``pos`` (M, 2), last seen at ``last_seen`` (M,),
        seen from frames at steps ``t`` (R,) and robot positions ``xy`` (R, 2)."""
        cfg = self.config
        sx, sy, sth = np.asarray(cfg.odometry_sigma, dtype=float)
        n = np.clip(np.asarray(t, float)[:, None] - last_seen[None], 0, cfg.drift_max_steps)
        d2 = ((pos[None, :, 0] - xy[:, 0:1]) ** 2 + (pos[None, :, 1] - xy[:, 1:2]) ** 2)
        return n * (0.5 * (sx**2 + sy**2) + d2 * sth**2)

    def _births(self, frame: _Frame) -> None:
        if len(frame.z) == 0:
            return
        new_mass = frame.w[:, -2] + (frame.w[:, -1] if self.config.birth_rule == "unexplained" else 0)
        born = np.flatnonzero(new_mass >= self.config.birth_weight)
        if len(born) == 0:
            return
        pose = self._poses[frame.t]
        world = robot_to_world(pose, frame.z[born])
        c, s = np.cos(pose[2]), np.sin(pose[2])
        r = np.array([[c, -s], [s, c]])
        new_ids = []
        for b, p in zip(born, world):
            tid = self._next_id
            self._next_id += 1
            self._tracks[tid] = _Track(tid, p, r @ frame.cov[b] @ r.T, frame.t, frame.t)
            new_ids.append(tid)
        m = len(frame.ids)
        w = np.zeros((len(frame.z), m + len(born) + 2))
        w[:, :m] = frame.w[:, :m]
        w[:, -2:] = frame.w[:, -2:]
        w[born] = 0.0
        w[born, m + np.arange(len(born))] = 1.0
        frame.ids = np.concatenate([frame.ids, np.array(new_ids, dtype=np.int64)])
        frame.w = w

    # -- M-step -----------------------------------------------------------------------------------
    def _frame_factors(self, f: _Frame):
        """Detection factors of a frame for the M-step, cached until its weights change:
        (track id (F,), z (F, 2), sqrt(w)·W (F, 2, 2), track ids of the columns with a factor (J,),
        Σ_k w_kj R_k⁻¹ of those columns in the robot frame (J, 2, 2))."""
        c = f.factor_cache
        if c is not None and c[0] is f.w and c[1] is f.ids:
            return c[2]
        nid = len(f.ids)
        out = None
        if len(f.z) and nid:
            wl = f.w[:, :nid]
            ok = wl >= self.config.min_factor_weight
            kk, jj = np.nonzero(ok)
            if len(kk):
                cols = np.flatnonzero(ok.any(axis=0))  # == columns with max w ≥ min_factor_weight
                out = (f.ids[jj], f.z[kk], np.sqrt(wl[kk, jj])[:, None, None] * f.sqrt_info[kk],
                       f.ids[cols], np.einsum("kj,kab->jab", wl[:, cols], f.rinv))
        f.factor_cache = (f.w, f.ids, out)
        return out

    def _m_step(self) -> None:
        cfg = self.config
        frames = self._window
        ft, fz, fs, ct, ca, nfac, ncol = [], [], [], [], [], [], []
        for f in frames:
            fac = self._frame_factors(f)
            if fac is None:
                nfac.append(0)
                ncol.append(0)
                continue
            ft.append(fac[0])
            fz.append(fac[1])
            fs.append(fac[2])
            ct.append(fac[3])
            ca.append(fac[4])
            nfac.append(len(fac[0]))
            ncol.append(len(fac[3]))
        if not ft:
            return
        p = len(frames)
        fp = np.repeat(np.arange(p), nfac)
        cf = np.repeat(np.arange(p), ncol)
        ft = np.concatenate(ft)
        # the landmarks with a factor, sorted, and each factor's row among them (np.unique with
        # return_inverse, by a lookup table over the track ids: ids are < self._next_id)
        present = np.zeros(self._next_id, dtype=bool)
        present[ft] = True
        lm_ids = np.flatnonzero(present)
        remap = np.cumsum(present) - 1
        fl = remap[ft]
        nl = len(lm_ids)
        trs = [self._tracks[i] for i in lm_ids.tolist()]
        lm0 = np.array([t.pos for t in trs]).reshape(nl, 2)
        prior_mean = np.array([t.prior_mean for t in trs]).reshape(nl, 2)
        pinfo = np.array([t.prior_info for t in trs]).reshape(nl, 2, 2)
        psqrt = np.array([t.prior_sqrt for t in trs]).reshape(nl, 2, 2)
        poses0 = np.array([self._poses[f.t] for f in frames])
        odo = np.array([f.odom for f in frames[1:]]).reshape(p - 1, 3)
        pr = WindowProblem(
            poses=poses0, pose_prior_mean=self._oldest_prior[0],
            pose_prior_sqrt_info=self._oldest_prior[1], odometry=odo,
            odometry_sqrt_info=self._odo_sqrt_info,
            landmarks=lm0, landmark_prior_mean=prior_mean,
            landmark_prior_sqrt_info=psqrt, factor_pose=fp,
            factor_landmark=fl, factor_z=np.concatenate(fz).reshape(-1, 2),
            factor_sqrt_info=np.concatenate(fs).reshape(-1, 2, 2))
        if cfg.solver == "gn":
            poses, lms, res = solve_window_gn(pr, max_iterations=cfg.max_nfev, tol=cfg.solver_tol,
                                              step_tol_abs=cfg.solver_step_tol_abs,
                                              kernels=cfg.kernels)
            iters = res.iterations
        else:
            poses, lms, res = solve_window(pr, max_nfev=cfg.max_nfev, tol=cfg.solver_tol)
            iters = int(res.nfev)
        self._timing["solves"] += 1
        self._timing["solve_variables"] = 3 * p + 2 * nl
        self._timing["solve_iterations"] += iters
        for f, x in zip(frames, poses):
            self._poses[f.t] = x
        # landmark positions and covariances P_j = (Λ_prior + Σ w H_tᵀ R⁻¹ H_t)⁻¹
        rot = _rotate_cov(poses[cf, 2], np.concatenate(ca))
        info = pinfo.copy()
        np.add.at(info, remap[np.concatenate(ct)], rot)
        det = info[:, 0, 0] * info[:, 1, 1] - info[:, 0, 1] * info[:, 1, 0]
        cov = _inv2(info)
        cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
        for a_, tr in enumerate(trs):
            tr.pos = lms[a_]
            if det[a_] > 1e-12:
                tr.cov = cov[a_]

    # -- bookkeeping ------------------------------------------------------------------------------
    def _class_log_prior(self) -> np.ndarray:
        c = self._n_classes
        if self.config.class_log_prior is not None:
            return np.asarray(self.config.class_log_prior, dtype=float)
        return np.full(c, -np.log(c)) if c else np.zeros(0)

    def _frame_class_evidence(self, f: _Frame) -> dict:
        out = {}
        if f.ll is None or len(f.ids) == 0:
            return out
        ev = accumulate_class_evidence(f.w[:, :len(f.ids)], f.ll)
        for j, tid in enumerate(f.ids):
            out[int(tid)] = ev[j]
        return out

    @staticmethod
    def _columns(ids: np.ndarray, f: _Frame):
        """Rows of ``f.ids`` in the sorted track ids ``ids`` and a mask of those present."""
        if len(ids) == 0:
            return np.zeros(len(f.ids), dtype=np.int64), np.zeros(len(f.ids), dtype=bool)
        rows = np.minimum(np.searchsorted(ids, f.ids), len(ids) - 1)
        return rows, ids[rows] == f.ids

    @staticmethod
    def _frame_votes(f: _Frame) -> np.ndarray:
        """(len(f.ids), C) Σ_k w_kj log p_ψ(μ_k | c) of a frame's columns (f.ll0 must be set),
        cached until its weights change (every change of f.w / f.ids makes new arrays)."""
        c = f.votes_cache
        if c is not None and c[0] is f.w and c[1] is f.ids:
            return c[2]
        e = f.w[:, :len(f.ids)].T @ f.ll0
        f.votes_cache = (f.w, f.ids, e)
        return e

    def _class_evidence_array(self, ids: np.ndarray, skip: _Frame | None = None):
        """(M, C) Σ_{t,k} w_kj log p_ψ(μ_k | c) of the tracks ``ids`` (sorted), marginalised + window
        frames (without ``skip``), or None before any class log-likelihood was seen."""
        if self._n_classes is None:
            return None
        ev = np.zeros((len(ids), self._n_classes))
        out = [(r, oc) for r, oc in enumerate(self._tracks[tid].out_class for tid in ids.tolist())
               if oc is not None]
        if out:
            ev[[r for r, _ in out]] = [oc for _, oc in out]
        fids = [f.ids for f in self._window if f is not skip and f.ll0 is not None and len(f.ids)]
        if fids and len(ids):
            votes = [self._frame_votes(f) for f in self._window
                     if f is not skip and f.ll0 is not None and len(f.ids)]
            fids = np.concatenate(fids)
            rows = np.minimum(np.searchsorted(ids, fids), len(ids) - 1)
            ok = ids[rows] == fids
            np.add.at(ev, rows[ok], np.concatenate(votes)[ok])
        return ev

    def _class_evidence(self) -> dict:
        """Σ_{t,k} w_kj log p_ψ(μ_k | c) for every track (marginalised + window frames)."""
        if self._n_classes is None:
            return {}
        ids = np.array(sorted(self._tracks), dtype=np.int64)
        ev = self._class_evidence_array(ids)
        return {tid: ev[r] for r, tid in enumerate(ids.tolist())}

    def _feature_means(self, ids: np.ndarray):
        """(Σ w μ (M, D), Σ w (M,)) of the tracks ``ids`` (sorted), or None without features."""
        if self._feature_dim is None:
            return None
        fs = np.zeros((len(ids), self._feature_dim))
        fw = np.zeros(len(ids))
        for r, tid in enumerate(ids.tolist()):
            tr = self._tracks[tid]
            if tr.out_feat is not None:
                fs[r] = tr.out_feat
            fw[r] = tr.out_feat_w
        for f in self._window:
            if f.feat0 is None or len(f.ids) == 0:
                continue
            rows, ok = self._columns(ids, f)
            w = f.w[:, :len(f.ids)] * f.feat_ok[:, None]
            fs[rows[ok]] += (w.T @ f.feat0)[ok]
            fw[rows[ok]] += w.sum(0)[ok]
        return fs, fw

    def _feature_mean(self, tr: _Track):
        fm = self._feature_means(np.array([tr.id], dtype=np.int64))
        if fm is None or fm[1][0] <= 0:
            return None
        return fm[0][0] / fm[1][0]

    def _marginalise(self, f: _Frame) -> None:
        """Fold a frame leaving the window into per-landmark priors and accumulators."""
        if len(f.z) and len(f.ids):
            nid = len(f.ids)
            wl = f.w[:, :nid]
            wsum = wl.sum(0)
            cols = np.flatnonzero(wsum >= self.config.min_factor_weight)
            cols = [j for j in cols.tolist() if int(f.ids[j]) in self._tracks]
            if cols:
                info = _rotate_cov(self._poses[f.t][2],
                                   np.einsum("kj,kab->jab", wl[:, cols], f.rinv))
                ev = wl[:, cols].T @ f.ll0 if f.ll0 is not None else None
                if f.feat0 is not None:
                    wf = wl[:, cols] * f.feat_ok[:, None]
                    fsum, fw = wf.T @ f.feat0, wf.sum(0)
                trs = [self._tracks[int(f.ids[j])] for j in cols]
                new_info = np.array([tr.prior_info for tr in trs]) + info
                new_sqrt = _prior_sqrt_info(new_info)  # one closed-form batch for all columns
                for a, j in enumerate(cols):
                    tr = trs[a]
                    tr.prior_info = new_info[a]
                    tr.prior_sqrt = new_sqrt[a]
                    tr.prior_mean = tr.pos.copy()
                    tr.out_w += float(wsum[j])
                    if ev is not None:
                        tr.out_class = ev[a] + (tr.out_class if tr.out_class is not None else 0.0)
                    if f.feat0 is not None:
                        tr.out_feat = fsum[a] if tr.out_feat is None else tr.out_feat + fsum[a]
                        tr.out_feat_w += float(fw[a])
        oldest = self._window[0]
        sig = np.asarray(self.config.window_prior_sigma, dtype=float)
        self._oldest_prior = (self._poses[oldest.t].copy(), np.diag(1.0 / sig))

    def _bookkeeping(self, frame: _Frame) -> None:
        cfg = self.config
        # observation counts over the window + marginalised
        tids = np.array(sorted(self._tracks), dtype=np.int64)
        cnt = np.zeros(len(tids))
        fr = [f for f in self._window if len(f.ids)]
        if fr and len(tids):
            fids = np.concatenate([f.ids for f in fr])
            rows = np.minimum(np.searchsorted(tids, fids), len(tids) - 1)
            ok = tids[rows] == fids
            np.add.at(cnt, rows[ok], np.concatenate([f.w[:, :len(f.ids)].sum(0) for f in fr])[ok])
        for tid, c in zip(tids.tolist(), cnt.tolist()):
            tr = self._tracks[tid]
            tr.n_obs = tr.out_w + c
        # hard assignment of the new frame
        assign = []
        for k in range(len(frame.z)):
            j = int(np.argmax(frame.w[k]))
            if j < len(frame.ids):
                tid = int(frame.ids[j])
                assign.append(tid)
                if tid in self._tracks and frame.w[k, j] >= 0.5:
                    self._tracks[tid].last_seen = frame.t
            else:
                assign.append(-1)
        self._last_assignment = assign
        if cfg.merge_chi2 is not None:
            self._merge_duplicates()
        # expected observations and pruning
        ids = list(self._tracks)
        if cfg.sensor_range is not None and cfg.sensor_fov is not None and ids:
            pos = np.array([self._tracks[i].pos for i in ids])
            rel = self._to_robot(np.broadcast_to(self._poses[-1], (len(ids), 3)), pos)
            # geometry.in_field_of_view on the robot-frame points (one transform for all)
            vis = ((rel[:, 0] ** 2 + rel[:, 1] ** 2 <= cfg.sensor_range ** 2)
                   & (np.abs(np.arctan2(rel[:, 1], rel[:, 0])) <= 0.5 * cfg.sensor_fov))
            for i, v in zip(ids, vis):
                self._tracks[i].n_expected += int(v)
        dead = []
        for tid, tr in self._tracks.items():
            age = self._t - tr.created
            if age >= cfg.prune_age and tr.n_obs < cfg.prune_min_obs:
                dead.append(tid)
            elif (tr.n_expected >= cfg.prune_min_expected
                  and tr.n_obs / tr.n_expected < cfg.prune_ratio):
                dead.append(tid)
        if dead:
            self._remove_tracks(set(dead))

    def _merge_compatible(self, a: int, b: int, class_ev: dict) -> bool:
        """Whether tracks ``a`` and ``b`` may be one object (geometry already agrees)."""
        return True

    def _merge_duplicates(self) -> None:
        """Merge pairs of landmarks that are statistically the same point: EM cannot remove a
        duplicate by itself (each frame's detection is shared between the two, and both stay)."""
        ids = sorted(self._tracks)
        if len(ids) < 2:
            return
        pos, cov = self._track_arrays(ids)
        d = pos[:, None] - pos[None]
        sc = cov[:, None] + cov[None]
        det = sc[..., 0, 0] * sc[..., 1, 1] - sc[..., 0, 1] ** 2
        d2 = (sc[..., 1, 1] * d[..., 0] ** 2 - 2 * sc[..., 0, 1] * d[..., 0] * d[..., 1]
              + sc[..., 0, 0] * d[..., 1] ** 2) / det
        iu, ju = np.nonzero(d2 < self.config.merge_chi2)
        upper = iu < ju
        iu, ju = iu[upper], ju[upper]
        if len(iu) == 0:
            return
        # class evidence of the tracks in candidate pairs only (most steps have a pair that stays)
        involved = np.unique(np.concatenate([iu, ju]))
        sub = np.asarray(ids, dtype=np.int64)[involved]
        ev = self._class_evidence_array(sub)
        class_ev = {} if ev is None else {tid: ev[r] for r, tid in enumerate(sub.tolist())}
        gone: set = set()
        for i, j in sorted(zip(iu, ju), key=lambda p: d2[p[0], p[1]]):
            a, b = ids[i], ids[j]  # a is older (smaller id)
            if a in gone or b in gone or not self._merge_compatible(a, b, class_ev):
                continue
            self._absorb(self._tracks[a], self._tracks[b])
            gone.add(b)
        for b in gone:
            del self._tracks[b]

    def _absorb(self, ta: _Track, tb: _Track) -> None:
        """Merge track ``tb`` into ``ta`` (information-weighted position, summed evidence)."""
        ia, ib = np.linalg.inv(ta.cov), np.linalg.inv(tb.cov)
        ta.cov = np.linalg.inv(ia + ib)
        ta.pos = ta.cov @ (ia @ ta.pos + ib @ tb.pos)
        pinfo = ta.prior_info + tb.prior_info
        if np.linalg.det(pinfo) > 1e-12:
            ta.prior_mean = np.linalg.solve(pinfo, ta.prior_info @ ta.prior_mean
                                            + tb.prior_info @ tb.prior_mean)
        ta.prior_info = pinfo
        ta.prior_sqrt = _prior_sqrt_info(pinfo[None])[0]
        for attr in ("out_class", "out_feat"):
            va, vb = getattr(ta, attr), getattr(tb, attr)
            setattr(ta, attr, vb if va is None else (va if vb is None else va + vb))
        ta.out_feat_w += tb.out_feat_w
        ta.out_w += tb.out_w
        ta.n_obs += tb.n_obs
        ta.n_expected = max(ta.n_expected, tb.n_expected)
        ta.created = min(ta.created, tb.created)
        ta.last_seen = max(ta.last_seen, tb.last_seen)
        for f in self._window:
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

    def _remove_tracks(self, dead: set) -> None:
        for tid in dead:
            del self._tracks[tid]
        for f in self._window:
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
        cfg = self.config
        m = len(ids)
        trs = [self._tracks[int(i)] for i in ids]
        pos = np.array([t.pos for t in trs]).reshape(m, 2)
        cov = np.array([t.cov for t in trs]).reshape(m, 2, 2)
        nk = [len(f.z) for f in frames]
        group = np.repeat(np.arange(len(frames)), nk)
        fposes = np.array([self._poses[f.t] for f in frames])
        z = np.concatenate([f.z for f in frames])
        dcov = np.concatenate([f.cov for f in frames])
        lm_var = None
        if cfg.drift_inflation and m:
            last = np.array([t.last_seen for t in trs], dtype=float)
            lm_var = self._drift_variance(pos, last, np.array([f.t for f in frames]),
                                          fposes[:, :2])[group]
        det_ll = belief = prior = None
        if cfg.use_semantics and self._n_classes is not None and any(
                f.ll is not None for f in frames):
            c = self._n_classes
            det_ll = np.concatenate([f.ll if f.ll is not None else np.full((len(f.z), c), np.nan)
                                     for f in frames])
            prior = self._class_log_prior()
            if m:
                ev = self._class_evidence_array(ids)
                cav = np.broadcast_to(ev, (len(frames), m, c)).copy()
                for i, f in enumerate(frames):  # cavity: remove this frame's own votes
                    if f.ll0 is not None and len(f.ids):
                        rows, ok = self._columns(ids, f)
                        cav[i, rows[ok]] -= self._frame_votes(f)[ok]
                cav += prior
                cav -= np.logaddexp.reduce(cav, axis=2, keepdims=True)
                belief = cav[group]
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

    def _associate(self, frame: _Frame, ids: np.ndarray, class_ev: dict) -> np.ndarray:
        cfg = self.config
        pos, cov = self._track_arrays(ids, frame)
        belief = None
        if cfg.use_semantics and frame.ll is not None and len(ids):
            own = self._frame_class_evidence(frame)  # cavity: remove this frame's own votes
            prior = self._class_log_prior()
            belief = np.empty((len(ids), self._n_classes))
            for a, tid in enumerate(ids):
                e = class_ev.get(int(tid), np.zeros(self._n_classes)) - own.get(int(tid), 0.0)
                e = e + prior
                belief[a] = e - np.logaddexp.reduce(e)
        loglik, lb, lc = frame_log_likelihoods(
            self._poses[frame.t], frame.z, frame.cov, pos, cov, det_class_loglik=frame.ll,
            lm_class_logbelief=belief, birth_density=cfg.birth_density,
            clutter_density=cfg.clutter_density, gate_chi2=cfg.gate_chi2,
            use_semantics=cfg.use_semantics, semantic_mode=cfg.semantic_mode,
            semantic_temperature=cfg.semantic_temperature,
            class_log_prior=None if cfg.class_log_prior is None else self._class_log_prior())
        res = association_weights(loglik, lb, lc, method=cfg.association_method,
                                  exact_max_size=cfg.exact_max_size, k_best=cfg.k_best,
                                  exact_max_detections=cfg.exact_max_detections,
                                  kbest_max_detections=cfg.kbest_max_detections)
        return res.weights
