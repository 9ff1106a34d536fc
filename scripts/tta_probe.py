"""Test-time translation averaging for one single view: does it raise MLE and IoU on validation?

A single view s° is shifted by each offset (dx, dy) of a set, every shifted copy is encoded, and
(a) the class log-likelihoods log p_ψ(μ^{sc} | c) are averaged over the copies before the argmax, (b) the
decoded occupancy probabilities are shifted back and averaged before the threshold. It is still one
view: the copies differ only by where the grid frame puts the object, which the training already
varies (``train.augment_translation``: a fresh l^t per sample per epoch, within ±``translation_max``
voxels). VoxNet votes over rotated copies at test time in the same way (Maturana & Scherer 2015).

    python scripts/tta_probe.py --checkpoint modelnet10 --data data/modelnet10_12v.npz --split val \\
        --out docs/results/tta_probe.json

Reports, per offset set (the centre alone; the 5 of a plus; the 9 of [-1, 1]²; optionally the 25 of [-2, 2]²),
MLE accuracy with its object-level interval, the paired difference against the centre alone, and the
mean IoU at every threshold of :data:`vfe.evaluate.RECON_THRESHOLDS`. Only validation (or train) is
allowed, so that the choice is made where the issue says choices are made.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

SETS = {
    "centre": [(0, 0)],
    "plus5": [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)],
    "box9": [(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)],
    "box25": [(a, b) for a in (-2, -1, 0, 1, 2) for b in (-2, -1, 0, 1, 2)],
}
DEFAULT_SETS = ("centre", "plus5", "box9")


def main(argv=None) -> int:
    from vfe.api import load_encoder
    from vfe.dataset import VoxelDataset
    from vfe.evaluate import RECON_THRESHOLDS, accuracy_report, iou, paired_hits
    from vfe.fileio import write_json
    from vfe.protocol import centre_translation, test_samples
    from vfe.voxel import translate, translation_label

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default="modelnet10")
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="val", choices=["val", "train", "val_shift", "train_shift"],
                    help="validation (default; val_shift for a checkpoint trained with data.val: val_shift) or "
                         "train: the test split is not read by a probe that chooses")
    ap.add_argument("--max-samples", type=int, default=None)
    ap.add_argument("--sets", nargs="+", default=list(DEFAULT_SETS), choices=sorted(SETS),
                    help="offset sets to score (box25 costs 25 passes per view)")
    ap.add_argument("--chunk", type=int, default=128)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)

    import torch

    sets = {n: SETS[n] for n in dict.fromkeys(["centre", *args.sets])}  # the centre is the reference
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    enc = load_encoder(args.checkpoint, precision="fp32")
    ds = VoxelDataset.load(args.data)
    k = ds.translation_max
    if k < 2:
        ap.error(f"--data {args.data}: translation_max is {k}; the probe's offsets need 2")
    idx = test_samples(ds, args.split)
    if args.max_samples is not None and len(idx) > args.max_samples:
        idx = np.sort(np.random.default_rng(0).choice(idx, args.max_samples, replace=False))
    centre = np.full(len(idx), centre_translation(ds))
    labels = ds.label_class[idx].astype(np.int64)
    objects = ds.model_index[idx]
    offsets = sorted({o for s in sets.values() for o in s})
    label_of = {(a, b): int(translation_label(a, b, k)) for a, b in offsets}
    ll = {name: np.zeros((len(idx), len(ds.classes))) for name in sets}
    ious = {name: {t: np.zeros(len(idx)) for t in RECON_THRESHOLDS} for name in sets}
    for s in range(0, len(idx), args.chunk):
        sl = slice(s, s + args.chunk)
        views = ds.single_views(idx[sl], translation=centre[sl])
        full = ds.full_shapes(idx[sl], translation=centre[sl])
        probs = {name: np.zeros(full.shape, np.float32) for name in sets}
        for a, b in offsets:
            shifted = translate(views, label_of[(a, b)], k)
            code = enc.encode(shifted)
            lli = enc.class_log_likelihood(code)
            p = translate(enc.reconstruct(shifted), label_of[(-a, -b)], k)  # back into the centre frame
            for name, members in sets.items():
                if (a, b) in members:
                    ll[name][sl] += lli / len(members)
                    probs[name] += p / len(members)
        for name in sets:
            for t in RECON_THRESHOLDS:
                ious[name][t][sl] = iou(probs[name] >= t, full)
        print(f"{min(s + args.chunk, len(idx))}/{len(idx)} views, {time.perf_counter() - t0:.0f} s", flush=True)
    hit0 = ll["centre"].argmax(1) == labels
    out = {"checkpoint": str(enc.source), "data": args.data, "split": args.split, "samples": int(len(idx)),
           "models": int(len(np.unique(objects))), "sets": {n: [list(o) for o in m] for n, m in sets.items()},
           "results": {}}
    for name in sets:
        pred = ll[name].argmax(1)
        rep = accuracy_report(labels, pred, ds.classes, objects)
        by_t = {str(t): float(ious[name][t].mean()) for t in RECON_THRESHOLDS}
        best = max(by_t, key=by_t.get)
        out["results"][name] = {
            "mle": rep["accuracy"], "mle_ci95_objects": rep["ci95_objects"],
            "minus_centre": paired_hits(pred == labels, hit0, objects),
            "iou_by_threshold": by_t, "iou_best": {"threshold": float(best), "mean": by_t[best]},
            "iou_at_checkpoint_threshold": by_t.get(str(enc.recon_threshold)),
        }
    out["seconds"] = round(time.perf_counter() - t0, 1)
    write_json(args.out, out)
    print(json.dumps({n: {"mle": r["mle"], "iou_best": r["iou_best"], "minus_centre": r["minus_centre"]}
                      for n, r in out["results"].items()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
