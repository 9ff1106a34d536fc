"""Evaluate PPO policies and baselines on the **eval split** (unseen object instances).

    python agents/evaluate.py --policy runs/ppo/default/model.zip --baseline random --baseline heuristic \
        --episodes 50 --seed 0 --out runs/eval/default [--features vfe] [--env key=value ...] \
        [--video runs/eval/default/episode.mp4]

(``vfe-evaluate-agents`` is the same command; both need the package installed, ``pip install -e .``.)

Every agent plays the same N episodes: episode i is ``reset(seed=seed + i)`` of a fresh-seeded env, so
rooms, targets and start poses are identical across agents. The env settings are those of the policy's
run (``config.yaml`` beside ``model.zip``, section ``env``) with ``split="eval"``; ``--features``,
``--checkpoint`` and ``--env key=value`` override them (without a policy: the env defaults).
``--task NAME|FILE`` (a task of ``configs/tasks/``: ``default``, ``small_room``, ``multiroom``) replaces
the keys the task file sets (room, layout, objects, step budget, …) for every agent; a policy keeps the
rest of its run's env (features, encoder checkpoint, slots, camera, reward), so it is evaluated in the
task's rooms with the observations it was trained on, and the keys the task changed are printed.
``--features``, ``--checkpoint`` and ``--env`` still override both.

Reported per agent (``results.json`` and ``results.md``): Success, SPL, SoftSPL, distance_to_goal
(geodesic, m, at the episode's end), episode_length and return, each as mean with a 95 % interval over
episodes: the **Wilson score interval** for Success (a proportion: valid at 0/n and n/n) and the
**Student-t interval** for the continuous metrics, clipped to the metric's range (:mod:`agents.stats`);
then the paired differences of the first agent and every other one on the same episodes.
Policies act deterministically (argmax) unless the run was evaluated stochastically during training
(``eval.deterministic: false`` in its config) or ``--stochastic`` is given; sampled actions are seeded
per episode, so every result is reproducible.

``--add-results FILE`` (repeatable) adds the agents of an earlier run's ``results.json`` to the report,
as if they had been evaluated in this run: the file must hold the same episodes (seed, count, split,
task) in the same env (its ``meta.env``), so the paired differences stay paired. Evaluate the slow
baselines once, then each new policy against them (``--policy P --add-results BASELINES/results.json``).
With no ``--policy`` or ``--baseline`` it merges the files alone.

``--video PATH`` records the first episode of the first agent. It uses gymnasium's ``RecordVideo``
(``render_mode="rgb_array"``) when moviepy is installed; without moviepy (RecordVideo needs it) it
falls back to an animated GIF written with imageio (or PIL), at PATH with the suffix ``.gif``.

The library parts live in :mod:`agents.rollout` (env factory, agents, episodes, video),
:mod:`agents.stats` (intervals, paired differences) and :mod:`agents.report` (tables, results files);
their names are re-exported here for the callers of the old ``agents.evaluate`` paths.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from agents.baselines import BASELINES
from agents.report import _atomic_write, markdown_table, paired_table, write_report
from agents.rollout import (
    ENV_ENTRY,
    EXPECTED_ACTION_SPACE,
    PolicyFileError,
    check_observation_space,
    check_policy_spaces,
    env_kwargs,
    episode_seeds,
    evaluate_agent,
    evaluate_agents,
    load_policy,
    make_agent,
    make_env,
    policy_obs_keys,
    record_video,
    run_config_of,
    run_episode,
)
from agents.stats import (
    METRIC_RANGE,
    METRIC_TITLES,
    METRICS,
    PAIRED_METRICS,
    confidence_interval,
    paired_differences,
    proportion_interval,
    summarise,
)

__all__ = [  # the re-exported library names, then this CLI's own
    "ENV_ENTRY", "EXPECTED_ACTION_SPACE", "METRICS", "METRIC_RANGE", "METRIC_TITLES", "PAIRED_METRICS",
    "PolicyFileError", "_atomic_write", "check_observation_space", "check_policy_spaces", "confidence_interval",
    "env_kwargs", "episode_seeds", "evaluate_agent", "evaluate_agents", "load_policy", "make_agent", "make_env",
    "markdown_table", "paired_differences", "paired_table", "policy_obs_keys", "proportion_interval",
    "record_video", "run_config_of", "run_episode", "summarise", "write_report",
    "main", "parse_env_overrides", "task_env_kwargs", "task_env_or_exit", "rollout_parser", "check_rollout_args",
]


# -- CLI ---------------------------------------------------------------------------------------------
def parse_env_overrides(items: list[str]) -> dict:
    """``--env KEY=VALUE`` items -> env kwargs, through :mod:`vfe.config` (YAML 1.2 values: ``1e-3`` is a
    number); a key that is not a ``vfe_env.EnvConfig`` field is a ConfigError naming the valid ones."""
    from vfe.config import apply_overrides
    from vfe_env import EnvConfig

    return apply_overrides({}, [f"env.{it}" for it in items], {"env": EnvConfig}).get("env", {})


def parse_baseline_options(items: list[str]) -> dict:
    """``--baseline-option KEY=VALUE`` items -> constructor keywords (values parsed as YAML 1.2 by
    :func:`vfe.config.parse_value`); an item without ``=``, with an empty key or value, or a key given
    twice is a ConfigError."""
    from vfe.config import ConfigError, parse_value

    out = {}
    for it in items:
        key, sep, value = it.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise ConfigError(f"--baseline-option {it!r}: expected KEY=VALUE, e.g. belief_threshold=0.05")
        if key.strip() in out:
            raise ConfigError(f"--baseline-option {key.strip()} is given twice")
        out[key.strip()] = parse_value(value)
    return out


def task_env_kwargs(task: str, items: list[str]) -> dict:
    """The env kwargs of task ``task`` (configs/tasks) with ``--env KEY=VALUE`` ``items`` on top; a bad
    task or key is a ValueError naming it."""
    from vfe_env.tasks import load_task

    return {**load_task(task), **parse_env_overrides(items)}


def task_env_or_exit(ap, task: str, items: list[str]) -> tuple[dict, dict]:
    """(:func:`task_env_kwargs`, the parsed ``items`` alone) for the analysis scripts' command lines; a
    bad task or item ends the program through ``ap.error`` (argparse's one-line usage error)."""
    from vfe_env.tasks import load_task

    try:
        overrides = parse_env_overrides(items)
        return {**load_task(task), **overrides}, overrides
    except (ValueError, FileNotFoundError) as err:  # a bad item; a task name with no file
        ap.error(str(err))


def rollout_parser(doc: str, episodes: int, seed: int, workers: int = 1, env_help: str = "env overrides"):
    """The argument parser the frontier-rollout analysis scripts share (``doc``: the script's docstring):
    ``--task``, ``--episodes``, ``--seed`` (the first train-split episode seed), ``--workers``, ``--env``;
    each script adds its own. :func:`check_rollout_args` checks the shared ones."""
    import argparse

    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=doc)
    ap.add_argument("--task", default="multiroom", help="a task of configs/tasks (default: multiroom)")
    ap.add_argument("--episodes", type=int, default=episodes, help="train-split episodes to play")
    ap.add_argument("--seed", type=int, default=seed, help="first train-split episode seed")
    ap.add_argument("--workers", type=int, default=workers)
    ap.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE", help=env_help)
    return ap


def check_rollout_args(ap, args) -> None:
    """``ap.error`` unless ``--episodes`` and ``--workers`` are >= 1."""
    if args.episodes < 1 or args.workers < 1:
        ap.error(f"--episodes and --workers must be >= 1, got {args.episodes} and {args.workers}")


def main(argv: list[str] | None = None) -> int:
    """The ``agents/evaluate.py`` / ``vfe-evaluate-agents`` command line; 0 when the report was written
    (user errors exit with one line naming the file or argument)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", action="append", default=[],
                    help="SB3 model.zip or RLlib checkpoint folder of agents/train_rllib.py (repeatable)")
    ap.add_argument("--baseline", action="append", default=[], choices=sorted(BASELINES))
    ap.add_argument("--baseline-option", action="append", default=[], metavar="KEY=VALUE",
                    help="keyword of every --baseline's constructor, e.g. belief_threshold=0.05 for frontier "
                         "(YAML value; recorded in the report's meta; use --suffix to name the rows)")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--features", default=None, help="override the env's features (vfe|oracle|geometry)")
    ap.add_argument("--checkpoint", default=None, help="encoder checkpoint for the env")
    ap.add_argument("--env", action="append", default=[], metavar="KEY=VALUE", help="env override")
    ap.add_argument("--task", default=None, metavar="NAME|FILE",
                    help="task configuration for every agent's env (configs/tasks/NAME.yaml or a YAML file)")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--stochastic", dest="deterministic", action="store_false", default=None,
                      help="sample policy actions")
    mode.add_argument("--deterministic", dest="deterministic", action="store_true", help="argmax actions")
    ap.add_argument("--add-results", action="append", default=[], metavar="FILE",
                    help="results.json of an earlier run on the same episodes: its agents join the report")
    ap.add_argument("--suffix", default="", metavar="TEXT",
                    help="appended to the name of every agent this run plays (e.g. '+size'), so that its rows can "
                         "be merged with an earlier file's rows of the same agents in another env")
    ap.add_argument("--video", default=None, help="record the first episode of the first agent here")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if not args.policy and not args.baseline and not args.add_results:
        ap.error("give at least one --policy, --baseline or --add-results")
    from vfe.config import ConfigError

    try:
        _main(args)
        return 0
    except (PolicyFileError, FileNotFoundError, ConfigError) as err:  # expected user errors: one line
        sys.exit(f"evaluate.py: error: {err}")


def _task_env(task: str | None) -> dict | None:
    """The env kwargs of ``--task`` (None without it); a bad task is a one-line error naming it."""
    if task is None:
        return None
    from vfe_env.tasks import load_task

    try:
        return load_task(task)
    except ValueError as err:
        sys.exit(f"evaluate.py: error: --task {task}: {err}")


def _with_task(run_env: dict | None, task_env: dict | None, policy: str | None) -> dict | None:
    """A run's env with ``--task``'s keys replacing the run's (printed for ``policy`` when they differ)."""
    if task_env is None:
        return run_env
    run_env = dict(run_env or {})
    changed = sorted(k for k, v in task_env.items() if k in run_env and _json_norm(run_env[k]) != _json_norm(v))
    if policy is not None and changed:
        print(f"{policy}: --task replaces its run's env keys {changed}", file=sys.stderr)
    return {**run_env, **task_env}


def _main(args) -> None:
    from vfe.config import ConfigError

    task_env = _task_env(args.task)
    run_cfg = run_config_of(args.policy[0]) if args.policy else {}
    deterministic = args.deterministic
    if deterministic is None:  # as the run was evaluated during training (default: deterministic)
        deterministic = bool(run_cfg.get("eval", {}).get("deterministic", True))
    overrides = parse_env_overrides(args.env)
    base_env = _with_task(run_cfg.get("env"), task_env, args.policy[0] if args.policy else None)
    kwargs = env_kwargs(base_env, features=args.features, checkpoint=args.checkpoint, **overrides)
    agents, agent_kwargs = {}, {}
    for p in args.policy:
        # a run's model.zip (SB3) or checkpoint/ folder (RLlib, agents/train_rllib.py): named after the run
        name = Path(p).parent.name if Path(p).name in ("model.zip", "checkpoint") else Path(p).stem
        name = name if name not in agents else p
        agents[name] = make_agent(p, args.seed)
        # every policy plays in the env of its own run (its features, room, camera), on the same seeds
        own_env = _with_task(run_config_of(p).get("env"), task_env, p if p != args.policy[0] else None)
        kw = env_kwargs(own_env, features=args.features, checkpoint=args.checkpoint, **overrides)
        if kw != kwargs:
            agent_kwargs[name] = kw
            diff = sorted(k for k in set(kw) | set(kwargs) if kw.get(k) != kwargs.get(k))
            print(f"{name}: evaluated in its own run's env (differs from the first policy's in {diff})",
                  file=sys.stderr)
    baseline_options = parse_baseline_options(args.baseline_option)
    if baseline_options and not args.baseline:
        raise ConfigError("--baseline-option needs a --baseline to apply to")
    agent_options = {}  # each baseline's constructor options (--baseline-option), by row name
    for b in args.baseline:
        agents[b] = make_agent(b, args.seed, **baseline_options)
        if baseline_options:
            agent_options[b] = baseline_options
    if args.suffix:
        agents = {f"{n}{args.suffix}": a for n, a in agents.items()}
        agent_kwargs = {f"{n}{args.suffix}": kw for n, kw in agent_kwargs.items()}
        agent_options = {f"{n}{args.suffix}": o for n, o in agent_options.items()}
    meta = {"task": args.task, "split": kwargs["split"], "seed": args.seed, "episodes": args.episodes,
            "features": kwargs.get("features", "vfe"), "env": kwargs, "policies": args.policy,
            "baselines": args.baseline, "deterministic": deterministic, "agent_env": agent_kwargs,
            "agent_options": agent_options}
    earlier = [_load_results(f) for f in args.add_results]
    if earlier and not agents:  # merge only: this run's episodes are those of the first file
        if args.video:
            sys.exit("evaluate.py: error: --video needs an agent to play (a --policy or --baseline)")
        m0 = earlier[0][1]["meta"]
        meta = {**{k: m0.get(k) for k in ("task", "split", "seed", "episodes", "features", "env")},
                "policies": [], "baselines": [], "deterministic": m0.get("deterministic"), "agent_env": {}}
    names = set(agents)
    for path, payload in earlier:  # checked before the (slow) evaluation
        _check_same_episodes(path, payload["meta"], meta)
        for name in payload["results"]:
            if name in names:
                sys.exit(f"evaluate.py: error: --add-results {path}: agent {name!r} is already in the report")
            names.add(name)
    results = evaluate_agents(agents, kwargs, args.episodes, args.seed, deterministic=deterministic,
                              agent_kwargs=agent_kwargs) if agents else {}
    for path, payload in earlier:
        theirs = payload["meta"]
        for name, res in payload["results"].items():
            results[name] = res
            # the env each added agent played in: its own, else its file's (when that is not this run's)
            env = (theirs.get("agent_env") or {}).get(name) or theirs.get("env")
            if env is not None and _json_norm(env) != _json_norm(meta["env"]):
                meta["agent_env"][name] = env
            if (theirs.get("agent_options") or {}).get(name):
                meta.setdefault("agent_options", {})[name] = theirs["agent_options"][name]
        meta.setdefault("added_results", []).append(str(path))
    if earlier:
        _check_paired(results)
    if args.video:
        first = next(iter(agents.values()))
        meta["video"] = str(record_video(first, kwargs, args.seed, args.video, deterministic))
    paired = paired_differences(results)
    jpath, mpath = write_report(results, args.out, meta, paired)
    print(markdown_table(results))
    print(paired_table(paired))
    print(f"wrote {jpath} and {mpath}" + (f" and {meta['video']}" if args.video else ""))


def _load_results(path: str):
    """(path, payload) of an earlier run's results.json; a missing or foreign file is a one-line error."""
    import json
    from pathlib import Path

    p = Path(path)
    try:
        payload = json.loads(p.read_text())
    except OSError as err:
        sys.exit(f"evaluate.py: error: --add-results {path}: cannot read it ({err.strerror or err})")
    except json.JSONDecodeError as err:
        sys.exit(f"evaluate.py: error: --add-results {path}: not JSON ({err})")
    if not isinstance(payload, dict) or not isinstance(payload.get("results"), dict) or "meta" not in payload:
        sys.exit(f"evaluate.py: error: --add-results {path}: not a results.json of agents/evaluate.py "
                 f"(expected keys 'meta' and 'results')")
    return path, payload


def _json_norm(obj):
    """``obj`` as it reads back from JSON (tuples become lists), for comparing env kwargs with a file's."""
    import json

    return json.loads(json.dumps(obj, default=str))


def _with_env_defaults(env: dict) -> dict:
    """Env kwargs as JSON with every ``vfe_env.EnvConfig`` default filled in (nested ones too): a key
    one run set to its default value and the other left out is the same setting, not a difference."""
    from dataclasses import asdict

    from vfe_env import EnvConfig

    full = _json_norm(asdict(EnvConfig()))
    env = _json_norm(env)
    nested = {k: {**(full.get(k) or {}), **(env.get(k) or {})} for k, v in full.items() if isinstance(v, dict)}
    return {**full, **env, **nested}


def _check_same_episodes(path, theirs: dict, ours: dict) -> None:
    """The earlier run's seed, episode count, split and task are this run's; env keys that differ are
    printed (observation and reward keys may: a policy plays with the inputs it was trained on)."""

    for key in ("seed", "episodes", "split", "task"):
        if theirs.get(key) != ours.get(key):
            sys.exit(f"evaluate.py: error: --add-results {path}: its {key} is {theirs.get(key)!r}, this run's "
                     f"{ours.get(key)!r}; the episodes must be the same")
    a, b = _with_env_defaults(theirs.get("env") or {}), _with_env_defaults(ours.get("env") or {})
    diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    if diff:
        print(f"--add-results {path}: its env differs from this run's in {diff}", file=sys.stderr)


def _episode_keys(res: dict) -> list[tuple]:
    """What identifies each episode an agent played: seed, target class, geodesic start distance."""
    return [(e["seed"], e.get("target_class"), round(float(e.get("geodesic_start_distance", 0.0)), 4))
            for e in res["episodes"]]


def _check_paired(results: dict) -> None:
    """Every agent played the very same episodes (same rooms, targets and starts), not only the same
    seeds: the check that makes merged results pairable."""
    ref_name, ref = next(iter(results.items()))
    want = _episode_keys(ref)
    for name, res in results.items():
        if _episode_keys(res) != want:
            sys.exit(f"evaluate.py: error: agent {name!r} played other episodes than {ref_name!r} (seed, target "
                     f"class or start distance differ): its env's task keys differ; results cannot be paired")


if __name__ == "__main__":
    sys.exit(main())
