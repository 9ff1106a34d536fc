"""Fit a frontier value (agents/frontier_value.py) by DAgger from a privileged expert, on train episodes.

    python scripts/fit_frontier_value.py --task multiroom --episodes 100 --rounds 3 --seed 97000 \\
        --workers 2 --out agents/frontier_values/multiroom.json --report docs/results/frontier_value_fit.json

Round 0 plays the frontier baseline with the nearest-frontier rule (``relaxed_inflation`` 0.0: the
``frontier_relaxed`` agent) on ``--episodes`` **train-split** episodes; each time the agent picks a new
frontier, up to ``--max-candidates`` of its candidate cells are recorded with their features
(:func:`agents.frontier_value.frontier_features`, the agent's own map) and the expert's label, the env's
true geodesic distance from the cell to the target (:func:`agents.rollout.oracle_goal_distance`; the
expert of ``scripts/frontier_headroom.py``). A :class:`~agents.frontier_value.FrontierValue` is fitted
on all rows so far; round r plays the next ``--episodes`` seeds with round r − 1's value choosing the
frontiers (the student's own states: DAgger, Ross et al. 2011), records, refits. The rows of a seeded
fifth of the episodes (``--holdout``) are never fitted on; on them the report scores each choice rule
by its regret (true path + remaining distance of its pick minus the best recorded candidate's): the
nearest frontier, the information-gain choice (W = 1.5 m) and the learned value.

Writes the value (JSON, atomic) and a JSON report: per round the roll-in's success / SPL, the rows, and
the held-out regression error and choice regrets. No eval-split episode is read.
"""

from __future__ import annotations

import functools
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


class _Recorder:
    """The agent's ``frontier_value`` hook while collecting: records the candidates and the expert's
    labels, then returns the roll-in's cost (the inner value's, or 0: the nearest frontier)."""

    def __init__(self, env, inner, max_candidates: int, seed: int):
        from agents.rollout import oracle_goal_distance

        self.oracle = oracle_goal_distance(env)
        self.inner = inner
        self.max_candidates = int(max_candidates)
        self.rng = np.random.default_rng(seed)
        self.events: list[dict] = []
        self.episode = None

    def cost(self, features: np.ndarray, xy: np.ndarray) -> np.ndarray:
        true = self.oracle(xy)
        ok = np.flatnonzero(np.isfinite(true))
        if len(ok):
            path = features[:, 0]
            must = {int(ok[np.argmin(true[ok] + path[ok])]), int(ok[np.argmin(path[ok])])}
            rest = np.setdiff1d(ok, list(must))
            take = self.rng.choice(rest, size=min(len(rest), self.max_candidates - len(must)), replace=False) \
                if len(rest) else np.zeros(0, np.int64)
            keep = np.concatenate([np.array(sorted(must), np.int64), np.asarray(take, np.int64)])
            self.events.append({"seed": self.episode, "x": features[keep].astype(np.float32),
                                "y": true[keep].astype(np.float32)})
        return np.zeros(len(xy)) if self.inner is None else np.asarray(self.inner.cost(features, xy), float)


def _collect(env, play, value_path: str | None = None, max_candidates: int = 64, seed: int = 0):
    """A :func:`agents.rollout.frontier_rollouts` worker: plays its episodes with the recorder as the
    agent's frontier value; returns (episode metrics, recorded choice events)."""
    from agents.frontier_value import FrontierValue
    from agents.rollout import run_episode

    agent = play.agent
    inner = FrontierValue.load(value_path) if value_path else None
    rec = _Recorder(env, inner, max_candidates, seed)
    agent.frontier_value = rec
    rows = []
    for s in play.seeds:
        rec.episode = int(s)
        r = run_episode(agent, env, int(s))
        rows.append({k: r[k] for k in ("seed", "success", "spl", "episode_length", "stopped")})
    return rows, rec.events


def choice_regret(events: list[dict], score) -> float:
    """Mean over choice events of (true cost of the candidate ``score`` picks) − (the best candidate's),
    true cost = path + the expert's remaining distance; ``score(x) -> (n,)`` (lower is picked)."""
    out = [float((e["x"][:, 0] + e["y"])[int(np.argmin(score(e["x"])))] - (e["x"][:, 0] + e["y"]).min())
           for e in events]
    return float(np.mean(out)) if out else float("nan")


def _value_rule(value, a: np.ndarray) -> np.ndarray:
    return a[:, 0] + value.predict(a.astype(np.float64))


def main(argv: list[str] | None = None) -> int:
    from agents.evaluate import check_rollout_args, rollout_parser, task_env_or_exit
    from agents.frontier_value import FEATURE_NAMES, fit_frontier_value
    from agents.rollout import frontier_rollouts
    from agents.stats import proportion_interval
    from vfe.fileio import write_json

    ap = rollout_parser(__doc__, episodes=100, seed=97000)
    ap.add_argument("--rounds", type=int, default=3, help="DAgger rounds (round 0 rolls in with the rule)")
    ap.add_argument("--max-candidates", type=int, default=64, help="candidate cells recorded per choice")
    ap.add_argument("--holdout", type=float, default=0.2, help="share of each round's episodes held out")
    ap.add_argument("--target", choices=("within-choice", "absolute"), default="within-choice",
                    help="regress the distances minus their choice's mean (default) or as they are")
    ap.add_argument("--hidden", type=int, nargs="*", default=[64, 64],
                    help="hidden layer widths of the MLP (none: a linear value)")
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--weight-decay", type=float, default=1e-4)
    ap.add_argument("--fit-seed", type=int, default=0)
    ap.add_argument("--relaxed-inflation", type=float, default=0.0)
    ap.add_argument("--events", default=None, metavar="NPZ",
                    help="the recorded choices of every round (written after each round, atomically); rounds "
                         "already in it are not played again, so a collection resumes and settings can be refitted")
    ap.add_argument("--out", required=True, help="write the fitted value here (JSON)")
    ap.add_argument("--report", default=None, help="write the report here (JSON)")
    args = ap.parse_args(argv)
    check_rollout_args(ap, args)
    if args.rounds < 1 or args.max_candidates < 2 or not 0.0 < args.holdout < 1.0:
        ap.error(f"--rounds >= 1, --max-candidates >= 2 and 0 < --holdout < 1, got {args.rounds}, "
                 f"{args.max_candidates}, {args.holdout}")
    if any(item.split("=", 1)[0] in ("features", "split") for item in args.env):
        ap.error("the expert's labels need the train split and vfe features: do not override features or split")
    env_kw, overrides = task_env_or_exit(ap, args.task, args.env)
    env_kw = {**env_kw, "split": "train", "features": "vfe"}
    fit_kw = {"hidden": args.hidden, "epochs": args.epochs, "lr": args.lr, "weight_decay": args.weight_decay,
              "seed": args.fit_seed, "target": args.target, "holdout": args.holdout}
    collection = {"task": args.task, "env_overrides": overrides, "first_seed": args.seed,
                  "episodes_per_round": args.episodes, "max_candidates": args.max_candidates,
                  "relaxed_inflation": args.relaxed_inflation, "feature_names": list(FEATURE_NAMES),
                  # one candidate-subsampling generator per worker process: the rows depend on the split
                  "workers": args.workers}
    stored = load_events(args.events, collection) if args.events and Path(args.events).exists() else []
    mixed = [r for r, rd in enumerate(stored) if rd["roll_in_fit"] not in (None, fit_kw)]
    if args.rounds > len(stored) and mixed:
        sys.exit(f"fit_frontier_value.py: rounds {mixed} of {args.events} were rolled in with a value fitted with "
                 f"{stored[mixed[0]]['roll_in_fit']}; this run's fit settings are {fit_kw}: refit the stored rounds "
                 f"(--rounds {len(stored)}) or give the same settings to play more")
    out = Path(args.out)
    tmp_value = out.with_name(out.stem + ".round.json")
    t0 = time.time()
    fit_events, held_events, rounds = [], [], []
    value = None
    for r in range(args.rounds):
        seeds = list(range(args.seed + r * args.episodes, args.seed + (r + 1) * args.episodes))
        held = set(np.random.default_rng([args.seed, r]).choice(seeds, size=max(1, round(args.holdout * len(seeds))),
                                                                   replace=False).tolist())
        t1 = time.time()
        if r < len(stored):
            episodes, events, roll_in_fit = stored[r]["episodes"], stored[r]["events"], stored[r]["roll_in_fit"]
        else:
            worker = functools.partial(_collect, value_path=str(tmp_value) if value is not None else None,
                                       max_candidates=args.max_candidates, seed=args.seed + r)
            parts = frontier_rollouts(worker, env_kw, seeds, args.workers,
                                      agent_kw={"relaxed_inflation": args.relaxed_inflation})
            episodes = [e for p in parts for e in p[0]]
            events = [e for p in parts for e in p[1]]
            roll_in_fit = None if r == 0 else dict(fit_kw)
            stored.append({"episodes": episodes, "events": events, "roll_in_fit": roll_in_fit})
            if args.events:
                save_events(args.events, collection, stored)
        fit_events += [e for e in events if e["seed"] not in held]
        held_events += [e for e in events if e["seed"] in held]
        if not fit_events:
            sys.exit(f"fit_frontier_value.py: no frontier choice was recorded on the fitted episodes of rounds "
                     f"0-{r}: play more --episodes")
        x = np.concatenate([e["x"] for e in fit_events]).astype(np.float64)
        y = np.concatenate([e["y"] for e in fit_events]).astype(np.float64)
        groups = np.repeat(np.arange(len(fit_events)), [len(e["y"]) for e in fit_events])
        value = fit_frontier_value(x, y, groups=groups if args.target == "within-choice" else None,
                                   hidden=args.hidden, epochs=args.epochs, lr=args.lr,
                                   weight_decay=args.weight_decay, seed=args.fit_seed,
                                   meta={"task": args.task, "rounds": r + 1, "episodes": len(seeds) * (r + 1),
                                         "first_seed": args.seed})
        value.save(tmp_value)
        succ = np.array([float(e["success"]) for e in episodes])
        _, lo, hi = proportion_interval(succ)
        rules = {"nearest": lambda a: a[:, 0],
                 "info_gain_1.5": lambda a: a[:, 0] - 1.5 * a[:, FEATURE_NAMES.index("unknown_1m")],
                 "value": functools.partial(_value_rule, value)}
        row = {
            "round": r, "seeds": [seeds[0], seeds[-1]],
            "roll_in": "nearest frontier" if r == 0 else f"value of round {r - 1}", "roll_in_fit": roll_in_fit,
            "success": float(succ.mean()), "success_wilson95": [lo, hi],
            "spl": float(np.mean([e["spl"] for e in episodes])), "choice_events": len(events),
            "rows_fitted": int(len(x)), "heldout_events": len(held_events),
            "heldout_mae_within_choice_m": _within_mae(held_events, value),
            "heldout_mae_within_choice_constant_m": _within_mae(held_events, None),
            "heldout_regret_m": {k: choice_regret(held_events, f) for k, f in rules.items()},
            "seconds": round(time.time() - t1, 1),
        }
        rounds.append(row)
        mae = "no held-out choices" if not held_events else (
            f"held-out within-choice MAE {row['heldout_mae_within_choice_m']:.2f} m (constant "
            f"{row['heldout_mae_within_choice_constant_m']:.2f}), regret "
            + ", ".join(f"{k} {v:.2f}" for k, v in row["heldout_regret_m"].items()))
        print(f"round {r}: roll-in success {row['success']:.3f} SPL {row['spl']:.3f}, {len(events)} choices, "
              f"{mae} ({row['seconds']} s)", flush=True)
    value.meta["command"] = "python scripts/fit_frontier_value.py " + " ".join(sys.argv[1:] if argv is None else argv)
    value.save(out)
    tmp_value.unlink(missing_ok=True)
    print(f"wrote {out}")
    if args.report:
        write_json(args.report, {**collection, "split": "train", "holdout": args.holdout, "fit": fit_kw,
                                 "value": str(out), "rounds": rounds, "seconds": round(time.time() - t0, 1),
                                 "command": value.meta["command"]})
        print(f"wrote {args.report}")
    return 0


def _within_mae(events: list[dict], value) -> float | None:
    """Mean |prediction − target| over held-out rows, both minus their choice's mean (None: no events);
    ``value`` None scores the constant prediction."""
    if not events:
        return None
    err = []
    for e in events:
        p = np.zeros(len(e["y"])) if value is None else value.predict(e["x"].astype(np.float64))
        err.append(np.abs((p - p.mean()) - (e["y"] - e["y"].mean())))
    return float(np.concatenate(err).mean())


def save_events(path, collection: dict, stored: list[dict]) -> None:
    """The recorded rounds as one npz (atomic): the rows, their round / choice / seed, and a JSON header
    (the collection's settings, each round's episode metrics and roll-in)."""
    import json

    from vfe.fileio import atomic_path

    rows = [(r, k, e) for r, rd in enumerate(stored) for k, e in enumerate(rd["events"])]
    n = [len(e["y"]) for _, _, e in rows]
    header = {"collection": collection, "rounds": [{"episodes": rd["episodes"], "roll_in_fit": rd["roll_in_fit"],
                                                    "choices": len(rd["events"])} for rd in stored]}
    width = len(collection["feature_names"])
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez_compressed(
            tmp, header=np.array(json.dumps(header)),
            x=np.concatenate([e["x"] for _, _, e in rows]) if rows else np.zeros((0, width), np.float32),
            y=np.concatenate([e["y"] for _, _, e in rows]) if rows else np.zeros(0, np.float32),
            round=np.repeat([r for r, _, _ in rows], n).astype(np.int32),
            choice=np.repeat([k for _, k, _ in rows], n).astype(np.int32),
            seed=np.repeat([e["seed"] for _, _, e in rows], n).astype(np.int64))


def load_events(path, collection: dict) -> list[dict]:
    """The rounds of :func:`save_events`; refuses, naming the file, a collection with other settings."""
    import json

    try:
        with np.load(path) as z:
            header = json.loads(str(z["header"]))
            x, y, rnd, choice, seed = z["x"], z["y"], z["round"], z["choice"], z["seed"]
    except (OSError, KeyError, ValueError) as e:
        sys.exit(f"fit_frontier_value.py: cannot read the events file {path}: {e}")
    if not isinstance(header, dict) or not isinstance(header.get("rounds"), list) or not (
            len(x) == len(y) == len(rnd) == len(choice) == len(seed)):
        sys.exit(f"fit_frontier_value.py: {path} is not an events file of this script (header or row arrays "
                 f"do not match): give another --events file")
    if header.get("collection") != json.loads(json.dumps(collection)):
        sys.exit(f"fit_frontier_value.py: {path} was collected with other settings ({header.get('collection')}); "
                 f"this run has {collection}: give another --events file")
    # the rows are stored choice by choice, round by round: split where (round, choice) changes
    cuts = np.flatnonzero((np.diff(rnd) != 0) | (np.diff(choice) != 0)) + 1
    blocks = np.split(np.arange(len(y)), cuts) if len(y) else []
    n_choices = sum(int(rd.get("choices", -1)) for rd in header["rounds"])
    if n_choices != len(blocks):
        sys.exit(f"fit_frontier_value.py: {path} holds {len(blocks)} recorded choices, its header {n_choices}: "
                 f"a damaged events file; give another --events file")
    stored, b = [], 0
    for rd in header["rounds"]:
        events = []
        for _ in range(rd["choices"]):
            i = blocks[b]
            b += 1
            events.append({"seed": int(seed[i[0]]), "x": x[i], "y": y[i]})
        stored.append({"episodes": rd["episodes"], "events": events, "roll_in_fit": rd["roll_in_fit"]})
    return stored


if __name__ == "__main__":
    raise SystemExit(main())
