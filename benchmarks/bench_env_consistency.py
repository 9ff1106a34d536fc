"""Consistency of the environment's perception with the VAE's training data: prints JSON.

    python benchmarks/bench_env_consistency.py [--checkpoint procedural] [--data data/procedural_12v.npz]
        [--episodes 40] [--steps 40] [--modelnet-root ROOT] [--out FILE]

The encoder's MLE accuracy on single views cut from environment renders of **evaluation-split**
objects (unseen instances), against its accuracy on the dataset's test single views (clean views,
untranslated, as :mod:`vfe.evaluate` measures it). Env views are collected under a random
exploration policy; accuracy is reported over all detections and over those whose object lies
wholly inside the image and not hidden behind a nearer object ("complete views": the only ones
that give class evidence in the environment by default), per class, and by distance.
"""

from __future__ import annotations

import argparse
import json

import gymnasium as gym
import numpy as np

import vfe_env


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=None, help="encoder checkpoint (default: the env's default)")
    ap.add_argument("--data", default="data/procedural_12v.npz", help="dataset file for the reference accuracy")
    ap.add_argument("--modelnet-root", default=None)
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="also write the JSON here (atomically)")
    args = ap.parse_args()
    # every view is encoded here ("all"), and accuracy is reported for all and for complete views
    kw = {"features": "vfe", "split": "eval", "semantic_views": "all"}
    if args.checkpoint:
        kw["checkpoint"] = args.checkpoint
    if args.modelnet_root:
        kw["modelnet_root"] = args.modelnet_root
    env = gym.make(vfe_env.ENV_ID, **kw)
    u = env.unwrapped
    rng = np.random.default_rng(args.seed)
    true, pred, trunc, dist, occ, names = [], [], [], [], [], []

    def collect():
        per = u.perception
        if per.last_loglik is None:
            return
        cls = {o.body: o.class_id for o in u.room.objects}
        name = {o.body: o.name for o in u.room.objects}
        for v, ll in zip(per.last_views, per.last_loglik):
            true.append(cls[v.body])
            pred.append(int(np.argmax(ll)))
            trunc.append(not v.complete)
            dist.append(float(np.hypot(*v.position)))
            occ.append(int(v.grid.sum()))
            names.append(name[v.body])

    for ep in range(args.episodes):
        env.reset(seed=args.seed * 100_000 + ep)
        collect()
        for _ in range(args.steps):
            _, _, term, tr, _ = env.step(int(rng.choice([1, 1, 2, 3])))
            collect()
            if term or tr:
                break
    env.close()
    true, pred, trunc, dist, occ, names = map(np.asarray, (true, pred, trunc, dist, occ, names))
    ok = true == pred
    out = {"checkpoint": str(u.encoder.source), "episodes": args.episodes, "env_views": int(len(true)),
           "env_accuracy_all": float(ok.mean()),
           "env_accuracy_complete_views": float(ok[~trunc].mean()) if (~trunc).any() else None,
           "env_complete_views": int((~trunc).sum()),
           "env_accuracy_by_distance": {f"{a}-{b} m": float(ok[(dist >= a) & (dist < b)].mean())
                                        for a, b in [(0, 1.5), (1.5, 2.5), (2.5, 4), (4, 99)]
                                        if ((dist >= a) & (dist < b)).any()},
           # complete views by the occupied voxels of their single-view grid: a small object far away
           # is complete but seen by few pixels (the dataset's views: hundreds of voxels, `vfe.data summary`)
           "env_accuracy_complete_by_voxels": {
               f"{a}-{b}": {"accuracy": float(ok[sel].mean()), "views": int(sel.sum())}
               for a, b in [(0, 150), (150, 300), (300, 10**9)]
               for sel in [~trunc & (occ >= a) & (occ < b)] if sel.any()},
           "env_accuracy_per_class": {u.classes[c]: float(ok[true == c].mean()) for c in np.unique(true)},
           # per class over complete views only, with the counts behind every rate (a class whose
           # objects never fit in the image has no complete view and no entry here)
           "env_accuracy_complete_per_class": {u.classes[c]: float(ok[(true == c) & ~trunc].mean())
                                               for c in np.unique(true[~trunc])},
           "env_views_per_class": {u.classes[c]: int((true == c).sum()) for c in np.unique(true)},
           "env_complete_views_per_class": {u.classes[c]: int(((true == c) & ~trunc).sum())
                                            for c in np.unique(true)},
           # which models the complete views came from (a few objects seen often can carry a class)
           "env_complete_views_per_object": {
               str(n): {"views": int(sel.sum()), "correct": int(ok[sel].sum()),
                        "median_voxels": float(np.median(occ[sel])),
                        "median_distance_m": round(float(np.median(dist[sel])), 2),
                        "predicted": {u.classes[c]: int((pred[sel] == c).sum()) for c in np.unique(pred[sel])}}
               for n in np.unique(names[~trunc]) for sel in [(names == n) & ~trunc]}}
    if args.data:
        from vfe.evaluate import evaluate

        ref = evaluate(u.encoder.source, args.data)
        out["dataset_test_accuracy"] = ref["mle"]["accuracy"]
        out["dataset_test_samples"] = ref["samples"]
        out["gap_points_all"] = round(100 * (out["dataset_test_accuracy"] - out["env_accuracy_all"]), 2)
        if out["env_accuracy_complete_views"] is not None:
            out["gap_points_complete_views"] = round(
                100 * (out["dataset_test_accuracy"] - out["env_accuracy_complete_views"]), 2)
    print(json.dumps(out, indent=2))
    if args.out:
        from vfe.fileio import write_json

        write_json(args.out, out)


if __name__ == "__main__":
    main()
