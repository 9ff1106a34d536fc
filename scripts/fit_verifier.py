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
   evaluate with) if its SPL is above ``frontier_relaxed``'s, else ``null``; every tuning run is kept
   in ``meta["tunes"]``, with how often the veto fired. ``--verifier PATH`` tunes an already fitted
   verifier. No eval-split episode is played.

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
    """The episodes' metrics, each with ``vetoes``: the steps in which the verifier vetoed the
    belief's goal (0 without a veto), so that "never fired" and "fired, and did not help" differ."""
    u, agent, counts = env.unwrapped, play.agent, []

    def on_step():
        if u._steps == 1:
            counts.append(0)
        counts[-1] = int(agent.vetoes)

    eps = play(on_step)
    return [{**e, "vetoes": c} for e, c in zip(eps, counts, strict=True)]


def _tune_history(meta: dict) -> list:
    """The verifier's tuning runs (``meta["tunes"]``), oldest first; a file written before the list
    kept one run in ``meta["tune"]`` and its choice in ``meta["belief_threshold"]``: moved into it."""
    tunes = list(meta.pop("tunes", []))
    old = meta.pop("tune", None)
    if old is not None:
        rows = {k: v for k, v in old.items() if isinstance(v, dict)}
        run = {"seed": old.get("seed"), "episodes": old.get("episodes"), "rows": rows}
        if "belief_threshold" in meta:
            t = meta.pop("belief_threshold")
            run["chosen"], run["chosen_options"] = f"verifier@{t:g}", {"belief_threshold": t}
            if run["chosen"] in rows and "frontier_relaxed" in rows:
                run["beats_baseline"] = rows[run["chosen"]]["spl"] > rows["frontier_relaxed"]["spl"]
        tunes.insert(0, run)
    return tunes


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
    if not any(len(v) for v in cols["y"]):
        sys.exit("fit_verifier.py: no landmark snapshot was recorded; play more episodes")
    d = {k: np.concatenate([v for v in vs if len(v)]) for k, vs in cols.items()}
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

    verifier = None
    if args.verifier:  # the cheap checks before an env is built
        from agents.verifier import LandmarkVerifier
        from vfe.config import ConfigError

        try:
            verifier = LandmarkVerifier.load(args.verifier)
        except ConfigError as e:
            ap.error(f"--verifier: {e}")
        fitted = verifier.meta.get("fit", {})
        if fitted.get("task", args.task) != args.task:
            ap.error(f"--verifier {args.verifier} was fitted on --task {fitted['task']}, not {args.task}")
        first = int(fitted.get("seed", 0))
        if tune_seeds & set(range(first, first + int(fitted.get("episodes", 0)))):
            ap.error(f"the --tune-seed episodes overlap the episodes {args.verifier} was fitted on")
    env_kw, overrides = task_env_or_exit(ap, args.task, args.env)
    if "split" in overrides and overrides["split"] != "train":
        ap.error(f"--env split={overrides['split']}: the verifier is fitted and tuned on train-split episodes only")
    env_kw = {**env_kw, "split": "train"}
    probe = make_env(env_kw)
    classes = list(probe.unwrapped.classes)
    probe.close()
    if verifier is not None and verifier.classes != classes:
        ap.error(f"--verifier {args.verifier} has the classes {verifier.classes}; this env's are {classes}")
    t0 = time.time()
    relaxed = {"relaxed_inflation": 0.0}
    if verifier is not None:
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
            base = summary.get("frontier_relaxed")
            summary[name] = {"success": float(np.mean([e["success"] for e in eps])),
                             "spl": float(np.mean([e["spl"] for e in eps])), "episodes": len(eps),
                             "spl_per_episode": [round(float(e["spl"]), 4) for e in eps],
                             "veto_steps": int(sum(e["vetoes"] for e in eps)),
                             "episodes_with_veto": int(sum(e["vetoes"] > 0 for e in eps))}
            if base is not None:  # paired over the same episodes
                d = np.array(summary[name]["spl_per_episode"]) - np.array(base["spl_per_episode"])
                summary[name].update(better=int((d > 1e-9).sum()), worse=int((d < -1e-9).sum()))
            print(f"  tune {name}: success {summary[name]['success']:.3f} SPL {summary[name]['spl']:.3f}"
                  f" (veto fired in {summary[name]['veto_steps']} steps of {summary[name]['episodes_with_veto']}"
                  f" episodes)")
        best = max((n for n in variants if n != "frontier_relaxed"), key=lambda n: summary[n]["spl"])
        beats = summary[best]["spl"] > summary["frontier_relaxed"]["spl"]
        run = {"seed": args.tune_seed, "episodes": args.tune_episodes, "rows": summary,
               "chosen": best, "chosen_options": variants[best][1], "beats_baseline": bool(beats)}
        report["tune"] = run
        tunes = _tune_history(verifier.meta)
        verifier.meta["tunes"] = [*tunes, {**run, "rows": {n: {k: r[k] for k in r if k != "spl_per_episode"}
                                                           for n, r in summary.items()}}]
        # the FrontierAgent keywords to evaluate with: only a variant above frontier_relaxed earns them
        verifier.meta["agent_options"] = variants[best][1] if beats else None
        if not beats:
            print("  no variant is above frontier_relaxed on the tuning episodes: agent_options = null")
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
