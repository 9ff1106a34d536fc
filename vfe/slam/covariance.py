"""Closed-form algebra of 2×2 covariances, in stacks, without LAPACK calls.

The mappers handle tens of 2×2 matrices a step (detection covariances R_k, landmark covariances
P_j, their informations); ``np.linalg`` on each costs far more in call overhead than in arithmetic,
so these helpers work on whole stacks ``(..., 2, 2)`` in closed form. :func:`rotate_cov` uses the
compiled kernel when Numba is available (same result; :mod:`vfe.slam._kernels`).
"""

from __future__ import annotations

import numpy as np

from . import _kernels


def inv2(a: np.ndarray) -> np.ndarray:
    """Inverse of a stack (..., 2, 2) of 2×2 matrices in closed form."""
    det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    out = np.empty_like(a)
    out[..., 0, 0] = a[..., 1, 1]
    out[..., 1, 1] = a[..., 0, 0]
    out[..., 0, 1] = -a[..., 0, 1]
    out[..., 1, 0] = -a[..., 1, 0]
    return out / det[..., None, None]


def sqrt_info2(cov: np.ndarray) -> np.ndarray:
    """W = L⁻¹ (cov = L Lᵀ, L lower triangular) of a stack (n, 2, 2) of SPD matrices in closed
    form: :func:`vfe.slam.optimise.sqrt_information` for 2×2 (Cholesky + inverse)."""
    l00 = np.sqrt(cov[:, 0, 0])
    l10 = cov[:, 1, 0] / l00
    l11 = np.sqrt(cov[:, 1, 1] - l10 * l10)
    out = np.zeros_like(cov)
    out[:, 0, 0] = 1.0 / l00
    out[:, 1, 0] = -l10 / (l00 * l11)
    out[:, 1, 1] = 1.0 / l11
    return out


def rotate_cov(theta, a: np.ndarray) -> np.ndarray:
    """R(θ) a R(θ)ᵀ for a stack (n, 2, 2) and angles θ (n,) or a scalar: a robot-frame
    covariance / information expressed in the world frame."""
    if _kernels.HAVE_NUMBA:
        a = np.ascontiguousarray(a, dtype=float)
        return _kernels.rotate_cov(np.broadcast_to(np.asarray(theta, float), (len(a),)).copy(), a)
    c, s = np.cos(theta), np.sin(theta)
    r = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    return r @ a @ np.swapaxes(r, -1, -2)


def prior_sqrt_info(info: np.ndarray) -> np.ndarray:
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


def drift_variance(pos: np.ndarray, last_seen: np.ndarray, t, xy: np.ndarray,
                   odometry_sigma, max_steps: int) -> np.ndarray:
    """Isotropic drift variance (R, M) of landmarks at ``pos`` (M, 2), last seen at step
    ``last_seen`` (M,), seen from frames at steps ``t`` (R,) with robot positions ``xy`` (R, 2):
    ``n (σ_x² + σ_y²)/2 + n (d σ_θ)²`` for n = t − last_seen steps (at most ``max_steps``) of
    odometry noise ``odometry_sigma`` = (σ_x, σ_y, σ_θ) and the distance d from the robot."""
    sx, sy, sth = np.asarray(odometry_sigma, dtype=float)
    n = np.clip(np.asarray(t, float)[:, None] - last_seen[None], 0, max_steps)
    d2 = ((pos[None, :, 0] - xy[:, 0:1]) ** 2 + (pos[None, :, 1] - xy[:, 1:2]) ** 2)
    return n * (0.5 * (sx**2 + sy**2) + d2 * sth**2)
