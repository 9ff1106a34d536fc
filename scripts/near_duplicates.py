"""How close each held-out object is to its nearest training object, and what that does to MLE accuracy.

    python scripts/near_duplicates.py --data data/modelnet10_12v.npz \
        --predictions val=vfe/checkpoints/modelnet10/val.json test=vfe/checkpoints/modelnet10/eval.json \
        --out docs/results/near_duplicates.json

ModelNet's train split holds near-copies of many of its models (the same CAD model re-uploaded, or
re-scaled); a validation split carved from train by object can therefore keep a near-copy of a
validation object on the train side, while a test object has none. If so, validation accuracy is
optimistic in a way that no choice made on it can see. This script measures it:

* every model's full shapes s^f (all V views, clean, untranslated) come from the dataset file;
* for each validation model (:mod:`vfe.splits` with ``--val-fraction`` / ``--val-seed``, whose defaults
  are the training configs') and each test model, its view-0
  full shape is compared with every view of every *training* model (train split minus validation):
  ``nn_iou`` is the largest voxel IoU, ``nn_class`` the class of that training model;
* reported per query split: quantiles of ``nn_iou``, the share of objects above 0.7 / 0.8 / 0.9 / 0.95,
  the 1-nearest-neighbour full-shape classification accuracy, and, where ``--predictions`` gives a
  ``vfe.evaluate`` metrics file of that split, the MLE accuracy of its views binned by ``nn_iou``.

``--holdout tail`` holds out, instead of :mod:`vfe.splits`' seeded draw, the *last* ``--val-fraction``
of each class's train models in catalogue order (the number in ``<class>_NNNN``). ModelNet's test
models continue that numbering (e.g. chair train 1–889, test 890–989), so if the catalogue order
followed how the models were collected, the tail would resemble the test split more than a random
draw does. ``--holdout shift`` holds out :func:`vfe.splits.shift_holdout_models`' shape clusters (the
``val_shift`` split). Both are analyses of the split only (``--predictions`` needs the default holdout).

The IoU is computed as a product of 0/1 matrices in float32 (torch.mm, exact for counts < 2^24), in
chunks of training views so that memory stays under ~1 GB.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from vfe.dataset import VoxelDataset, unpack_grids
from vfe.fileio import write_json
from vfe.splits import VAL_FRACTION, VAL_SEED, held_out_side, holdout_count, shift_holdout_models, split_indices

BINS = (0.0, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0001)
THRESHOLDS = (0.7, 0.8, 0.9, 0.95)


def model_views(ds: VoxelDataset, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(models, rows): the sorted model ids among samples ``idx`` and, per model, the full-shape row
    of each viewpoint 0..V-1 (M, V) int."""
    idx = np.asarray(idx)
    models, inv = np.unique(ds.model_index[idx], return_inverse=True)
    rows = np.full((len(models), ds.views), -1, np.int64)
    rows[inv, ds.label_viewpoint[idx]] = ds.full_index[idx]  # noisy copies share their clean view's row
    if (rows < 0).any():
        missing = int((rows < 0).any(1).sum())
        raise ValueError(f"{missing} models lack a sample for some viewpoint; the dataset is inconsistent")
    return models, rows


def nearest(query: np.ndarray, bank: np.ndarray, grid: int, chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """For packed grids ``query`` (q, G³/8) and ``bank`` (b, G³/8): the best IoU of each query over the
    bank, and the bank row that gives it. (:func:`vfe.evaluate.iou` scores aligned pairs; this needs
    every query × bank pair, so it counts intersections as one matrix product.)"""
    q = torch.from_numpy(unpack_grids(query, grid).reshape(len(query), -1).astype(np.float32))
    q_n = q.sum(1, keepdim=True)
    best = torch.full((len(query),), -1.0)
    arg = torch.zeros(len(query), dtype=torch.long)
    for start in range(0, len(bank), chunk):
        b = torch.from_numpy(unpack_grids(bank[start:start + chunk], grid).reshape(-1, grid**3).astype(np.float32))
        inter = q @ b.T
        union = q_n + b.sum(1)[None, :] - inter
        iou = inter / union.clamp_min(1.0)
        v, a = iou.max(1)
        better = v > best
        best[better] = v[better]
        arg[better] = a[better] + start
    return best.numpy(), arg.numpy()


def load_predictions(path: str) -> tuple[np.ndarray, np.ndarray]:
    """(sample indices, MLE predicted class) from a ``vfe.evaluate`` metrics.json / eval.json."""
    with open(path) as fh:
        d = json.load(fh)
    try:
        return np.asarray(d["predictions"]["sample"]), np.asarray(d["predictions"]["mle"])
    except KeyError as err:
        raise ValueError(f"{path}: no predictions.sample / predictions.mle (a vfe.evaluate metrics file "
                         f"was expected)") from err


def tail_holdout(ds: VoxelDataset, fraction: float) -> np.ndarray:
    """Sorted ids of the last ``round(fraction · n)`` train models (at least 1) of each class, in the
    order of the number that ends their file name (ModelNet's ``<class>_NNNN``)."""
    import re

    train = ds.indices("train")
    models, first = np.unique(ds.model_index[train], return_index=True)
    cls = ds.label_class[train][first]
    number = []
    for m in models:
        name = str(ds.meta["models"][m]).rsplit("/", 1)[-1]
        hit = re.search(r"(\d+)(\.\w+)?$", name)
        if hit is None:
            raise ValueError(f"--holdout tail: model {ds.meta['models'][m]!r} has no catalogue number at the end "
                             f"of its name (ModelNet's <class>_NNNN was expected)")
        number.append(int(hit.group(1)))
    number = np.asarray(number)
    held = []
    for c in np.unique(cls):
        group = np.flatnonzero(cls == c)
        if len(group) < 2:  # never the whole class (as vfe.splits.holdout_models)
            continue
        k = holdout_count(len(group), fraction)
        held.append(models[group[np.argsort(number[group], kind="stable")[-k:]]])
    return np.sort(np.concatenate(held)) if held else np.array([], dtype=models.dtype)


def _split(ds: VoxelDataset, split: str, fraction: float, seed: int, held: np.ndarray | None) -> np.ndarray:
    """Sample indices of ``split`` ("train", "val" or "test"), with ``held`` (model ids) as the
    validation models where given, else :mod:`vfe.splits`' draw."""
    if held is None or split == "test":
        return split_indices(ds, split, fraction, seed)
    return held_out_side(ds, held, "held" if split == "val" else "rest")


def study(ds: VoxelDataset, predictions: dict[str, str], fraction: float, seed: int,
          held: np.ndarray | None = None) -> dict:
    train_models, train_rows = model_views(ds, _split(ds, "train", fraction, seed, held))
    bank = ds.full_shape[train_rows.reshape(-1)]
    bank_model = np.repeat(train_models, ds.views)
    class_of = np.full(int(ds.model_index.max()) + 1, -1, np.int64)  # model id -> class
    class_of[ds.model_index] = ds.label_class
    out = {"train_models": int(len(train_models)), "bank_views": int(len(bank)), "splits": {}}
    for split in ("val", "test"):
        idx = _split(ds, split, fraction, seed, held)
        models, rows = model_views(ds, idx)
        t = time.time()
        nn_iou, arg = nearest(ds.full_shape[rows[:, 0]], bank, ds.grid)
        nn_model = bank_model[arg]
        cls, nn_cls = class_of[models], class_of[nn_model]
        rep = {
            "models": int(len(models)),
            "seconds": round(time.time() - t, 1),
            "nn_iou_quantiles": {str(p): round(float(np.quantile(nn_iou, p)), 3) for p in (0.1, 0.25, 0.5, 0.75, 0.9)},
            "nn_iou_mean": round(float(nn_iou.mean()), 3),
            "share_above": {str(th): round(float((nn_iou >= th).mean()), 3) for th in THRESHOLDS},
            "nn_full_shape_accuracy": round(float((nn_cls == cls).mean()), 4),
            "per_class_nn_iou_median": {ds.classes[c]: round(float(np.median(nn_iou[cls == c])), 3)
                                        for c in np.unique(cls)},
        }
        if split in predictions:
            sample, pred = load_predictions(predictions[split])
            if not np.isin(sample, idx).all():
                raise ValueError(f"{predictions[split]}: its samples are not all in the {split} split of "
                                 f"this dataset (another file, or another val fraction/seed?)")
            pos = {int(m): i for i, m in enumerate(models)}
            view_nn = nn_iou[[pos[int(m)] for m in ds.model_index[sample]]]
            correct = pred == ds.label_class[sample]
            bins = []
            for lo, hi in zip(BINS[:-1], BINS[1:]):
                sel = (view_nn >= lo) & (view_nn < hi)
                bins.append({"nn_iou": [lo, min(hi, 1.0)], "views": int(sel.sum()),
                             "models": int(len(np.unique(ds.model_index[sample][sel]))),
                             "mle_accuracy": round(float(correct[sel].mean()), 4) if sel.any() else None})
            rep["mle_by_nn_iou"] = bins
            rep["mle_accuracy"] = round(float(correct.mean()), 4)
            for th in (0.8, 0.9):
                sel = view_nn < th
                rep[f"mle_accuracy_nn_below_{th}"] = round(float(correct[sel].mean()), 4) if sel.any() else None
            rep["predictions"] = predictions[split]
            # per object: MLE accuracy over its views, for the comparison between the splits
            objs, inv = np.unique(ds.model_index[sample], return_inverse=True)
            acc = np.bincount(inv, weights=correct.astype(float)) / np.bincount(inv)
            rep["_objects"] = {"accuracy": acc, "nn_iou": nn_iou[[pos[int(m)] for m in objs]]}
        rep["_nn_hits"] = int((nn_cls == cls).sum())
        rep["nn_iou"] = [round(float(v), 4) for v in nn_iou]
        rep["model"] = [int(m) for m in models]
        out["splits"][split] = rep
    out["val_minus_test"] = compare(out["splits"]["val"], out["splits"]["test"])
    for rep in out["splits"].values():
        rep.pop("_objects", None)
        rep.pop("_nn_hits", None)
    return out


def compare(val: dict, test: dict, seed: int = 0) -> dict:
    """Validation minus test: the 1-NN full-shape accuracy (Fisher's exact test on the object counts)
    and, where both splits have predictions, the MLE accuracy over all objects and over those with
    nn_iou < 0.5, each with a 95 % percentile bootstrap interval that resamples objects within each
    split (the splits are independent samples; an object's views are not)."""
    from scipy import stats

    n_v, n_t = val["models"], test["models"]
    table = [[val["_nn_hits"], n_v - val["_nn_hits"]], [test["_nn_hits"], n_t - test["_nn_hits"]]]
    out = {"nn_full_shape_accuracy": {
        "difference": round(val["_nn_hits"] / n_v - test["_nn_hits"] / n_t, 4),
        "fisher_p": round(float(stats.fisher_exact(table).pvalue), 4)}}
    if "_objects" in val and "_objects" in test:
        for name, lim in (("mle_all_objects", 2.0), ("mle_objects_nn_below_0.5", 0.5)):
            a = val["_objects"]["accuracy"][val["_objects"]["nn_iou"] < lim]
            b = test["_objects"]["accuracy"][test["_objects"]["nn_iou"] < lim]
            na = val["_objects"]["nn_iou"][val["_objects"]["nn_iou"] < lim]
            nb = test["_objects"]["nn_iou"][test["_objects"]["nn_iou"] < lim]
            rep = {"objects": [int(len(a)), int(len(b))],
                   "mean_nn_iou": [round(float(na.mean()), 3) if len(na) else None,
                                   round(float(nb.mean()), 3) if len(nb) else None]}
            if len(a) >= 2 and len(b) >= 2:
                res = stats.bootstrap((a, b), lambda x, y, axis=-1: x.mean(axis) - y.mean(axis), paired=False,
                                      vectorized=True, n_resamples=5000, confidence_level=0.95,
                                      method="percentile", random_state=seed)
                rep.update(difference=round(float(a.mean() - b.mean()), 4),
                           ci95=[round(float(res.confidence_interval.low), 4),
                                 round(float(res.confidence_interval.high), 4)])
            out[name] = rep
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="dataset file (python -m vfe.data build)")
    ap.add_argument("--predictions", nargs="*", default=[], metavar="SPLIT=METRICS_JSON",
                    help="vfe.evaluate metrics of the val or test split, for MLE accuracy by nn_iou")
    ap.add_argument("--val-fraction", type=float, default=VAL_FRACTION)
    ap.add_argument("--val-seed", type=int, default=VAL_SEED)
    ap.add_argument("--holdout", choices=("random", "tail", "shift"), default="random",
                    help="validation models: vfe.splits' seeded draw (default), the last of each class, or "
                         "the held-out shape clusters (val_shift)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", help="write the JSON here (atomically) as well as to stdout")
    args = ap.parse_args(argv)
    if not 0.0 < args.val_fraction < 1.0:
        ap.error(f"--val-fraction must lie in (0, 1), got {args.val_fraction}")
    preds = {}
    for item in args.predictions:
        split, sep, path = item.partition("=")
        if not sep or split not in ("val", "test") or not Path(path).is_file():
            ap.error(f"--predictions expects val=FILE or test=FILE with an existing file, got {item!r}")
        preds[split] = path
    if preds and args.holdout != "random":
        ap.error("--predictions are per-view results of the default validation split; use them with --holdout random")
    torch.set_num_threads(args.threads)
    ds = VoxelDataset.load(args.data)
    res = {"data": args.data, "val_fraction": args.val_fraction, "val_seed": args.val_seed,
           "holdout": args.holdout,
           **study(ds, preds, args.val_fraction, args.val_seed,
                   {"random": lambda: None, "tail": lambda: tail_holdout(ds, args.val_fraction),
                    "shift": lambda: shift_holdout_models(ds, args.val_fraction, args.val_seed)}[args.holdout]())}
    if args.out:
        write_json(args.out, res)
    brief = {k: ({s: {kk: vv for kk, vv in r.items() if kk not in ("nn_iou", "model")} for s, r in v.items()}
                 if k == "splits" else v) for k, v in res.items()}
    json.dump(brief, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
