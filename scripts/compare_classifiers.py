"""Paired accuracy difference of two softmax classifiers (``vfe.classifier`` model.pt files) on the same
held-out samples, with the object-level bootstrap interval (``vfe.evaluate.paired_hits``).

    python scripts/compare_classifiers.py --data data/modelnet10_12v.npz --split val_shift \
        --a runs/study/s26_clf4_st115_val_shift/model.pt --b runs/study/s26_clf4_base_val_shift/model.pt

Both must have been trained without ``--split``'s models (the metrics.json beside each says which split
it held out); ``--split test`` scores the dev test models. Prints one JSON object (``--out``: also written).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from vfe.classifier import load_classifier
from vfe.dataset import VoxelDataset
from vfe.evaluate import paired_hits
from vfe.fileio import report_json
from vfe.protocol import centre_translation, test_samples
from vfe.splits import VAL_FRACTION, VAL_SEED


def held_out(model_path: Path) -> dict | None:
    """What the classifier held out, from the metrics.json beside it: {"split", "fraction", "seed"}
    ("split" None: it trained on the whole train split); None where there is no metrics.json."""
    metrics = model_path.parent / "metrics.json"
    if not metrics.is_file():
        return None
    m = json.loads(metrics.read_text())
    return {"split": m.get("val_split"), "fraction": m.get("val_fraction", VAL_FRACTION),
            "seed": m.get("val_seed", VAL_SEED)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="val", choices=("val", "val_shift", "test"))
    ap.add_argument("--a", required=True, type=Path, help="model.pt of the arm (a − b is reported)")
    ap.add_argument("--b", required=True, type=Path, help="model.pt of the baseline")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    draws = set()
    for name in ("a", "b"):
        path = getattr(args, name)
        if not path.is_file():
            ap.error(f"--{name}: {path} is not a file (a vfe.classifier model.pt)")
        held = held_out(path)
        if args.split == "test" or held is None:
            continue
        if held["split"] is None:
            ap.error(f"--{name}: {path} held nothing out (it trained on the whole train split, --split "
                     f"{args.split!r} included)")
        if held["split"] != args.split:
            ap.error(f"--{name}: {path} held out {held['split']!r}, not --split {args.split!r}: it trained on "
                     f"those models")
        draws.add((held["fraction"], held["seed"]))
    if len(draws) > 1:
        ap.error(f"--a and --b held out different draws of {args.split!r} (val fraction, seed): {sorted(draws)}")
    fraction, seed = draws.pop() if draws else (VAL_FRACTION, VAL_SEED)
    ds = VoxelDataset.load(args.data)
    idx = test_samples(ds, args.split, val_fraction=fraction, val_seed=seed)  # the draw they held out
    grids = ds.single_views(idx, np.full(len(idx), centre_translation(ds)))
    hits = {}
    for name in ("a", "b"):
        clf = load_classifier(getattr(args, name))
        if clf.input != "single":
            ap.error(f"--{name}: a {clf.input!r}-input classifier; this compares single-view ones")
        hits[name] = clf.predict(grids) == ds.label_class[idx]
    res = {"split": args.split, "samples": int(len(idx)), "objects": int(len(np.unique(ds.model_index[idx]))),
           "a": str(args.a), "b": str(args.b), "accuracy_a": float(hits["a"].mean()),
           "accuracy_b": float(hits["b"].mean()), **paired_hits(hits["a"], hits["b"], ds.model_index[idx])}
    report_json(res, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
