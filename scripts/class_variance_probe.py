"""Class prior variances: would a diagonal Σ^C (the paper's general prior) raise MLE on validation?

The paper's prior is p_ψ(z | l) = N(μ_ψ(l), Σ_ψ(l)) with a diagonal Σ, simplified to Σ = I (Section III),
and the class likelihood of the MLE, retrieval and EM association is log N(μ^{sc}; μ^C_c, I). This probe
keeps a checkpoint's class prior means μ^C, encodes clean, centred views of the training side of its
split (a seeded sample) and fits, by maximum likelihood around those means,

* ``shared``:    one diagonal Σ for every class, σ²_n = mean over train views of (μ^{sc}_n − μ^C_{c,n})²;
* ``per_class``: a diagonal Σ_c per class, the same mean over each class's own train views;

then scores every validation view by argmax_c log N(μ^{sc}; μ^C_c, Σ_c) (with the log-determinant)
against ``identity`` (Σ = I, today). Only the training side or validation is read, so that a choice
made from it is made where the issue says choices are made.

    python scripts/class_variance_probe.py --checkpoint modelnet10 --data data/modelnet10_12v.npz \\
        --out docs/results/class_variance_probe.json

Prints and writes JSON: per variant the validation MLE with its object-level interval, the mean class
accuracy, per class, and the paired difference against ``identity``; the fitted variances' summary.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

#: Floor of a fitted variance (a dimension the encoder never moves would otherwise get σ² = 0).
VAR_FLOOR = 1e-4


def fit_variances(mu: np.ndarray, labels: np.ndarray, means: np.ndarray, mode: str) -> np.ndarray:
    """ML diagonal variances around fixed means: (C, D) for every ``mode`` ("identity": ones; "shared":
    one row repeated; "per_class": a row per class). ``mu`` (N, D) posteriors, ``labels`` (N,) in [0, C)."""
    mu, means = np.asarray(mu, np.float64), np.asarray(means, np.float64)
    labels = np.asarray(labels)
    c, d = means.shape
    if mu.ndim != 2 or mu.shape[1] != d or labels.shape != (len(mu),):
        raise ValueError(f"mu must be (N, {d}) and labels (N,), got {mu.shape} and {labels.shape}")
    if mode == "identity":
        return np.ones((c, d))
    sq = (mu - means[labels]) ** 2
    if mode == "shared":
        return np.maximum(np.broadcast_to(sq.mean(0), (c, d)).copy(), VAR_FLOOR)
    if mode == "per_class":
        missing = sorted(set(range(c)) - set(np.unique(labels).tolist()))
        if missing:
            raise ValueError(f"classes {missing} have no train views to fit a variance on")
        return np.maximum(np.stack([sq[labels == k].mean(0) for k in range(c)]), VAR_FLOOR)
    raise ValueError(f"mode must be 'identity', 'shared' or 'per_class', got {mode!r}")


def diag_gaussian_loglik(mu: np.ndarray, means: np.ndarray, var: np.ndarray) -> np.ndarray:
    """log N(μ; μ_c, diag var_c) for every class: mu (N, D), means and var (C, D) -> (N, C)."""
    mu, means, var = (np.asarray(a, np.float64) for a in (mu, means, var))
    if var.shape != means.shape or mu.ndim != 2 or mu.shape[1] != means.shape[1]:
        raise ValueError(f"mu (N, D), means and var (C, D) must agree, got {mu.shape}, {means.shape}, {var.shape}")
    diff = mu[:, None, :] - means[None]
    return -0.5 * ((diff ** 2 / var[None]).sum(2) + np.log(var).sum(1)[None] + mu.shape[1] * np.log(2 * np.pi))


def main(argv=None) -> int:
    from vfe.api import load_encoder
    from vfe.dataset import VoxelDataset
    from vfe.evaluate import accuracy_report, paired_hits
    from vfe.fileio import write_json
    from vfe.priors import class_posteriors
    from vfe.splits import split_names, split_settings

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default="modelnet10")
    ap.add_argument("--data", required=True, help="dataset file (.npz of vfe.data build)")
    ap.add_argument("--train-samples", type=int, default=12000, help="train views to fit the variances on")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if args.train_samples < 100:
        ap.error(f"--train-samples must be at least 100, got {args.train_samples}")
    if not Path(args.data).is_file():
        ap.error(f"--data {args.data}: no such file (build it with python -m vfe.data build)")

    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    enc = load_encoder(args.checkpoint, precision="fp32")
    ds = VoxelDataset.load(args.data)
    if ds.classes != enc.classes:
        ap.error(f"--data {args.data} has classes {ds.classes}, the checkpoint {enc.classes}")
    dcfg = (enc.train_config or {}).get("data") or {}
    if dcfg.get("val", "val") == "test":
        ap.error(f"--checkpoint {args.checkpoint} was trained with data.val: test: it has no validation split")
    split = split_settings(dcfg)
    (tr, mu_tr, y_tr), (va, mu_va, y_va) = class_posteriors(enc, ds, split, args.train_samples, args.seed,
                                                            split_names(dcfg))
    means = enc.prior_means("class").astype(np.float64)
    objects = ds.model_index[va]
    out = {"checkpoint": str(enc.source), "data": args.data, "train_views": int(len(tr)),
           "val_views": int(len(va)), "val_models": int(len(np.unique(objects))), "seed": args.seed, **split,
           "variants": {}}
    hit_id = None
    for mode in ("identity", "shared", "per_class"):
        var = fit_variances(mu_tr, y_tr, means, mode)
        pred = diag_gaussian_loglik(mu_va, means, var).argmax(1)
        rep = accuracy_report(y_va, pred, ds.classes, objects)
        hit = pred == y_va
        if hit_id is None:
            hit_id = hit
        out["variants"][mode] = {
            "mle": rep["accuracy"], "mle_ci95_objects": rep["ci95_objects"],
            "mean_class_accuracy": rep["mean_class_accuracy"], "per_class": rep["per_class"],
            "minus_identity": paired_hits(hit, hit_id, objects),
            "variance_mean_per_class": {c: float(v) for c, v in zip(ds.classes, var.mean(1))},
            "variance_min_max": [float(var.min()), float(var.max())],
            "train_mle": float((diag_gaussian_loglik(mu_tr, means, var).argmax(1) == y_tr).mean()),
        }
    out["seconds"] = round(time.perf_counter() - t0, 1)
    write_json(args.out, out)
    print(json.dumps({m: {k: v[k] for k in ("mle", "mean_class_accuracy", "minus_identity", "train_mle")}
                      for m, v in out["variants"].items()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
