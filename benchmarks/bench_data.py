"""Data-pipeline throughput, one process: prints JSON.

    python benchmarks/bench_data.py [--source procedural|modelnet] [--root DIR] [--n 30]

* ``full_shapes_per_s``: mesh load + dense surface sampling + voxelization of s^f in one frame;
* ``single_views_per_s``: depth render (PyBullet TinyRenderer) + :func:`vfe.voxel.single_view`;
* ``models_per_s``: :func:`vfe.data.render_model`, i.e. V views + noisy copies + V full shapes.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from vfe.data import BuildConfig, render_model, select_items, view_poses
from vfe.render import DepthRenderer
from vfe.voxel import full_shape, sample_surface, single_view


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--source", default="modelnet", choices=["procedural", "modelnet"])
    ap.add_argument("--root", default=os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data",
                                                   "modelnet10-dev"))
    ap.add_argument("--n", type=int, default=30, help="models to time")
    ap.add_argument("--views", type=int, default=12)
    args = ap.parse_args()
    select = {"subset": "dev"} if args.source == "modelnet" else None
    items = select_items(args.source, args.root, select=select)
    rng = np.random.default_rng(0)
    items = [items[i] for i in rng.choice(len(items), size=min(args.n, len(items)), replace=False)]
    cfg = BuildConfig(views=args.views)
    out = {"source": args.source, "models": len(items), "views": cfg.views, "grid": cfg.grid,
           "image_size": cfg.image_size, "surface_samples": cfg.surface_samples,
           "cpu": platform.processor() or platform.machine(), "threads": 1}
    with DepthRenderer() as r:
        # single views: render + back-project + voxelize
        meshes = [it.load() for it in items]
        t0 = time.perf_counter()
        n_views, frames = 0, []
        for mesh in meshes:
            body = r.add(mesh)
            for pose in view_poses(mesh, cfg):
                depth, seg = r.render(cfg.camera, pose)
                frames.append(single_view(depth, seg == body, cfg.camera, pose).frame)
                n_views += 1
            r.remove(body)
        out["single_views_per_s"] = round(n_views / (time.perf_counter() - t0), 1)
        # full shapes: load + sample + voxelize (one frame per mesh)
        t0 = time.perf_counter()
        for it, frame in zip(items, frames[:: cfg.views]):
            full_shape(sample_surface(it.load(), cfg.surface_samples, seed=0), frame)
        out["full_shapes_per_s"] = round(len(items) / (time.perf_counter() - t0), 1)
        t0 = time.perf_counter()
        for it in items:
            render_model(it, cfg, r)
        dt = time.perf_counter() - t0
        out["models_per_s"] = round(len(items) / dt, 2)
        out["samples_per_s"] = round(len(items) * cfg.views * (2 if cfg.noisy_copy else 1) / dt, 1)
        out["est_full_modelnet10_s_per_worker"] = round(4899 / out["models_per_s"], 0)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
