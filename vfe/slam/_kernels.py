r"""Compiled (Numba) kernels of the mapper's two inner loops: the E-step weights of a window and
the Levenberg–Marquardt window solve.

Why compiled code here: at the sizes of one step (≈ 10 landmarks, 5 detections a frame, a window
of 10 frames, ≈ 50 variables) the NumPy versions in :mod:`.association` and :mod:`.optimise` are
a few hundred array operations of 5–500 elements each, so their cost is the per-call overhead of
NumPy, not arithmetic (profiles: no single hot spot). A loop over the factors or over the
subsets of a component does the same arithmetic without that overhead. The NumPy versions stay:
they are the reference the kernels are tested against (``tests/test_slam_kernels.py``) and the
path used where Numba is not installed (``EMConfig.kernels``).

Both kernels compute exactly what their NumPy counterparts compute (same algorithm, same stopping
rules; floating-point summation order differs, so results agree to ~1e-12, not bit for bit).
Compiled on first use and cached on disk (``cache=True``: a few seconds once per install).
"""

from __future__ import annotations

import logging
import os

import numpy as np

log = logging.getLogger(__name__)

try:  # numba is a dependency of the package; the guard keeps a broken install usable
    import numba

    HAVE_NUMBA = os.environ.get("VFE_DISABLE_NUMBA", "") not in ("1", "true", "yes")
except Exception as exc:  # pragma: no cover - depends on the install
    numba = None
    HAVE_NUMBA = False
    log.warning("numba unavailable (%s): the mapper uses its NumPy kernels (slower)", exc)


def resolve(kernels: str) -> bool:
    """Whether to use the compiled kernels for ``EMConfig.kernels`` ("auto" | "numba" | "numpy")."""
    if kernels == "numpy":
        return False
    if kernels == "numba" and not HAVE_NUMBA:
        raise RuntimeError("EMConfig.kernels='numba' but numba is not importable "
                           "(pip install numba, or use kernels='auto' / 'numpy')")
    return HAVE_NUMBA


def _njit(fn):
    if numba is None:  # pragma: no cover
        return fn
    return numba.njit(cache=True, nogil=True)(fn)


# ---------------------------------------------------------------------------------------------
# E-step: association weights of the detections of several frames (association_weights_grouped)
# ---------------------------------------------------------------------------------------------
@_njit
def _find(parent, i):
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@_njit
def _dp_component(a, b, w_out, d_out):
    """Exact marginals of one component by the subset DP (see association._dp_marginals):
    a (K, M) scaled likelihoods, b (K,) scaled dummy likelihoods. Writes w_out (K, M), d_out (K,);
    returns Z."""
    k, m = a.shape
    n = 1 << k
    fwd = np.zeros((m + 1, n))
    fwd[0, 0] = 1.0
    for j in range(m):
        for s in range(n):
            v = fwd[j, s]
            for d in range(k):
                if (s >> d) & 1:
                    v += fwd[j, s ^ (1 << d)] * a[d, j]
            fwd[j + 1, s] = v
    bwd = np.zeros((m + 1, n))
    for s in range(n):
        v = 1.0
        for d in range(k):
            if not (s >> d) & 1:
                v *= b[d]
        bwd[m, s] = v
    for j in range(m - 1, -1, -1):
        for s in range(n):
            v = bwd[j + 1, s]
            for d in range(k):
                if not (s >> d) & 1:
                    v += a[d, j] * bwd[j + 1, s | (1 << d)]
            bwd[j, s] = v
    z = bwd[0, 0]
    for d in range(k):
        tot = 0.0
        for j in range(m):
            acc = 0.0
            for s in range(n):
                if not (s >> d) & 1:
                    acc += fwd[j, s] * bwd[j + 1, s | (1 << d)]
            w_out[d, j] = a[d, j] * acc / z
            tot += w_out[d, j]
        d_out[d] = 1.0 - tot
    return z


@_njit
def grouped_weights(loglik, log_birth, log_clutter, group, method_code, exact_max_size, k_best,
                    dp_max_detections, exact_max_detections):
    """Weights (N, M+2) and a per-row flag (N,) bool: True where the row's component needs the
    NumPy path (k-best, components above ``dp_max_detections``, numerical trouble). Rows of one
    frame are contiguous in ``group``. method_code: 0 auto, 1 exact, 2 kbest."""
    n, m = loglik.shape
    w = np.zeros((n, m + 2))
    todo = np.zeros(n, dtype=np.bool_)
    parent = np.arange(n)
    first = np.full(m, -1)
    start = 0
    while start < n:
        end = start
        while end < n and group[end] == group[start]:
            end += 1
        # components of the frame [start, end): rows sharing a gated landmark
        for j in range(m):
            first[j] = -1
        for r in range(start, end):
            for j in range(m):
                if loglik[r, j] > -np.inf:
                    if first[j] < 0:
                        first[j] = r
                    else:
                        ra, rb = _find(parent, r), _find(parent, first[j])
                        if ra != rb:
                            parent[max(ra, rb)] = min(ra, rb)
        for root in range(start, end):
            if _find(parent, root) != root:
                continue
            rows = np.empty(end - start, dtype=np.int64)
            kc = 0
            for r in range(root, end):
                if _find(parent, r) == root:
                    rows[kc] = r
                    kc += 1
            lms = np.empty(m, dtype=np.int64)
            mc = 0
            for j in range(m):
                for q in range(kc):
                    if loglik[rows[q], j] > -np.inf:
                        lms[mc] = j
                        mc += 1
                        break
            if kc == 1:
                ok1 = (method_code == 1 or k_best >= mc + 1
                       or (method_code == 0 and (mc + 1 <= exact_max_size
                                                 or exact_max_detections >= 1)))
                if not ok1:
                    todo[rows[0]] = True
                    continue
                r = rows[0]
                ld = np.logaddexp(log_birth[r], log_clutter[r])
                mx = ld
                for q in range(mc):
                    mx = max(mx, loglik[r, lms[q]])
                tot = np.exp(ld - mx)
                for q in range(mc):
                    tot += np.exp(loglik[r, lms[q]] - mx)
                lse = mx + np.log(tot)
                for q in range(mc):
                    w[r, lms[q]] = np.exp(loglik[r, lms[q]] - lse)
                dummy = np.exp(ld - lse)
                share = np.exp(log_birth[r] - ld)
                w[r, m] = dummy * share
                w[r, m + 1] = dummy * (1.0 - share)
                continue
            exact = method_code == 1 or (method_code == 0 and (kc + mc <= exact_max_size
                                                               or kc <= exact_max_detections))
            if not exact or kc > dp_max_detections:
                for q in range(kc):
                    todo[rows[q]] = True
                continue
            a = np.empty((kc, mc))
            b = np.empty(kc)
            for q in range(kc):
                r = rows[q]
                ld = np.logaddexp(log_birth[r], log_clutter[r])
                sc = ld
                for t in range(mc):
                    sc = max(sc, loglik[r, lms[t]])
                for t in range(mc):
                    a[q, t] = np.exp(loglik[r, lms[t]] - sc)
                b[q] = np.exp(ld - sc)
            wc = np.empty((kc, mc))
            dc = np.empty(kc)
            z = _dp_component(a, b, wc, dc)
            good = z > 0 and np.isfinite(z)
            for q in range(kc):
                if dc[q] < -1e-7:
                    good = False
                for t in range(mc):
                    if wc[q, t] < -1e-7:
                        good = False
            if not good:
                for q in range(kc):
                    todo[rows[q]] = True
                continue
            for q in range(kc):
                r = rows[q]
                tot = 0.0
                for t in range(mc):
                    v = max(wc[q, t], 0.0)
                    w[r, lms[t]] = v
                    tot += v
                dummy = max(dc[q], 0.0)
                ld = np.logaddexp(log_birth[r], log_clutter[r])
                share = np.exp(log_birth[r] - ld)
                w[r, m] = dummy * share
                w[r, m + 1] = dummy * (1.0 - share)
                tot += dummy
                for t in range(m + 2):
                    w[r, t] /= tot
        start = end
    return w, todo


# ---------------------------------------------------------------------------------------------
# M-step: Levenberg–Marquardt on the window's normal equations (optimise.solve_window_gn)
# ---------------------------------------------------------------------------------------------
@_njit
def _wrap(a):
    return (a + np.pi) % (2.0 * np.pi) - np.pi


@_njit
def _linearise(x, p, idx, z, sq, prior_mean, prior_si, lp, lp_sqrt, lp_mean, want_normal,
               h, g):
    """Cost ½‖r‖² at x; with ``want_normal`` also H = JᵀJ (nv, nv) and g = Jᵀr (nv,) in place.
    Factor layout as optimise._GNStructure (odometry first, then detections with a zero third
    row/column of the square-root information)."""
    if want_normal:
        h[:, :] = 0.0
        g[:] = 0.0
    cost = 0.0
    # prior on the oldest pose
    e0 = np.empty(3)
    for a in range(3):
        e0[a] = x[a] - prior_mean[a]
    e0[2] = _wrap(e0[2])
    r0 = prior_si @ e0
    for a in range(3):
        cost += 0.5 * r0[a] * r0[a]
    if want_normal:
        for a in range(3):
            for b in range(3):
                acc = 0.0
                for q in range(3):
                    acc += prior_si[q, a] * prior_si[q, b]
                h[a, b] += acc
            acc = 0.0
            for q in range(3):
                acc += prior_si[q, a] * r0[q]
            g[a] += acc
    # landmark priors
    for t in range(lp.shape[0]):
        c0 = 3 * p + 2 * lp[t]
        e = np.empty(2)
        e[0] = x[c0] - lp_mean[t, 0]
        e[1] = x[c0 + 1] - lp_mean[t, 1]
        for q in range(2):
            rq = lp_sqrt[t, q, 0] * e[0] + lp_sqrt[t, q, 1] * e[1]
            cost += 0.5 * rq * rq
            if want_normal:
                for a in range(2):
                    g[c0 + a] += lp_sqrt[t, q, a] * rq
                    for b in range(2):
                        h[c0 + a, c0 + b] += lp_sqrt[t, q, a] * lp_sqrt[t, q, b]
    # odometry and detection factors
    n = idx.shape[1]
    k = np.zeros((3, 6))
    jf = np.empty((3, 6))
    rf = np.empty(3)
    for f in range(n):
        v0, v1, v2 = x[idx[0, f]], x[idx[1, f]], x[idx[2, f]]
        v3, v4, v5 = x[idx[3, f]], x[idx[4, f]], x[idx[5, f]]
        c, s = np.cos(v2), np.sin(v2)
        dx, dy = v3 - v0, v4 - v1
        h0 = c * dx + s * dy
        h1 = c * dy - s * dx
        e_0 = h0 - z[f, 0]
        e_1 = h1 - z[f, 1]
        e_2 = _wrap(v5 - v2 - z[f, 2])
        for q in range(3):
            rf[q] = sq[f, q, 0] * e_0 + sq[f, q, 1] * e_1 + sq[f, q, 2] * e_2
            cost += 0.5 * rf[q] * rf[q]
        if not want_normal:
            continue
        # d e / d (p_ax, p_ay, θ_a, q_x, q_y, θ_b)
        k[0, 0], k[0, 1], k[0, 2], k[0, 3], k[0, 4] = -c, -s, h1, c, s
        k[1, 0], k[1, 1], k[1, 2], k[1, 3], k[1, 4] = s, -c, -h0, -s, c
        k[2, 2], k[2, 5] = -1.0, 1.0
        for q in range(3):
            for a in range(6):
                jf[q, a] = sq[f, q, 0] * k[0, a] + sq[f, q, 1] * k[1, a] + sq[f, q, 2] * k[2, a]
        for a in range(6):
            ia = idx[a, f]
            acc = 0.0
            for q in range(3):
                acc += jf[q, a] * rf[q]
            g[ia] += acc
            for b in range(6):
                acc = 0.0
                for q in range(3):
                    acc += jf[q, a] * jf[q, b]
                h[ia, idx[b, f]] += acc
    return cost


@_njit
def lm_solve(x, p, idx, z, sq, prior_mean, prior_si, lp, lp_sqrt, lp_mean, max_iterations, tol,
             damping, step_tol_abs):
    """optimise.solve_window_gn's loop on (x, factors): returns (x, cost, iterations, converged).
    The detections' θ_b slot points at θ_a with zero Jacobian column, so no scratch column."""
    nv = x.shape[0]
    h = np.zeros((nv, nv))
    g = np.zeros(nv)
    dummy_h = np.zeros((0, 0))
    dummy_g = np.zeros(0)
    cost = _linearise(x, p, idx, z, sq, prior_mean, prior_si, lp, lp_sqrt, lp_mean, True, h, g)
    lam = damping
    it = 1
    converged = False
    xmax = 0.0
    for i in range(nv):
        xmax = max(xmax, abs(x[i]))
    step_tol = max(tol * (tol + xmax), step_tol_abs)
    model_tol = np.sqrt(tol) * (1.0 + xmax)
    x_new = np.empty(nv)
    cost_new = cost
    smax = 0.0
    while True:
        dh = np.empty(nv)
        for i in range(nv):
            dh[i] = h[i, i] if h[i, i] > 0 else 1.0
        accepted = False
        final = False
        while True:
            hd = h.copy()
            for i in range(nv):
                hd[i, i] += lam * dh[i]
            solved = True
            step = np.empty(nv)
            try:
                step = -np.linalg.solve(hd, g)
            except Exception:  # singular: more damping
                solved = False
            if solved:
                smax = 0.0
                for i in range(nv):
                    smax = max(smax, abs(step[i]))
                hs = h @ step
                pred = -(g @ step) - 0.5 * (step @ hs)
                if smax <= step_tol or (smax <= model_tol and 0 <= pred <= tol * cost):
                    for i in range(nv):
                        x[i] += step[i]
                    cost = max(cost - max(pred, 0.0), 0.0)
                    accepted = True
                    final = True
                    break
                for i in range(nv):
                    x_new[i] = x[i] + step[i]
                cost_new = _linearise(x_new, p, idx, z, sq, prior_mean, prior_si, lp, lp_sqrt,
                                      lp_mean, False, dummy_h, dummy_g)
                if cost_new <= cost:
                    accepted = True
                    break
            lam *= 10.0
            if lam > 1e12:
                break
        if not accepted or final:
            converged = True
            break
        decrease = cost - cost_new
        x[:] = x_new
        cost = cost_new
        lam = max(lam / 10.0, 1e-12)
        if decrease <= tol * max(cost, 1e-300) or smax <= step_tol_abs:
            converged = True
            break
        if it >= max_iterations:
            break
        it += 1
        _linearise(x, p, idx, z, sq, prior_mean, prior_si, lp, lp_sqrt, lp_mean, True, h, g)
    return x, cost, it, converged


# ---------------------------------------------------------------------------------------------
# E-step likelihoods (association.window_log_likelihoods)
# ---------------------------------------------------------------------------------------------
@_njit
def window_geometry(poses, det_pos, det_cov, lm_pos, lm_cov, lm_var, gate_chi2):
    """log N(ν; 0, S) (N, M) with ν = s^p − R(θ)ᵀ(l − p), S = R_k + R(θ)ᵀ P_j R(θ) + lm_var I,
    −inf beyond the χ² gate (the closed-form 2×2 algebra of window_log_likelihoods)."""
    n, m = det_pos.shape[0], lm_pos.shape[0]
    out = np.empty((n, m))
    l2pi = np.log(2.0 * np.pi)
    for i in range(n):
        c, s = np.cos(poses[i, 2]), np.sin(poses[i, 2])
        cc, ss, cs = c * c, s * s, c * s
        for j in range(m):
            dx = lm_pos[j, 0] - poses[i, 0]
            dy = lm_pos[j, 1] - poses[i, 1]
            r0 = det_pos[i, 0] - (c * dx + s * dy)
            r1 = det_pos[i, 1] - (c * dy - s * dx)
            pa, pb, pd = lm_cov[j, 0, 0], lm_cov[j, 0, 1], lm_cov[j, 1, 1]
            s00 = cc * pa + 2 * cs * pb + ss * pd + det_cov[i, 0, 0] + lm_var[i, j]
            s11 = ss * pa - 2 * cs * pb + cc * pd + det_cov[i, 1, 1] + lm_var[i, j]
            s01 = (cc - ss) * pb + cs * (pd - pa) + det_cov[i, 0, 1]
            det = s00 * s11 - s01 * s01
            d2 = (s11 * r0 * r0 - 2 * s01 * r0 * r1 + s00 * r1 * r1) / det
            if d2 <= gate_chi2:
                out[i, j] = -0.5 * d2 - 0.5 * np.log(det) - l2pi
            else:
                out[i, j] = -np.inf
    return out


@_njit
def add_belief_semantics(loglik, ll0, has, belief):
    """loglik[n, j] += log Σ_c exp(ll0[n, c] + belief[n, j, c]) where has[n] (in place)."""
    n, m = loglik.shape
    nc = ll0.shape[1]
    for i in range(n):
        if not has[i]:
            continue
        for j in range(m):
            mx = -np.inf
            for c in range(nc):
                mx = max(mx, ll0[i, c] + belief[i, j, c])
            if not np.isfinite(mx):
                loglik[i, j] += mx
                continue
            tot = 0.0
            for c in range(nc):
                tot += np.exp(ll0[i, c] + belief[i, j, c] - mx)
            loglik[i, j] += mx + np.log(tot)


# ---------------------------------------------------------------------------------------------
# Small 2-D helpers of the mapper (the NumPy versions are ~10 array calls each on ~10 rows)
# ---------------------------------------------------------------------------------------------
@_njit
def to_robot(poses, pts):
    """h(x_n, l_n) = R(θ_n)ᵀ(l_n − p_n) for rows of poses (n, 3) and points (n, 2)."""
    n = pts.shape[0]
    out = np.empty((n, 2))
    for i in range(n):
        c, s = np.cos(poses[i, 2]), np.sin(poses[i, 2])
        dx, dy = pts[i, 0] - poses[i, 0], pts[i, 1] - poses[i, 1]
        out[i, 0] = c * dx + s * dy
        out[i, 1] = c * dy - s * dx
    return out


@_njit
def rotate_cov(theta, a):
    """R(θ_n) a_n R(θ_n)ᵀ for angles (n,) and a stack (n, 2, 2)."""
    n = a.shape[0]
    out = np.empty((n, 2, 2))
    for i in range(n):
        c, s = np.cos(theta[i]), np.sin(theta[i])
        # r a
        b00 = c * a[i, 0, 0] - s * a[i, 1, 0]
        b01 = c * a[i, 0, 1] - s * a[i, 1, 1]
        b10 = s * a[i, 0, 0] + c * a[i, 1, 0]
        b11 = s * a[i, 0, 1] + c * a[i, 1, 1]
        # (r a) rᵀ
        out[i, 0, 0] = b00 * c - b01 * s
        out[i, 0, 1] = b00 * s + b01 * c
        out[i, 1, 0] = b10 * c - b11 * s
        out[i, 1, 1] = b10 * s + b11 * c
    return out

