r"""M-step of the EM mappers and marginalisation of the frames leaving the window.

M-step (paper Eq. 10): 𝒳, l^p = argmin Σ −w log p(s^p | x, l^p) over the window, a weighted
least-squares problem (:class:`vfe.slam.optimise.WindowProblem`) of odometry factors, the prior on
the oldest pose, the landmark priors of marginalised frames and one factor per detection–landmark
pair with weight ≥ ``min_factor_weight``; then P_j = (Λ_prior + Σ w H_tᵀ R⁻¹ H_t)⁻¹. The class
half of the M-step is the evidence accumulation of :mod:`vfe.slam.evidence`.

Marginalisation: a frame leaving the window folds its weighted detections into each landmark's
Gaussian prior and evidence accumulators (class, feature, observation weight), and the new oldest
pose gets the ``window_prior_sigma`` prior, so the cost of a step is bounded by the window.
"""

from __future__ import annotations

import numpy as np

from .config import EMConfig
from .covariance import inv2, prior_sqrt_info, rotate_cov
from .optimise import WindowProblem, solve_window, solve_window_gn
from .state import Frame, MapState


def frame_factors(f: Frame, cfg: EMConfig):
    """Detection factors of a frame for the M-step, cached until its weights change:
    (track id (F,), z (F, 2), sqrt(w)·W (F, 2, 2), track ids of the columns with a factor (J,),
    Σ_k w_kj R_k⁻¹ of those columns in the robot frame (J, 2, 2)), or None without any."""
    c = f.factor_cache
    if c is not None and c[0] is f.w and c[1] is f.ids:
        return c[2]
    nid = len(f.ids)
    out = None
    if len(f.z) and nid:
        wl = f.w[:, :nid]
        ok = wl >= cfg.min_factor_weight
        kk, jj = np.nonzero(ok)
        if len(kk):
            cols = np.flatnonzero(ok.any(axis=0))  # == columns with max w ≥ min_factor_weight
            out = (f.ids[jj], f.z[kk], np.sqrt(wl[kk, jj])[:, None, None] * f.sqrt_info[kk],
                   f.ids[cols], np.einsum("kj,kab->jab", wl[:, cols], f.rinv))
    f.factor_cache = (f.w, f.ids, out)
    return out


def m_step(state: MapState, cfg: EMConfig, odometry_sqrt_info: np.ndarray) -> tuple[int, int] | None:
    """Re-fit the window's poses and the landmarks with a factor; update their covariances.
    Returns (variables of the least squares, linearisations / residual evaluations), or None
    when no frame of the window has a detection factor (nothing is solved)."""
    frames = state.window
    ft, fz, fs, ct, ca, nfac, ncol = [], [], [], [], [], [], []
    for f in frames:
        fac = frame_factors(f, cfg)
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
        return None
    p = len(frames)
    fp = np.repeat(np.arange(p), nfac)
    cf = np.repeat(np.arange(p), ncol)
    ft = np.concatenate(ft)
    # the landmarks with a factor, sorted, and each factor's row among them (np.unique with
    # return_inverse, by a lookup table over the track ids: ids are < state.next_id)
    present = np.zeros(state.next_id, dtype=bool)
    present[ft] = True
    lm_ids = np.flatnonzero(present)
    remap = np.cumsum(present) - 1
    fl = remap[ft]
    nl = len(lm_ids)
    trs = [state.tracks[i] for i in lm_ids.tolist()]
    lm0 = np.array([t.pos for t in trs]).reshape(nl, 2)
    prior_mean = np.array([t.prior_mean for t in trs]).reshape(nl, 2)
    pinfo = np.array([t.prior_info for t in trs]).reshape(nl, 2, 2)
    psqrt = np.array([t.prior_sqrt for t in trs]).reshape(nl, 2, 2)
    poses0 = np.array([state.poses[f.t] for f in frames])
    odo = np.array([f.odom for f in frames[1:]]).reshape(p - 1, 3)
    pr = WindowProblem(
        poses=poses0, pose_prior_mean=state.oldest_prior[0],
        pose_prior_sqrt_info=state.oldest_prior[1], odometry=odo,
        odometry_sqrt_info=odometry_sqrt_info,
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
    for f, x in zip(frames, poses):
        state.poses[f.t] = x
    # landmark positions and covariances P_j = (Λ_prior + Σ w H_tᵀ R⁻¹ H_t)⁻¹
    rot = rotate_cov(poses[cf, 2], np.concatenate(ca))
    info = pinfo.copy()
    np.add.at(info, remap[np.concatenate(ct)], rot)
    det = info[:, 0, 0] * info[:, 1, 1] - info[:, 0, 1] * info[:, 1, 0]
    cov = inv2(info)
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    for a_, tr in enumerate(trs):
        tr.pos = lms[a_]
        if det[a_] > 1e-12:
            tr.cov = cov[a_]
    return 3 * p + 2 * nl, iters


def marginalise(state: MapState, cfg: EMConfig, f: Frame) -> None:
    """Fold a frame leaving the window into per-landmark priors and accumulators; the window's
    new oldest pose gets the ``window_prior_sigma`` prior."""
    if len(f.z) and len(f.ids):
        nid = len(f.ids)
        wl = f.w[:, :nid]
        wsum = wl.sum(0)
        cols = np.flatnonzero(wsum >= cfg.min_factor_weight)
        cols = [j for j in cols.tolist() if int(f.ids[j]) in state.tracks]
        if cols:
            info = rotate_cov(state.poses[f.t][2],
                              np.einsum("kj,kab->jab", wl[:, cols], f.rinv))
            ev = wl[:, cols].T @ f.ll0 if f.ll0 is not None else None
            if f.feat0 is not None:
                wf = wl[:, cols] * f.feat_ok[:, None]
                fsum, fw = wf.T @ f.feat0, wf.sum(0)
            trs = [state.tracks[int(f.ids[j])] for j in cols]
            new_info = np.array([tr.prior_info for tr in trs]) + info
            new_sqrt = prior_sqrt_info(new_info)  # one closed-form batch for all columns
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
    oldest = state.window[0]
    sig = np.asarray(cfg.window_prior_sigma, dtype=float)
    state.oldest_prior = (state.poses[oldest.t].copy(), np.diag(1.0 / sig))
