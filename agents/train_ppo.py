"""Train PPO on ``VFEObjectSearch-v0`` with the landmark-set features extractor.

    python agents/train_ppo.py [--config configs/ppo/default.yaml] [key=value ...] [--n-envs N]
                               [--seed S] [--out DIR] [--resume]

(``vfe-train-ppo`` is the same command; both need the package installed, ``pip install -e .``, which
makes ``agents`` importable from any directory.)

Every hyper-parameter lives in the YAML config; ``key=value`` overrides use dotted keys into it (the value
is parsed as YAML), e.g. ``total_timesteps=2000 env.features=geometry ppo.learning_rate=1e-3``. Keys under
``env`` are ``VFEObjectSearch-v0`` arguments (any field of ``vfe_env.EnvConfig``).

The script reads top to bottom: config -> vector envs -> PPO -> callbacks -> learn -> save. Written to
``--out`` (default: the config's ``out``):

    config.yaml           the resolved config (with the command line)
    model.zip             the final policy (SB3 ``PPO.load``-able)
    checkpoints/          ppo_<steps>_steps.zip every ``checkpoint.freq`` env steps (``--resume`` uses the last)
    tb/                   TensorBoard: SB3's rollout/train scalars, train_episodes/{success_rate,spl,soft_spl}
                          over the last 100 training episodes, eval/{success_rate,spl,soft_spl,...}
    train_episodes.csv    timestep, success, spl, soft_spl, length, return of every training episode
    evals.json            every evaluation (timestep, mean and 95% interval of each metric: Wilson for
                          success, Student-t for the others, see agents.stats) + the random agent
    learning_curve.png    success rate and SPL vs timesteps: training episodes (rolling mean), eval points

Evaluations run on the **eval split** (``split="eval"``: object instances unseen in training) on the
same ``eval.episodes`` seeded episodes each time, at the start (untrained policy), every ``eval.freq``
env steps and at the end; the random agent is evaluated once on the same episodes as a reference line.
Files the script writes itself are written atomically (temp file + ``os.replace``); SB3's own
checkpoints are saved to a temp name and renamed too.

Pitfalls handled: the seed goes into ``PPO(seed=...)`` and ``make_vec_env(seed=...)``; with
``n_envs > 1`` a ``SubprocVecEnv`` with ``start_method="spawn"`` is used, the env id is
``"vfe_env:VFEObjectSearch-v0"`` so every spawned worker imports ``vfe_env`` (which registers it), env
kwargs are plain picklable values, and the entry point sits under ``if __name__ == "__main__":``. No
``VecNormalize``: the extractor rescales the bounded observation itself, masks are never normalised.
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import math
import os
import re
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from agents.callbacks import (
    AtomicCheckpointCallback,
    CriticWarmupCallback,
    EpisodeStatsCallback,
    SearchEvalCallback,
)
from agents.rollout import ENV_ENTRY, env_kwargs, episode_seeds, evaluate_agent, make_env
from agents.stats import summarise
from vfe.fileio import atomic_write_text

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = REPO / "configs" / "ppo" / "default.yaml"
CKPT_RE = re.compile(r"ppo_(\d+)_steps\.zip$")


# -- config ------------------------------------------------------------------------------------------
#: ``PPO`` arguments the script sets itself (not config keys).
PPO_SET_BY_SCRIPT = ("policy", "env", "seed", "device", "policy_kwargs", "tensorboard_log", "verbose",
                     "_init_setup_model")


def config_schema() -> dict:
    """What a PPO config may hold (:mod:`vfe.config` schema): the top-level run keys with their types,
    ``env`` = the fields of ``vfe_env.EnvConfig``, ``ppo`` = the keyword arguments of
    ``stable_baselines3.PPO`` (less those the script sets), ``policy.extractor`` = the arguments of
    :class:`agents.extractors.LandmarkSetExtractor`; ``bc`` (and its ``teacher``) is open."""
    from stable_baselines3 import PPO

    from agents.extractors import LandmarkSetExtractor
    from vfe.config import Key, signature_schema
    from vfe_env import EnvConfig

    return {
        "seed": Key(0, int, "seeds PPO, the envs and the episodes", lo=0),
        "n_envs": Key(2, int, "parallel envs (SubprocVecEnv when > 1)", lo=1),
        "total_timesteps": Key(50_000, int, "env steps to train", lo=1),
        "torch_threads": Key(1, int, "torch threads per process", lo=1),
        "device": Key("cpu", str, "torch device of the policy"),
        "progress_bar": Key(True, bool, "SB3's progress bar"),
        "verbose": Key(0, int, "SB3 verbosity", lo=0, hi=2),
        "out": Key("runs/ppo/default", str, "output folder"),
        "command": Key(None, str, "the command line (written by the script into config.yaml)"),
        # a named task of configs/tasks (vfe_env.load_task) or its YAML file: the env keys the env
        # section starts from; the env section's own keys (and env.* overrides) replace them
        "task": Key(None, str, "configs/tasks name or YAML file the env section starts from"),
        "env": EnvConfig,
        "ppo": signature_schema(PPO, exclude=PPO_SET_BY_SCRIPT),
        "policy": {"net_arch": None,  # SB3 net_arch of the heads: a list or {pi: [...], vf: [...]}
                   "activation": Key("Tanh", str, "torch.nn activation class name of the heads"),
                   "extractor": signature_schema(LandmarkSetExtractor, exclude=("observation_space",)),
                   # the frontier rule as a fixed logit prior (agents/prior_policy.py); needs 'options'
                   "teacher_prior": None},
        "bc": None,
        "options": None,  # decision-level training (agents/options.py): OptionExecutor keyword arguments
        "eval": {"episodes": Key(20, int, "seeded eval-split episodes per evaluation", lo=1),
                 "seed": Key(10_000, int, "seed of the first eval episode", lo=0),
                 "freq": Key(10_000, int, "env steps between evaluations", lo=1),
                 "deterministic": Key(True, bool, "deterministic actions in evaluation")},
        "checkpoint": {"freq": Key(10_000, int, "env steps between checkpoints", lo=1)},
    }


def with_task(task: str, env: dict, path) -> dict:
    """The env keys of ``task`` (:func:`vfe_env.tasks.load_task`), replaced by those of ``env`` (a
    ``robot`` section key by key): what the run's env is, written out in its config.yaml."""
    from vfe.config import ConfigError
    from vfe_env.tasks import load_task

    try:
        base = load_task(task)
    except (FileNotFoundError, ValueError) as err:
        raise ConfigError(f"{path}: task: {err}") from err
    base = {k: list(v) if isinstance(v, tuple) else v for k, v in base.items()}  # as YAML writes them
    robot = {**(base.get("robot") or {}), **(env.get("robot") or {})}
    return {**base, **env, **({"robot": robot} if robot else {})}


def load_config(path: str | os.PathLike | None, overrides: list[str] = ()) -> dict:
    """The YAML file (YAML 1.2 numbers: ``5e-4`` is a float), then dotted ``key=value`` overrides ->
    config dict, every key checked against :func:`config_schema` (:mod:`vfe.config`): an unknown key
    is a :class:`vfe.config.ConfigError` naming it and the valid ones, e.g. ``ppo.target_kl=0.02``
    is accepted (a PPO argument) and ``ppo.not_an_arg=1`` refused."""
    from vfe.config import ConfigError, load_config_file

    path = Path(path or DEFAULT_CONFIG)
    cfg = load_config_file(path, overrides, config_schema(), ("env", "ppo", "policy", "eval", "checkpoint"),
                           "PPO config")
    if cfg.get("task") is not None:
        cfg["env"] = with_task(cfg["task"], cfg.get("env") or {}, path)
    for sec in ("bc", "options"):
        if cfg.get(sec) is not None and not isinstance(cfg[sec], dict):
            raise ConfigError(f"{path}: section {sec!r} must be a mapping")
    if cfg.get("options") is not None:
        allowed = {"max_option_steps", "view_distance", "interrupt_delta", "belief_threshold", "stop_distance",
                   "blocked_stop_distance", "inflation", "relaxed_inflation", "lookahead", "min_frontier_distance",
                   "scan_turns"}
        bad = sorted(set(cfg["options"]) - allowed)
        if bad:
            raise ConfigError(f"{path}: options keys {bad} unknown; valid: {sorted(allowed)}")
        if not (cfg.get("env") or {}).get("include_depth", False):
            raise ConfigError(f"{path}: the options section plans on a map built from depth: set "
                              "env.include_depth: true")
        from agents.options import OptionExecutor

        try:  # values checked here, not first inside the spawned env workers
            OptionExecutor(n_slots=int((cfg.get("env") or {}).get("n_slots", 8)), **cfg["options"])
        except (TypeError, ValueError) as err:
            raise ConfigError(f"{path}: options: {err}") from None
    prior = (cfg.get("policy") or {}).get("teacher_prior")
    if prior is not None:
        if not isinstance(prior, dict):
            raise ConfigError(f"{path}: policy.teacher_prior must be a mapping (prior_logit, belief_threshold, "
                              "pointer)")
        bad = sorted(set(prior) - {"prior_logit", "belief_threshold", "pointer"})
        if bad:
            raise ConfigError(f"{path}: policy.teacher_prior keys {bad} unknown; valid: ['belief_threshold', "
                              "'pointer', 'prior_logit']")
        if not isinstance(prior.get("pointer", False), bool):
            raise ConfigError(f"{path}: policy.teacher_prior.pointer must be true or false, got {prior['pointer']!r}")
        codes = ((cfg.get("policy") or {}).get("extractor") or {}).get("slot_codes", 0)
        if prior.get("pointer") and not (isinstance(codes, int) and not isinstance(codes, bool) and codes > 0):
            raise ConfigError(f"{path}: policy.teacher_prior.pointer scores the slot codes: set "
                              f"policy.extractor.slot_codes to an integer > 0, got {codes!r}")
        if cfg.get("options") is None:
            raise ConfigError(f"{path}: policy.teacher_prior is a prior over options: add an 'options' section")
        for key, lo in (("prior_logit", 0.0), ("belief_threshold", 0.0)):
            v = prior.get(key, lo)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and float(v) >= lo):
                raise ConfigError(f"{path}: policy.teacher_prior.{key} must be a number >= {lo}, got {v!r}")
        # the rule of the prior and the executor's interrupts (a crossing of the threshold) must agree
        t_prior, t_opts = (float(d.get("belief_threshold", 0.5)) for d in (prior, cfg["options"]))
        if t_prior != t_opts:
            raise ConfigError(f"{path}: policy.teacher_prior.belief_threshold ({t_prior}) differs from "
                              f"options.belief_threshold ({t_opts}, the interrupts' threshold): set both")
    return cfg


# -- learning curve ----------------------------------------------------------------------------------
def plot_learning_curve(history: list[dict], evals: list[dict], path: Path, window: int = 50) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, key, title in ((axes[0], "success", "success rate"), (axes[1], "spl", "SPL")):
        if history:
            t = np.array([r["timestep"] for r in history])
            v = np.array([r[key] for r in history], float)
            w = max(1, min(window, len(v)))
            roll = np.convolve(v, np.ones(w) / w, mode="valid")
            ax.plot(t[w - 1:], roll, color="C0", label=f"train episodes (rolling mean of {w})")
        ppo = [e for e in evals if e["agent"] == "ppo"]
        if ppo:
            t = np.array([e["timestep"] for e in ppo])
            m = np.array([e[key]["mean"] for e in ppo])
            err = np.array([[e[key]["mean"] - e[key]["ci_low"] for e in ppo],
                            [e[key]["ci_high"] - e[key]["mean"] for e in ppo]])
            ax.errorbar(t, m, yerr=err, fmt="o-", color="C1", capsize=3, label="eval split (95% CI)")
        for e in evals:
            if e["agent"] in ("random", "heuristic"):
                ax.axhline(e[key]["mean"], color="grey" if e["agent"] == "random" else "C2", ls="--",
                           label=f"{e['agent']} agent (eval split)")
        ax.set_xlabel("timesteps")
        ax.set_ylabel(title)
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".partial_{path.name}")
    fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    os.replace(tmp, path)


# -- main --------------------------------------------------------------------------------------------
def last_checkpoint(folder: Path) -> tuple[Path | None, int]:
    found = [(int(m.group(1)), p) for p in folder.glob("ppo_*_steps.zip") if (m := CKPT_RE.search(p.name))]
    if not found:
        return None, 0
    steps, p = max(found)
    return p, steps


#: ``bc.teacher_agent`` values: the scripted agents a policy can be cloned from
TEACHERS = ("heuristic", "frontier", "frontier_options")


def check_resumed_policy(policy, cfg: dict, ckpt) -> None:
    """--resume continues the checkpoint's policy, whose settings were saved with it: refuse a config
    whose ``policy.teacher_prior`` (β, threshold, pointer head) says otherwise, rather than ignore it."""
    from agents.prior_policy import TeacherPriorPolicy
    from vfe.config import ConfigError

    prior = (cfg.get("policy") or {}).get("teacher_prior")
    is_prior = isinstance(policy, TeacherPriorPolicy)
    if (prior is not None) != is_prior:
        raise ConfigError(f"--resume: {ckpt} holds a {type(policy).__name__}, but the config "
                          f"{'sets' if prior is not None else 'has no'} policy.teacher_prior: resume with the "
                          "run's own config, or start a new run (another --out)")
    if not is_prior:
        return
    import inspect

    defaults = inspect.signature(TeacherPriorPolicy.__init__).parameters  # the policy's own defaults
    want = {k: type(defaults[k].default)(prior.get(k, defaults[k].default))
            for k in ("prior_logit", "belief_threshold", "pointer")}
    have = {k: getattr(policy, k) for k in want}
    bad = {k: (have[k], want[k]) for k in want if have[k] != want[k]}
    if bad:
        raise ConfigError(f"--resume: {ckpt} was trained with policy.teacher_prior "
                          + ", ".join(f"{k}={h!r}" for k, (h, _) in bad.items()) + "; the config asks "
                          + ", ".join(f"{k}={w!r}" for k, (_, w) in bad.items())
                          + ": a resumed run keeps its policy; start a new run (another --out) to change it")


def make_teacher(bc: dict, cfg: dict, train_kw: dict):
    """The ``bc.teacher_agent`` (:data:`TEACHERS`; default "heuristic") with ``bc.teacher`` as its keyword
    arguments: :class:`agents.baselines.HeuristicAgent` or :class:`agents.frontier.FrontierAgent` (which
    maps from the depth observation, so the env needs ``include_depth: true``, and gets the env's robot)."""
    from vfe.config import ConfigError

    name = bc.get("teacher_agent", "heuristic")
    kwargs = dict(bc.get("teacher") or {})
    if cfg.get("options") is not None and name != "frontier_options":
        raise ConfigError(f"with an 'options' section the policy picks options: bc.teacher_agent must be "
                          f"frontier_options, got {name!r}")
    if name == "heuristic":
        from agents.baselines import HeuristicAgent

        return HeuristicAgent(seed=int(cfg["seed"]), **kwargs)
    if name == "frontier":
        if not train_kw.get("include_depth", False):
            raise ConfigError("bc.teacher_agent=frontier builds its map from the depth observation: set "
                              "env.include_depth: true")
        from agents.frontier import FrontierAgent

        return FrontierAgent(robot=train_kw.get("robot"), seed=int(cfg["seed"]), **kwargs)
    if name == "frontier_options":
        if cfg.get("options") is None:
            raise ConfigError("bc.teacher_agent=frontier_options decides among options: add an 'options' section")
        from agents.options import FrontierOptionTeacher

        return FrontierOptionTeacher(**kwargs)
    raise ConfigError(f"bc.teacher_agent must be one of {TEACHERS}, got {name!r}")


def bc_warm_start(model, cfg: dict, train_kw: dict, out: Path) -> dict:
    """Behaviour-cloning warm start (config section ``bc``, see :mod:`agents.imitation`):
    ``bc.episodes`` teacher episodes on the training split (seeds ``bc.seed + i``, disjoint from the
    eval seeds), then ``bc.epochs`` of supervised pre-training of actor and critic. Writes bc.json."""
    from agents.imitation import collect_demonstrations, pretrain_policy

    bc = cfg["bc"]
    t0 = time.perf_counter()
    teacher = make_teacher(bc, cfg, train_kw)
    env = make_train_env(train_kw, cfg)
    try:
        demos = collect_demonstrations(env, teacher, episode_seeds(int(bc["episodes"]), int(bc.get("seed", 50_000))),
                                       gamma=float(cfg["ppo"].get("gamma", 0.99)))
    finally:
        env.close()
    t_collect = time.perf_counter() - t0
    eps = demos["episodes"]
    print(f"[bc] {len(eps)} teacher episodes, {len(demos['actions'])} steps in {t_collect:.0f} s: "
          f"success {np.mean([e['success'] for e in eps]):.2f} spl {np.mean([e['spl'] for e in eps]):.3f}",
          flush=True)
    hist = pretrain_policy(model.policy, demos, epochs=int(bc.get("epochs", 10)),
                           batch_size=int(bc.get("batch_size", 256)), lr=float(bc.get("learning_rate", 1e-3)),
                           vf_coef=float(bc.get("vf_coef", 0.5)), seed=int(cfg["seed"]))
    report = {"teacher": bc.get("teacher_agent", "heuristic"), "teacher_kwargs": dict(bc.get("teacher") or {}),
              "episodes": len(eps), "steps": int(len(demos["actions"])),
              "teacher_success": float(np.mean([e["success"] for e in eps])),
              "teacher_spl": float(np.mean([e["spl"] for e in eps])),
              "collect_s": round(t_collect, 1), "epochs": hist, "wall_s": round(time.perf_counter() - t0, 1)}
    atomic_write_text(out / "bc.json", json.dumps(report, indent=2))
    model.save(out / ".partial_bc_model.zip")  # the clone alone, to measure what the RL stage adds
    os.replace(out / ".partial_bc_model.zip", out / "bc_model.zip")
    return report


def make_train_env(kwargs: dict, cfg: dict):
    """One env of the run: ``VFEObjectSearch-v0``, at the decision level (:class:`agents.options.OptionEnv`)
    when the config has an ``options`` section."""
    env = make_env(kwargs)
    if cfg.get("options") is not None:
        from agents.options import wrap_option_env

        env = wrap_option_env(env, cfg["options"])
    return env


def train(cfg: dict, out: str | os.PathLike, resume: bool = False, command: str | None = None) -> dict:
    """Train with a resolved config; returns {"model": path, "evals": [...], ...}."""
    os.environ.setdefault("OMP_NUM_THREADS", str(cfg.get("torch_threads", 1)))  # spawned workers inherit it
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from agents.baselines import HeuristicAgent, RandomAgent
    from agents.extractors import LandmarkSetExtractor

    torch.set_num_threads(int(cfg.get("torch_threads", 1)))
    out = Path(out)
    ckpt_dir = out / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    seed, n_envs, total = int(cfg["seed"]), int(cfg["n_envs"]), int(cfg["total_timesteps"])
    cfg = copy.deepcopy(cfg)
    cfg["command"] = command
    atomic_write_text(out / "config.yaml", yaml.safe_dump(cfg, sort_keys=False))

    # envs: training split for learning, eval split (unseen instances) for evaluation. make_vec_env wraps
    # each env in Monitor (info["episode"] at episode ends), so no VecMonitor on top (it would only
    # overwrite the same statistics).
    train_kw = env_kwargs(cfg["env"], split="train")
    if int((cfg.get("bc") or {}).get("episodes", 0)) > 0 and not resume:
        make_teacher(cfg["bc"], cfg, train_kw)  # a bad teacher fails here, before any env process starts
    vec_cls = SubprocVecEnv if n_envs > 1 else DummyVecEnv
    vec_kwargs = {"start_method": "spawn"} if n_envs > 1 else None
    wrap = {}
    if cfg.get("options") is not None:
        from agents.options import wrap_option_env

        wrap = {"wrapper_class": wrap_option_env, "wrapper_kwargs": {"options": cfg["options"]}}
    venv = make_vec_env(ENV_ENTRY, n_envs=n_envs, seed=seed, env_kwargs=train_kw, vec_env_cls=vec_cls,
                        vec_env_kwargs=vec_kwargs, **wrap)
    eval_env = make_train_env(env_kwargs(cfg["env"], split="eval"), cfg)
    ref_env = make_env(env_kwargs(cfg["env"], split="eval")) if wrap else eval_env
    seeds = episode_seeds(int(cfg["eval"]["episodes"]), int(cfg["eval"]["seed"]))

    # PPO with the landmark-set extractor
    pol = cfg["policy"]
    ext = dict(pol.get("extractor", {}))
    for k in ("phi_hidden", "context_hidden", "cnn_channels", "map_channels"):
        if k in ext:
            ext[k] = tuple(ext[k])
    policy_kwargs = {"features_extractor_class": LandmarkSetExtractor, "features_extractor_kwargs": ext,
                     "net_arch": pol["net_arch"], "activation_fn": getattr(torch.nn, pol.get("activation", "Tanh"))}
    policy_cls = "MultiInputPolicy"
    if pol.get("teacher_prior") is not None:  # the frontier rule as a logit prior: PPO learns the residual
        from agents.prior_policy import TeacherPriorPolicy

        policy_cls = TeacherPriorPolicy
        policy_kwargs.update({k: (bool(v) if k == "pointer" else float(v)) for k, v in pol["teacher_prior"].items()})
    ckpt, done_steps = last_checkpoint(ckpt_dir) if resume else (None, 0)
    history: list[dict] = []
    evals: list[dict] = []
    if ckpt is not None:
        model = PPO.load(ckpt, env=venv, device=cfg.get("device", "cpu"), tensorboard_log=str(out / "tb"))
        check_resumed_policy(model.policy, cfg, ckpt)
        model.set_random_seed(seed + done_steps)  # a fresh, reproducible stream for the continued run
        done_steps = model.num_timesteps
        if (out / "train_episodes.csv").is_file():
            with open(out / "train_episodes.csv") as fh:
                history = [{k: (float(v) if k not in ("timestep", "length") else int(float(v))) for k, v in r.items()}
                           for r in csv.DictReader(fh) if int(float(r["timestep"])) <= done_steps]
        if (out / "evals.json").is_file():
            evals = [e for e in json.loads((out / "evals.json").read_text())
                     if e["agent"] != "ppo" or e["timestep"] <= done_steps]
        print(f"resuming from {ckpt} at {done_steps} timesteps", flush=True)
    else:
        if resume:
            print(f"--resume: no checkpoint in {ckpt_dir}, starting from scratch", flush=True)
        model = PPO(policy_cls, venv, seed=seed, device=cfg.get("device", "cpu"),
                    policy_kwargs=policy_kwargs, tensorboard_log=str(out / "tb"), verbose=int(cfg.get("verbose", 0)),
                    **cfg["ppo"])

    bc_cfg = cfg.get("bc") or {}
    if ckpt is None and pol.get("teacher_prior") is not None:  # the untrained policy (= the rule): what PPO adds
        model.save(out / ".partial_prior_model.zip")
        os.replace(out / ".partial_prior_model.zip", out / "prior_model.zip")
    if ckpt is None and int(bc_cfg.get("episodes", 0)) > 0:
        bc_warm_start(model, cfg, train_kw, out)

    # reference lines on the same episodes: the random agent and the scripted heuristic
    for name, ref in (("random", lambda: RandomAgent(seed=seed)), ("heuristic", lambda: HeuristicAgent(seed=seed))):
        if not any(e["agent"] == name for e in evals):
            s = summarise(evaluate_agent(ref(), ref_env, seeds))
            evals.append({"agent": name, "timestep": 0, **s})

    stats = EpisodeStatsCallback(out / "train_episodes.csv", history)
    callbacks = [stats,
                 SearchEvalCallback(eval_env, seeds, cfg["eval"]["freq"], out / "evals.json", evals,
                                    bool(cfg["eval"].get("deterministic", True))),
                 AtomicCheckpointCallback(max(int(cfg["checkpoint"]["freq"]) // n_envs, 1), str(ckpt_dir),
                                          name_prefix="ppo")]
    warm_start = int(bc_cfg.get("episodes", 0)) > 0 or pol.get("teacher_prior") is not None
    if warm_start and int(bc_cfg.get("critic_warmup_steps", 0)) > 0:  # after BC, or before a teacher_prior policy moves
        callbacks.append(CriticWarmupCallback(int(bc_cfg["critic_warmup_steps"])))
    progress = bool(cfg.get("progress_bar", True))
    if progress:
        try:
            import rich  # noqa: F401
            import tqdm  # noqa: F401
        except ImportError:
            print("progress bar off: SB3's progress bar needs tqdm and rich", flush=True)
            progress = False
    t0 = time.perf_counter()
    remaining = total - done_steps
    interrupted = False
    try:
        if remaining > 0:
            model.learn(total_timesteps=remaining, callback=callbacks, progress_bar=progress,
                        reset_num_timesteps=ckpt is None, tb_log_name="PPO")
    except KeyboardInterrupt:  # keep what was learnt: a checkpoint --resume can continue from
        interrupted = True
        p = ckpt_dir / f"ppo_{model.num_timesteps}_steps.zip"
        model.save(ckpt_dir / ".partial_interrupt.zip")
        os.replace(ckpt_dir / ".partial_interrupt.zip", p)
        stats.flush()
        print(f"interrupted: saved {p}; continue with --resume", flush=True)
    wall = time.perf_counter() - t0
    steps_run = model.num_timesteps - done_steps

    tmp = out / ".partial_model.zip"
    model.save(tmp)
    os.replace(tmp, out / "model.zip")
    atomic_write_text(out / "evals.json", json.dumps(evals, indent=2))
    plot_learning_curve(history, evals, out / "learning_curve.png")
    summary = {"timesteps": int(model.num_timesteps), "wall_s": round(wall, 1),
               "steps_per_s": round(steps_run / wall, 1) if wall > 0 and steps_run > 0 else None,
               "train_episodes": len(history), "interrupted": interrupted,
               "final_eval": next((e for e in reversed(evals) if e["agent"] == "ppo"), None),
               "random_eval": next((e for e in evals if e["agent"] == "random"), None),
               "heuristic_eval": next((e for e in evals if e["agent"] == "heuristic"), None)}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    try:
        venv.close()
    except (EOFError, BrokenPipeError, ConnectionResetError):  # workers already gone after Ctrl-C
        pass
    eval_env.close()
    if ref_env is not eval_env:
        ref_env.close()
    fe, re_ = summary["final_eval"], summary["random_eval"]
    print(f"done: {summary['timesteps']} steps in {wall:.0f} s ({summary['steps_per_s']} steps/s); eval success "
          f"{fe['success']['mean'] if fe else math.nan:.2f} vs random {re_['success']['mean']:.2f}; wrote {out}",
          flush=True)
    return {"model": out / "model.zip", "out": out, "evals": evals, "summary": summary}


def main(argv: list[str] | None = None) -> int:
    """The ``agents/train_ppo.py`` / ``vfe-train-ppo`` command line; 0 when training finished."""
    ap = argparse.ArgumentParser(description="Train PPO on VFEObjectSearch-v0 (see the module docstring).")
    ap.add_argument("--config", default=str(DEFAULT_CONFIG))
    ap.add_argument("overrides", nargs="*", help="dotted key=value, value parsed as YAML")
    ap.add_argument("--n-envs", type=int, default=None)
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--out", default=None)
    ap.add_argument("--resume", action="store_true", help="continue from the last checkpoint in OUT/checkpoints")
    args = ap.parse_args(argv)
    from vfe.config import ConfigError

    try:
        cfg = load_config(args.config, args.overrides)
    except (ConfigError, FileNotFoundError) as err:
        ap.error(str(err))
    if args.n_envs is not None:
        cfg["n_envs"] = args.n_envs
    if args.seed is not None:
        cfg["seed"] = args.seed
    out = args.out or cfg.get("out") or "runs/ppo/default"
    cfg["out"] = str(out)
    train(cfg, out, resume=args.resume, command=" ".join([Path(sys.argv[0]).name, *sys.argv[1:]]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
