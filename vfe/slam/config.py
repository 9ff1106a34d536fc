r"""Configuration of the mappers: :class:`EMConfig`, one flat dataclass read in groups.

Every field is a flat keyword argument (``EMConfig(gate_chi2=9.21, window=8)``, what the YAML
configs, the environment's ``mapper`` section and ``dataclasses.replace`` pass). For reading, the
fields fall into the groups of :data:`GROUPS`, one per concern of the mapper:

``noise``        motion and prior noise models (the predictor and the window's pose priors);
``association``  the E-step's measurement and clutter model and how its weights are computed;
``em``           the sliding-window EM schedule and which frames are re-associated;
``solver``       the M-step's least squares;
``lifecycle``    birth, confirmation, pruning and merging of landmarks;
``speed``        exact fast paths (compiled kernels, batching, skipping empty frames).

:meth:`EMConfig.from_dict` accepts both the flat form and the grouped one
(``{"association": {"gate_chi2": 9.21}, "window": 8}``) and refuses an unknown key naming the
valid ones; :meth:`EMConfig.to_dict` writes the flat form, :meth:`EMConfig.grouped` the grouped one.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Field names of :class:`EMConfig` by concern (every field is in exactly one group).
GROUPS: dict[str, tuple[str, ...]] = {
    "noise": ("odometry_sigma", "pose0_sigma", "window_prior_sigma", "drift_inflation",
              "drift_max_steps"),
    "association": ("gate_chi2", "birth_density", "clutter_density", "use_semantics",
                    "semantic_mode", "semantic_temperature", "class_log_prior", "association_method",
                    "exact_max_size", "exact_max_detections", "k_best", "kbest_max_detections"),
    "em": ("window", "em_iterations", "reassociate_window", "incremental_em", "reassociate_tol",
           "min_factor_weight"),
    "solver": ("solver", "solver_tol", "solver_step_tol_abs", "max_nfev"),
    "lifecycle": ("birth_weight", "birth_rule", "confirm_min_obs", "prune_age", "prune_min_obs",
                  "sensor_range", "sensor_fov", "prune_min_expected", "prune_ratio", "merge_chi2"),
    "speed": ("kernels", "skip_empty_frames", "batch_estep"),
}


@dataclass
class EMConfig:
    """All thresholds and noise models of the mappers (the baselines use the same config).

    The fields are flat keyword arguments; the comments below group them as :data:`GROUPS` does.
    """

    # -- noise: motion and prior models ---------------------------------------------------------
    odometry_sigma: tuple = (0.05, 0.05, 0.02)  # std of (dx, dy, dθ) per step
    pose0_sigma: tuple = (1e-4, 1e-4, 1e-4)  # prior on the first pose (fixes the gauge)
    window_prior_sigma: tuple = (0.05, 0.05, 0.02)  # prior on the oldest pose once the window slides
    # inflate P_j by the odometry drift since l_j was last seen, for association (at most
    # drift_max_steps steps of it): the marginalised landmark priors ignore the pose-landmark
    # correlation, so a landmark met again after a loop would look too certain without it
    drift_inflation: bool = True
    drift_max_steps: int = 100
    # -- association: the E-step's model and method ----------------------------------------------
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
    # (association._bp_component), whose cost grows polynomially, not combinatorially, with the
    # component (None: always k-best, unbounded)
    kbest_max_detections: int | None = 16
    # -- em: the schedule over the sliding window ------------------------------------------------
    window: int = 10  # keyframes in the optimisation window
    em_iterations: int = 1
    reassociate_window: bool = True  # EM iterations after the first re-associate the window
    # incremental_em: the first E-step of a step also re-associates the window's frames (those
    # that reassociate_tol finds stale), with the estimates of the previous step's M-step, so
    # each step is one full window EM iteration and the iterations continue across steps
    # (incremental EM over the sliding window, Neal & Hinton 1998); with em_iterations = 1 this
    # halves the cost of the two-iteration schedule (False: the first E-step sees only the new
    # frame). docs/results/association.md compares the two.
    incremental_em: bool = True
    # reassociate_tol (in detection σ = sqrt(min_k tr R_k / 2) of the frame; None = off): in the
    # re-association pass a window frame keeps its cached weights unless, since its last
    # E-step, the predicted robot-frame position h(x_t, l_j) of a landmark it weights
    # (w ≥ min_factor_weight) moved by more than this (relative pose-landmark motion: a common
    # shift of the window does not count), or the trace of its innovation covariance R + P_j
    # changed by more than this fraction, a landmark it weighted was removed/merged, or a
    # landmark unknown to it was born within a conservative gate of one of its detections; the
    # newest frame is always re-associated (its first E-step saw the predicted pose and not the
    # landmarks its own detections started). A shift of tol·σ changes a log-likelihood by
    # ≤ tol·(r/σ) nats. None: every window frame, every iteration. (The cavity class belief of
    # an old frame also changes by the new frame's votes; that alone does not trigger a
    # re-association.)
    reassociate_tol: float | None = 0.5
    min_factor_weight: float = 1e-3  # detection factors with smaller weight are dropped
    # -- solver: the M-step's least squares ------------------------------------------------------
    # "gn" = Levenberg–Marquardt on the dense normal equations, warm-started
    # (optimise.solve_window_gn, the same optimum as "scipy" to ~1e-7, without scipy's fixed
    # per-call overhead); "scipy" = scipy.optimize.least_squares TRF (optimise.solve_window),
    # the reference
    solver: str = "gn"
    solver_tol: float = 1e-8  # relative step / cost-decrease tolerance of either solver
    # metres / radians (0 = off): the "gn" solver stops after an accepted step whose largest
    # component is ≤ this (quadratic convergence: what is left is far below it), tied to the
    # measurement noise (σ ≥ 0.05 m, odometry ≥ 0.005 per step). Not for scipy.
    solver_step_tol_abs: float = 1e-3
    max_nfev: int = 20  # most residual evaluations (scipy) / linearisations (gn) per M-step
    # -- lifecycle: birth, confirmation, pruning, merging of landmarks ---------------------------
    birth_weight: float = 0.5
    # "unexplained": a landmark starts when w_birth + w_clutter ≥ birth_weight (tentative until
    # confirmed, pruned if not re-observed); "birth": when w_birth ≥ birth_weight alone
    birth_rule: str = "unexplained"
    confirm_min_obs: float = 3.0  # landmarks with fewer effective observations are tentative
    prune_age: int = 10  # younger landmarks are never pruned for too few observations
    prune_min_obs: float = 2.0  # effective observations a landmark needs after prune_age steps
    sensor_range: float | None = None  # with sensor_fov: count the times a landmark was in view
    sensor_fov: float | None = None  # full angle, radians
    prune_min_expected: int = 6  # times in view before prune_ratio applies
    prune_ratio: float = 0.3  # least observations per time in view
    merge_chi2: float | None = 9.21  # merge two landmarks if Δᵀ(P_i + P_j)⁻¹Δ < this (None: never)
    # -- speed: exact fast paths -----------------------------------------------------------------
    # "auto" = the compiled (Numba) E-step weights, window likelihoods and "gn" solve when numba
    # imports (and $VFE_DISABLE_NUMBA is not set), else NumPy; "numba" = require them;
    # "numpy" = the NumPy reference code (same results to ~1e-12, see vfe/slam/_kernels.py)
    kernels: str = "auto"
    # a frame without detections only predicts the pose (x_t = x_{t-1} ⊕ u_t) and slides the
    # window; no E-step and no M-step (which would only re-fit the window after the
    # marginalisation of its oldest frame: a small shift, caught up at the next detection).
    # False: run the full EM on every frame.
    skip_empty_frames: bool = True
    # associate all frames of an EM iteration in one vectorised pass (likelihoods of every
    # window detection against every landmark at once, closed-form weights for one-detection
    # components); exactly the per-frame E-step, only faster. False: the frame loop.
    batch_estep: bool = True

    def __post_init__(self) -> None:
        for check in (_check_noise, _check_association, _check_em, _check_solver, _check_lifecycle,
                      _check_speed):
            check(self)

    # -- dict forms -------------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EMConfig:
        """An :class:`EMConfig` from flat keys and/or group sections (a mapping under a name of
        :data:`GROUPS` holding that group's keys). An unknown key, a key in the wrong group, or
        a key given twice is a :class:`ValueError` naming it and the valid ones."""
        if not isinstance(d, Mapping):
            raise ValueError(f"EMConfig.from_dict expects a mapping, got {type(d).__name__}")
        names = field_names()
        flat: dict[str, Any] = {}
        for key, value in d.items():
            if key in GROUPS and isinstance(value, Mapping):
                for sub, v in value.items():
                    if sub not in GROUPS[key]:
                        raise ValueError(f"EMConfig: unknown key {key}.{sub}; valid keys in {key}: "
                                         f"{', '.join(GROUPS[key])}")
                    _put(flat, sub, v)
            elif key in names:
                _put(flat, key, value)
            else:
                raise ValueError(f"EMConfig: unknown key {key!r}; valid keys: {', '.join(names)} "
                                 f"(or the groups {', '.join(GROUPS)})")
        return cls(**flat)

    def to_dict(self) -> dict[str, Any]:
        """The flat form: ``{field: value}`` (``EMConfig.from_dict(c.to_dict()) == c``)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def grouped(self) -> dict[str, dict[str, Any]]:
        """The grouped form: ``{group: {field: value}}`` (also accepted by :meth:`from_dict`)."""
        return {g: {n: getattr(self, n) for n in names} for g, names in GROUPS.items()}


def field_names() -> tuple[str, ...]:
    """The fields of :class:`EMConfig`, in declaration order."""
    return tuple(f.name for f in dataclasses.fields(EMConfig))


def _put(flat: dict, key: str, value: Any) -> None:
    if key in flat:
        raise ValueError(f"EMConfig: key {key!r} given twice (flat and in its group {_group_of(key)})")
    flat[key] = value


def _group_of(name: str) -> str:
    return next(g for g, names in GROUPS.items() if name in names)


# -- validation, by group ---------------------------------------------------------------------------
def _check_noise(c: EMConfig) -> None:
    for name in ("odometry_sigma", "pose0_sigma", "window_prior_sigma"):
        v = np.asarray(getattr(c, name), dtype=float)
        if v.shape != (3,) or not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise ValueError(f"EMConfig.{name} must be 3 positive numbers, got {v}")
        if np.any(v < 1e-9) or np.any(v > 1e6):  # 1/σ² must stay far from float64 overflow
            raise ValueError(f"EMConfig.{name} must lie in [1e-9, 1e6] (metres / radians), got {v}")


def _check_association(c: EMConfig) -> None:
    for name in ("gate_chi2", "birth_density", "clutter_density", "semantic_temperature"):
        if not getattr(c, name) > 0:
            raise ValueError(f"EMConfig.{name} must be > 0, got {getattr(c, name)}")
    if c.semantic_mode not in ("belief", "label"):
        raise ValueError(f"EMConfig.semantic_mode must be 'belief' or 'label', "
                         f"got {c.semantic_mode!r}")
    if c.association_method not in ("auto", "exact", "kbest", "brute"):
        raise ValueError(f"EMConfig.association_method invalid: {c.association_method!r}")
    if c.kbest_max_detections is not None and not int(c.kbest_max_detections) >= 1:
        raise ValueError(f"EMConfig.kbest_max_detections must be >= 1 or None, "
                         f"got {c.kbest_max_detections}")
    if int(c.exact_max_detections) < 0:
        raise ValueError(f"EMConfig.exact_max_detections must be >= 0, got {c.exact_max_detections}")
    _at_least_one(c, "exact_max_size", "k_best")


def _check_em(c: EMConfig) -> None:
    _at_least_one(c, "em_iterations", "window")
    if c.reassociate_tol is not None and not c.reassociate_tol >= 0:
        raise ValueError(f"EMConfig.reassociate_tol must be >= 0 or None, "
                         f"got {c.reassociate_tol}")


def _check_solver(c: EMConfig) -> None:
    if c.solver not in ("gn", "scipy"):
        raise ValueError(f"EMConfig.solver must be 'gn' or 'scipy', got {c.solver!r}")
    if not c.solver_step_tol_abs >= 0:
        raise ValueError(f"EMConfig.solver_step_tol_abs must be >= 0, "
                         f"got {c.solver_step_tol_abs}")
    if not c.solver_tol > 0:
        raise ValueError(f"EMConfig.solver_tol must be > 0, got {c.solver_tol}")
    _at_least_one(c, "max_nfev")


def _check_lifecycle(c: EMConfig) -> None:
    if c.birth_rule not in ("unexplained", "birth"):
        raise ValueError(f"EMConfig.birth_rule must be 'unexplained' or 'birth', "
                         f"got {c.birth_rule!r}")
    if not 0 < c.birth_weight <= 1:
        raise ValueError(f"EMConfig.birth_weight must be in (0, 1], got {c.birth_weight}")


def _check_speed(c: EMConfig) -> None:
    if c.kernels not in ("auto", "numba", "numpy"):
        raise ValueError(f"EMConfig.kernels must be 'auto', 'numba' or 'numpy', got {c.kernels!r}")


def _at_least_one(c: EMConfig, *names: str) -> None:
    for name in names:
        if int(getattr(c, name)) < 1:
            raise ValueError(f"EMConfig.{name} must be >= 1, got {getattr(c, name)}")
