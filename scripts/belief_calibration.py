"""How well the landmark map's class beliefs are calibrated, and what a semantic temperature does to them.

    python scripts/belief_calibration.py --task multiroom --episodes 40 --seed 82000 \
        --env size_likelihood=procedural --out docs/results/belief_calibration_multiroom.json

The frontier baseline plays ``--episodes`` **train-split** episodes of ``--task`` (seeds ``--seed`` + i);
after every ``--every``-th step each landmark with class evidence is recorded with its normalised class
log-belief log b_j(c) and the class of the nearest placed object, when one lies within ``--radius`` m
of it (else it is left out: a landmark of a wall, or one whose position is off). A landmark's belief
sums the log-likelihoods of every view associated with it; views of one object from neighbouring
poses are far from independent, so the sum is overconfident. Multiplying every view's log-likelihood
by a temperature τ (the mapper's ``semantic_temperature``) scales the log-belief by τ before it is
renormalised (exact with the uniform class prior, up to the association changing with it), which this
script applies afterwards, for each τ of ``--temperatures``:

* the mean negative log-likelihood of the true class (calibration);
* for the frontier rule's decision, b_j(target) > ``--threshold``: how many landmark snapshots pass,
  the share of them that are of the target class (precision), and the share of target-class
  snapshots that pass (recall).

It reads the env's ground truth (object positions and classes), so it is an analysis tool for choosing
``semantic_temperature`` on training episodes, not something an agent could run.
"""

from __future__ import annotations

import functools
import math
import sys
import time

import numpy as np


def _snapshots(env, play, every: int, radius: float) -> dict:
    """Landmark snapshots (log-beliefs, true class, target, n_obs) of the episodes
    :func:`agents.rollout.frontier_rollouts` plays in this process: after every ``every``-th step."""
    from agents.rollout import labelled_landmarks

    u = env.unwrapped
    lb, cls, tgt, nobs = [], [], [], []

    def on_step():
        if u._steps % every:
            return
        for lm, c in labelled_landmarks(env, radius):
            if lm.class_logbelief is None or np.ptp(lm.class_logbelief) < 1e-9:
                continue  # no class evidence yet
            lb.append(lm.class_logbelief)
            cls.append(c)
            tgt.append(u.target)
            nobs.append(lm.n_obs)

    play(on_step)
    c = len(u.classes)
    return {"lb": np.array(lb, np.float64).reshape(-1, c), "cls": np.array(cls, np.int64),
            "tgt": np.array(tgt, np.int64), "n_obs": np.array(nobs, np.float64)}


def calibration(lb: np.ndarray, cls: np.ndarray, tgt: np.ndarray, temperatures, threshold: float) -> list[dict]:
    """Per temperature: NLL of the true class, and precision / recall of b(target) > threshold."""
    rows = []
    idx = np.arange(len(cls))
    is_target = cls == tgt
    for tau in temperatures:
        z = float(tau) * lb
        z = z - np.logaddexp.reduce(z, axis=1, keepdims=True)
        passed = np.exp(z[idx, tgt]) > threshold
        rows.append({"temperature": float(tau), "nll": float(-z[idx, cls].mean()),
                     "accuracy": float((z.argmax(1) == cls).mean()), "passed": int(passed.sum()),
                     "precision": float(is_target[passed].mean()) if passed.any() else None,
                     "recall": float((passed & is_target).sum() / max(1, is_target.sum()))})
    return rows


def main(argv: list[str] | None = None) -> int:
    from agents.evaluate import check_rollout_args, rollout_parser, task_env_or_exit

    ap = rollout_parser(__doc__, episodes=40, seed=82000)
    ap.add_argument("--every", type=int, default=5, help="record the landmarks every this many steps")
    ap.add_argument("--radius", type=float, default=1.0, help="nearest object within this (m) labels a landmark")
    ap.add_argument("--threshold", type=float, default=0.5, help="the frontier rule's belief threshold")
    ap.add_argument("--temperatures", type=float, nargs="+", default=[1.0, 0.5, 0.3, 0.2, 0.1, 0.05, 0.02])
    ap.add_argument("--out", default=None, help="write the report here (JSON)")
    args = ap.parse_args(argv)
    check_rollout_args(ap, args)
    if args.every < 1 or not args.radius > 0:
        ap.error("--every must be >= 1 and --radius > 0")
    if any(not t > 0 for t in args.temperatures):
        ap.error("--temperatures must be > 0")
    from agents.rollout import frontier_rollouts
    from vfe.fileio import write_json

    env_kw, overrides = task_env_or_exit(ap, args.task, args.env)
    t0 = time.time()
    worker = functools.partial(_snapshots, every=args.every, radius=args.radius)
    parts = frontier_rollouts(worker, {**env_kw, "split": "train"}, range(args.seed, args.seed + args.episodes),
                              args.workers)
    d = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    if not len(d["cls"]):
        sys.exit("belief_calibration.py: no landmark with class evidence was recorded; play more episodes")
    rows = calibration(d["lb"], d["cls"], d["tgt"], args.temperatures, args.threshold)
    by_obs = []
    for lo, hi in ((0, 2), (2, 5), (5, 10), (10, math.inf)):
        m = (d["n_obs"] >= lo) & (d["n_obs"] < hi)
        if m.any():
            by_obs.append({"n_obs": [lo, hi if math.isfinite(hi) else None], "snapshots": int(m.sum()),
                           "accuracy": float((d["lb"][m].argmax(1) == d["cls"][m]).mean())})
    report = {"task": args.task, "split": "train", "episodes": args.episodes, "seed": args.seed,
              "env_overrides": overrides, "every": args.every, "radius": args.radius, "threshold": args.threshold,
              "snapshots": int(len(d["cls"])), "seconds": round(time.time() - t0, 1),
              "accuracy_by_n_obs": by_obs, "temperatures": rows,
              "command": "python scripts/belief_calibration.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    print(f"{report['snapshots']} landmark snapshots from {args.episodes} train-split episodes "
          f"in {report['seconds']:.0f} s")
    for r in by_obs:
        print(f"  n_obs in {r['n_obs']}: {r['snapshots']} snapshots, belief argmax accuracy {r['accuracy']:.3f}")
    print("  tau     NLL   acc   passed  precision  recall")
    for r in rows:
        prec = "  -  " if r["precision"] is None else f"{r['precision']:.3f}"
        print(f"  {r['temperature']:<6g} {r['nll']:.3f} {r['accuracy']:.3f} {r['passed']:6d}  {prec}"
              f"     {r['recall']:.3f}")
    if args.out:
        write_json(args.out, report)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
