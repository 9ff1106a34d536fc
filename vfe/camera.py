"""Pinhole depth camera shared by the offline renderer and the environment.

Conventions (written once, used everywhere):

* **World**: metres, z up (gravity).
* **Camera** (OpenCV): x right, y down, z forward along the optical axis. A pose is the 4×4 matrix
  ``world_from_camera`` (camera coordinates -> world coordinates).
* **Image**: row 0 at the top, column 0 at the left. Pixel (row r, column c) samples the scene at
  image coordinates (c + ox, r + oy), with ``Camera.pixel_offset = (ox, oy)``. The default (0, 1)
  is what PyBullet's TinyRenderer does (measured: it samples at integer coordinates of its bottom-up
  framebuffer, see ``tests/test_voxel.py``); a real camera calibrated the OpenCV way uses (0.5, 0.5).
  Depth images hold the z-depth along the optical axis in metres (not the range along the ray);
  pixels with no surface hold ``inf`` (or NaN).
* PyBullet's view and projection matrices (OpenGL, column-major) are derived here from the same
  numbers, so the pixels it renders are the pixels :func:`backproject` inverts.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

# OpenCV camera axes expressed in OpenGL camera axes (x right, y up, z backward): flip y and z.
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Camera:
    """Intrinsics of a pinhole depth camera with square pixels.

    Args:
        width, height: image size in pixels.
        pixel_offset: where in a pixel its depth is sampled (module docstring).
        fov_y: vertical field of view in degrees.
        near, far: clipping planes in metres (the valid depth range).
    """

    width: int = 64
    height: int = 64
    fov_y: float = 60.0
    near: float = 0.05
    far: float = 10.0
    pixel_offset: tuple[float, float] = (0.0, 1.0)

    def __post_init__(self):
        if int(self.width) < 1 or int(self.height) < 1:
            raise ValueError(f"Camera: width and height must be >= 1, got {self.width}x{self.height}")
        if not 1.0 <= float(self.fov_y) <= 170.0:
            raise ValueError(f"Camera: fov_y must be in [1, 170] degrees, got {self.fov_y}")
        if not 0.0 < float(self.near) < float(self.far):
            raise ValueError(f"Camera: need 0 < near < far, got near={self.near}, far={self.far}")

    @property
    def fy(self) -> float:
        return 0.5 * self.height / math.tan(math.radians(self.fov_y) / 2.0)

    @property
    def fx(self) -> float:
        return self.fy

    @property
    def cx(self) -> float:
        return 0.5 * self.width

    @property
    def cy(self) -> float:
        return 0.5 * self.height

    @property
    def fov_x(self) -> float:
        """Horizontal field of view in degrees."""
        return math.degrees(2.0 * math.atan(0.5 * self.width / self.fx))

    def intrinsic_matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def to_dict(self) -> dict:
        return asdict(self)

    # -- PyBullet -------------------------------------------------------------------------------
    def projection_matrix_gl(self) -> list[float]:
        """OpenGL projection matrix (column-major, 16 floats), equal to PyBullet's
        ``computeProjectionMatrixFOV(fov_y, width / height, near, far)``."""
        f = 1.0 / math.tan(math.radians(self.fov_y) / 2.0)
        a = self.width / self.height
        n, fa = self.near, self.far
        m = np.array(
            [
                [f / a, 0, 0, 0],
                [0, f, 0, 0],
                [0, 0, (fa + n) / (n - fa), 2 * fa * n / (n - fa)],
                [0, 0, -1, 0],
            ]
        )
        return m.T.reshape(-1).tolist()

    def depth_from_buffer(self, buffer: np.ndarray) -> np.ndarray:
        """PyBullet/OpenGL depth buffer values in [0, 1] -> metric z-depth; the far plane -> inf."""
        d = np.asarray(buffer, dtype=np.float64)
        z = self.far * self.near / (self.far - (self.far - self.near) * d)
        z[d >= 1.0] = np.inf
        return z.astype(np.float32)


def view_matrix_gl(world_from_camera: np.ndarray) -> list[float]:
    """PyBullet view matrix (OpenGL camera_from_world, column-major 16 floats) of an OpenCV pose."""
    pose = np.asarray(world_from_camera, dtype=np.float64)
    gl_from_world = _CV_TO_GL @ np.linalg.inv(pose)
    return gl_from_world.T.reshape(-1).tolist()


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV ``world_from_camera`` of a camera at ``eye`` looking at ``target`` (no roll)."""
    eye = np.asarray(eye, dtype=np.float64)
    fwd = np.asarray(target, dtype=np.float64) - eye
    n = np.linalg.norm(fwd)
    if n < 1e-12:
        raise ValueError("look_at: eye and target coincide")
    fwd /= n
    right = np.cross(fwd, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to up")
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, fwd, eye
    return pose


def pose_from_xyz_yaw_pitch(position, yaw: float, pitch: float = 0.0) -> np.ndarray:
    """OpenCV ``world_from_camera`` of a camera at ``position`` whose optical axis has heading
    ``yaw`` (radians, counter-clockwise from world +x) and ``pitch`` (radians, positive = down)."""
    fwd = np.array([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), -math.sin(pitch)])
    return look_at(position, np.asarray(position, dtype=np.float64) + fwd)


def _valid_pixels(depth: np.ndarray, camera: Camera, mask=None) -> np.ndarray:
    """(H, W) bool: pixels of ``mask`` (all when None) with finite depth inside (near, far); the depth
    image and mask are checked against the camera's size."""
    if depth.shape != (camera.height, camera.width):
        raise ValueError(f"depth image has shape {depth.shape}, expected (height, width) = "
                         f"({camera.height}, {camera.width}) of the camera")
    valid = np.isfinite(depth) & (depth > camera.near) & (depth < camera.far)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != depth.shape:
            raise ValueError(f"mask has shape {mask.shape}, expected the depth image's {depth.shape}")
        valid &= mask
    return valid


def backproject(depth: np.ndarray, camera: Camera, world_from_camera: np.ndarray, mask=None) -> np.ndarray:
    """Pixels of ``depth`` (H, W) where ``mask`` is true and depth is finite and inside
    (near, far) -> (n, 3) world points."""
    depth = np.asarray(depth)
    valid = _valid_pixels(depth, camera, mask)
    rows, cols = np.nonzero(valid)
    z = depth[rows, cols].astype(np.float64)
    ox, oy = camera.pixel_offset
    x = (cols + ox - camera.cx) / camera.fx * z
    y = (rows + oy - camera.cy) / camera.fy * z
    pts = np.stack([x, y, z], axis=1)
    pose = np.asarray(world_from_camera, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"world_from_camera has shape {pose.shape}, expected (4, 4)")
    return pts @ pose[:3, :3].T + pose[:3, 3]


def backproject_subpixel(depth: np.ndarray, camera: Camera, world_from_camera: np.ndarray, mask=None,
                         factor: int = 2, max_jump: float = 3.0) -> np.ndarray:
    """Like :func:`backproject`, but ``factor`` × ``factor`` points per valid pixel, spread evenly over
    the pixel's cell, each with its depth interpolated bilinearly from the neighbouring valid pixels.

    This is depth-image upsampling restricted to the object's own pixels: the points cover the surface
    each pixel sees without the gaps between pixel samples (a far object seen by few pixels voxelizes
    to a surface with holes otherwise), and nothing spreads beyond the pixels of ``mask``. A neighbour
    whose depth differs from the pixel's own by more than ``max_jump`` pixel footprints (z / fx) is a
    depth edge and takes no part (the pixel's cell then keeps its own depth there), so points are not
    smeared across a gap between an object's parts. ``factor=1`` gives :func:`backproject`'s points.
    """
    if isinstance(factor, bool) or not isinstance(factor, (int, np.integer)) or factor < 1:
        raise ValueError(f"factor must be an integer >= 1, got {factor!r}")
    if not (math.isfinite(max_jump) and max_jump > 0):
        raise ValueError(f"max_jump must be a finite number > 0 (pixel footprints), got {max_jump!r}")
    depth = np.asarray(depth)
    valid = _valid_pixels(depth, camera, mask)
    pose = np.asarray(world_from_camera, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"world_from_camera has shape {pose.shape}, expected (4, 4)")
    rows, cols = np.nonzero(valid)
    # one pixel of padding so that every neighbour index is in range; padded pixels are invalid
    d_pad = np.zeros((depth.shape[0] + 2, depth.shape[1] + 2))
    v_pad = np.zeros(d_pad.shape, dtype=bool)
    d_pad[1:-1, 1:-1] = np.where(valid, depth, 0.0)
    v_pad[1:-1, 1:-1] = valid
    z0 = d_pad[rows + 1, cols + 1]
    offs = (np.arange(factor) + 0.5) / factor - 0.5  # sub-sample positions in the cell, in (-0.5, 0.5)
    dr, dc = (a.ravel() for a in np.meshgrid(offs, offs, indexing="ij"))
    r = rows[:, None] + dr[None, :]  # (n, factor²) sub-sample positions, pixel units
    c = cols[:, None] + dc[None, :]
    r0, c0 = np.floor(r).astype(np.int64), np.floor(c).astype(np.int64)
    fr, fc = r - r0, c - c0
    jump = (max_jump / camera.fx) * z0[:, None]
    num = np.zeros_like(r)
    den = np.zeros_like(r)
    for ar, ac, w in ((0, 0, (1 - fr) * (1 - fc)), (0, 1, (1 - fr) * fc), (1, 0, fr * (1 - fc)), (1, 1, fr * fc)):
        nr, nc = r0 + ar + 1, c0 + ac + 1
        dn = d_pad[nr, nc]
        ok = v_pad[nr, nc] & (np.abs(dn - z0[:, None]) <= jump)
        w = np.where(ok, w, 0.0)
        num += w * dn
        den += w
    # the pixel itself is always one of the four corners (valid, and within its own jump), with weight
    # (1 - |dr|)(1 - |dc|) > 1/4, so den > 0
    z = (num / den).ravel()
    ox, oy = camera.pixel_offset
    x = (c.ravel() + ox - camera.cx) / camera.fx * z
    y = (r.ravel() + oy - camera.cy) / camera.fy * z
    pts = np.stack([x, y, z], axis=1)
    return pts @ pose[:3, :3].T + pose[:3, 3]
