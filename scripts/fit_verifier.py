"""Fit the landmark verifier (:mod:`agents.verifier`) on train-split episodes, and choose its threshold.

    python scripts/fit_verifier.py --task multiroom --episodes 100 --seed 83000 --workers 2 \
        --tune-episodes 40 --tune-seed 85000 --thresholds 0.5 0.7 \
        --out agents/verifiers/multiroom.json --report docs/results/verifier_multiroom.json

1. **Snapshots.** ``frontier_relaxed`` (the frontier baseline with ``relaxed_inflation=0``) plays
   ``--episodes`` train-split episodes of ``--task`` (seeds ``--seed`` + i). After every ``--every``-th
   step, every landmark slot of the observation is recorded with :func:`agents.verifier.slot_features`
   and the class of its nearest placed object within ``--radius`` m (-1, "no object", when none is):
   the env's ground truth, read by :func:`agents.rollout.landmark_classes`.
2. **Fit.** The first ``--fit-share`` of the episodes fit the logistic regression for each ``--l2``;
   the rest score it (negative log-likelihood of the label), and the best ``--l2`` is kept. The report
   compares, on those held-out snapshots, the rule "P(target) > t" of the verifier with the EM belief's
   b(target) > t (precision and recall of the target class).
3. **Tuning.** With ``--tune-episodes`` > 0, the verifier agent plays ``--tune-episodes`` *other*
   train-split episodes (seeds ``--tune-seed`` + i) in each variant, beside ``frontier_relaxed`` itself
   on the same episodes: ``frontier_relaxed`` with ``goal_scorer`` and ``belief_threshold`` t for each
   t of ``--thresholds`` (the verifier's P(target) replaces the belief), and with ``veto_threshold`` v
   for each v of ``--vetoes`` (the belief stays; the verifier vetoes goals below v). The variant of
   the highest mean SPL is written into the verifier's ``meta["agent_options"]`` (the keywords to
   evaluate with). ``--verifier PATH`` tunes an already fitted verifier. No eval-split episode is played.

Reads the env's ground truth, so it is a fitting tool, not something an agent runs; the fitted
verifier needs only observations.
"""

from __future__ import annotations

import functools
import sys
import time

import numpy as np


def _snapshots(env, play, every: int, radius: float) -> dict:
    """Slot features, labels and targets of the episodes this process plays (after every ``every``-th step)."""
    from agents.rollout import landmark_classes
    from agents.verifier import slot_features

    u = env.unwrapped
    xs, ys, tgt, lb, ep = [], [], [], [], []
    episode = [-1]

    def on_step():
        if u._steps == 1:
            episode[0] += 1
        if u._steps % every:
            return
        slots = u.slot_landmarks()
        if not len(slots):
            return
        obs = u._observation()
        cls = landmark_classes(env, radius)[slots]
        xs.append(slot_features(obs)[: len(slots)])
        lb.append(np.asarray(obs["landmark_logbelief"], np.float64)[: len(slots)])
        ys.append(cls)
        tgt.append(np.full(len(slots), int(u.target)))
        ep.append(np.full(len(slots), episode[0]))

    metrics = play(on_step)
    cat = (lambda v, d: np.concatenate(v) if v else np.zeros(d))
    return {"x": cat(xs, (0, 0)), "y": cat(ys, 0).astype(np.int64), "target": cat(tgt, 0).astype(np.int64),
            "lb": cat(lb, (0, 0)), "episode": cat(ep, 0).astype(np.int64), "metrics": metrics}


def _metrics(env, play) -> list:
    return play()


def _fit(args, env_kw: dict, overrides: dict, classes: list, relaxed: dict, t0: float):
    """Steps 1 and 2: snapshots, the fit per --l2, the held-out comparison; (verifier, report)."""
    from agents.rollout import frontier_rollouts
    from agents.verifier import belief_log_proba, decision_scores, fit_verifier

    seeds = list(range(args.seed, args.seed + args.episodes))
    worker = functools.partial(_snapshots, every=args.every, radius=args.radius)
    parts = frontier_rollouts(worker, env_kw, seeds, args.workers, relaxed)
    offset, cols = 0, {k: [] for k in ("x", "y", "target", "lb", "episode")}
    for p in parts:  # episode ids per process -> global (the chunks are in seed order)
        for k in cols:
            cols[k].append(p[k] + offset if k == "episode" else p[k])
        offset += len(p["metrics"])
    d = {k: np.concatenate([v for v in vs if len(v)]) for k, vs in cols.items()}
    if not len(d["y"]):
        sys.exit("fit_verifier.py: no landmark snapshot was recorded; play more episodes")
    t_snap = time.time() - t0
    n_fit = int(round(args.fit_share * args.episodes))
    fit, held = d["episode"] < n_fit, d["episode"] >= n_fit
    if not held.any() or not fit.any():
        sys.exit(f"fit_verifier.py: the fit/held-out split of {args.episodes} episodes left one side empty")
    fits = []
    for l2 in args.l2:
        v = fit_verifier(d["x"][fit], d["y"][fit], classes, l2=l2)
        lp = v.log_proba(d["x"][held])
        fits.append((decision_scores(lp, d["y"][held], d["target"][held], 0.5)["nll"], l2, v))
    nll, l2, verifier = min(fits, key=lambda f: f[0])
    lp = verifier.log_proba(d["x"][held])
    labelled = d["y"][held] >= 0  # the EM belief has no "no object": compare on labelled snapshots
    lb_lp = belief_log_proba(d["lb"][held])
    compare = []
    for t in sorted(set([0.5, *args.thresholds])):
        compare.append({
            "threshold": t,
            "verifier": decision_scores(lp, d["y"][held], d["target"][held], t),
            "verifier_labelled": decision_scores(lp[labelled], d["y"][held][labelled], d["target"][held][labelled], t),
            "belief_labelled": {k: v for k, v in decision_scores(lb_lp[labelled], d["y"][held][labelled],
                                                                 d["target"][held][labelled], t).items()
                                if k != "nll"}})
    report = {"task": args.task, "split": "train", "episodes": args.episodes, "seed": args.seed,
              "env_overrides": overrides, "every": args.every, "radius": args.radius,
              "snapshots": int(len(d["y"])), "fit_episodes": n_fit, "no_object_share": float((d["y"] < 0).mean()),
              "l2_heldout_nll": {str(f[1]): f[0] for f in fits}, "l2": l2, "heldout": compare,
              "snapshot_seconds": round(t_snap, 1)}
    print(f"{report['snapshots']} slot snapshots from {args.episodes} train-split episodes in {t_snap:.0f} s; "
          f"l2 {l2:g} (held-out NLL {nll:.3f})")
    for r in compare:
        a, b = r["verifier_labelled"], r["belief_labelled"]
        print(f"  t={r['threshold']:.2f}: verifier precision {a['precision']} recall {a['recall']:.3f} | "
              f"EM belief precision {b['precision']} recall {b['recall']:.3f}")
    verifier.meta.update({"fit": {k: report[k] for k in ("task", "split", "episodes", "seed", "every", "radius",
                                                         "snapshots", "fit_episodes", "l2")}})
    return verifier, report


def main(argv: list[str] | None = None) -> int:
    from agents.evaluate import check_rollout_args, rollout_parser, task_env_or_exit

    ap = rollout_parser(__doc__, episodes=100, seed=83000)
    ap.add_argument("--every", type=int, default=5, help="record the landmark slots every this many steps")
    ap.add_argument("--radius", type=float, default=1.0, help="nearest object within this (m) labels a landmark")
    ap.add_argument("--fit-share", type=float, default=0.8, help="share of the episodes the fit uses")
    ap.add_argument("--l2", type=float, nargs="+", default=[1e-4, 1e-3, 1e-2])
    ap.add_argument("--tune-episodes", type=int, default=0, help="train-split episodes per threshold (0: no tuning)")
    ap.add_argument("--tune-seed", type=int, default=85000)
    ap.add_argument("--thresholds", type=float, nargs="*", default=[0.5],
                    help="tune: the verifier's P(target) replaces the belief, with these thresholds")
    ap.add_argument("--vetoes", type=float, nargs="*", default=[],
                    help="tune: the belief stays, and the verifier vetoes a goal whose P(target) is below these")
    ap.add_argument("--verifier", default=None,
                    help="skip the snapshots and the fit: tune this fitted verifier (written again to --out)")
    ap.add_argument("--out", required=True, help="the verifier (JSON)")
    ap.add_argument("--report", default=None, help="the fit's report (JSON)")
    args = ap.parse_args(argv)
    check_rollout_args(ap, args)
    if args.every < 1 or not args.radius > 0 or not 0 < args.fit_share < 1 or args.tune_episodes < 0:
        ap.error("--every must be >= 1, --radius > 0, --fit-share in (0, 1) and --tune-episodes >= 0")
    if any(not 0 < t < 1 for t in args.thresholds + args.vetoes) or any(not v > 0 for v in args.l2):
        ap.error("--thresholds and --vetoes must be in (0, 1) and --l2 > 0")
    if args.tune_episodes and not (args.thresholds or args.vetoes):
        ap.error("--tune-episodes needs --thresholds or --vetoes to tune")
    if args.verifier and not args.tune_episodes:
        ap.error("--verifier (a fitted verifier) needs --tune-episodes: there is nothing else to do")
    tune_seeds = set(range(args.tune_seed, args.tune_seed + args.tune_episodes))
    if not args.verifier and tune_seeds & set(range(args.seed, args.seed + args.episodes)):
        ap.error("the --tune-seed episodes overlap the fitting episodes")
    from agents.rollout import frontier_rollouts, make_env
    from vfe.fileio import write_json

    env_kw, overrides = task_env_or_exit(ap, args.task, args.env)
    env_kw = {**env_kw, "split": "train"}
    probe = make_env(env_kw)
    classes = list(probe.unwrapped.classes)
    probe.close()
    t0 = time.time()
    relaxed = {"relaxed_inflation": 0.0}
    if args.verifier:
        from agents.verifier import LandmarkVerifier

        verifier = LandmarkVerifier.load(args.verifier)
        fitted = verifier.meta.get("fit", {})
        first = int(fitted.get("seed", 0))
        if tune_seeds & set(range(first, first + int(fitted.get("episodes", 0)))):
            ap.error(f"the --tune-seed episodes overlap the episodes {args.verifier} was fitted on")
        report = {"task": args.task, "split": "train", "verifier": args.verifier, "env_overrides": overrides,
                  "fit": fitted}
    else:
        verifier, report = _fit(args, env_kw, overrides, classes, relaxed, t0)
    if args.tune_episodes:
        verifier.save(args.out)  # the workers load it by path
        tune = list(range(args.tune_seed, args.tune_seed + args.tune_episodes))
        variants = {"frontier_relaxed": (relaxed, None)}
        for t in args.thresholds:
            variants[f"verifier@{t:g}"] = ({**relaxed, "goal_scorer": str(args.out), "belief_threshold": float(t)},
                                           {"belief_threshold": float(t)})
        for v in args.vetoes:
            variants[f"veto@{v:g}"] = ({**relaxed, "goal_scorer": str(args.out), "veto_threshold": float(v)},
                                       {"veto_threshold": float(v)})
        rows = {name: frontier_rollouts(_metrics, env_kw, tune, args.workers, kw) for name, (kw, _) in variants.items()}
        summary = {}
        for name, chunks in rows.items():
            eps = [e for c in chunks for e in c]
            summary[name] = {"success": float(np.mean([e["success"] for e in eps])),
                             "spl": float(np.mean([e["spl"] for e in eps])), "episodes": len(eps),
                             "spl_per_episode": [round(float(e["spl"]), 4) for e in eps]}
            print(f"  tune {name}: success {summary[name]['success']:.3f} SPL {summary[name]['spl']:.3f}")
        best = max((n for n in variants if n != "frontier_relaxed"), key=lambda n: summary[n]["spl"])
        report["tune"] = {"seed": args.tune_seed, "episodes": args.tune_episodes, "rows": summary,
                          "chosen": best, "chosen_options": variants[best][1]}
        verifier.meta["agent_options"] = variants[best][1]  # the FrontierAgent keywords to evaluate with
        verifier.meta["tune"] = {"seed": args.tune_seed, "episodes": args.tune_episodes,
                                 **{n: {k: r[k] for k in ("success", "spl")} for n, r in summary.items()}}
    report["seconds"] = round(time.time() - t0, 1)
    report["command"] = "python scripts/fit_verifier.py " + " ".join(argv if argv is not None else sys.argv[1:])
    verifier.meta["tune_command" if args.verifier else "command"] = report["command"]
    verifier.save(args.out)
    print(f"wrote {args.out}")
    if args.report:
        write_json(args.report, report)
        print(f"wrote {args.report}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
