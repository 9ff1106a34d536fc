"""A 2D occupancy grid built from the depth camera and the pose estimate: the map memory.

:class:`OccupancyMapper` keeps a grid in the frame of the pose estimate (the start frame of the env's
semantic mapper: what ``obs["pose"]`` holds), built from depth images as a robot would:

* every valid depth pixel is back-projected with the robot's camera model
  (:class:`vfe_env.robot.RobotConfig`); points on the floor (below ``floor_height``) and the ground
  line from the robot to them are **free**, points between ``floor_height`` and
  ``obstacle_height`` are **obstacles** (furniture, walls);
* a blocked MOVE_FORWARD marks the cells just ahead of the robot as obstacles;
* the cells under the robot are free, and are its **trail**.

Two users: the frontier baseline (:class:`agents.frontier.FrontierAgent`, which plans on it) and the
env's optional ``map`` observation (``EnvConfig.include_map``): :func:`OccupancyMapper.egocentric`, a
robot-centred, heading-up crop with the channels obstacle / free / trail. It is the memory a
feed-forward policy cannot keep itself: where it has looked and where it has been (the map input of
Active Neural SLAM (Chaplot et al., 2020) and of the semantic-map ObjectNav agents that followed it).

The grid is plain numpy: scipy's and scikit-image's rasterisers draw into a grid but do not
integrate rays with this free / obstacle split, and a Habitat-style mapper would bring its simulator
along.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from vfe.camera import pose_from_xyz_yaw_pitch
from vfe_env.robot import RobotConfig

#: channels of :meth:`OccupancyMapper.egocentric`
MAP_CHANNELS = ("obstacle", "free", "trail")


class OccupancyMapper:
    """Depth -> 2D occupancy grid (module docstring).

    Args:
        robot: :class:`vfe_env.robot.RobotConfig` fields of the env's robot (camera model, radius).
        cell: grid resolution (m). extent: the grid covers [-extent, extent]² m around the start.
        floor_height, obstacle_height: points below the first are floor; between the two, obstacles.
        free_range: floor rays mark free space up to this distance (m).

    The state of one episode is a ``dict`` from :meth:`new_memory` (so one mapper serves several
    environments): boolean grids ``occ``, ``free``, ``visited`` (for a planner's own use) and ``trail``.
    """

    def __init__(self, robot: dict | RobotConfig | None = None, cell: float = 0.1, extent: float = 21.0,
                 floor_height: float = 0.08, obstacle_height: float = 2.0, free_range: float = 4.0):
        self.robot = robot if isinstance(robot, RobotConfig) else RobotConfig(**(robot or {}))
        if not (math.isfinite(cell) and cell > 0):
            raise ValueError(f"cell must be a grid resolution > 0 (m), got {cell!r}")
        if not (math.isfinite(extent) and extent > cell):
            raise ValueError(f"extent must be > cell = {cell} (m), got {extent!r}")
        if not floor_height < obstacle_height:
            raise ValueError(f"floor_height ({floor_height}) must be below obstacle_height ({obstacle_height})")
        self.cell = float(cell)
        self.n = int(math.ceil(2 * extent / self.cell))
        self.origin = -0.5 * self.n * self.cell
        self.floor_height = floor_height
        self.obstacle_height = obstacle_height
        self.free_range = free_range

    def new_memory(self) -> dict:
        z = lambda: np.zeros((self.n, self.n), bool)  # noqa: E731
        return {"occ": z(), "free": z(), "visited": z(), "trail": z()}

    def to_cell(self, xy: np.ndarray) -> np.ndarray:
        """Cell indices of points (..., 2), clipped to the grid (for planning from a pose)."""
        return np.clip(np.floor((np.asarray(xy) - self.origin) / self.cell).astype(int), 0, self.n - 1)

    def _cells_inside(self, xy: np.ndarray) -> np.ndarray:
        """Cell indices (n, 2) of the points (n, 2) that fall inside the grid; the others are dropped
        (clipping them would pile them up on the border as false walls)."""
        ij = np.floor((np.asarray(xy).reshape(-1, 2) - self.origin) / self.cell).astype(int)
        return ij[np.all((ij >= 0) & (ij < self.n), axis=1)]

    def to_xy(self, ij: np.ndarray) -> np.ndarray:
        return (np.asarray(ij) + 0.5) * self.cell + self.origin

    def integrate_depth(self, depth: np.ndarray, pose: np.ndarray, mem: dict) -> None:
        """Back-project the (h, w) depth observation (depth / depth_max, nearest-pixel downsampled
        from the robot's camera image as the env's ``depth`` observation is) into the grid, seen from
        ``pose`` (x, y, yaw) of the pose estimate."""
        cfg, cam = self.robot, self.robot.camera
        h, w = depth.shape
        rows = ((np.arange(h) + 0.5) * cam.height / h).astype(int)  # the env's nearest-pixel downsampling
        cols = ((np.arange(w) + 0.5) * cam.width / w).astype(int)
        z = depth.astype(np.float64) * cfg.depth_max
        valid = (z > cfg.depth_min) & (z < 0.999 * cfg.depth_max)
        r, c = np.nonzero(valid)
        if len(r) == 0:
            return
        zz = z[r, c]
        ox, oy = cam.pixel_offset
        pts = np.stack([(cols[c] + ox - cam.cx) / cam.fx * zz, (rows[r] + oy - cam.cy) / cam.fy * zz, zz,
                        np.ones_like(zz)], axis=1)
        x, y, yaw = pose
        world = (pose_from_xyz_yaw_pitch((x, y, cfg.camera_height), yaw, math.radians(cfg.camera_pitch)) @ pts.T).T
        height = world[:, 2]
        obst = (height >= self.floor_height) & (height <= self.obstacle_height)
        floor = height < self.floor_height
        fpts = world[floor, :2]
        if len(fpts):
            rel = fpts - np.asarray(pose[:2])
            dist = np.hypot(rel[:, 0], rel[:, 1])
            keep = dist <= self.free_range
            rel, dist = rel[keep], dist[keep]
            steps = np.arange(0.0, self.free_range + 1e-9, 0.5 * self.cell)
            for k in range(0, len(rel), 256):  # sample every ray at half-cell spacing up to its floor point
                rr, dd = rel[k:k + 256], dist[k:k + 256]
                t = steps[None, :] / np.maximum(dd[:, None], 1e-9)
                ok = t <= 1.0
                samples = np.asarray(pose[:2]) + rr[:, None, :] * t[..., None]
                ij = self._cells_inside(samples[ok])
                mem["free"][ij[:, 0], ij[:, 1]] = True
        if obst.any():
            ij = self._cells_inside(world[obst, :2])
            mem["occ"][ij[:, 0], ij[:, 1]] = True

    def mark_robot(self, pose: np.ndarray, mem: dict) -> None:
        """The cells under the robot's disc (their centres within ``robot.radius``, and the cell the
        robot is in) are free (it stands there) and on its trail (nothing outside the grid).

        A disc, not its bounding square: the square's corners reach 1.4 radii out, past the cells that
        a blocked move marks just ahead of the robot, and clearing those let the planner steer into the
        same obstacle until the episode ran out."""
        xy = np.asarray(pose[:2], float)
        i, j = np.floor((xy - self.origin) / self.cell).astype(int)
        r = max(1, int(math.ceil(self.robot.radius / self.cell)))
        if not (-r <= i < self.n + r and -r <= j < self.n + r):
            return
        i0, i1, j0, j1 = max(0, i - r), min(self.n, i + r + 1), max(0, j - r), min(self.n, j + r + 1)
        if i0 >= i1 or j0 >= j1:
            return
        ci = self.origin + (np.arange(i0, i1) + 0.5) * self.cell
        cj = self.origin + (np.arange(j0, j1) + 0.5) * self.cell
        disc = np.hypot(ci[:, None] - xy[0], cj[None, :] - xy[1]) <= self.robot.radius
        if 0 <= i < self.n and 0 <= j < self.n:
            disc[i - i0, j - j0] = True
        sl = (slice(i0, i1), slice(j0, j1))
        mem["occ"][sl] &= ~disc
        mem["free"][sl] |= disc
        mem["trail"][sl] |= disc

    def mark_blocked(self, pose: np.ndarray, mem: dict) -> None:
        """A blocked forward move: the cells just beyond the robot's front are occupied."""
        x, y, yaw = pose
        for d in (self.robot.radius + 0.05, self.robot.radius + 0.15):
            for off in (-0.1, 0.0, 0.1):
                px = x + d * math.cos(yaw) - off * math.sin(yaw)
                py = y + d * math.sin(yaw) + off * math.cos(yaw)
                for i, j in self._cells_inside(np.array([px, py])):
                    mem["occ"][i, j] = True
                    mem["free"][i, j] = False

    def update(self, mem: dict, depth: np.ndarray, pose: np.ndarray, blocked: bool) -> None:
        """One step of mapping: the blocked move (if any), the depth image, the robot's cells."""
        if blocked:
            self.mark_blocked(pose, mem)
        self.integrate_depth(depth, pose, mem)
        self.mark_robot(pose, mem)

    @staticmethod
    @functools.lru_cache(maxsize=8)
    def _crop_offsets(size: int, cell: float, samples: int) -> tuple[np.ndarray, np.ndarray]:
        """(forward, left) metres of every sub-sample of the crop, (size, size, samples, samples) each,
        in the robot frame: built once per crop shape, not per step."""
        half = 0.5 * size
        a = np.arange(size)[:, None] + (np.arange(samples) + 0.5)[None, :] / samples  # output-cell units
        along = (half - a) * cell  # row -> metres ahead; column -> metres to the left
        shape = (size, size, samples, samples)
        fw = np.ascontiguousarray(np.broadcast_to(along[:, None, :, None], shape))
        lf = np.ascontiguousarray(np.broadcast_to(along[None, :, None, :], shape))
        fw.flags.writeable = lf.flags.writeable = False
        return fw, lf

    def egocentric(self, mem: dict, pose: np.ndarray, size: int, cell: float, samples: int = 3) -> np.ndarray:
        """(3, size, size) float32 crop of the grid around ``pose`` (x, y, yaw), heading up.

        Row 0 is farthest ahead, column 0 farthest to the left; the robot stands at the centre
        (between rows and columns ``size // 2 - 1`` and ``size // 2`` for an even size). Each output
        cell of ``cell`` m is 1 in a channel (:data:`MAP_CHANNELS`) when any of ``samples``² points
        spread over it falls in a grid cell of that kind (max-pooling, so a thin wall of the finer
        grid is not lost); outside the grid it is 0 (unknown).
        """
        fw, lf = self._crop_offsets(size, cell, samples)
        x, y, yaw = float(pose[0]), float(pose[1]), float(pose[2])
        c, s = math.cos(yaw), math.sin(yaw)
        wx = x + c * fw - s * lf
        wy = y + s * fw + c * lf
        fi = np.floor((wx - self.origin) / self.cell).astype(np.int64)
        fj = np.floor((wy - self.origin) / self.cell).astype(np.int64)
        inside = (fi >= 0) & (fi < self.n) & (fj >= 0) & (fj < self.n)
        fi, fj = np.clip(fi, 0, self.n - 1), np.clip(fj, 0, self.n - 1)
        out = np.zeros((len(MAP_CHANNELS), size, size), np.float32)
        free = mem["free"] & ~mem["occ"]
        for ch, grid in enumerate((mem["occ"], free, mem["trail"])):
            out[ch] = (grid[fi, fj] & inside).any(axis=(2, 3))
        return out
