"""How an encoder's single-view MLE depends on the depth image's sampling density; prints JSON.

    python scripts/density_study.py --checkpoint modelnet10 --data data/modelnet10_12v.npz \
        --root ../shared/data/modelnet10-dev --per-class 5 --out docs/results/density_study.json

The environment sees objects from afar with a 128 × 96 camera: an object 3 m away covers a few hundred
pixels, whose depth samples lie 1.5–3 voxels apart in its grid, where the dataset's 64 × 64 renders
(the object filling the image) put them 0.3–0.8 voxels apart. This study renders **validation** models
(a seeded sample per class of the dataset's held-out train models, :func:`vfe.splits.split_indices`;
never the test split) from the dataset's 12 viewpoints at several image sizes (the same camera and
distance, fewer pixels), and classifies each view's grid by MLE with the encoder, once with the plain
back-projection (``max_pixel_spacing=None``) and once per ``--spacing`` value of
:func:`vfe.voxel.single_view`'s sub-pixel back-projection. Per image size it reports the sample
spacing (voxels; median, 5th/95th percentile, max), and per variant the accuracy (with a 95 % Wilson
interval over views) and the mean occupied voxels.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents.stats import proportion_interval  # noqa: E402
from vfe.api import load_encoder  # noqa: E402
from vfe.camera import Camera, backproject  # noqa: E402
from vfe.data import BuildConfig, view_poses  # noqa: E402
from vfe.dataset import VoxelDataset  # noqa: E402
from vfe.fileio import atomic_write_text  # noqa: E402
from vfe.meshes.modelnet import modelnet_items  # noqa: E402
from vfe.render import DepthRenderer  # noqa: E402
from vfe.splits import split_indices  # noqa: E402
from vfe.voxel import EmptyViewError, pixel_spacing, single_view  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default="modelnet10")
    ap.add_argument("--data", required=True, help="the encoder's dataset file (its validation split is sampled)")
    ap.add_argument("--root", required=True, help="the ModelNet root the dataset was built from")
    ap.add_argument("--per-class", type=int, default=5, help="validation models per class")
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 32, 24, 16], help="square image sizes, pixels")
    ap.add_argument("--spacing", type=float, nargs="+", default=[1.0, 0.8, 0.5],
                    help="max_pixel_spacing values (voxels) of the sub-pixel back-projection")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="also write the JSON here (atomically)")
    args = ap.parse_args(argv)
    if args.per_class < 1:
        ap.error(f"--per-class must be >= 1, got {args.per_class}")
    if any(s < 8 for s in args.sizes):
        ap.error(f"--sizes must be >= 8 pixels, got {args.sizes}")
    if any(not s > 0 for s in args.spacing):
        ap.error(f"--spacing values must be > 0 voxels, got {args.spacing}")

    ds = VoxelDataset.load(args.data)
    if ds.meta.get("source") != "modelnet":
        ap.error(f"--data {args.data}: a ModelNet dataset is needed (its source is {ds.meta.get('source')!r})")
    val = split_indices(ds, "val")
    names = sorted({ds.meta["models"][i] for i in np.unique(ds.model_index[val])})
    rng = np.random.default_rng(args.seed)
    by_class: dict[str, list[str]] = {}
    for n in names:
        by_class.setdefault(n.split("/")[0], []).append(n)
    pick = set()
    for c in sorted(by_class):
        pick.update(rng.choice(by_class[c], size=min(args.per_class, len(by_class[c])), replace=False).tolist())
    items = [it for it in modelnet_items(args.root, splits=("train",)) if f"{it.class_name}/train/{it.name}" in pick]
    if len(items) != len(pick):
        ap.error(f"--root {args.root}: {len(pick) - len(items)} of the {len(pick)} validation models are missing")

    enc = load_encoder(args.checkpoint)
    classes = list(enc.classes)
    built = {k: v for k, v in (ds.meta.get("build_config") or {}).items() if k in BuildConfig.__dataclass_fields__}
    cfg = BuildConfig(**built)  # the dataset's own viewpoints, camera and distance
    variants = [None, *args.spacing]
    grids: dict[tuple, list] = {}
    spacing: dict[int, list[float]] = {s: [] for s in args.sizes}
    t0 = time.time()
    with DepthRenderer() as renderer:
        for it in items:
            mesh = it.load()
            body = renderer.add(mesh)
            y = classes.index(it.class_name)
            try:
                for pose in view_poses(mesh, cfg):
                    for size in args.sizes:
                        cam = Camera(size, size, cfg.fov_deg, near=0.02, far=50.0)
                        depth, seg = renderer.render(cam, pose)
                        mask = seg == body
                        for v in variants:
                            try:
                                sv = single_view(depth, mask, cam, pose, scale=enc.frame_scale, max_pixel_spacing=v)
                            except EmptyViewError:
                                break  # too few pixels at this size: no variant has the view
                            grids.setdefault((size, v), []).append((sv.grid, y))
                            if v is None:
                                pts = backproject(depth, cam, pose, mask)
                                spacing[size].append(pixel_spacing(pts, cam, pose, sv.frame.voxel_size))
            finally:
                renderer.remove(body)
    render_s = time.time() - t0
    out = {"checkpoint": str(args.checkpoint), "data": str(args.data), "models": len(items),
           "views_per_model": cfg.views, "render_s": round(render_s, 1), "sizes": {}}
    for size in args.sizes:
        s = np.asarray(spacing[size])
        row = {"spacing_voxels": {"median": round(float(np.median(s)), 3),
                                  "p5": round(float(np.percentile(s, 5)), 3),
                                  "p95": round(float(np.percentile(s, 95)), 3),
                                  "max": round(float(s.max()), 3)} if len(s) else None}
        for v in variants:
            lst = grids.get((size, v), [])
            if not lst:
                continue
            g = np.stack([a for a, _ in lst])
            y = np.array([b for _, b in lst])
            acc, lo, hi = proportion_interval((enc.classify(g) == y).astype(float))  # Wilson, as agents/evaluate.py
            row["plain" if v is None else f"subpixel_{v:g}"] = {
                "accuracy": round(acc, 4), "ci95": [round(lo, 4), round(hi, 4)], "views": len(y),
                "occupied_mean": round(float(g.reshape(len(g), -1).sum(1).mean()), 1)}
        out["sizes"][str(size)] = row
    text = json.dumps(out, indent=2)
    print(text)
    if args.out:
        atomic_write_text(args.out, text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
