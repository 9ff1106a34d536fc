"""How the grid frame's scale behaves across the views of one object, per frame variant; prints JSON.

    python scripts/frame_study.py --root data/ModelNet10 --per-class 20 \
        --scales extent footprint footprint:1.4 --out docs/results/frame_study.json

For train models (a seeded sample per class; never the test split), each of the V views is rendered as
the dataset builder does (:func:`vfe.data.view_poses`, PyBullet TinyRenderer) and its single-view
frame is computed with every ``--scales`` variant (:func:`vfe.voxel.frame_from_points`). Per variant it reports:

* ``voxel_ratio``: max / min voxel size over an object's views (1.0 = the same scale in every view),
  mean and 95th percentile over objects, and per class;
* ``clipped``: share of the object's surface samples that fall outside the grid (cut off from s^f),
  mean over views and the worst view;
* ``occupied_single`` / ``occupied_full``: mean occupied voxels of s° and s^f (resolution spent on
  the object).

This is the geometric half of the representation study; the classifier half (validation accuracy
per variant) needs one dataset per variant (``python -m vfe.data build --frame-scale ...``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from vfe.data import BuildConfig, select_items, view_poses
from vfe.fileio import write_json
from vfe.render import DepthRenderer
from vfe.voxel import full_shape, parse_scale, sample_surface, single_view


def study(items, cfg: BuildConfig, scales: list[str], surface_samples: int = 30_000) -> dict:
    per = {s: defaultdict(list) for s in scales}
    with DepthRenderer() as r:
        for it in items:
            mesh = it.load()
            surface = sample_surface(mesh, surface_samples, seed=0)
            body = r.add(mesh)
            sizes = {s: [] for s in scales}
            clipped = {s: [] for s in scales}
            occ_s = {s: [] for s in scales}
            occ_f = {s: [] for s in scales}
            try:
                for pose in view_poses(mesh, cfg):
                    depth, seg = r.render(cfg.camera, pose)
                    for s in scales:
                        sv = single_view(depth, seg == body, cfg.camera, pose, grid=cfg.grid, pad=cfg.pad, scale=s)
                        c = sv.frame.world_to_grid(surface)
                        inside = np.all((c >= 0) & (c < cfg.grid), axis=1)
                        sizes[s].append(sv.frame.voxel_size)
                        clipped[s].append(1.0 - inside.mean())
                        occ_s[s].append(int(sv.grid.sum()))
                        occ_f[s].append(int(full_shape(surface, sv.frame).sum()))
            finally:
                r.remove(body)
            for s in scales:
                d = per[s]
                d["class"].append(it.class_name)
                d["ratio"].append(max(sizes[s]) / min(sizes[s]))
                d["clip_mean"].append(float(np.mean(clipped[s])))
                d["clip_max"].append(float(np.max(clipped[s])))
                d["occ_single"].append(float(np.mean(occ_s[s])))
                d["occ_full"].append(float(np.mean(occ_f[s])))
    out = {}
    for s, d in per.items():
        ratio, cls = np.asarray(d["ratio"]), np.asarray(d["class"])
        out[s] = {
            "voxel_ratio_mean": round(float(ratio.mean()), 4),
            "voxel_ratio_p95": round(float(np.percentile(ratio, 95)), 4),
            "voxel_ratio_max": round(float(ratio.max()), 4),
            "voxel_ratio_per_class": {c: round(float(ratio[cls == c].mean()), 4) for c in sorted(set(cls))},
            "clipped_mean": round(float(np.mean(d["clip_mean"])), 5),
            "clipped_worst_view_mean": round(float(np.mean(d["clip_max"])), 5),
            "clipped_worst_view_max": round(float(np.max(d["clip_max"])), 5),
            "clipped_mean_per_class": {c: round(float(np.mean(np.asarray(d["clip_mean"])[cls == c])), 5)
                                       for c in sorted(set(cls))},
            "occupied_single": round(float(np.mean(d["occ_single"])), 1),
            "occupied_full": round(float(np.mean(d["occ_full"])), 1),
        }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--source", default="modelnet", choices=["modelnet", "procedural"])
    ap.add_argument("--root", default=None, help="ModelNet root (official layout)")
    ap.add_argument("--per-class", type=int, default=20, help="train models per class (seeded sample)")
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scales", nargs="+", default=["extent", "footprint"],
                    help="frame scale variants (vfe.voxel: extent, footprint, footprint:A)")
    ap.add_argument("--out", default=None, help="also write the JSON here (atomic)")
    args = ap.parse_args(argv)
    for sc in args.scales:
        try:
            parse_scale(sc)
        except ValueError as exc:
            ap.error(f"--scales: {exc}")
    if args.per_class < 1:
        ap.error(f"--per-class must be >= 1, got {args.per_class}")
    if args.source == "modelnet" and not args.root:
        ap.error("--root is required for --source modelnet")
    items = [it for it in select_items(args.source, args.root) if it.split == "train"]
    rng = np.random.default_rng(args.seed)
    by_class = defaultdict(list)
    for it in items:
        by_class[it.class_name].append(it)
    chosen = []
    for c in sorted(by_class):
        group = by_class[c]
        idx = rng.choice(len(group), size=min(args.per_class, len(group)), replace=False)
        chosen += [group[i] for i in sorted(idx)]
    cfg = BuildConfig(views=args.views)
    t0 = time.perf_counter()
    res = {"source": args.source, "root": args.root, "models": len(chosen), "views": cfg.views,
           "grid": cfg.grid, "pad": cfg.pad, "split": "train", "seed": args.seed,
           "variants": study(chosen, cfg, args.scales), "wall_s": None}
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    text = json.dumps(res, indent=2)
    print(text)
    if args.out:
        write_json(Path(args.out), res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
