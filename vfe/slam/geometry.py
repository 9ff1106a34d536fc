"""Planar SE(2) helpers shared by the SLAM modules.

A pose is ``x = (p_x, p_y, θ)``: the robot frame has its origin at ``(p_x, p_y)`` and its x axis
(forward) at angle θ from the world x axis; y is to the left. The measurement function of a
landmark position ``l^p`` seen from pose ``x`` is

    h(x, l^p) = R(θ)ᵀ (l^p − p),

and its Jacobian with respect to ``l^p`` is ``H = R(θ)ᵀ``.
"""

from __future__ import annotations

import numpy as np

from . import _kernels


def wrap_angle(a):
    """Wrap angles to [-π, π)."""
    return (np.asarray(a, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def rot(theta: float) -> np.ndarray:
    """2×2 rotation matrix R(θ)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def se2_compose(pose, delta) -> np.ndarray:
    """``pose ⊕ delta``: apply ``delta = (dx, dy, dθ)``, given in the frame of ``pose``."""
    x, y, th = pose
    dx, dy, dth = delta
    c, s = np.cos(th), np.sin(th)
    return np.array([x + c * dx - s * dy, y + s * dx + c * dy, float(wrap_angle(th + dth))])


def se2_between(a, b) -> np.ndarray:
    """``a⁻¹ ⊕ b``: the pose of ``b`` in the frame of ``a`` (what odometry measures)."""
    xa, ya, tha = a
    xb, yb, thb = b
    c, s = np.cos(tha), np.sin(tha)
    dx, dy = xb - xa, yb - ya
    return np.array([c * dx + s * dy, -s * dx + c * dy, float(wrap_angle(thb - tha))])


def world_to_robot(pose, points) -> np.ndarray:
    """h(x, l): world points (n, 2) -> robot frame (n, 2)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = pts - np.asarray(pose[:2], dtype=float)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def world_to_robot_rows(poses: np.ndarray, points: np.ndarray) -> np.ndarray:
    """h(x_n, l_n) row by row: poses (n, 3) and world points (n, 2) -> robot frame (n, 2), one
    pose per point (the compiled kernel when Numba is available, same result)."""
    if _kernels.HAVE_NUMBA:
        return _kernels.to_robot(np.ascontiguousarray(poses, dtype=float),
                                 np.ascontiguousarray(points, dtype=float))
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    dx, dy = points[:, 0] - poses[:, 0], points[:, 1] - poses[:, 1]
    return np.stack([c * dx + s * dy, c * dy - s * dx], axis=1)


def robot_to_world(pose, points) -> np.ndarray:
    """Inverse of :func:`world_to_robot`: robot-frame points (n, 2) -> world (n, 2)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.stack([pose[0] + c * pts[:, 0] - s * pts[:, 1],
                     pose[1] + s * pts[:, 0] + c * pts[:, 1]], axis=1)


def in_field_of_view(pose, points, max_range: float, fov: float) -> np.ndarray:
    """Boolean mask (n,) of world points within ``max_range`` and the horizontal ``fov`` (radians,
    full angle, centred on the forward axis)."""
    rel = world_to_robot(pose, points)
    r = np.hypot(rel[:, 0], rel[:, 1])
    bearing = np.arctan2(rel[:, 1], rel[:, 0])
    return (r <= max_range) & (np.abs(bearing) <= 0.5 * fov)
