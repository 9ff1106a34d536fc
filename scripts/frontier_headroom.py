"""What the choice of frontier is worth: the frontier baseline with the nearest frontier (the rule)
against the same agent choosing the frontier that an oracle says is on the shortest way to the target.

    python scripts/frontier_headroom.py --task multiroom --episodes 40 --seed 95000 --workers 2 \\
        --out docs/results/frontier_headroom_multiroom.json

Both arms are :class:`agents.frontier.FrontierAgent` with the same options (``--relaxed-inflation``,
vfe features by default) on the same **train-split** episodes (no eval episode is read). The oracle arm
sets the agent's ``frontier_value`` hook to the env's true geodesic distance (``env.unwrapped._dist``, the
distance field to the success region) from each candidate frontier, so that a new frontier is chosen by
path length to it + the true remaining distance from it to the target. Everything else (the map, the
landmark rule, the STOP) is the rule's. It is an upper bound of what a smarter choice of *where to
explore* could add to this planner with these features, not an agent: the oracle knows the room.

``--frontier-value PATH ...`` adds an arm per learned frontier value (``scripts/fit_frontier_value.py``):
``FrontierAgent(frontier_value=PATH)``, the choice by path length + the value's predicted distance to the target.

``--info-gain W ...`` adds, per weight W (m), an arm that needs no oracle: the classical
information-gain frontier choice (Yamauchi 1997's frontiers, scored by the unknown area they open, as in
Bourgault et al. 2002), path length − W × the unknown share of the agent's own map within 1 m of the
frontier: ``FrontierAgent(info_gain_weight=W)``, also a baseline option of ``agents/evaluate.py``.
It is what the map alone tells about where to explore: if it recovers much of the oracle's
gain, it is a stronger scripted baseline; if it does not, the choice needs more than the map's geometry.

Prints and writes JSON: per arm success (Wilson interval), SPL, time-outs and wrong STOPs, and the
paired differences (each arm − nearest) with t intervals over the episodes.
"""

from __future__ import annotations

import functools
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _play(env, play, oracle: bool = False) -> list[dict]:
    """One arm's episodes in this process (a :func:`agents.rollout.frontier_rollouts` worker); the
    information-gain arms differ only in the agent's keywords, the oracle arm in its hook. Each row
    also has the episode's frontier choices: how many, and the mean distance (m) from each to the one before."""
    from agents.rollout import run_episode

    if oracle:
        from agents.frontier_value import PositionCost
        from agents.rollout import oracle_goal_distance

        play.agent.frontier_value = PositionCost(oracle_goal_distance(env))
    rows = []
    for seed in play.seeds:
        r = run_episode(play.agent, env, seed)
        xy = np.asarray(play.agent.choices, float).reshape(-1, 2)
        jumps = np.hypot(*np.diff(xy, axis=0).T) if len(xy) > 1 else np.zeros(0)
        rows.append({**{k: r[k] for k in ("seed", "success", "spl", "episode_length", "stopped")},
                     "choices": int(len(xy)), "mean_jump_m": float(jumps.mean()) if len(jumps) else 0.0})
    return rows


def main(argv: list[str] | None = None) -> int:
    from agents.evaluate import check_rollout_args, rollout_parser, task_env_or_exit
    from agents.rollout import frontier_rollouts
    from agents.stats import confidence_interval, proportion_interval
    from vfe.fileio import write_json

    ap = rollout_parser(__doc__, episodes=40, seed=95000)
    ap.add_argument("--features", default="vfe", choices=("vfe", "oracle"))
    ap.add_argument("--relaxed-inflation", type=float, default=0.0,
                    help="the agent's relaxed_inflation (m; default 0.0: the frontier_relaxed baseline)")
    ap.add_argument("--info-gain", type=float, nargs="*", default=[], metavar="W",
                    help="also play the information-gain choice with these weights (m; > 0)")
    ap.add_argument("--frontier-value", nargs="*", default=[], metavar="PATH",
                    help="also play the agent with these learned frontier values (scripts/fit_frontier_value.py)")
    ap.add_argument("--switch-weight", type=float, nargs="*", default=[], metavar="LAMBDA",
                    help="also play every --frontier-value arm with these switch weights "
                         "(FrontierAgent(switch_weight=); >= 0)")
    ap.add_argument("--out", default=None, help="write the report here (JSON)")
    args = ap.parse_args(argv)
    if any(not w > 0 for w in args.info_gain):
        ap.error(f"--info-gain weights must be > 0 m, got {args.info_gain}")
    if any(not (np.isfinite(w) and w >= 0) for w in args.switch_weight):
        ap.error(f"--switch-weight values must be numbers >= 0, got {args.switch_weight}")
    if args.switch_weight and not args.frontier_value:
        ap.error("--switch-weight applies to the --frontier-value arms: give at least one")
    check_rollout_args(ap, args)
    if args.relaxed_inflation is not None and not 0 <= args.relaxed_inflation <= 0.05:
        ap.error("--relaxed-inflation must be a margin in [0, 0.05] m (the agent's inflation)")
    if any(item.split("=", 1)[0] == "features" for item in args.env):
        ap.error("give the features with --features, not --env features=...")
    env_kw, overrides = task_env_or_exit(ap, args.task, args.env)
    env_kw = {**env_kw, "split": "train", "features": args.features}
    seeds = range(args.seed, args.seed + args.episodes)
    agent_kw = {"relaxed_inflation": args.relaxed_inflation}
    t0 = time.time()
    arms = {}
    runs = [("nearest", _play, agent_kw), ("oracle_choice", functools.partial(_play, oracle=True), agent_kw)]
    runs += [(f"info_gain_{w:g}", _play, {**agent_kw, "info_gain_weight": w}) for w in args.info_gain]
    runs += [(f"value_{Path(v).stem}", _play, {**agent_kw, "frontier_value": str(v)}) for v in args.frontier_value]
    runs += [(f"value_{Path(v).stem}_switch_{w:g}", _play, {**agent_kw, "frontier_value": str(v), "switch_weight": w})
             for v in args.frontier_value for w in args.switch_weight]
    names = [name for name, _, _ in runs]
    if len(set(names)) != len(names):
        ap.error(f"two arms would share a name ({names}): give the --frontier-value files different names")
    for name, worker, kw in runs:
        parts = frontier_rollouts(worker, env_kw, seeds, args.workers, agent_kw=kw)
        arms[name] = [e for p in parts for e in p]
        if len(arms[name]) != args.episodes:
            sys.exit(f"frontier_headroom.py: {name}: {len(arms[name])} episodes, expected {args.episodes}")
    report = {"task": args.task, "split": "train", "features": args.features, "episodes": args.episodes,
              "seed": args.seed, "relaxed_inflation": args.relaxed_inflation, "env_overrides": overrides,
              "info_gain_radius_m": 1.0, "arms": {}, "minus_nearest": {}}
    for name, rows in arms.items():
        succ = np.array([float(r["success"]) for r in rows])
        spl = np.array([float(r["spl"]) for r in rows])
        _, lo, hi = proportion_interval(succ)
        report["arms"][name] = {
            "success": float(succ.mean()), "success_wilson95": [lo, hi], "spl": float(spl.mean()),
            "timeouts": int(sum(1 for r in rows if not r["success"] and not r["stopped"])),
            "wrong_stops": int(sum(1 for r in rows if not r["success"] and r["stopped"])),
            "mean_length": float(np.mean([r["episode_length"] for r in rows])),
            "mean_choices": float(np.mean([r["choices"] for r in rows])),
            "mean_jump_m": float(np.mean([r["mean_jump_m"] for r in rows if r["choices"] > 1] or [0.0])),
        }
    for name in arms:
        if name == "nearest":
            continue
        report["minus_nearest"][name] = {}
        for metric in ("success", "spl"):
            d = [float(a[metric]) - float(b[metric]) for a, b in zip(arms[name], arms["nearest"])]
            mean, lo, hi = confidence_interval(d)  # Student-t over the paired episodes
            report["minus_nearest"][name][metric] = {"mean": mean, "ci95": [lo, hi]}
    report["per_episode"] = [{"seed": s, **{name: rows[i] for name, rows in arms.items()}}
                             for i, s in enumerate(seeds)]
    report["seconds"] = round(time.time() - t0, 1)
    report["command"] = "python scripts/frontier_headroom.py " + " ".join(argv if argv is not None else sys.argv[1:])
    for name, r in report["arms"].items():
        print(f"{name:14s} success {r['success']:.3f} [{r['success_wilson95'][0]:.3f}, {r['success_wilson95'][1]:.3f}] "
              f"SPL {r['spl']:.3f}  time-outs {r['timeouts']}  wrong STOPs {r['wrong_stops']}  "
              f"choices {r['mean_choices']:.1f} (jump {r['mean_jump_m']:.2f} m)")
    for name, per in report["minus_nearest"].items():
        for m, r in per.items():
            print(f"{name} - nearest, {m}: {r['mean']:+.3f} [{r['ci95'][0]:+.3f}, {r['ci95'][1]:+.3f}]")
    if args.out:
        write_json(args.out, report)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
