"""What the choice of frontier is worth: the frontier baseline with the nearest frontier (the rule)
against the same agent choosing the frontier that an oracle says is on the shortest way to the target.

    python scripts/frontier_headroom.py --task multiroom --episodes 40 --seed 95000 --workers 2 \\
        --out docs/results/frontier_headroom_multiroom.json

Both arms are :class:`agents.frontier.FrontierAgent` with the same options (``--relaxed-inflation``,
vfe features by default) on the same **train-split** episodes (no eval episode is read). The oracle arm
sets the agent's ``frontier_cost`` hook to the env's true geodesic distance (``env.unwrapped._dist``, the
distance field to the success region) from each candidate frontier, so that a new frontier is chosen by
path length to it + the true remaining distance from it to the target. Everything else (the map, the
landmark rule, the STOP) is the rule's. It is an upper bound of what a smarter choice of *where to
explore* could add to this planner with these features, not an agent: the oracle knows the room.

Prints and writes JSON: per arm success (Wilson interval), SPL, time-outs and wrong STOPs, and the
paired differences (oracle choice − nearest) with t intervals over the episodes.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _oracle_cost(env):
    """The hook: frontier positions in the mapper's frame -> the env's geodesic distance (m) to the
    success region from there (inf where the room's free space does not reach)."""
    u = env.unwrapped

    def cost(xy_map: np.ndarray) -> np.ndarray:
        world = u.world_from_map(np.asarray(xy_map, np.float64).reshape(-1, 2))
        return np.array([u._dist[u.room.to_cell(p)] for p in world], np.float64)

    return cost


def _play(env, play, oracle: bool) -> list[dict]:
    if oracle:
        play.agent.frontier_cost = _oracle_cost(env)
    rows = play()
    return [{k: r[k] for k in ("seed", "success", "spl", "episode_length", "stopped")} for r in rows]


def _oracle(env, play):
    return _play(env, play, True)


def _nearest(env, play):
    return _play(env, play, False)


def main(argv: list[str] | None = None) -> int:
    from agents.evaluate import check_rollout_args, rollout_parser, task_env_or_exit
    from agents.rollout import frontier_rollouts
    from agents.stats import proportion_interval
    from vfe.fileio import write_json

    ap = rollout_parser(__doc__, episodes=40, seed=95000)
    ap.add_argument("--features", default="vfe", choices=("vfe", "oracle"))
    ap.add_argument("--relaxed-inflation", type=float, default=0.0,
                    help="the agent's relaxed_inflation (m; default 0.0: the frontier_relaxed baseline)")
    ap.add_argument("--out", default=None, help="write the report here (JSON)")
    args = ap.parse_args(argv)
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
    for name, worker in (("nearest", _nearest), ("oracle_choice", _oracle)):
        parts = frontier_rollouts(worker, env_kw, seeds, args.workers, agent_kw=agent_kw)
        arms[name] = [e for p in parts for e in p]
        if len(arms[name]) != args.episodes:
            sys.exit(f"frontier_headroom.py: {name}: {len(arms[name])} episodes, expected {args.episodes}")
    from scipy import stats

    report = {"task": args.task, "split": "train", "features": args.features, "episodes": args.episodes,
              "seed": args.seed, "relaxed_inflation": args.relaxed_inflation, "env_overrides": overrides,
              "arms": {}, "oracle_choice_minus_nearest": {}}
    for name, rows in arms.items():
        succ = np.array([float(r["success"]) for r in rows])
        spl = np.array([float(r["spl"]) for r in rows])
        _, lo, hi = proportion_interval(succ)
        report["arms"][name] = {
            "success": float(succ.mean()), "success_wilson95": [lo, hi], "spl": float(spl.mean()),
            "timeouts": int(sum(1 for r in rows if not r["success"] and not r["stopped"])),
            "wrong_stops": int(sum(1 for r in rows if not r["success"] and r["stopped"])),
            "mean_length": float(np.mean([r["episode_length"] for r in rows])),
        }
    for metric in ("success", "spl"):
        d = np.array([float(a[metric]) - float(b[metric]) for a, b in zip(arms["oracle_choice"], arms["nearest"])])
        half = float(stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d))) if d.std() > 0 else 0.0
        report["oracle_choice_minus_nearest"][metric] = {"mean": float(d.mean()),
                                                         "ci95": [float(d.mean() - half), float(d.mean() + half)]}
    report["per_episode"] = [{"seed": s, "nearest": a, "oracle_choice": b}
                             for s, a, b in zip(seeds, arms["nearest"], arms["oracle_choice"])]
    report["seconds"] = round(time.time() - t0, 1)
    report["command"] = "python scripts/frontier_headroom.py " + " ".join(argv if argv is not None else sys.argv[1:])
    for name, r in report["arms"].items():
        print(f"{name:14s} success {r['success']:.3f} [{r['success_wilson95'][0]:.3f}, {r['success_wilson95'][1]:.3f}] "
              f"SPL {r['spl']:.3f}  time-outs {r['timeouts']}  wrong STOPs {r['wrong_stops']}")
    for m, r in report["oracle_choice_minus_nearest"].items():
        print(f"oracle choice - nearest, {m}: {r['mean']:+.3f} [{r['ci95'][0]:+.3f}, {r['ci95'][1]:+.3f}]")
    if args.out:
        write_json(args.out, report)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
