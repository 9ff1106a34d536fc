"""What the size measurement costs per view: prints JSON.

    python benchmarks/bench_visible_size.py [--repeats 200]

:func:`vfe.voxel.single_view` computes :func:`vfe.voxel.visible_size` (height above the floor and the
horizontal span over 12 directions) for every view, whether or not the env's ``size_likelihood`` uses
it. For a synthetic box seen from 2 m by the env's camera (its default robot), this times, per view:
``single_view`` itself, ``visible_size`` on the same points, and the exact alternative for the span,
:func:`vfe.voxel.footprint_diameter` (a convex hull per view), as ratios in one run.
"""

# ruff: noqa: E402 - the thread variables must be set before numpy loads
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one thread, as the env processes

import argparse
import json
import platform
import time

import numpy as np

from vfe.voxel import backproject, footprint_diameter, single_view, visible_size
from vfe_env.robot import RobotConfig, camera_pose


def _view(robot: RobotConfig, distance: float):
    """Depth and mask of a 1.2 x 0.5 x 0.8 m box ``distance`` m ahead of the robot (analytic ray cast)."""
    cam = robot.camera
    pose = camera_pose((0.0, 0.0, 0.0), robot)
    v, u = np.mgrid[0:cam.height, 0:cam.width]
    rays_cam = np.stack([(u + 0.5 - cam.cx) / cam.fx, (v + 0.5 - cam.cy) / cam.fy, np.ones_like(u, float)], -1)
    rays = rays_cam @ pose[:3, :3].T
    origin = pose[:3, 3]
    lo, hi = np.array([distance, -0.6, 0.0]), np.array([distance + 0.5, 0.6, 0.8])
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - origin) / rays, (hi - origin) / rays
    tnear = np.nanmax(np.minimum(t1, t2), -1)
    tfar = np.nanmin(np.maximum(t1, t2), -1)
    hit = (tnear <= tfar) & (tfar > 0)
    depth = np.where(hit, tnear * rays_cam[..., 2], np.nan)  # z-depth of the ray at the hit
    return depth, hit, pose


def _time(f, repeats: int) -> float:
    f()
    t = time.perf_counter()
    for _ in range(repeats):
        f()
    return (time.perf_counter() - t) / repeats


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args(argv)
    robot = RobotConfig()
    out = {"cpu": platform.processor() or platform.machine(), "repeats": args.repeats, "views": []}
    for distance in (1.5, 2.0, 3.0):
        depth, mask, pose = _view(robot, distance)
        pts = backproject(depth, robot.camera, pose, mask)
        sv = _time(lambda d=depth, m=mask, p=pose: single_view(d, m, robot.camera, p), args.repeats)
        vs = _time(lambda p=pts: visible_size(p), args.repeats)
        fd = _time(lambda p=pts: footprint_diameter(p[:, :2]), args.repeats)
        out["views"].append({"distance_m": distance, "points": int(len(pts)), "single_view_us": round(sv * 1e6, 1),
                             "visible_size_us": round(vs * 1e6, 1), "footprint_diameter_us": round(fd * 1e6, 1),
                             "visible_size_over_single_view": round(vs / sv, 3),
                             "footprint_diameter_over_visible_size": round(fd / vs, 2)})
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
