"""Evaluate a VFE checkpoint the way the paper does: ``python -m vfe.evaluate --checkpoint C --data D``.

Writes ``--out DIR/metrics.json`` (and prints it) with PNGs beside it:

* **MLE classification** of single views, argmax_c log p_ψ(μ^{sc} | c): overall and per-class
  accuracy, the confusion matrix (``confusion.png``);
* **MLE with μ^{sC}** (``mle_sC``): the paper writes the class likelihood of (μ^{sc}, μ^{si}) with
  p_ψ(z | l^c) = p_ψ(z | l^c) p_ψ(z | l^i); for an unseen object the instance is unknown, so its
  factor enters as the uniform mixture over the class's training instances
  (:func:`vfe.model.instance_mixture_loglik`). Reported beside the class-factor MLE above (the
  API's ``classify``); skipped, with the reason, when the dataset does not hold the checkpoint's
  training instances;
* **softmax baselines** (``--baseline NAME=CKPT``, made by ``python -m vfe.classifier``): the same
  encoder trained as a plain classifier, on single views and on full shapes, evaluated on the same
  test samples, so the MLE accuracy is read next to a discriminative model of equal size;
* **prior-mean distances**: Euclidean and cosine matrices between the class prior means μ^c
  (``prior_distances.png``), the paper's figure;
* **retrieval**: every test single view is a query against all other test single views, ranked by
  L2 distance between their μ^{sC} = (μ^{sc}, μ^{si}); relevant = same class. The views of the
  query's own object are **excluded** from its gallery (otherwise a query would find its own object
  from the neighbouring viewpoints, which says nothing about class retrieval). mAP = mean over
  queries of average precision; AUC = area under the mean precision–recall curve (precision
  interpolated on 101 recall levels, as in TREC); ``pr_curve.png``;
* **reconstruction IoU** of the decoded full shape (p ≥ the checkpoint's ``recon_threshold``, 0.5
  unless one was chosen on validation; every threshold of :data:`RECON_THRESHOLDS` beside it) against
  the true s^f;
* **per object** (``objects``): every method's accuracy over each test object's views and the MLE's
  main confusion, to see which objects fail and whether a baseline on full shapes fails them too;
  per-sample predictions (``predictions``) for paired comparisons (``--compare-to``).

Test samples are the clean (non-noisy) single views of the test split, untranslated (l^t = no shift):
one per model and viewpoint (60 models × 12 views = 720 for the ModelNet10 dev test set here).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

from vfe.dataset import VoxelDataset
from vfe.fileio import write_json
from vfe.protocol import centre_translation, test_samples
from vfe.splits import SPLIT_NAMES, VAL_FRACTION, VAL_SEED

log = logging.getLogger("vfe.evaluate")


def confusion_matrix(true: np.ndarray, pred: np.ndarray, n: int) -> np.ndarray:
    cm = np.zeros((n, n), np.int64)
    np.add.at(cm, (true, pred), 1)
    return cm


def model_bootstrap_ci(correct: np.ndarray, groups: np.ndarray, n_resamples: int = 2000,
                       seed: int = 0) -> list[float] | None:
    """95 % percentile interval of the mean of per-sample values (``correct``: 0/1 hits for an
    accuracy, −1/0/1 for a paired difference of two), resampling whole objects (``groups``: the
    model of each sample), because the views of one object are not independent draws. None below
    2 objects."""
    from scipy import stats

    _, inv = np.unique(groups, return_inverse=True)
    hits = np.bincount(inv, weights=np.asarray(correct, float))
    count = np.bincount(inv).astype(float)
    if len(count) < 2:
        return None
    res = stats.bootstrap((hits, count), lambda h, n, axis=-1: h.sum(axis) / n.sum(axis), paired=True,
                          vectorized=True, n_resamples=n_resamples, confidence_level=0.95,
                          method="percentile", random_state=seed)
    return [float(res.confidence_interval.low), float(res.confidence_interval.high)]


def accuracy_report(true: np.ndarray, pred: np.ndarray, classes: list[str],
                    groups: np.ndarray | None = None) -> dict:
    """Accuracy, mean class accuracy, per class, confusion; with ``groups`` (the object of each
    sample) also ``ci95_objects``, the object-level bootstrap interval (:func:`model_bootstrap_ci`)."""
    cm = confusion_matrix(true, pred, len(classes))
    per = {c: (float(cm[i, i] / cm[i].sum()) if cm[i].sum() else None) for i, c in enumerate(classes)}
    present = [v for v in per.values() if v is not None]
    out = {"accuracy": float((true == pred).mean()), "mean_class_accuracy": float(np.mean(present)),
           "per_class": per, "confusion": cm.tolist(), "n": int(len(true))}
    if groups is not None:
        out["ci95_objects"] = model_bootstrap_ci(true == pred, groups)
    return out


def per_object(predictions: dict, labels: np.ndarray, objects: np.ndarray, ds: VoxelDataset) -> list[dict]:
    """Per test object: its model name, class, number of views, and the accuracy over its views of
    every method in ``predictions`` (MLE and the baselines), with the MLE's most frequent wrong class.
    Lists which objects fail and whether a softmax baseline (e.g. on full shapes) fails them too."""
    names = ds.meta.get("models") or []
    methods = [k for k in predictions if k != "sample"]
    rows = []
    for o in np.unique(objects):
        m = objects == o
        row = {"object": names[o] if o < len(names) else int(o), "class": ds.classes[int(labels[m][0])],
               "views": int(m.sum())}
        for k in methods:
            hit = np.asarray(predictions[k])[m] == labels[m]
            row[f"{k}_accuracy"] = float(hit.mean())
        wrong = np.asarray(predictions["mle"])[m]
        wrong = wrong[wrong != labels[m]]
        row["mle_confused_with"] = ds.classes[int(np.bincount(wrong).argmax())] if len(wrong) else None
        rows.append(row)
    return rows


def instance_classes(checkpoint_instances, ds: VoxelDataset) -> tuple[np.ndarray | None, str]:
    """The class of each of a checkpoint's instance labels, from the training split of ``ds``.

    Instances are matched by model name (``meta["instances"]`` of the checkpoint and of the dataset),
    so a dataset that holds the training models under other labels (a superset, another order) still
    maps. Returns (classes (L_i,), "") or (None, why) when some instance cannot be placed."""
    names = list(checkpoint_instances or [])
    ds_names = ds.meta.get("instances") or []
    if not names:
        return None, "the checkpoint records no instance names (meta['instances'])"
    tr = ds.indices("train")
    cls_of = {}
    for k, c in zip(ds.label_instance[tr].tolist(), ds.label_class[tr].tolist()):
        if k < len(ds_names):
            cls_of[ds_names[k]] = c
    missing = [n for n in names if n not in cls_of]
    if missing:
        return None, (f"{len(missing)} of the checkpoint's {len(names)} training instances are not training models "
                      f"of this dataset (e.g. {missing[0]!r})")
    return np.array([cls_of[n] for n in names], dtype=np.int64), ""


def prior_distances(prior_means: np.ndarray) -> dict:
    """Euclidean distances and cosine similarities between class prior means (C, Z)."""
    d = np.linalg.norm(prior_means[:, None] - prior_means[None], axis=-1)
    unit = prior_means / np.maximum(np.linalg.norm(prior_means, axis=1, keepdims=True), 1e-12)
    return {"euclidean": d.tolist(), "cosine": (unit @ unit.T).tolist()}


def retrieval(features: np.ndarray, labels: np.ndarray, objects: np.ndarray, levels: int = 101) -> dict:
    """Retrieval of same-class items by L2 distance of ``features`` (N, D), own object excluded.

    Returns mAP, the area under the mean interpolated precision–recall curve, and that curve.
    """
    n = len(features)
    sq = (features**2).sum(1)
    dist = sq[:, None] + sq[None] - 2 * features @ features.T
    recall_levels = np.linspace(0, 1, levels)
    aps, curves = [], []
    for q in range(n):
        keep = objects != objects[q]
        rel = labels[keep] == labels[q]
        if not rel.any():
            continue
        order = np.argsort(dist[q, keep], kind="stable")
        hits = rel[order]
        cum = np.cumsum(hits)
        ranks = np.arange(1, len(hits) + 1)
        precision = cum / ranks
        recall = cum / hits.sum()
        aps.append(float(precision[hits].mean()))
        # interpolated precision: max precision at recall >= r
        interp = np.maximum.accumulate(precision[::-1])[::-1]
        pos = np.searchsorted(recall, recall_levels, side="left")
        curves.append(np.where(pos < len(interp), interp[np.minimum(pos, len(interp) - 1)], 0.0))
    if not aps:  # no query has a same-class item of another object in the gallery
        return {"mAP": None, "AUC": None, "queries": 0, "own_object_excluded": True, "pr_curve": None}
    mean_curve = np.mean(curves, axis=0)
    return {"mAP": float(np.mean(aps)), "AUC": float(np.trapezoid(mean_curve, recall_levels)),
            "queries": len(aps), "own_object_excluded": True,
            "pr_curve": {"recall": recall_levels.tolist(), "precision": mean_curve.tolist()}}


#: thresholds of ``reconstruction_iou.by_threshold``; the reported mean is at the checkpoint's
#: ``recon_threshold`` (:attr:`vfe.api.VFEEncoder.recon_threshold`: 0.5 unless chosen on validation)
RECON_THRESHOLDS = (0.01, 0.02, 0.03, 0.05, 0.07, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5)


def iou(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    inter = (pred & true).reshape(len(pred), -1).sum(1)
    union = (pred | true).reshape(len(pred), -1).sum(1)
    return inter / np.maximum(union, 1)


def reconstruction_ious(enc, views: np.ndarray, full: np.ndarray, thresholds=RECON_THRESHOLDS,
                        chunk: int = 256) -> tuple[dict[float, np.ndarray], dict[float, np.ndarray]]:
    """Per-sample IoU of the decoded full shape (p_θ(s^f | μ) ≥ t) with ``full``, and the number of
    voxels predicted occupied, for each threshold t: ({t: (N,) IoU}, {t: (N,) counts}). Decodes
    ``chunk`` views at a time, so a 10,000-view split never holds its float grids at once."""
    n = len(views)
    ious = {t: np.zeros(n) for t in thresholds}
    counts = {t: np.zeros(n, np.int64) for t in thresholds}
    for s in range(0, n, chunk):
        probs = enc.reconstruct(views[s:s + chunk])
        true = full[s:s + chunk]
        for t in thresholds:
            m = probs >= t
            ious[t][s:s + chunk] = iou(m, true)
            counts[t][s:s + chunk] = m.reshape(len(m), -1).sum(1)
    return ious, counts


def choose_recon_threshold(by_threshold: dict[str, float]) -> float:
    """The threshold of the highest mean IoU in ``reconstruction_iou.by_threshold`` (of a validation
    run); on a tie the one nearer 0.5. What ``scripts/bundle_checkpoint.py --recon-threshold val``
    stores in the checkpoint."""
    if not by_threshold:
        raise ValueError("by_threshold is empty: no thresholds to choose from")
    items = [(float(t), float(v)) for t, v in by_threshold.items()]
    return max(items, key=lambda tv: (tv[1], -abs(tv[0] - 0.5)))[0]


# -- plots ---------------------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_confusion(cm: np.ndarray, classes: list[str], title: str, path: Path) -> None:
    plt = _plt()
    cmn = cm / np.maximum(cm.sum(1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    im = ax.imshow(cmn, cmap="Blues", vmin=0, vmax=1)
    ax.set_xticks(range(len(classes)), classes, rotation=60, ha="right")
    ax.set_yticks(range(len(classes)), classes)
    for i in range(len(classes)):
        for j in range(len(classes)):
            if cm[i, j]:
                ax.text(j, i, cm[i, j], ha="center", va="center", fontsize=7,
                        color="white" if cmn[i, j] > 0.5 else "black")
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(title)
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_prior_distances(dists: dict, classes: list[str], path: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    for ax, key, title in [(axes[0], "euclidean", "Euclidean distance ‖μ^c_i − μ^c_j‖"),
                           (axes[1], "cosine", "cosine similarity of μ^c")]:
        m = np.asarray(dists[key])
        im = ax.imshow(m, cmap="viridis")
        ax.set_xticks(range(len(classes)), classes, rotation=60, ha="right")
        ax.set_yticks(range(len(classes)), classes)
        ax.set_title(title)
        fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_pr(curves: dict[str, dict], path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 4.5))
    for name, r in curves.items():
        c = r["pr_curve"]
        if c is None:
            continue
        ax.plot(c["recall"], c["precision"], label=f"{name} (AUC {100 * r['AUC']:.1f}, mAP {100 * r['mAP']:.1f})")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("single-view retrieval, mean PR curve")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def viewpoint_labels_for(labels: np.ndarray, data_views: int, model_views: int) -> np.ndarray | None:
    """The data's viewpoint labels (of ``data_views`` views at azimuths 2πv/V) in a model's
    ``model_views`` bins: v · model_views / data_views when the model's count is a multiple of the
    data's (a 24-view checkpoint scored on 12-view data), else None (no exact correspondence)."""
    labels = np.asarray(labels)
    if model_views % data_views:
        return None
    return labels * (model_views // data_views)


# -- the evaluation ----------------------------------------------------------------------------------
def _warn_if_trained_on(enc, split: str) -> None:
    """Log a warning when a held-out split ("val" or "val_shift") is not the one the checkpoint's run
    held out: most of its models were then training models of that checkpoint."""
    if split not in ("val", "val_shift"):
        return
    from vfe.splits import split_names

    data_cfg = enc.train_config.get("data")
    if data_cfg is None:
        return
    held = "none (data.val: test)" if data_cfg.get("val") == "test" else split_names(data_cfg)[1]
    if held != split:
        log.warning("checkpoint %s held out %s in training, not %s: most of the %s models were its training "
                    "models, so this is not a held-out score", enc.source, held, split, split)


def evaluate(checkpoint, data: str | os.PathLike, out: str | os.PathLike | None = None,
             baselines: dict[str, str] | None = None, split: str = "test", device: str = "cpu",
             max_samples: int | None = None, precision: str = "auto", val_fraction: float = VAL_FRACTION,
             val_seed: int = VAL_SEED) -> dict:
    from vfe.api import load_encoder

    t0 = time.perf_counter()
    enc = load_encoder(checkpoint, device=device, precision=precision)
    ds = VoxelDataset.load(data)
    if ds.classes != enc.classes:
        raise ValueError(f"checkpoint classes {enc.classes} differ from the dataset's {ds.classes} ({data})")
    if ds.grid != enc.grid:
        raise ValueError(f"checkpoint grid {enc.grid} differs from the dataset's {ds.grid} ({data})")
    idx = test_samples(ds, split, val_fraction=val_fraction, val_seed=val_seed)
    if not len(idx):
        raise ValueError(f"split {split!r} of {data} holds no samples")
    _warn_if_trained_on(enc, split)
    if max_samples is not None and len(idx) > max_samples:
        idx = np.sort(np.random.default_rng(0).choice(idx, max_samples, replace=False))
    centre = np.full(len(idx), centre_translation(ds))
    views = ds.single_views(idx, translation=centre)
    labels = ds.label_class[idx].astype(np.int64)
    code = enc.encode(views)
    ll = enc.class_log_likelihood(code)
    pred = ll.argmax(1)
    result = {
        "checkpoint": str(enc.source), "data": str(data), "split": split, "samples": int(len(idx)),
        **({"val_fraction": val_fraction, "val_seed": val_seed} if split not in ("test", "train_all") else {}),
        "models": int(len(np.unique(ds.model_index[idx]))), "views": ds.views, "classes": ds.classes,
        "protocol": "clean single views of the split, untranslated; MLE = argmax_c log N(mu_sc; mu_c, I)",
        # the encoder's arithmetic: bf16 autocast and fp32 can differ in a view or two near a class border
        "precision": enc.precision,
        "mle": accuracy_report(labels, pred, ds.classes, ds.model_index[idx]),
        # per sample (row of the dataset file, MLE label): for paired comparisons of checkpoints
        "predictions": {"sample": idx.tolist(), "mle": pred.tolist()},
    }
    # the paper's μ^{sC} = (μ^{sc}, μ^{si}) form: + the instance factor as a mixture over the class's
    # training instances (vfe.model.instance_mixture_loglik); reported beside, not instead of, the MLE
    inst_cls, why = instance_classes(enc.meta.get("instances"), ds)
    if inst_cls is None:
        log.warning("mle_sC skipped: %s", why)
        result["mle_sC"] = {"skipped": why}
    else:
        import torch

        from vfe.model import instance_mixture_loglik

        ll_sc = ll + instance_mixture_loglik(torch.from_numpy(code.mu["instance"]).float(),
                                             torch.from_numpy(enc.prior_means("instance")).float(),
                                             torch.from_numpy(inst_cls), len(ds.classes)).numpy()
        pred_sc = ll_sc.argmax(1)
        result["mle_sC"] = dict(accuracy_report(labels, pred_sc, ds.classes, ds.model_index[idx]),
                                definition="argmax_c log N(mu_sc; mu_c, I) + log mean_{i in class c} "
                                           "N(mu_si; mu_i, I) over the class's training instances")
        result["mle_sC"]["minus_mle"] = paired_hits(pred_sc == labels, pred == labels, ds.model_index[idx])
        result["predictions"]["mle_sC"] = pred_sc.tolist()
    vp_true = viewpoint_labels_for(ds.label_viewpoint[idx], ds.views, enc.views)
    if vp_true is None:
        why = (f"the checkpoint's {enc.views} viewpoints are not a multiple of the data's {ds.views}: "
               f"its bins do not contain the data's views")
        log.warning("viewpoint_accuracy skipped: %s", why)
        result["viewpoint_accuracy"] = {"skipped": why}
    else:
        result["viewpoint_accuracy"] = float((enc.viewpoint(code) == vp_true).mean())
    prior = enc.prior_means("class")
    result["prior_distances"] = prior_distances(prior)
    objects = ds.model_index[idx]
    result["retrieval"] = retrieval(code.mu_C, labels, objects)
    full = ds.full_shapes(idx, translation=centre)
    result["reconstruction_iou"] = reconstruction_report(enc, views, full, labels, ds.classes)
    result["baselines"] = {}
    for name, path in (baselines or {}).items():
        from vfe.classifier import load_classifier

        clf = load_classifier(path, device=device)
        inputs = full if clf.input == "full" else views
        bpred = clf.predict(inputs)
        result["baselines"][name] = dict(accuracy_report(labels, bpred, ds.classes, ds.model_index[idx]),
                                         input=clf.input,
                                         checkpoint=str(path))
        result["predictions"][f"baseline_{name}"] = bpred.tolist()
    result["objects"] = per_object(result["predictions"], labels, objects, ds)
    result["seconds"] = round(time.perf_counter() - t0, 1)

    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        plot_confusion(np.asarray(result["mle"]["confusion"]), ds.classes,
                       f"single-view MLE, accuracy {100 * result['mle']['accuracy']:.1f} %", out / "confusion.png")
        for name, b in result["baselines"].items():
            plot_confusion(np.asarray(b["confusion"]), ds.classes,
                           f"softmax baseline ({b['input']}), accuracy {100 * b['accuracy']:.1f} %",
                           out / f"confusion_{name}.png")
        plot_prior_distances(result["prior_distances"], ds.classes, out / "prior_distances.png")
        plot_pr({"VFE μ^{sC}": result["retrieval"]}, out / "pr_curve.png")
        write_json(out / "metrics.json", result)
    return result


def reconstruction_report(enc, views: np.ndarray, full: np.ndarray, labels: np.ndarray,
                          classes: list[str]) -> dict:
    """``reconstruction_iou`` of metrics.json: IoU at the encoder's ``recon_threshold`` (mean, median,
    per class, voxels predicted) and the mean IoU at every :data:`RECON_THRESHOLDS` value.

    The paper's L^rc (targets {−1, 2}) is minimised at p = 3q − 1 for a voxel occupied with
    probability q, so p ≥ 0.5 iff q ≥ 0.5: at 0.5 a voxel is predicted only where it is more likely
    occupied than not, which under-fills the hidden side of a single view. A checkpoint may carry a
    threshold chosen on validation to maximise IoU instead (as Occupancy Networks choose theirs);
    ``threshold_source`` says which, and ``by_threshold["0.5"]`` is always there."""
    t_rep = float(enc.recon_threshold)
    thresholds = tuple(sorted(set(RECON_THRESHOLDS) | {0.5, t_rep}))
    ious, counts = reconstruction_ious(enc, views, full, thresholds)
    rep = ious[t_rep]
    return {"mean": float(rep.mean()), "median": float(np.median(rep)), "threshold": t_rep,
            "threshold_source": enc.recon_threshold_source,
            "by_threshold": {str(t): float(ious[t].mean()) for t in thresholds},
            "occupied_predicted_by_threshold": {str(t): float(counts[t].mean()) for t in thresholds},
            "occupied_predicted_mean": float(counts[t_rep].mean()),
            "occupied_true_mean": float(full.reshape(len(full), -1).sum(1).mean()),
            "per_class": {c: float(rep[labels == i].mean()) for i, c in enumerate(classes) if (labels == i).any()}}


def summary_line(r: dict) -> dict:
    out = {"mle_accuracy": r["mle"]["accuracy"], "mle_ci95_objects": r["mle"].get("ci95_objects"),
           "mle_mean_class_accuracy": r["mle"]["mean_class_accuracy"],
           "retrieval_mAP": r["retrieval"]["mAP"], "retrieval_AUC": r["retrieval"]["AUC"],
           "reconstruction_iou": r["reconstruction_iou"]["mean"],
           "reconstruction_iou_threshold": r["reconstruction_iou"].get("threshold", 0.5),
           "viewpoint_accuracy": r["viewpoint_accuracy"],
           "samples": r["samples"], "models": r["models"], "precision": r.get("precision")}
    if "accuracy" in r.get("mle_sC", {}):
        out["mle_sC_accuracy"] = r["mle_sC"]["accuracy"]
    for name, b in r["baselines"].items():
        out[f"baseline_{name}_accuracy"] = b["accuracy"]
    if r.get("objects"):
        hard = [o for o in r["objects"] if o["mle_accuracy"] < 0.5]
        out["objects_mle_below_half"] = len(hard)
        # how concentrated the errors are: the share of all wrong MLE views inside those objects
        wrong_views = sum((1.0 - o["mle_accuracy"]) * o["views"] for o in r["objects"])
        out["wrong_views_share_in_those_objects"] = (
            sum((1.0 - o["mle_accuracy"]) * o["views"] for o in hard) / wrong_views if wrong_views else 0.0)
        for name in r["baselines"]:
            out[f"objects_mle_below_half_also_{name}"] = sum(o[f"baseline_{name}_accuracy"] < 0.5 for o in hard)
    return out


def paired_difference(result: dict, reference: dict, ds: VoxelDataset) -> dict:
    """MLE accuracy of ``result`` minus that of ``reference`` (two :func:`evaluate` results, or
    their metrics.json / eval.json, on the same samples of ``ds``), with the object-level bootstrap
    interval of the difference (:func:`model_bootstrap_ci` on hit differences)."""
    for name, r in (("result", result), ("reference", reference)):
        if "predictions" not in r:
            raise ValueError(f"the {name} has no per-sample predictions (re-run python -m vfe.evaluate)")
    a = np.asarray(result["predictions"]["sample"])
    b = np.asarray(reference["predictions"]["sample"])
    if a.shape != b.shape or not np.array_equal(a, b):
        raise ValueError("the two evaluations are not on the same samples (same --data, --split, "
                         "--max-samples needed)")
    truth = ds.label_class[a]
    d = paired_hits(np.asarray(result["predictions"]["mle"]) == truth,
                    np.asarray(reference["predictions"]["mle"]) == truth, ds.model_index[a])
    return {"reference": reference.get("checkpoint"), "mle_accuracy_difference": d["accuracy_difference"],
            "ci95_objects": d["ci95_objects"], "samples_that_differ": d["samples_that_differ"]}


def paired_hits(hit_a: np.ndarray, hit_b: np.ndarray, groups: np.ndarray) -> dict:
    """Accuracy of a minus that of b on the same samples (bool hits), with the object-level bootstrap
    interval of the difference and the number of samples one gets right and the other wrong."""
    hit_a, hit_b = np.asarray(hit_a, bool), np.asarray(hit_b, bool)
    diff = hit_a.astype(float) - hit_b
    return {"accuracy_difference": float(diff.mean()), "ci95_objects": model_bootstrap_ci(diff, groups),
            "samples_that_differ": int((hit_a != hit_b).sum())}


def parse_baselines(ap: argparse.ArgumentParser, values: list[str]) -> dict[str, str]:
    """``--baseline NAME=CKPT`` values (repeatable) -> {name: checkpoint}; a malformed one is a usage error."""
    baselines = {}
    for b in values:
        name, sep, path = b.partition("=")
        if not sep or not name or not path:
            ap.error(f"--baseline expects NAME=CKPT, got {b!r}")
        baselines[name] = path
    return baselines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m vfe.evaluate", description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default=None, help="checkpoint file or bundled name (default: bundled default)")
    ap.add_argument("--data", required=True, help="dataset file (python -m vfe.data build)")
    ap.add_argument("--out", default=None, help="folder for metrics.json and the PNGs")
    ap.add_argument("--split", default="test", choices=list(SPLIT_NAMES),
                    help="test; val: the validation models held out of train (vfe.splits, --val-fraction, "
                         "--val-seed; where every choice is made); train: the train split without them; "
                         "train_all: the whole train split; val_shift / train_shift: held-out shape clusters "
                         "(vfe.splits.shift_holdout_models) and the train split without them")
    ap.add_argument("--val-fraction", type=float, default=VAL_FRACTION,
                    help=f"fraction of each class's train models in the val split (default {VAL_FRACTION})")
    ap.add_argument("--val-seed", type=int, default=VAL_SEED, help=f"seed of the val split (default {VAL_SEED})")
    ap.add_argument("--baseline", action="append", default=[], metavar="NAME=CKPT",
                    help="a softmax classifier checkpoint (python -m vfe.classifier) to evaluate alongside")
    ap.add_argument("--max-samples", type=int, default=None)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16"],
                    help="encoder arithmetic (auto: bf16 autocast where the CPU supports it, else fp32); "
                         "recorded in metrics.json")
    ap.add_argument("--compare-to", default=None, metavar="METRICS_JSON",
                    help="an earlier metrics.json / eval.json on the same samples: report the paired MLE "
                         "accuracy difference (this − that) with its object-level bootstrap interval")
    args = ap.parse_args(argv)
    reference = None
    if args.compare_to is not None:
        try:
            reference = json.loads(Path(args.compare_to).read_text())
        except (OSError, json.JSONDecodeError) as err:
            ap.error(f"--compare-to {args.compare_to}: not a readable JSON file ({err})")
    baselines = parse_baselines(ap, args.baseline)
    if not 0 < args.val_fraction < 1:
        ap.error(f"--val-fraction must be in (0, 1), got {args.val_fraction}")
    r = evaluate(args.checkpoint, args.data, args.out, baselines, args.split, args.device, args.max_samples,
                 args.precision, args.val_fraction, args.val_seed)
    line = summary_line(r)
    if reference is not None:
        r["paired"] = line["paired"] = paired_difference(r, reference, VoxelDataset.load(args.data))
        if args.out:
            write_json(Path(args.out) / "metrics.json", r)
    json.dump(line, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
