"""Where the class priors would sit without the hinge: a frozen-encoder probe of L^rg; prints JSON.

    python scripts/prior_geometry.py --checkpoint modelnet10 \
        --data data/modelnet10_12v.npz [--train-samples 6000] [--out runs/prior_geometry]

The encoder of a trained checkpoint is kept fixed. Its class posteriors μ^{sc} on clean train views
(the train split without the validation models) enter the part of the training loss that moves the
class prior means: the batch mean of ½‖μ^{sc} − μ_{c}‖² (the class KL's μ-term, Σ^c = I) plus
L^rg. The class prior means are then fitted anew with

* ``own_regulariser``: the checkpoint's own class L^rg (``loss.rg_mode``, δ^c, weights from its
  saved config) — the probe's check: it should land near the checkpoint's own priors;
* ``hinge``: the paper's L^rg (:func:`vfe.losses.prior_separation_loss`);
* ``spread``: :func:`vfe.losses.prior_spread_loss` (``loss.rg_mode: {class: spread}``), which holds
  only the mean pairwise distance at δ^c;
* ``centroids``: no regulariser (the class means of μ^{sc}: what the KL alone asks for),

and each set is scored by MLE accuracy on the validation split's clean views, with its distance
matrix, the number of pairs pinned at δ^c, and the named pairs of the paper's Fig. 5 (desk–table,
night stand–dresser against bed–monitor). The encoder learnt its posteriors beside the hinge's
priors, so this shows the pull on the priors, not what a training run with ``spread`` ends at.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from vfe.api import load_encoder
from vfe.checkpoint import load_checkpoint
from vfe.dataset import VoxelDataset
from vfe.evaluate import plot_prior_distances, prior_distances
from vfe.losses import LossConfig, prior_separation_loss, prior_spread_loss
from vfe.priors import class_posteriors, fit_prior_means, score_prior_means
from vfe.splits import split_names, split_settings

PAIRS = [("desk", "table"), ("night_stand", "dresser"), ("bed", "monitor")]


def describe(means: np.ndarray, mu_val: np.ndarray, y_val: np.ndarray, classes: list[str], delta: float) -> dict:
    d = np.asarray(prior_distances(means)["euclidean"])
    iu = np.triu_indices(len(classes), 1)
    idx = {c: i for i, c in enumerate(classes)}
    return {**score_prior_means(means, mu_val, y_val, delta), "pairs": int(len(iu[0])),
            "named_pairs": {f"{a}-{b}": float(d[idx[a], idx[b]]) for a, b in PAIRS if a in idx and b in idx},
            "closest_pairs": [f"{classes[i]}-{classes[j]} {d[i, j]:.2f}"
                              for i, j in sorted(zip(*iu), key=lambda p: d[p])[:5]],
            "euclidean": d.round(3).tolist()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--train-samples", type=int, default=6000, help="clean train views encoded (seeded sample)")
    ap.add_argument("--floor", type=float, default=None, help="rg_floor of the spread form (default: the "
                    "checkpoint's loss.rg_floor)")
    ap.add_argument("--delta", type=float, default=None, help="δ^c (default: the checkpoint's own)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="folder for result.json and the heatmaps")
    args = ap.parse_args()
    enc = load_encoder(args.checkpoint)
    ds = VoxelDataset.load(args.data)
    if ds.classes != enc.classes:
        raise SystemExit(f"--checkpoint classes {enc.classes} differ from --data's {ds.classes}")
    # the checkpoint's own loss and split settings (an older checkpoint: the defaults)
    cfg = load_checkpoint(enc.source).get("config") or {}
    loss_cfg = LossConfig.from_dict(cfg.get("loss") or {})
    data_cfg = cfg.get("data") or {}
    delta = float(loss_cfg.delta["class"]) if args.delta is None else args.delta
    floor = loss_cfg.rg_floor if args.floor is None else args.floor
    split = split_settings(data_cfg)
    try:
        (tr, mu_tr, y_tr), (va, mu_va, y_va) = class_posteriors(enc, ds, split, args.train_samples, args.seed,
                                                                 names=split_names(data_cfg))
    except ValueError as err:
        raise SystemExit(f"--data {args.data}: {err}") from err
    C = len(ds.classes)
    learned = enc.prior_means("class").astype(np.float64)
    kw = {"kl_weight": loss_cfg.kl_weight}
    regs = {"hinge": lambda m: loss_cfg.rg_weight * prior_separation_loss(m, delta),
            "spread": lambda m: loss_cfg.rg_weight * prior_spread_loss(m, delta, floor)}
    fits = {k: fit_prior_means(mu_tr, y_tr, C, learned, r, **kw) for k, r in regs.items()}
    own_mode = loss_cfg.rg_mode.get("class", "hinge")
    # the checkpoint's own class L^rg (the probe's check: it should land near the checkpoint's priors);
    # it is one of the two fits above unless --floor differs from the checkpoint's rg_floor
    own = fits[own_mode] if own_mode == "hinge" or floor == loss_cfg.rg_floor else fit_prior_means(
        mu_tr, y_tr, C, learned, lambda m: loss_cfg.rg_weight * prior_spread_loss(m, delta, loss_cfg.rg_floor), **kw)
    sets = {"checkpoint": learned, "own_regulariser": own, **fits,
            "centroids": np.stack([mu_tr[y_tr == c].mean(0) for c in range(C)])}
    out = {"checkpoint": str(enc.source), "data": args.data, "delta_class": delta, "floor": floor,
           "checkpoint_rg_mode_class": own_mode, **split,
           "train_views": int(len(tr)), "val_views": int(len(va)),
           "priors": {k: describe(v, mu_va, y_va, ds.classes, delta) for k, v in sets.items()}}
    if args.out:
        from vfe.fileio import write_json

        folder = Path(args.out)
        folder.mkdir(parents=True, exist_ok=True)
        write_json(folder / "result.json", out)
        for k, v in sets.items():
            plot_prior_distances(prior_distances(v), ds.classes, folder / f"prior_distances_{k}.png")
    print(json.dumps({**out, "priors": {k: {kk: vv for kk, vv in v.items() if kk != "euclidean"}
                                        for k, v in out["priors"].items()}}, indent=2))


if __name__ == "__main__":
    main()
