"""The robot: a planar base (x, y, yaw) with a forward-looking depth camera and noisy odometry."""

from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Integral, Real

import numpy as np

from vfe.camera import Camera, pose_from_xyz_yaw_pitch

STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT = 0, 1, 2, 3
ACTION_NAMES = ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT")


@dataclass(frozen=True)
class RobotConfig:
    """Base, camera and noise parameters (ObjectNav defaults for the actions).

    Args:
        radius: base disc radius (m), used for collisions.
        forward_step: MOVE_FORWARD distance (m).
        turn_angle: TURN_LEFT / TURN_RIGHT angle (degrees).
        camera_height: optical centre above the floor (m).
        camera_pitch: downward tilt of the optical axis (degrees).
        fov_y: vertical field of view (degrees); image_width/image_height in pixels.
        depth_min, depth_max: the sensor's valid range (m); farther pixels read as missing.
        depth_noise: std of multiplicative Gaussian depth noise (0 = none).
        odometry_noise: std of (dx, dy, dyaw) errors per step, (m, m, rad), in the odometry reading.
    """

    radius: float = 0.2
    forward_step: float = 0.25
    turn_angle: float = 30.0
    camera_height: float = 0.9
    camera_pitch: float = 20.0
    fov_y: float = 60.0
    image_width: int = 128
    image_height: int = 96
    depth_min: float = 0.1
    depth_max: float = 6.0
    depth_noise: float = 0.0
    odometry_noise: tuple[float, float, float] = (0.01, 0.01, 0.01)

    def __post_init__(self):
        """Refuse non-finite or out-of-range values up front, naming the field (``robot.<name>``)."""
        for name, lo, hi, lo_open in (("radius", 0.0, 2.0, True), ("forward_step", 0.0, 2.0, True),
                                      ("turn_angle", 0.0, 180.0, True), ("camera_height", 0.0, 3.0, True),
                                      ("camera_pitch", -89.0, 89.0, False), ("fov_y", 0.0, 170.0, True),
                                      ("depth_min", 0.0, 100.0, True), ("depth_max", 0.0, 100.0, True),
                                      ("depth_noise", 0.0, 1.0, False)):
            check_real(f"robot.{name}", getattr(self, name), lo, hi, lo_open=lo_open)
        for name in ("image_width", "image_height"):
            check_int(f"robot.{name}", getattr(self, name), 8, 2048)
        if not self.depth_min < self.depth_max:
            raise ValueError(f"robot.depth_min ({self.depth_min}) must be smaller than robot.depth_max "
                             f"({self.depth_max})")
        noise = self.odometry_noise
        if isinstance(noise, (str, bytes)) or not hasattr(noise, "__len__") or len(noise) != 3:
            raise ValueError(f"robot.odometry_noise must be 3 numbers (m, m, rad), got {noise!r}")
        for i, v in enumerate(noise):
            check_real(f"robot.odometry_noise[{i}]", v, 0.0, 1.0)

    @property
    def camera(self) -> Camera:
        return Camera(self.image_width, self.image_height, self.fov_y, near=self.depth_min, far=self.depth_max)


def check_real(name: str, value, lo: float, hi: float, lo_open: bool = False) -> float:
    """``value`` as a float if it is a finite real number in [lo, hi] (or (lo, hi] with ``lo_open``);
    otherwise a ValueError naming ``name`` and the valid range (bools are refused, NaN fails every test)."""
    if isinstance(value, bool) or not isinstance(value, Real):
        raise ValueError(f"{name} must be a number in {'(' if lo_open else '['}{lo:g}, {hi:g}], got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and (v > lo if lo_open else v >= lo) and v <= hi):
        raise ValueError(f"{name} must be a finite number in {'(' if lo_open else '['}{lo:g}, {hi:g}], got {value!r}")
    return v


def check_int(name: str, value, lo: int, hi: int) -> int:
    """``value`` if it is an integer in [lo, hi] (bools and floats such as 2.5 or 3.0 are refused);
    otherwise a ValueError naming ``name`` and the valid range."""
    if isinstance(value, bool) or not isinstance(value, Integral) or not lo <= int(value) <= hi:
        raise ValueError(f"{name} must be an integer in [{lo}, {hi}], got {value!r}")
    return int(value)


def camera_pose(pose, cfg: RobotConfig) -> np.ndarray:
    """OpenCV world_from_camera of the camera on a robot at ``pose`` = (x, y, yaw)."""
    x, y, yaw = pose
    return pose_from_xyz_yaw_pitch((x, y, cfg.camera_height), yaw, math.radians(cfg.camera_pitch))


def motion(action: int, cfg: RobotConfig) -> tuple[float, float]:
    """(forward distance, yaw change) commanded by ``action``."""
    if action == MOVE_FORWARD:
        return cfg.forward_step, 0.0
    if action == TURN_LEFT:
        return 0.0, math.radians(cfg.turn_angle)
    if action == TURN_RIGHT:
        return 0.0, -math.radians(cfg.turn_angle)
    return 0.0, 0.0


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def noisy_odometry(true_delta, cfg: RobotConfig, rng: np.random.Generator) -> np.ndarray:
    """The odometry reading (dx, dy, dyaw) in the previous robot frame for a true motion.

    No noise is added while the robot stands still (STOP or a blocked move with no turn).
    """
    delta = np.asarray(true_delta, dtype=np.float64)
    if not np.any(delta):
        return delta.copy()
    return delta + rng.normal(0.0, 1.0, 3) * np.asarray(cfg.odometry_noise)
