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

:func:`solve_window_gn` is the mapper's default solver (``EMConfig.solver="gn"``): Levenberg–
Marquardt on the dense normal equations ``(JᵀJ + λ diag(JᵀJ)) δ = −Jᵀr`` with the same analytic
Jacobian, written into a dense matrix whose sparsity pattern (index arrays) is computed once per
solve. A window has at most ``3W + 2L`` ≈ 50 variables, so the dense solve costs microseconds and
the whole call is a few dozen NumPy operations per iteration instead of ``least_squares``'
~1 ms fixed overhead; warm-started from the previous estimates it converges in 1–3 iterations.
It reaches the same optimum as :func:`solve_window` (tests: random windows, 1e-7). With
``kernels="auto"`` (the mapper's default) the same loop runs compiled (:func:`._kernels.lm_solve`:
JᵀJ and Jᵀr accumulated factor by factor, no dense Jacobian), identical iterations and results
to ~1e-12; ``least_squares`` stays the reference (``EMConfig.solver="scipy"``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix, lil_matrix

from . import _kernels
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


_COL3 = np.arange(3)[:, None]
_COL2 = np.arange(2)[:, None]
_ROW2 = np.arange(2)[None, :]
_ROW3 = np.arange(3)[None, :]


@functools.lru_cache(maxsize=64)
def _odometry_gather(p: int) -> np.ndarray:
    """(6, p − 1) gather indices of the odometry factors (pose t−1 → pose t)."""
    a = 3 * np.arange(p - 1)
    out = np.stack([a, a + 1, a + 2, a + 3, a + 4, a + 5])
    out.flags.writeable = False
    return out


def _factor_arrays(pr: WindowProblem):
    """The window's factors in the layout of :class:`_GNStructure` (shared with the compiled
    solver :func:`._kernels.lm_solve`): (P, L, gather indices (6, n), errors' offsets z (n, 3),
    square-root informations (n, 3, 3), landmarks with a prior (Lp,), their Lᵀ (Lp, 2, 2) and
    means (Lp, 2), pose prior mean (3,) and square-root information (3, 3))."""
    p, nl = len(pr.poses), len(pr.landmarks)
    lp_sqrt = np.asarray(pr.landmark_prior_sqrt_info, float).reshape(nl, 2, 2)
    lp = np.flatnonzero(np.abs(lp_sqrt).reshape(nl, 4).sum(1) > 0)
    fp = np.asarray(pr.factor_pose, dtype=np.int64).reshape(-1)
    fl = np.asarray(pr.factor_landmark, dtype=np.int64).reshape(-1)
    no, nf = p - 1, len(fp)
    n = no + nf
    # gather indices into x, rows (p_ax, p_ay, θ_a, q_x, q_y, θ_b); detections: θ_b = θ_a
    idx = np.empty((6, n), dtype=np.int64)
    idx[:, :no] = _odometry_gather(p)
    if nf:
        idx[0:3, no:] = 3 * fp + _COL3
        idx[3:5, no:] = 3 * p + 2 * fl + _COL2
        idx[5, no:] = idx[2, no:]
    z = np.zeros((n, 3))
    z[:no] = np.asarray(pr.odometry, float).reshape(no, 3)
    z[no:, :2] = np.asarray(pr.factor_z, float).reshape(nf, 2)
    sq = np.zeros((n, 3, 3))
    sq[:no] = np.asarray(pr.odometry_sqrt_info, float)
    sq[no:, :2, :2] = np.asarray(pr.factor_sqrt_info, float).reshape(nf, 2, 2)
    lp_mean = np.asarray(pr.landmark_prior_mean, float).reshape(nl, 2)[lp]
    return (p, nl, idx, z, sq, lp, lp_sqrt[lp], lp_mean,
            np.asarray(pr.pose_prior_mean, float), np.asarray(pr.pose_prior_sqrt_info, float))


class _GNStructure:
    """Index arrays of the dense Jacobian of one window (they depend on the graph, not on x).

    Odometry and detection factors are linearised together: both are ``R(θ_a)ᵀ(q − p_a)`` for a
    pose a and a point q (the next pose's position, or a landmark), completed for odometry by the
    heading difference ``θ_b − θ_a``. Every such factor gets a 3-vector error
    ``e = (h − z_xy, wrap(θ_b − θ_a − z_θ))`` and a 3×3 square-root information (a detection's
    third row and column are zero, and its θ_b slot points at a scratch column), so one gather,
    one ``stack`` and one batched matmul give all residuals and Jacobian blocks."""

    def __init__(self, pr: WindowProblem):
        (p, nl, self.idx, self.z, self.sq, self.lp, self.lp_sqrt, self.lp_mean,
         self.prior_mean, self.prior_si) = _factor_arrays(pr)
        self.p, self.nl = p, nl
        self.nv = nv = 3 * p + 2 * nl
        nc = nv + 1  # + scratch column
        no, nlp = p - 1, len(self.lp)
        self.n = n = self.idx.shape[1]
        idx = self.idx
        self.r_lp = 3
        self.r_f = 3 + 2 * nlp
        self.nr = self.r_f + 3 * n
        j0 = np.zeros((self.nr, nc))
        j0[0:3, 0:3] = pr.pose_prior_sqrt_info
        if nlp:
            rr = 3 + 2 * np.arange(nlp)[:, None, None] + _COL2[None]
            j0[rr, 3 * p + 2 * self.lp[:, None, None] + _ROW2[None]] = self.lp_sqrt
        self.j0 = j0
        cols = idx.T.copy()
        cols[no:, 5] = nv  # scratch
        rows = self.r_f + 3 * np.arange(n)[:, None] + _ROW3  # (n, 3)
        self.flat = (rows[:, :, None] * nc + cols[:, None, :]).ravel()
        self.zeros = np.zeros(n)
        self.ones = np.ones(n)

    def residuals(self, x, jacobian: bool = True):
        """r (nr,) and, with ``jacobian``, the dense J (nr, nv + 1) (last column: scratch, not a
        variable) of the window cost at x; ½‖r‖² equals the cost of :func:`_residuals`."""
        p = self.p
        r = np.empty(self.nr)
        e0 = x[:3] - self.prior_mean
        e0[2] = (e0[2] + np.pi) % (2.0 * np.pi) - np.pi
        r[0:3] = self.prior_si @ e0
        if len(self.lp):
            e = x[3 * p:].reshape(-1, 2)[self.lp] - self.lp_mean
            r[self.r_lp:self.r_f] = np.einsum("lab,lb->la", self.lp_sqrt, e).ravel()
        if self.n == 0:
            return r, (self.j0.copy() if jacobian else None)
        v = x[self.idx]
        c, s = np.cos(v[2]), np.sin(v[2])
        dx, dy = v[3] - v[0], v[4] - v[1]
        h0 = c * dx + s * dy
        h1 = c * dy - s * dx
        e = np.stack([h0, h1, v[5] - v[2]], axis=1) - self.z
        e[:, 2] = (e[:, 2] + np.pi) % (2.0 * np.pi) - np.pi
        r[self.r_f:] = (self.sq @ e[:, :, None]).ravel()
        if not jacobian:
            return r, None
        z, o = self.zeros, self.ones
        # d e / d (p_ax, p_ay, θ_a, q_x, q_y, θ_b)
        k = np.stack([-c, -s, h1, c, s, z, s, -c, -h0, -s, c, z, z, z, -o, z, z, o],
                     axis=1).reshape(-1, 3, 6)
        jac = self.j0.copy()
        jac.ravel()[self.flat] = (self.sq @ k).ravel()
        return r, jac


@dataclass
class GNResult:
    """What :func:`solve_window_gn` did: ``x`` (solution), ``cost`` (½‖r‖²), ``iterations``
    (linearisations), ``n_variables``, ``n_residuals``, ``converged``."""

    x: np.ndarray
    cost: float
    iterations: int
    n_variables: int
    n_residuals: int
    converged: bool


def solve_window_gn(pr: WindowProblem, max_iterations: int = 20, tol: float = 1e-8,
                    damping: float = 1e-6, step_tol_abs: float = 0.0, kernels: str = "numpy"):
    """Solve the window problem by Levenberg–Marquardt on the dense normal equations.

    Each iteration linearises at x (residual and analytic Jacobian in one pass), solves
    ``(JᵀJ + λ·diag(JᵀJ)) δ = −Jᵀ r`` and accepts the step if the cost decreases (λ ← λ/10),
    else rejects it and retries with λ ← 10λ from the same linearisation. It stops when the step
    is below ``tol·(tol + ‖x‖∞)`` (max norm) or the relative cost decrease is below ``tol``.
    Starting from the previous window's solution plus the odometry prediction of the new pose,
    1–3 iterations are typical.

    ``step_tol_abs`` (metres / radians, 0 = off) is an absolute stop tied to the measurement
    noise: an accepted step whose largest component is ≤ it ends the solve without another
    linearisation (Gauss–Newton converges quadratically near the optimum, so what is left after
    such a step is far below it), and a computed step ≤ it is taken without a cost check.
    The Jacobian at a trial point is only formed once the step is accepted.
    ``kernels``: "numpy" (this function's dense-Jacobian code, the reference), "numba" or "auto"
    (the same loop compiled, :func:`._kernels.lm_solve`: the normal equations are accumulated
    factor by factor, no dense J; "auto" falls back to NumPy without numba).
    Returns (poses (P, 3), landmarks (L, 2), :class:`GNResult`)."""
    if _kernels.resolve(kernels):
        return _solve_window_gn_compiled(pr, max_iterations, tol, damping, step_tol_abs)
    st = _GNStructure(pr)
    p = st.p
    nv = st.nv
    x = np.concatenate([np.asarray(pr.poses, float).ravel(),
                        np.asarray(pr.landmarks, float).ravel()])
    r, jac = st.residuals(x)
    cost = 0.5 * float(r @ r)
    lam = damping
    it, converged = 1, False
    step_tol = max(tol * (tol + np.max(np.abs(x), initial=0.0)), step_tol_abs)
    model_tol = np.sqrt(tol) * (1.0 + np.max(np.abs(x), initial=0.0))
    while True:
        jv = jac[:, :nv]
        h = jv.T @ jv
        g = jv.T @ r
        dh = np.diag(h).copy()
        dh[dh <= 0] = 1.0
        accepted = final = False
        while True:
            hd = h.copy()
            hd.flat[::nv + 1] += lam * dh
            try:
                step = -np.linalg.solve(hd, g)
            except np.linalg.LinAlgError:
                step = None
            if step is not None:
                smax = np.max(np.abs(step), initial=0.0)
                # predicted decrease of the Gauss–Newton model: −gᵀδ − ½ δᵀHδ
                pred = -float(g @ step) - 0.5 * float(step @ (h @ step))
                if smax <= step_tol or (smax <= model_tol and 0 <= pred <= tol * cost):
                    # converged: the step is negligible, or small with a negligible predicted
                    # decrease (the quadratic model is exact to that order): take it, no check
                    x, cost, accepted, final = x + step, max(cost - max(pred, 0.0), 0.0), True, True
                    break
                x_new = x + step
                r_new, _ = st.residuals(x_new, jacobian=False)
                cost_new = 0.5 * float(r_new @ r_new)
                if cost_new <= cost:
                    accepted = True
                    break
            lam *= 10.0
            if lam > 1e12:
                break
        if not accepted or final:  # converged (or no descent direction left: a minimum)
            converged = True
            break
        decrease = cost - cost_new
        x, r, cost = x_new, r_new, cost_new
        lam = max(lam / 10.0, 1e-12)
        if decrease <= tol * max(cost, 1e-300) or smax <= step_tol_abs:
            converged = True
            break
        if it >= max_iterations:
            break
        it += 1
        _, jac = st.residuals(x)
    return _split_solution(x, p) + (GNResult(x, cost, it, st.nv, st.nr, converged),)


def _split_solution(x: np.ndarray, p: int):
    """(poses (P, 3) with wrapped headings, landmarks (L, 2)) of the window's variable vector."""
    poses = x[:3 * p].reshape(p, 3).copy()
    poses[:, 2] = wrap_angle(poses[:, 2])
    return poses, x[3 * p:].reshape(-1, 2).copy()


def _solve_window_gn_compiled(pr, max_iterations, tol, damping, step_tol_abs):
    p, nl, idx, z, sq, lp, lp_sqrt, lp_mean, prior_mean, prior_si = _factor_arrays(pr)
    x = np.concatenate([np.asarray(pr.poses, float).ravel(),
                        np.asarray(pr.landmarks, float).ravel()])
    x, cost, it, converged = _kernels.lm_solve(
        x, p, idx, z, sq, prior_mean, np.ascontiguousarray(prior_si, dtype=float), lp,
        np.ascontiguousarray(lp_sqrt), np.ascontiguousarray(lp_mean), int(max_iterations),
        float(tol), float(damping), float(step_tol_abs))
    res = GNResult(x, float(cost), int(it), len(x), 3 + 2 * len(lp) + 3 * idx.shape[1],
                   bool(converged))
    return _split_solution(x, p) + (res,)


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
