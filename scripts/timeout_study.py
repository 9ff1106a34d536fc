"""Why the frontier baseline fails: each failed episode put in one of five classes.

    python scripts/timeout_study.py --task multiroom --episodes 120 --seed 90000 --features oracle \
        --workers 2 --out docs/results/timeout_study_multiroom.json

The frontier baseline (agents/frontier.py) plays ``--episodes`` **train-split** episodes (seeds
``--seed``, ``--seed`` + 1, …; no eval episode is read). After every env step the script reads the env's
ground truth (``env.unwrapped``): the robot's geodesic distance to the success region, whether the
mapper holds a landmark whose nearest object is a target-class one, within ``--radius``, and that
landmark's belief in the target class. A failed episode is then ``wrong_stop`` when it ended by a STOP
(away from every target), else a time-out of one of four kinds:

* ``never_mapped``: no landmark ever formed at a target object (exploration did not find it);
* ``mapped_below_threshold``: a landmark formed there, but its belief in the target class never reached
  ``--threshold`` (the frontier rule's goal test). With ``--features oracle`` this still happens: the
  env gives class evidence for complete views only (``semantic_views="complete"``: not cut by the image
  border, not occluded), so an object never seen whole keeps a uniform belief;
* ``mapped_not_reached``: the belief passed the threshold, but the robot never came within the success
  distance (navigation failed);
* ``reached_no_stop``: the belief passed, and after that the robot was within the success distance of
  a target (the env's own test) and did not STOP there in time.

Per class it reports the episodes, their start distance, and the shares of all steps that turned in
place, that were blocked forward moves (the env's collision flag), and that entered a 0.5 m cell
visited before (moves within one cell do not count); for ``never_mapped`` also whether any visited
pose had a line of sight to a target
(``env.target_visible_from``: walls only, no camera field of view or range), i.e. whether the robot
passed where it could have seen it. With ``--features oracle`` the classes are exact, so the time-outs
left are the planner's, not perception's.
"""

from __future__ import annotations

import functools
import sys
import time

import numpy as np

KINDS = ("wrong_stop", "never_mapped", "mapped_below_threshold", "mapped_not_reached", "reached_no_stop")


def _trace(env, play, radius: float, threshold: float, los_every: int) -> list[dict]:
    """One record per episode this process plays (:func:`agents.rollout.frontier_rollouts`)."""
    import math

    from agents.rollout import labelled_landmarks

    u = env.unwrapped
    episodes: list[dict] = []
    cur: dict = {}

    def start():
        cur.clear()
        cur.update(steps=0, turns=0, blocked=0, revisits=0, cells=set(), cell=None, first_mapped=None,
                   first_passed=None, reached=False, stopped=False, min_geo=math.inf, los=False,
                   start_geo=float(u._geodesic(u._pose_start)), max_steps=int(u.cfg.max_steps))

    def on_step():
        if not cur or u._steps == 1:
            if cur:
                episodes.append(_finish(cur))
            start()
        a = u._last_action
        cur["steps"] = int(u._steps)
        cur["turns"] += int(a in (2, 3))
        cur["blocked"] += int(a == 1 and bool(u._collided))
        cur["stopped"] = a == 0
        cell = tuple(np.floor(np.asarray(u._pose[:2], float) / 0.5).astype(int))
        cur["revisits"] += int(cell != cur["cell"] and cell in cur["cells"])
        cur["cells"].add(cell)
        cur["cell"] = cell
        cur["min_geo"] = min(cur["min_geo"], float(u._geodesic(u._pose)))
        if los_every and not cur["los"] and u._steps % los_every == 0:
            cur["los"] = bool(u.target_visible_from(np.asarray(u._pose[:2], float)))
        for lm, c in labelled_landmarks(env, radius):
            if c != u.target:
                continue
            if cur["first_mapped"] is None:
                cur["first_mapped"] = int(u._steps)
            lb = lm.class_logbelief
            if cur["first_passed"] is None and lb is not None and math.exp(float(lb[u.target])) >= threshold:
                cur["first_passed"] = int(u._steps)
        if cur["first_passed"] is not None and not cur["reached"]:  # reached only once the belief passed
            cur["reached"] = u._target_distance(u._pose) <= u.cfg.success_distance
        cur["success"] = bool(u._success)

    play(on_step)
    if cur:
        episodes.append(_finish(cur))
    return episodes


def _finish(cur: dict) -> dict:
    n = max(1, cur["steps"])
    return {"steps": cur["steps"], "max_steps": cur["max_steps"], "success": cur["success"],
            "start_geodesic": cur["start_geo"], "min_geodesic": cur["min_geo"],
            "first_mapped": cur["first_mapped"], "first_passed": cur["first_passed"],
            "line_of_sight": cur["los"], "turn_share": cur["turns"] / n, "blocked_share": cur["blocked"] / n,
            "revisit_share": cur["revisits"] / n, "cells": len(cur["cells"]),
            "reached": bool(cur["reached"]), "stopped": bool(cur["stopped"])}


def classify(ep: dict) -> str | None:
    """The failure class of one episode record (None for a success)."""
    if ep["success"]:
        return None
    if ep["stopped"]:
        return "wrong_stop"
    if ep["first_mapped"] is None:
        return "never_mapped"
    if ep["first_passed"] is None:
        return "mapped_below_threshold"
    return "reached_no_stop" if ep["reached"] else "mapped_not_reached"


def summarise(episodes: list[dict]) -> dict:
    kinds = [classify(e) for e in episodes]
    out = {"episodes": len(episodes), "successes": kinds.count(None),
           "failures": {k: kinds.count(k) for k in KINDS}, "by_kind": {}}
    for k in (None, *KINDS):
        sel = [e for e, c in zip(episodes, kinds) if c == k]
        if not sel:
            continue
        row = {"episodes": len(sel), **{f: float(np.mean([e[f] for e in sel])) for f in
               ("start_geodesic", "steps", "turn_share", "blocked_share", "revisit_share", "cells")}}
        mapped = [e["first_mapped"] for e in sel if e["first_mapped"] is not None]
        row["first_mapped_step_mean"] = float(np.mean(mapped)) if mapped else None
        if k == "never_mapped":
            row["line_of_sight_share"] = float(np.mean([e["line_of_sight"] for e in sel]))
            row["min_geodesic_mean"] = float(np.mean([e["min_geodesic"] for e in sel]))
        out["by_kind"]["success" if k is None else k] = row
    return out


def main(argv: list[str] | None = None) -> int:
    from agents.evaluate import check_rollout_args, rollout_parser, task_env_or_exit

    ap = rollout_parser(__doc__, episodes=120, seed=90000)
    ap.add_argument("--features", default="oracle", choices=("vfe", "oracle", "geometry"))
    ap.add_argument("--radius", type=float, default=1.0, help="a landmark within this (m) of a target object maps it")
    ap.add_argument("--threshold", type=float, default=0.5, help="the frontier rule's belief threshold")
    ap.add_argument("--los-every", type=int, default=5, help="test the line of sight every this many steps (0: never)")
    ap.add_argument("--relaxed-inflation", type=float, default=None,
                    help="the frontier agent's relaxed_inflation (m; default: off)")
    ap.add_argument("--out", default=None, help="write the report here (JSON)")
    args = ap.parse_args(argv)
    check_rollout_args(ap, args)
    if args.los_every < 0 or not args.radius > 0:
        ap.error("--los-every must be >= 0 and --radius > 0")
    if not 0 < args.threshold < 1:
        ap.error("--threshold must lie in (0, 1)")
    if args.relaxed_inflation is not None and not 0 <= args.relaxed_inflation <= 0.05:
        ap.error("--relaxed-inflation must be a margin in [0, 0.05] m (the agent's inflation)")
    if any(item.split("=", 1)[0] == "features" for item in args.env):
        ap.error("give the features with --features, not --env features=...")
    from agents.rollout import frontier_rollouts
    from vfe.fileio import write_json

    env_kw, overrides = task_env_or_exit(ap, args.task, args.env)
    t0 = time.time()
    worker = functools.partial(_trace, radius=args.radius, threshold=args.threshold, los_every=args.los_every)
    parts = frontier_rollouts(worker, {**env_kw, "split": "train", "features": args.features},
                              range(args.seed, args.seed + args.episodes), args.workers,
                              agent_kw={"relaxed_inflation": args.relaxed_inflation})
    episodes = [e for p in parts for e in p]
    if len(episodes) != args.episodes:
        sys.exit(f"timeout_study.py: recorded {len(episodes)} episodes, expected {args.episodes}")
    seeds = list(range(args.seed, args.seed + args.episodes))
    for s, e in zip(seeds, episodes):
        e["seed"] = s
        e["kind"] = classify(e)
    report = {"task": args.task, "split": "train", "features": args.features, "episodes": args.episodes,
              "relaxed_inflation": args.relaxed_inflation,
              "seed": args.seed, "env_overrides": overrides, "radius": args.radius, "threshold": args.threshold,
              "seconds": round(time.time() - t0, 1), **summarise(episodes), "per_episode": episodes,
              "command": "python scripts/timeout_study.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    print(f"{args.episodes} train-split episodes ({args.features} features) in {report['seconds']:.0f} s: "
          f"{report['successes']} successes; failures {report['failures']}")
    for k, r in report["by_kind"].items():
        print(f"  {k:24s} n={r['episodes']:3d} start {r['start_geodesic']:.1f} m, steps {r['steps']:.0f}, "
              f"turns {r['turn_share']:.2f}, blocked {r['blocked_share']:.2f}, revisits {r['revisit_share']:.2f}"
              + (f", line of sight {r['line_of_sight_share']:.2f}" if "line_of_sight_share" in r else ""))
    if args.out:
        write_json(args.out, report)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
