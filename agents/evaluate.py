"""Evaluate PPO policies and baselines on the **eval split** (unseen object instances).

    python agents/evaluate.py --policy runs/ppo/default/model.zip --baseline random --baseline heuristic \
        --episodes 50 --seed 0 --out runs/eval/default [--features vfe] [--env key=value ...] \
        [--video runs/eval/default/episode.mp4]

Every agent plays the same N episodes: episode i is ``reset(seed=seed + i)`` of a fresh-seeded env, so
rooms, targets and start poses are identical across agents. The env settings are those of the policy's
run (``config.yaml`` beside ``model.zip``, section ``env``) with ``split="eval"``; ``--features``,
``--checkpoint`` and ``--env key=value`` override them (without a policy: the env defaults).

Reported per agent (``results.json`` and ``results.md``): Success, SPL, SoftSPL, distance_to_goal
(geodesic, m, at the episode's end), episode_length and return, each as mean with a **95 % Student-t
confidence interval** over episodes (``scipy.stats.t.interval``, mean ± t_{0.975, n−1} · s/√n),
clipped to the metric's range (Success, SPL, SoftSPL in [0, 1]; distance, length ≥ 0).
Policies act deterministically (argmax) unless the run was evaluated stochastically during training
(``eval.deterministic: false`` in its config) or ``--stochastic`` is given; sampled actions are seeded
per episode, so every result is reproducible.

``--video PATH`` records the first episode of the first agent. It uses gymnasium's ``RecordVideo``
(``render_mode="rgb_array"``) when moviepy is installed; without moviepy (RecordVideo needs it) it
falls back to an animated GIF written with imageio (or PIL), at PATH with the suffix ``.gif``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import yaml

if __package__ in (None, ""):  # `python agents/evaluate.py`: make `agents` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import vfe_env  # noqa: E402,F401  (registers the env id)
from agents.baselines import BASELINES  # noqa: E402
from vfe.fileio import atomic_write_text  # noqa: E402

METRICS = ("success", "spl", "soft_spl", "distance_to_goal", "episode_length", "return")
METRIC_TITLES = {"success": "Success", "spl": "SPL", "soft_spl": "SoftSPL", "distance_to_goal": "Dist. to goal (m)",
                 "episode_length": "Length", "return": "Return"}
_TUPLE_KEYS = ("room_size", "depth_obs_size", "classes")


# -- env ---------------------------------------------------------------------------------------------
def env_kwargs(cfg_env: dict | None = None, split: str = "eval", **overrides) -> dict:
    """Env kwargs from a config's ``env`` section plus overrides (None values dropped), split forced."""
    kw = {**(cfg_env or {}), **{k: v for k, v in overrides.items() if v is not None}}
    for k in _TUPLE_KEYS:
        if isinstance(kw.get(k), list):
            kw[k] = tuple(kw[k])
    for k in ("robot", "mapper"):
        if isinstance(kw.get(k), dict):
            kw[k] = {a: tuple(b) if isinstance(b, list) else b for a, b in kw[k].items()}
    kw["split"] = split
    return kw


def make_env(kwargs: dict, render_mode: str | None = None) -> gym.Env:
    return gym.make(vfe_env.ENV_ID, render_mode=render_mode, **kwargs)


# -- agents ------------------------------------------------------------------------------------------
class PolicyFileError(ValueError):
    """A policy file is missing, unreadable or not a model of this env; the message names the file."""


def load_policy(path: str | os.PathLike, device: str = "cpu"):
    """An SB3 PPO model from ``path`` (a ``model.zip`` written by train_ppo.py), with errors that name
    the file: missing (SB3 would look for ``model.zip.zip``), not a zip or truncated (SB3 says
    ``AssertionError: No data found``), or its spaces not those of VFEObjectSearch-v0 (checked here
    against :data:`EXPECTED_ACTION_SPACE` and a Dict observation; the shapes are checked against the
    env in :func:`check_observation_space`)."""
    import zipfile

    from stable_baselines3 import PPO

    path = Path(path)
    expected = "an SB3 PPO model.zip written by agents/train_ppo.py"
    if not path.is_file():
        raise FileNotFoundError(f"policy {str(path)!r}: no such file (expected {expected})")
    try:
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
            bad = zf.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as err:
        raise PolicyFileError(f"policy {str(path)!r} is not a readable zip (truncated or corrupt? {err}); "
                              f"expected {expected}") from None
    if bad is not None:
        raise PolicyFileError(f"policy {str(path)!r}: member {bad!r} fails its CRC check (corrupt file); "
                              f"expected {expected}")
    missing = {"data", "policy.pth"} - names
    if missing:
        # a truncated SB3 zip can still open: Python finds the end record of the torch zip nested inside
        raise PolicyFileError(f"policy {str(path)!r} lacks the members {sorted(missing)}: truncated, corrupt or not an "
                              f"SB3 model (expected {expected})")
    try:
        model = PPO.load(str(path), device=device)
    except Exception as err:  # SB3 raises assorted errors (AssertionError, KeyError, pickle errors)
        raise PolicyFileError(f"policy {str(path)!r} could not be loaded by stable_baselines3.PPO "
                              f"({type(err).__name__}: {err}); expected {expected}") from err
    check_policy_spaces(path, model)
    return model


#: the action space of VFEObjectSearch-v0 (STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT)
EXPECTED_ACTION_SPACE = gym.spaces.Discrete(4)


def check_policy_spaces(path, model) -> None:
    """Refuse, naming the file, a policy whose action space is not ``Discrete(4)`` or whose
    observation space is not a Dict with the env's keys (e.g. a CartPole policy), before any episode."""
    act = getattr(model, "action_space", None)
    obs = getattr(model, "observation_space", None)
    if act != EXPECTED_ACTION_SPACE:
        raise PolicyFileError(f"policy {str(path)!r} acts in {act}, VFEObjectSearch-v0 expects "
                              f"{EXPECTED_ACTION_SPACE}: is it a policy of another env?")
    keys = {"target", "landmark_position", "landmark_mask"}
    if not isinstance(obs, gym.spaces.Dict) or not keys <= set(obs.spaces):
        raise PolicyFileError(f"policy {str(path)!r} observes {obs}, VFEObjectSearch-v0 gives a Dict with keys "
                              f"'target', 'landmark_position', 'landmark_mask', ...: is it a policy of another env?")


def run_config_of(policy_path: str | os.PathLike) -> dict:
    """The ``config.yaml`` written by train_ppo.py beside a model (or in its parent folder), or {}."""
    p = Path(policy_path).resolve()
    for d in (p.parent, p.parent.parent):
        if (d / "config.yaml").is_file():
            return yaml.safe_load((d / "config.yaml").read_text()) or {}
    return {}


def make_agent(spec: str, seed: int = 0):
    """'random' | 'heuristic' | a path to an SB3 model.zip -> an object with ``predict``."""
    if spec in BASELINES:
        return BASELINES[spec](seed=seed)
    return load_policy(spec)


def _reset_agent(agent, seed: int):
    if hasattr(agent, "reset") and not hasattr(agent, "policy"):
        agent.reset(seed=seed)


# -- episodes ----------------------------------------------------------------------------------------
def run_episode(agent, env: gym.Env, seed: int, deterministic: bool = True, on_step=None) -> dict:
    """One episode from ``reset(seed=seed)``; returns the per-episode metrics.

    A stochastic SB3 policy samples from torch's global generator: it is seeded with ``seed`` inside
    ``torch.random.fork_rng`` so the episode is reproducible and the caller's RNG state is untouched.
    """
    if deterministic or not hasattr(agent, "policy"):
        return _play(agent, env, seed, deterministic, on_step)
    import torch

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return _play(agent, env, seed, deterministic, on_step)


def policy_obs_keys(agent) -> tuple | None:
    """The observation keys an SB3 policy was trained on (None for the baselines): a policy saved
    before the env gained a key (e.g. ``last_action``) gets the observation without it."""
    space = getattr(agent, "observation_space", None)
    if isinstance(space, gym.spaces.Dict) and hasattr(agent, "policy"):
        return tuple(space.spaces)
    return None


def _play(agent, env: gym.Env, seed: int, deterministic: bool, on_step) -> dict:
    _reset_agent(agent, seed)
    keys = policy_obs_keys(agent)
    if keys is not None and not set(keys) <= set(env.observation_space.spaces):
        raise ValueError(f"the policy needs observation keys {sorted(set(keys) - set(env.observation_space.spaces))} "
                         f"that this env does not provide (check include_depth / include_action_history)")
    obs, info = env.reset(seed=seed)
    start, ret, length = True, 0.0, 0
    while True:
        o = obs if keys is None else {k: obs[k] for k in keys}
        action, _ = agent.predict(o, episode_start=np.array([start]), deterministic=deterministic)
        obs, r, term, trunc, info = env.step(int(np.asarray(action).reshape(-1)[0]))
        ret += float(r)
        length += 1
        start = False
        if on_step is not None:
            on_step()
        if term or trunc:
            break
    return {"seed": int(seed), "success": float(info["is_success"]), "spl": float(info["spl"]),
            "soft_spl": float(info["soft_spl"]), "distance_to_goal": float(info["distance_to_goal"]),
            "episode_length": float(length), "return": ret, "target_class": info["target_class"],
            "geodesic_start_distance": float(info["geodesic_start_distance"])}


def episode_seeds(n: int, seed: int) -> list[int]:
    return [int(seed) + i for i in range(n)]


def evaluate_agent(agent, env: gym.Env, seeds: list[int], deterministic: bool = True) -> list[dict]:
    return [run_episode(agent, env, s, deterministic) for s in seeds]


def confidence_interval(values, level: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high): Student-t interval mean ± t_{(1+level)/2, n−1} · s/√n (degenerate if n < 2)."""
    from scipy import stats

    v = np.asarray(values, dtype=np.float64)
    mean = float(v.mean()) if len(v) else float("nan")
    if len(v) < 2 or float(v.std(ddof=1)) == 0.0:
        return mean, mean, mean
    lo, hi = stats.t.interval(level, len(v) - 1, loc=mean, scale=float(v.std(ddof=1)) / math.sqrt(len(v)))
    return mean, float(lo), float(hi)


# the t-interval is clipped to each metric's range (a proportion's interval can cross 0 or 1)
METRIC_RANGE = {"success": (0.0, 1.0), "spl": (0.0, 1.0), "soft_spl": (0.0, 1.0),
                "distance_to_goal": (0.0, math.inf), "episode_length": (0.0, math.inf), "return": (-math.inf, math.inf)}


def summarise(episodes: list[dict], level: float = 0.95) -> dict:
    out = {"n_episodes": len(episodes)}
    for m in METRICS:
        mean, lo, hi = confidence_interval([e[m] for e in episodes], level)
        a, b = METRIC_RANGE[m]
        out[m] = {"mean": mean, "ci_low": max(lo, a), "ci_high": min(hi, b)}
    return out


def check_observation_space(name: str, agent, env: gym.Env) -> None:
    """A clear error when a policy was trained on observations of other shapes than ``env`` gives
    (other features, slots or camera), or acts in another action space, instead of SB3's shape
    error deep inside ``predict``."""
    space = getattr(agent, "observation_space", None)
    if space is None or not hasattr(agent, "policy"):
        return
    env_space = env.observation_space
    if getattr(agent, "action_space", env.action_space) != env.action_space:
        raise ValueError(f"policy {name!r} acts in {agent.action_space}, this env in {env.action_space}")
    if not hasattr(space, "spaces"):
        raise ValueError(f"policy {name!r} observes {space}, this env gives a Dict {sorted(env_space.spaces)}")
    for k, sub in space.spaces.items():
        if k not in env_space.spaces:
            raise ValueError(f"policy {name!r}: its observation {k!r} is not in this env's observations "
                             f"{sorted(env_space.spaces)}")
        if tuple(env_space[k].shape) != tuple(sub.shape):
            raise ValueError(f"policy {name!r}: observation {k!r} has shape {tuple(env_space[k].shape)} in this "
                             f"env but {tuple(sub.shape)} in training: was it trained with other env settings "
                             f"(features, n_slots, camera)? Give it its run's config.yaml beside model.zip")


def evaluate_agents(agents: dict, kwargs: dict, episodes: int, seed: int, deterministic: bool = True,
                    agent_kwargs: dict | None = None) -> dict:
    """{name: agent} -> {name: {"summary": ..., "episodes": [...]}} on the same seeded episodes.

    ``agent_kwargs`` ({name: env kwargs}) gives an agent an env of its own, e.g. a policy trained
    with ``features="geometry"`` next to ``"vfe"`` ones: the seeds fix rooms, objects, targets and
    starts whatever the features, so the episodes are still the same; the others use ``kwargs``."""
    seeds = episode_seeds(episodes, seed)
    envs: dict[str, gym.Env] = {}
    results = {}
    try:
        for name, agent in agents.items():
            kw = (agent_kwargs or {}).get(name, kwargs)
            key = json.dumps(kw, sort_keys=True, default=str)
            if key not in envs:
                envs[key] = make_env(kw)
            check_observation_space(name, agent, envs[key])
            t0 = time.perf_counter()
            eps = evaluate_agent(agent, envs[key], seeds, deterministic)
            results[name] = {"summary": summarise(eps), "episodes": eps,
                             "wall_s": round(time.perf_counter() - t0, 2)}
    finally:
        for env in envs.values():
            env.close()
    return results


PAIRED_METRICS = ("success", "spl", "soft_spl")


def paired_differences(results: dict, reference: str | None = None, level: float = 0.95) -> dict:
    """``reference`` (default: the first agent) minus every other agent, episode by episode.

    Every agent plays the same seeded episodes (same rooms, objects, targets and starts), so the
    per-episode differences are paired: their t-interval is much tighter than comparing two
    independent intervals. For each metric: mean difference, its interval and the two-sided
    p-value of the paired t-test (``scipy.stats.ttest_rel``); {} with fewer than two agents."""
    from scipy import stats

    names = list(results)
    if len(names) < 2:
        return {}
    ref = reference or names[0]
    a_eps = results[ref]["episodes"]
    out = {}
    for name in names:
        if name == ref:
            continue
        b_eps = results[name]["episodes"]
        if [e.get("seed") for e in a_eps] != [e.get("seed") for e in b_eps]:
            raise ValueError(f"paired_differences: {ref!r} and {name!r} did not play the same episodes")
        row = {}
        for m in PAIRED_METRICS:
            a = np.array([e[m] for e in a_eps], dtype=np.float64)
            b = np.array([e[m] for e in b_eps], dtype=np.float64)
            mean, lo, hi = confidence_interval(a - b, level)
            p = float(stats.ttest_rel(a, b).pvalue) if len(a) > 1 and np.any(a != b) else 1.0
            row[m] = {"mean": mean, "ci_low": lo, "ci_high": hi, "p_value": p}
        out[f"{ref} - {name}"] = row
    return out


def paired_table(paired: dict) -> str:
    if not paired:
        return ""
    head = "| difference | " + " | ".join(METRIC_TITLES[m] for m in PAIRED_METRICS) + " |"
    rows = [head, "|" + "---|" * (len(PAIRED_METRICS) + 1)]
    for name, r in paired.items():
        cells = [f"{r[m]['mean']:+.3f} [{r[m]['ci_low']:+.3f}, {r[m]['ci_high']:+.3f}] p={r[m]['p_value']:.3f}"
                 for m in PAIRED_METRICS]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


# -- reports -----------------------------------------------------------------------------------------
def _atomic_write(path: Path, text: str):
    atomic_write_text(path, text)


def markdown_table(results: dict) -> str:
    head = "| agent | " + " | ".join(METRIC_TITLES[m] for m in METRICS) + " |"
    rows = [head, "|" + "---|" * (len(METRICS) + 1)]
    for name, r in results.items():
        s = r["summary"]
        cells = [f"{s[m]['mean']:.3f} [{s[m]['ci_low']:.3f}, {s[m]['ci_high']:.3f}]" for m in METRICS]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


def write_report(results: dict, out: str | os.PathLike, meta: dict, paired: dict | None = None) -> tuple[Path, Path]:
    """results.json and results.md in ``out``; ``paired`` defaults to :func:`paired_differences`."""
    out = Path(out)
    n = next(iter(results.values()))["summary"]["n_episodes"] if results else 0
    if paired is None:
        paired = paired_differences(results)
    payload = {"meta": {**meta, "ci": "95% Student-t interval over episodes (scipy.stats.t.interval)"},
               "results": results, "paired": paired}
    _atomic_write(out / "results.json", json.dumps(payload, indent=2))
    md = (f"# Evaluation on split={meta.get('split', 'eval')} ({n} episodes, seeds {meta.get('seed')}…, "
          f"features={meta.get('features')})\n\nmean [95% t-interval]\n\n" + markdown_table(results))
    if paired:
        md += ("\nPaired differences on the same episodes (mean [95% t-interval], paired t-test p):\n\n"
               + paired_table(paired))
    _atomic_write(out / "results.md", md)
    return out / "results.json", out / "results.md"


# -- video -------------------------------------------------------------------------------------------
def record_video(agent, kwargs: dict, seed: int, path: str | os.PathLike, deterministic: bool = True) -> Path:
    """Record one episode; mp4 via RecordVideo (needs moviepy), else an animated GIF (imageio/PIL)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    env = make_env(kwargs, render_mode="rgb_array")
    try:
        from gymnasium.wrappers import RecordVideo

        folder = Path(tempfile.mkdtemp(dir=path.parent, prefix=".video.")) / "rec"  # RecordVideo creates it
        try:
            rec = RecordVideo(env, str(folder), episode_trigger=lambda e: e == 0, name_prefix="episode",
                              disable_logger=True)
        except gym.error.DependencyNotInstalled:  # moviepy missing: fall back to a GIF below
            shutil.rmtree(folder.parent, ignore_errors=True)
            rec = None
        if rec is not None:
            run_episode(agent, rec, seed, deterministic)
            rec.close()
            videos = sorted(folder.glob("*.mp4"))
            if videos:
                final = path.with_suffix(".mp4")
                os.replace(videos[0], final)
                shutil.rmtree(folder.parent, ignore_errors=True)
                return final
            shutil.rmtree(folder.parent, ignore_errors=True)
        # GIF fallback: RecordVideo writes through moviepy; without it we collect frames ourselves
        frames = [None]

        def grab():
            frames.append(env.render())

        run_episode(agent, env, seed, deterministic, on_step=grab)
        env.reset(seed=seed)
        frames[0] = env.render()  # the first frame is the start view of the same seeded episode
        final = path.with_suffix(".gif")
        fps = env.metadata.get("render_fps", 4)
        try:
            import imageio.v2 as imageio

            imageio.mimsave(final, frames, duration=1000.0 / fps, loop=0)
        except ImportError:
            from PIL import Image

            ims = [Image.fromarray(f) for f in frames]
            ims[0].save(final, save_all=True, append_images=ims[1:], duration=int(1000 / fps), loop=0)
        return final
    finally:
        env.close()


# -- CLI ---------------------------------------------------------------------------------------------
def parse_env_overrides(items: list[str]) -> dict:
    """``--env KEY=VALUE`` items -> env kwargs, through :mod:`vfe.config` (YAML 1.2 values: ``1e-3`` is a
    number); a key that is not a ``vfe_env.EnvConfig`` field is a ConfigError naming the valid ones."""
    from vfe.config import apply_overrides
    from vfe_env import EnvConfig

    return apply_overrides({}, [f"env.{it}" for it in items], {"env": EnvConfig}).get("env", {})


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", action="append", default=[], help="SB3 model.zip (repeatable)")
    ap.add_argument("--baseline", action="append", default=[], choices=sorted(BASELINES))
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--features", default=None, help="override the env's features (vfe|oracle|geometry)")
    ap.add_argument("--checkpoint", default=None, help="encoder checkpoint for the env")
    ap.add_argument("--env", action="append", default=[], metavar="KEY=VALUE", help="env override")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--stochastic", dest="deterministic", action="store_false", default=None,
                      help="sample policy actions")
    mode.add_argument("--deterministic", dest="deterministic", action="store_true", help="argmax actions")
    ap.add_argument("--video", default=None, help="record the first episode of the first agent here")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if not args.policy and not args.baseline:
        ap.error("give at least one --policy or --baseline")
    from vfe.config import ConfigError

    try:
        _main(args)
    except (PolicyFileError, FileNotFoundError, ConfigError) as err:  # expected user errors: one line
        sys.exit(f"evaluate.py: error: {err}")


def _main(args) -> None:
    run_cfg = run_config_of(args.policy[0]) if args.policy else {}
    deterministic = args.deterministic
    if deterministic is None:  # as the run was evaluated during training (default: deterministic)
        deterministic = bool(run_cfg.get("eval", {}).get("deterministic", True))
    overrides = parse_env_overrides(args.env)
    kwargs = env_kwargs(run_cfg.get("env"), features=args.features, checkpoint=args.checkpoint, **overrides)
    agents, agent_kwargs = {}, {}
    for p in args.policy:
        name = Path(p).parent.name if Path(p).name == "model.zip" else Path(p).stem
        name = name if name not in agents else p
        agents[name] = make_agent(p, args.seed)
        # every policy plays in the env of its own run (its features, room, camera), on the same seeds
        kw = env_kwargs(run_config_of(p).get("env"), features=args.features, checkpoint=args.checkpoint,
                        **overrides)
        if kw != kwargs:
            agent_kwargs[name] = kw
            diff = sorted(k for k in set(kw) | set(kwargs) if kw.get(k) != kwargs.get(k))
            print(f"{name}: evaluated in its own run's env (differs from the first policy's in {diff})",
                  file=sys.stderr)
    for b in args.baseline:
        agents[b] = make_agent(b, args.seed)
    results = evaluate_agents(agents, kwargs, args.episodes, args.seed, deterministic=deterministic,
                              agent_kwargs=agent_kwargs)
    meta = {"split": kwargs["split"], "seed": args.seed, "episodes": args.episodes,
            "features": kwargs.get("features", "vfe"), "env": kwargs, "policies": args.policy,
            "baselines": args.baseline, "deterministic": deterministic, "agent_env": agent_kwargs}
    if args.video:
        first = next(iter(agents.values()))
        meta["video"] = str(record_video(first, kwargs, args.seed, args.video, deterministic))
    paired = paired_differences(results)
    jpath, mpath = write_report(results, args.out, meta, paired)
    print(markdown_table(results))
    print(paired_table(paired))
    print(f"wrote {jpath} and {mpath}" + (f" and {meta['video']}" if args.video else ""))


if __name__ == "__main__":
    main()
