"""How independent are the errors of classifiers trained with different seeds? (issue 14, session 30)

Scores each ``vfe.classifier`` model.pt / model_ema.pt on the held-out split that all of them held out, and
the ensemble that averages their softmax probabilities; reports per model and ensemble accuracy, the share of
views every model gets wrong, and the ensemble's paired difference against the best single model (object-level
bootstrap, ``vfe.evaluate.paired_hits``). An ensemble far above its members says the held-out errors are
seed variance (more data, averaging or distillation would help); one at its members says they are shared (what
the representation or the labels make hard). Prints one JSON object (``--out``: also written)::

    python scripts/ensemble_probe.py --data data/modelnet10_12v.npz --split val_shift \
        runs/study/RUN_SEED1/model_ema.pt runs/study/RUN_SEED2/model_ema.pt
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from vfe.classifier import load_classifier
from vfe.dataset import VoxelDataset
from vfe.evaluate import paired_hits
from vfe.fileio import report_json
from vfe.protocol import centre_translation, test_samples

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compare_classifiers import held_out  # noqa: E402  (a sibling script: what a model.pt held out)


def evaluation_predictions(path: Path, idx: np.ndarray, split: str) -> np.ndarray | None:
    """The MLE class per sample of ``idx`` from a ``vfe.evaluate`` metrics.json of ``split``
    (``predictions``: ``sample``, ``mle``); None where the file is not one, is of another split or lacks a
    sample of ``idx``."""
    import json

    try:
        metrics = json.loads(path.read_text())
        if metrics.get("split", split) != split:
            return None
        pred = metrics["predictions"]
        by_sample = dict(zip(pred["sample"], pred["mle"]))
        return np.array([by_sample[int(i)] for i in idx])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="val_shift", choices=("val", "val_shift", "test"))
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--evaluation", type=Path, action="append", default=[],
                    help="a vfe.evaluate metrics.json on the same split (its per-view MLE predictions): counted "
                         "in the shared-error shares and paired with the best classifier, not ensembled")
    ap.add_argument("models", nargs="+", type=Path, help="two or more vfe.classifier model files")
    args = ap.parse_args(argv)
    if len(args.models) < 2:
        ap.error("give at least two model files")
    draws = set()
    for path in args.models:
        if not path.is_file():
            ap.error(f"{path} is not a file (a vfe.classifier model.pt / model_ema.pt)")
        held = held_out(path)
        if held is None:
            ap.error(f"{path}: no metrics.json beside it says what it held out")
        if args.split != "test" and held["split"] != args.split:
            ap.error(f"{path} held out {held['split']!r}, not --split {args.split!r}: it trained on those models")
        draws.add((held["fraction"], held["seed"]))
    if len(draws) > 1:
        ap.error(f"the models held out different draws (val fraction, seed): {sorted(draws)}")
    fraction, seed = draws.pop()
    torch.set_num_threads(1)
    ds = VoxelDataset.load(args.data)
    idx = test_samples(ds, args.split, val_fraction=fraction, val_seed=seed)
    grids = ds.single_views(idx, np.full(len(idx), centre_translation(ds)))
    truth, objects = ds.label_class[idx], ds.model_index[idx]
    probs, hits = [], {}
    for path in args.models:
        clf = load_classifier(path)
        if clf.input != "single":
            ap.error(f"{path}: a {clf.input!r}-input classifier; this probes single-view ones")
        p = clf.probabilities(grids)
        probs.append(p)
        hits[str(path)] = p.argmax(1) == truth
    ens = np.mean(probs, axis=0).argmax(1) == truth
    best = max(hits, key=lambda k: hits[k].mean())
    paired_evals = {}
    for path in args.evaluation:
        pred = evaluation_predictions(path, idx, args.split)
        if pred is None:
            ap.error(f"--evaluation {path}: not a vfe.evaluate metrics.json of --split {args.split!r} with "
                     f"predictions for every sample of {args.data}")
        hits[str(path)] = pred == truth
        paired_evals[str(path)] = paired_hits(hits[str(path)], hits[best], objects)
    res = {"split": args.split, "samples": int(len(idx)), "objects": int(len(np.unique(objects))),
           "accuracy": {k: float(v.mean()) for k, v in hits.items()}, "ensemble_accuracy": float(ens.mean()),
           "all_wrong_share": float(np.mean(~np.any(np.stack(list(hits.values())), axis=0))),
           "any_wrong_share": float(np.mean(~np.all(np.stack(list(hits.values())), axis=0))),
           "ensemble_vs_best": {"best": best, **paired_hits(ens, hits[best], objects)},
           "evaluations_vs_best": paired_evals}
    report_json(res, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
