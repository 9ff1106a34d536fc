r"""M-step: weighted nonlinear least squares over a sliding window (paper Eq. 10, Appendix I).

With the E-step weights fixed, the M-step of the paper splits into

    𝒳, l^p = argmin Σ_{t,k,j} −w^t_{kj} log p(s^p_k | x_t, l^p_j)          (geometry)
    l^c_j   = argmin_c Σ_{t,k} −w^t_{kj} log p_ψ(μ^{sC}_k | c)               (labels)

The geometric part, restricted to the window of the last W keyframes and completed with the
odometry factors and the approximate marginal of what left the window, is

    min  ‖x_{t0} ⊖ x̄_{t0}‖²_{Σ0⁻¹}                                   (prior on the oldest pose)
       + Σ_t ‖(x_{t−1}⁻¹ ⊕ x_t) ⊖ u_t‖²_{Q⁻¹}                          (odometry u_t)
       + Σ_j ‖l^p_j − l̄_j‖²_{Λ_j}                                        (landmark priors)
       + Σ_{t,k,j} w^t_{kj} ‖h(x_t, l^p_j) − s^p_k‖²_{R_k⁻¹}             (weighted detections)

where ``h(x, l) = R(θ)ᵀ(l − p)``. Frames leaving the window are marginalised approximately: the
next oldest pose gets a fixed prior around its current estimate (``window_prior_sigma``) and the
information ``Σ w H_tᵀ R_k⁻¹ H_t`` of the dropped detections is folded into a Gaussian prior on
each landmark around its current estimate (ignoring pose–landmark correlation). The per-step cost
is therefore bounded by the window, not by the episode length; landmarks without a factor in the
window are constants and keep their estimates.

Solver: ``scipy.optimize.least_squares`` (trust-region reflective) on the factor graph's sparse
Jacobian. The pattern (:func:`_sparsity`: each factor touches one or two poses and at most one
landmark) is used two ways: ``jacobian="sparse-fd"`` passes it as ``jac_sparsity`` and lets SciPy
finite-difference the residuals in structurally independent column groups;
``jacobian="analytic"`` (default) fills the same pattern with the closed-form derivatives of h and
of the SE(2) odometry residual (:func:`_jacobian`) — same optimum, ~10× less time per call
because SciPy's grouped differencing has a large per-call overhead at this problem size. This is
the problem a GTSAM/iSAM2 back-end would solve (analytic Jacobians, incremental elimination),
but GTSAM is not a dependency-free installable wheel here, while SciPy already is a dependency of
the library; for a window of ~10 poses and ~20 landmarks a batch solve takes milliseconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix, lil_matrix

from .geometry import wrap_angle


def sqrt_information(cov) -> np.ndarray:
    """W with Wᵀ W = cov⁻¹ (W = L⁻¹ for cov = L Lᵀ): ‖W r‖² = rᵀ cov⁻¹ r. Works on (..., n, n)."""
    cov = np.asarray(cov, dtype=float)
    return np.linalg.inv(np.linalg.cholesky(cov))


@dataclass
class WindowProblem:
    """The window's factor graph. Poses are in time order; pose 0 carries the prior."""

    poses: np.ndarray  # (P, 3) initial estimates
    pose_prior_mean: np.ndarray  # (3,)
    pose_prior_sqrt_info: np.ndarray  # (3, 3)
    odometry: np.ndarray  # (P-1, 3): u_t between poses t-1 and t (in the frame of t-1)
    odometry_sqrt_info: np.ndarray  # (3, 3)
    landmarks: np.ndarray  # (L, 2) initial estimates
    landmark_prior_mean: np.ndarray  # (L, 2)
    landmark_prior_sqrt_info: np.ndarray  # (L, 2, 2), zeros where there is no prior
    factor_pose: np.ndarray  # (F,) int, pose index of each detection factor
    factor_landmark: np.ndarray  # (F,) int
    factor_z: np.ndarray  # (F, 2) s^p in the robot frame
    factor_sqrt_info: np.ndarray  # (F, 2, 2) = sqrt(w) · W_k


def _residuals(x, pr: WindowProblem, has_prior):
    p = len(pr.poses)
    poses = x[:3 * p].reshape(p, 3)
    lms = x[3 * p:].reshape(-1, 2)
    out = []
    e0 = poses[0] - pr.pose_prior_mean
    e0[2] = wrap_angle(e0[2])
    out.append(pr.pose_prior_sqrt_info @ e0)
    if p > 1:
        a, b = poses[:-1], poses[1:]
        c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
        dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
        rel = np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[:, 2] - a[:, 2])], axis=1)
        e = rel - pr.odometry
        e[:, 2] = wrap_angle(e[:, 2])
        out.append((e @ pr.odometry_sqrt_info.T).ravel())
    if has_prior.any():
        e = lms[has_prior] - pr.landmark_prior_mean[has_prior]
        out.append(np.einsum("lab,lb->la", pr.landmark_prior_sqrt_info[has_prior], e).ravel())
    if len(pr.factor_pose):
        xp = poses[pr.factor_pose]
        lp = lms[pr.factor_landmark]
        c, s = np.cos(xp[:, 2]), np.sin(xp[:, 2])
        dx, dy = lp[:, 0] - xp[:, 0], lp[:, 1] - xp[:, 1]
        h = np.stack([c * dx + s * dy, -s * dx + c * dy], axis=1)
        out.append(np.einsum("fab,fb->fa", pr.factor_sqrt_info, h - pr.factor_z).ravel())
    return np.concatenate(out)


def _sparsity(pr: WindowProblem, has_prior):
    p, nl = len(pr.poses), len(pr.landmarks)
    n_odo = max(p - 1, 0)
    n_lp = int(has_prior.sum())
    nf = len(pr.factor_pose)
    n_res = 3 + 3 * n_odo + 2 * n_lp + 2 * nf
    js = lil_matrix((n_res, 3 * p + 2 * nl), dtype=np.int8)
    js[0:3, 0:3] = 1
    r = 3
    for t in range(1, p):
        js[r:r + 3, 3 * (t - 1):3 * (t + 1)] = 1
        r += 3
    for j in np.flatnonzero(has_prior):
        js[r:r + 2, 3 * p + 2 * j:3 * p + 2 * j + 2] = 1
        r += 2
    for f in range(nf):
        t, j = pr.factor_pose[f], pr.factor_landmark[f]
        js[r:r + 2, 3 * t:3 * t + 3] = 1
        js[r:r + 2, 3 * p + 2 * j:3 * p + 2 * j + 2] = 1
        r += 2
    return js.tocsr()


def _jacobian(x, pr: WindowProblem, has_prior):
    """Analytic Jacobian of :func:`_residuals`, assembled in COO form on the same pattern as
    :func:`_sparsity`. Returns (rows, cols, values, shape)."""
    p = len(pr.poses)
    poses = x[:3 * p].reshape(p, 3)
    lms = x[3 * p:].reshape(-1, 2)
    rows, cols, vals = [], [], []

    def put(r0, c0, blocks):  # blocks (n, a, b) at rows r0[i] + [0, a), cols c0[i] + [0, b)
        n, na, nb = blocks.shape
        rr = r0[:, None, None] + np.arange(na)[None, :, None]
        cc = c0[:, None, None] + np.arange(nb)[None, None, :]
        rows.append(np.broadcast_to(rr, blocks.shape).ravel())
        cols.append(np.broadcast_to(cc, blocks.shape).ravel())
        vals.append(blocks.ravel())

    put(np.array([0]), np.array([0]), pr.pose_prior_sqrt_info[None])
    r = 3
    if p > 1:
        a, b = poses[:-1], poses[1:]
        c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
        dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
        z, o = np.zeros(p - 1), np.ones(p - 1)
        ja = np.stack([np.stack([-c, -s, -s * dx + c * dy], 1),
                       np.stack([s, -c, -c * dx - s * dy], 1),
                       np.stack([z, z, -o], 1)], 1)
        jb = np.stack([np.stack([c, s, z], 1), np.stack([-s, c, z], 1), np.stack([z, z, o], 1)], 1)
        w = pr.odometry_sqrt_info
        r0 = r + 3 * np.arange(p - 1)
        put(r0, 3 * np.arange(p - 1), np.einsum("ab,nbc->nac", w, ja))
        put(r0, 3 * np.arange(1, p), np.einsum("ab,nbc->nac", w, jb))
        r += 3 * (p - 1)
    lp = np.flatnonzero(has_prior)
    if len(lp):
        put(r + 2 * np.arange(len(lp)), 3 * p + 2 * lp, pr.landmark_prior_sqrt_info[lp])
        r += 2 * len(lp)
    nf = len(pr.factor_pose)
    if nf:
        xp = poses[pr.factor_pose]
        lq = lms[pr.factor_landmark]
        c, s = np.cos(xp[:, 2]), np.sin(xp[:, 2])
        dx, dy = lq[:, 0] - xp[:, 0], lq[:, 1] - xp[:, 1]
        jx = np.stack([np.stack([-c, -s, -s * dx + c * dy], 1),
                       np.stack([s, -c, -c * dx - s * dy], 1)], 1)
        jl = np.stack([np.stack([c, s], 1), np.stack([-s, c], 1)], 1)
        r0 = r + 2 * np.arange(nf)
        put(r0, 3 * pr.factor_pose, np.einsum("fab,fbc->fac", pr.factor_sqrt_info, jx))
        put(r0, 3 * p + 2 * pr.factor_landmark, np.einsum("fab,fbc->fac", pr.factor_sqrt_info, jl))
        r += 2 * nf
    return (np.concatenate(rows), np.concatenate(cols), np.concatenate(vals), (r, len(x)))


def solve_window(pr: WindowProblem, max_nfev: int = 30, tol: float = 1e-8,
                 jacobian: str = "analytic"):
    """Solve the window problem with ``scipy.optimize.least_squares`` (TRF).

    jacobian: "analytic" (default) — the exact Jacobian on the factor graph's sparsity pattern,
              passed dense with the exact trust-region solver for windows up to 400 variables
              and as a CSR matrix (LSMR) above; "sparse-fd" — finite differences grouped by
              ``jac_sparsity`` (no hand-written derivatives; ~10× slower on typical windows
              because SciPy's grouped differencing has a high per-call overhead).
    Returns (poses (P, 3), landmarks (L, 2), scipy result)."""
    p = len(pr.poses)
    has_prior = np.abs(pr.landmark_prior_sqrt_info).reshape(len(pr.landmarks), 4).sum(1) > 0
    x0 = np.concatenate([np.asarray(pr.poses, float).ravel(),
                         np.asarray(pr.landmarks, float).ravel()])
    kw = dict(method="trf", args=(pr, has_prior), max_nfev=max_nfev, ftol=tol, xtol=tol, gtol=tol)
    if jacobian == "sparse-fd":
        res = least_squares(_residuals, x0, jac_sparsity=_sparsity(pr, has_prior), **kw)
    elif jacobian == "analytic":
        dense = len(x0) <= 400

        def jac(x, pr_, hp_):
            rr, cc, vv, shape = _jacobian(x, pr_, hp_)
            m = coo_matrix((vv, (rr, cc)), shape=shape)
            return m.toarray() if dense else m.tocsr()

        res = least_squares(_residuals, x0, jac=jac, tr_solver="exact" if dense else "lsmr", **kw)
    else:
        raise ValueError(f"jacobian must be 'analytic' or 'sparse-fd', got {jacobian!r}")
    poses = res.x[:3 * p].reshape(p, 3).copy()
    poses[:, 2] = wrap_angle(poses[:, 2])
    return poses, res.x[3 * p:].reshape(-1, 2).copy(), res


def accumulate_class_evidence(weights, class_loglik) -> np.ndarray:
    """Σ_k w_kj log p_ψ(μ_k | c) for every landmark column j: weights (K, M), class_loglik (K, C)
    with NaN rows for detections without semantics -> (M, C). Adding these over frames and taking
    ``argmax_c`` is the label update ``l^c_j = argmin_c Σ −w log p_ψ(μ | c)``."""
    w = np.asarray(weights, dtype=float)
    ll = np.asarray(class_loglik, dtype=float)
    ll = np.where(np.isnan(ll), 0.0, ll)
    return w.T @ ll


def update_labels(class_evidence, class_log_prior=None) -> np.ndarray:
    """l^c = argmin_c [−log π(c) − Σ w log p_ψ(μ | c)] for evidence (M, C) -> (M,) int."""
    ev = np.asarray(class_evidence, dtype=float)
    if class_log_prior is not None:
        ev = ev + np.asarray(class_log_prior, dtype=float)[None]
    return np.argmax(ev, axis=1)
