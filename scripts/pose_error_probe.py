"""How far the pose estimate the agents see is from the truth: the frontier baseline on train episodes.

    python scripts/pose_error_probe.py --task multiroom --episodes 8 --seed 96000 \\
        [--env 'mapper={odometry_sigma: [0.01, 0.01, 0.01]}'] --out docs/results/pose_error_default.json

Plays ``frontier_relaxed`` (:class:`agents.frontier.FrontierAgent`, ``relaxed_inflation`` 0.0) on
**train-split** episodes and after every step compares ``obs["pose"]`` (the env's SLAM estimate, in the
start frame of its mapper; taken to the world by ``env.unwrapped.world_from_map``) with the robot's true
position. Per episode: success, steps, blocked moves, the mean and largest position error and the error at
every 100th step; and their means. The estimate is every planner's frame (the occupancy map is built
from it), so an error of metres smears walls and doorways.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _probe(env, play) -> list[dict]:
    """A :func:`agents.rollout.frontier_rollouts` worker: each episode's pose errors and blocked moves."""
    from agents.rollout import run_episode

    u = env.unwrapped
    out = []
    for seed in play.seeds:
        errors, blocked = [], [0]

        def on_step(errors=errors, blocked=blocked):
            est = u.world_from_map(np.asarray(u.mapper.pose[:2], np.float32).astype(np.float64)[None])[0]  # obs["pose"]
            errors.append(float(np.hypot(*(est - u._pose[:2]))))
            blocked[0] += int(bool(u._collided))

        r = run_episode(play.agent, env, int(seed), on_step=on_step)
        out.append({"seed": int(seed), "success": bool(r["success"]), "steps": int(r["episode_length"]),
                    "blocked": blocked[0], "mean_error_m": float(np.mean(errors)),
                    "max_error_m": float(np.max(errors)),
                    "error_every_100_m": [round(e, 3) for e in errors[99::100]]})
    return out


def main(argv: list[str] | None = None) -> int:
    from agents.evaluate import check_rollout_args, rollout_parser, task_env_or_exit
    from agents.rollout import frontier_rollouts
    from vfe.fileio import write_json

    ap = rollout_parser(__doc__, episodes=8, seed=96000)
    ap.add_argument("--features", default="vfe", choices=("vfe", "oracle", "geometry"))
    ap.add_argument("--out", default=None, help="write the report here (JSON)")
    args = ap.parse_args(argv)
    check_rollout_args(ap, args)
    if any(item.split("=", 1)[0] in ("features", "split") for item in args.env):
        ap.error("give the features with --features; the split is train")
    env_kw, overrides = task_env_or_exit(ap, args.task, args.env)
    env_kw = {**env_kw, "split": "train", "features": args.features}
    t0 = time.time()
    parts = frontier_rollouts(_probe, env_kw, range(args.seed, args.seed + args.episodes), args.workers,
                              agent_kw={"relaxed_inflation": 0.0})
    rows = [e for p in parts for e in p]
    report = {"task": args.task, "split": "train", "features": args.features, "env_overrides": overrides,
              "agent": "frontier_relaxed", "episodes": rows,
              "mean": {k: float(np.mean([r[k] for r in rows]))
                       for k in ("success", "steps", "blocked", "mean_error_m", "max_error_m")},
              "seconds": round(time.time() - t0, 1),
              "command": "python scripts/pose_error_probe.py " + " ".join(sys.argv[1:] if argv is None else argv)}
    for r in rows:
        print(f"seed {r['seed']}: success {r['success']}, {r['steps']} steps, {r['blocked']} blocked, pose error "
              f"mean {r['mean_error_m']:.2f} m, max {r['max_error_m']:.2f} m, every 100 steps {r['error_every_100_m']}")
    m = report["mean"]
    print(f"mean over {len(rows)} episodes: error {m['mean_error_m']:.2f} m (max {m['max_error_m']:.2f}), "
          f"{m['blocked']:.1f} blocked moves, success {m['success']:.2f}")
    if args.out:
        write_json(args.out, report)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
