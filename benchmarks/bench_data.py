"""Data-pipeline throughput, one process: prints JSON.

    python benchmarks/bench_data.py [--source procedural|modelnet] [--root DIR] [--n 30]

* ``full_shapes_per_s``: mesh load + dense surface sampling + voxelization of s^f in one frame;
* ``single_views_per_s``: depth render (PyBullet TinyRenderer) + :func:`vfe.voxel.single_view`;
* ``models_per_s``: :func:`vfe.data.render_model`, i.e. V views + noisy copies + V full shapes;
* ``large_mesh_model_s``: one :func:`vfe.data.render_model` of a synthetic 132,000-face torus (above
  PyBullet's 87,381-face cap of one visual shape, like ``bathtub_0150.off`` of the official test split);
* ``sha256_mb_per_s``: the content hash of the per-model cache key over the timed OFF files;
* ``est_full_modelnet10_s_per_worker``: all 4,899 ModelNet10 models, from a fit ``a + b * faces`` of the
  timed models' build times and the original face counts (``orig_faces`` of MANIFEST.tsv; the models
  it lacks counted at its mean, the 63 train files of 4 MiB or more at ``--large-faces``).
"""

# ruff: noqa: E402 - the thread variables must be set before numpy loads
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # "threads": 1, as each build worker (before numpy loads)

import argparse
import csv
import hashlib
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from vfe.data import BuildConfig, render_model, select_items, view_poses
from vfe.render import DepthRenderer
from vfe.voxel import full_shape, sample_surface, single_view


def _hash_rate(paths) -> float:
    """MB/s of the SHA-256 content hash that keys the per-model cache (files already in the page cache)."""
    if not paths:
        return float("nan")
    for path in paths:
        Path(path).read_bytes()
    t0 = time.perf_counter()
    size = 0
    for path in paths:
        with open(path, "rb") as fh:
            hashlib.file_digest(fh, "sha256")
        size += os.path.getsize(path)
    return round(size / 1e6 / (time.perf_counter() - t0), 1)


def _large_mesh_model_s(cfg, renderer, sections=(300, 220)) -> tuple[float, int]:
    """Seconds of one model build (OFF parse, render, s^f) of a torus of 2 * sections faces
    (default 132,000: rendered in pieces)."""
    import trimesh

    from vfe.meshes import MeshItem

    torus = trimesh.creation.torus(major_radius=0.4, minor_radius=0.15, major_sections=sections[0],
                                    minor_sections=sections[1])
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bathtub_9999.off"
        with open(path, "w") as fh:
            fh.write(f"OFF\n{len(torus.vertices)} {len(torus.faces)} 0\n")
            np.savetxt(fh, torus.vertices, fmt="%.6g")
            np.savetxt(fh, np.column_stack([np.full(len(torus.faces), 3), torus.faces]), fmt="%d")
        item = MeshItem("modelnet", "bathtub", "test", "bathtub_9999", path=path)
        t0 = time.perf_counter()
        render_model(item, cfg, renderer)
        return time.perf_counter() - t0, len(torus.faces)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--source", default="modelnet", choices=["procedural", "modelnet"])
    ap.add_argument("--root", default=os.environ.get("VFE_MODELNET_ROOT"),
                    help="ModelNet root in the official layout (default: $VFE_MODELNET_ROOT)")
    ap.add_argument("--n", type=int, default=30, help="models to time")
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--large-faces", type=int, default=150_000,
                    help="assumed mean face count of the 63 train files of >= 4 MiB the MANIFEST lacks")
    args = ap.parse_args()
    select = {"subset": "dev"} if args.source == "modelnet" else None
    if args.source == "modelnet" and not args.root:
        ap.error("--source modelnet needs --root (or $VFE_MODELNET_ROOT)")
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
        times, faces = [], []
        for it in items:
            t0 = time.perf_counter()
            render_model(it, cfg, r)
            times.append(time.perf_counter() - t0)
            faces.append(len(it.load().faces))
        dt = sum(times)
        out["models_per_s"] = round(len(items) / dt, 2)
        out["samples_per_s"] = round(len(items) * cfg.views * (2 if cfg.noisy_copy else 1) / dt, 1)
        out["sha256_mb_per_s"] = _hash_rate([it.path for it in items if it.path is not None])
        synthetic = [_large_mesh_model_s(cfg, r, sec) for sec in ((100, 100), (200, 150), (300, 220))]
        large_s, large_faces = synthetic[-1]
        out["large_mesh_faces"], out["large_mesh_model_s"] = large_faces, round(large_s, 2)
        out["synthetic_model_s_by_faces"] = {f: round(t, 2) for t, f in synthetic}
    if args.source == "modelnet":
        # build time ~ a + b * faces (mesh parsing and rasterisation grow with the faces)
        x = np.array(faces + [f for _, f in synthetic], float)
        y = np.array(times + [t for t, _ in synthetic])
        b, a = np.polyfit(x, y, 1)
        out["fit_s_per_model"] = {"a": round(float(a), 3), "b_per_1000_faces": round(float(b) * 1000, 4)}
        orig = [int(r["orig_faces"]) for r in csv.DictReader(open(Path(args.root) / "MANIFEST.tsv"),
                                                            delimiter="\t")]
        n_large, n_rest = 63, 4899 - len(orig) - 63
        total_faces = sum(orig) + n_large * args.large_faces + n_rest * float(np.mean(orig))
        out["est_full_modelnet10_faces"] = int(total_faces)
        out["est_full_modelnet10_s_per_worker"] = round(4899 * a + b * total_faces, 0)
    else:
        out["est_full_modelnet10_s_per_worker"] = round(4899 / out["models_per_s"], 0)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
