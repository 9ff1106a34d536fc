"""Train PPO on ``VFEObjectSearch-v0`` with Ray RLlib: N env runners on a local Ray, or on a cluster.

    python agents/train_rllib.py [--config configs/rllib/default.yaml] [key=value ...]
                                 [--address ADDR] [--num-env-runners N] [--seed S] [--out DIR] [--resume]

Needs the ``scale`` extra (``pip install -e ".[scale]"``). The RLlib twin of ``agents/train_ppo.py``:
the same env settings, the same landmark-set extractor as an RLModule
(:class:`agents.rllib_model.LandmarkSetPPOModule`; what differs from SB3 is said there), the same
evaluation on the eval split and the same output files where RLlib has an equivalent.

Ray: without ``--address`` (or ``ray.address`` in the config) a local Ray is started with
``ray.num_cpus`` CPUs (one per env runner); ``--address auto`` / ``ray://host:10001`` joins an
existing cluster, whose nodes must have this package installed (``pip install -e ".[scale]"``), as
env runners import ``vfe_env`` and ``agents``.

Every hyper-parameter lives in the YAML config; ``key=value`` overrides use dotted keys (values parsed
as YAML 1.2 by :mod:`vfe.config`). Sections: ``env`` (``vfe_env.EnvConfig`` fields), ``ppo`` (arguments
of ``PPOConfig.training``), ``env_runners`` (of ``AlgorithmConfig.env_runners``), ``learners`` (of
``AlgorithmConfig.learners``: ``num_learners: 0`` trains in this process; ``num_gpus_per_learner: 1`` puts
each learner on a GPU of the cluster), ``policy`` (the
module's ``net_arch``, ``activation`` and ``extractor``), ``eval``, ``checkpoint``, ``ray``.

Written to ``--out`` (default: the config's ``out``):

    config.yaml         the resolved config (with the command line); agents/evaluate.py reads its env
    checkpoint/         the final RLlib Algorithm checkpoint (``algo.save_to_path``); give it to
                        ``agents/evaluate.py --policy OUT/checkpoint``
    checkpoints/step_<steps>/   every ``checkpoint.freq`` env steps (``--resume`` restores the last)
    tb/                 TensorBoard: rllib/<RLlib's env_runners and learner scalars>,
                        train_episodes/{success_rate,spl,soft_spl} (last 100 training episodes),
                        eval/{success_rate,spl,soft_spl,...}
    evals.json          every evaluation (timestep, mean and 95 % interval per metric) + the random agent
    summary.json        steps, wall time, steps/s, the final evaluation

Checkpoints are written to a temporary folder and renamed, so a folder under ``checkpoints/`` is
always complete.
"""

from __future__ import annotations

import argparse
import copy
import inspect
import json
import math
import os
import re
import shutil
import sys
import time
from pathlib import Path

import yaml

from agents.rollout import env_kwargs, episode_seeds, evaluate_agent, make_env
from agents.stats import summarise
from vfe.fileio import atomic_write_text

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = REPO / "configs" / "rllib" / "default.yaml"
CKPT_RE = re.compile(r"^step_(\d+)$")
ENV_NAME = "VFEObjectSearch-v0"

#: ``PPOConfig.training`` / ``AlgorithmConfig.env_runners`` arguments the script sets itself
TRAINING_SET_BY_SCRIPT = ("model", "learner_class", "learner_connector", "add_default_connectors_to_learner_pipeline",
                          "learner_config_dict", "optimizer")
ENV_RUNNERS_SET_BY_SCRIPT = ("env_runner_cls", "env_to_module_connector", "module_to_env_connector",
                             "add_default_connectors_to_env_to_module_pipeline",
                             "add_default_connectors_to_module_to_env_pipeline")


# -- config ------------------------------------------------------------------------------------------
def _method_schema(*methods, exclude=()) -> dict:
    """A :mod:`vfe.config` section of the keyword arguments of RLlib config methods (they take
    ``**kwargs`` for forward compatibility, so :func:`vfe.config.signature_schema` cannot be used):
    deprecated ones (default ``DEPRECATED_VALUE``) and ``exclude`` left out."""
    from ray.rllib.algorithms import algorithm_config

    from vfe.config import Key

    deprecated = getattr(algorithm_config, "DEPRECATED_VALUE", -1)  # RLlib's marker of a deprecated argument

    keys: dict = {}
    for m in methods:
        for name, p in inspect.signature(m).parameters.items():
            if p.kind is not inspect.Parameter.KEYWORD_ONLY or name in exclude or p.default is deprecated:
                continue
            keys[name] = Key(None, object, optional=True)
    return keys


def config_schema() -> dict:
    """What an RLlib PPO config may hold: run keys, ``env`` = ``vfe_env.EnvConfig``, ``ppo`` =
    ``PPOConfig.training`` (and ``AlgorithmConfig.training``) arguments, ``env_runners`` = those of
    ``AlgorithmConfig.env_runners``, ``policy.extractor`` = :class:`LandmarkSetExtractor` arguments."""
    from ray.rllib.algorithms.algorithm_config import AlgorithmConfig
    from ray.rllib.algorithms.ppo import PPOConfig

    from agents.extractors import LandmarkSetExtractor
    from vfe.config import Key, signature_schema
    from vfe_env import EnvConfig

    return {
        "seed": Key(0, int, "seeds RLlib (env runners, module init) and the episodes", lo=0),
        "total_timesteps": Key(50_000, int, "env steps to train (stops at the first iteration past it)", lo=1),
        "torch_threads": Key(1, int, "torch threads per process", lo=1),
        "out": Key("runs/rllib/default", str, "output folder"),
        "command": Key(None, str, "the command line (written by the script into config.yaml)"),
        "env": EnvConfig,
        "ppo": _method_schema(PPOConfig.training, AlgorithmConfig.training, exclude=TRAINING_SET_BY_SCRIPT),
        "env_runners": _method_schema(AlgorithmConfig.env_runners, exclude=ENV_RUNNERS_SET_BY_SCRIPT),
        "learners": _method_schema(AlgorithmConfig.learners),
        "policy": {"net_arch": None,
                   "activation": Key("Tanh", str, "torch.nn activation class name of the heads"),
                   "ortho_init": Key(True, bool, "SB3's orthogonal initialisation"),
                   "extractor": signature_schema(LandmarkSetExtractor, exclude=("observation_space",))},
        "eval": {"episodes": Key(20, int, "seeded eval-split episodes per evaluation", lo=1),
                 "seed": Key(10_000, int, "seed of the first eval episode", lo=0),
                 "freq": Key(10_000, int, "env steps between evaluations", lo=1),
                 "deterministic": Key(True, bool, "deterministic actions in evaluation")},
        "checkpoint": {"freq": Key(10_000, int, "env steps between checkpoints", lo=1)},
        "ray": {"address": Key(None, str, "an existing Ray cluster (e.g. auto, ray://host:10001); null: local"),
                "num_cpus": Key(None, int, "CPUs of the local Ray (null: Ray's count)", lo=1),
                "include_dashboard": Key(False, bool, "start Ray's dashboard (local Ray)"),
                "log_to_driver": Key(False, bool, "print the workers' output here")},
    }


def load_config(path: str | os.PathLike | None, overrides: list[str] = ()) -> dict:
    """The YAML file then dotted ``key=value`` overrides, every key checked against
    :func:`config_schema`: an unknown key is a :class:`vfe.config.ConfigError` naming it."""
    from vfe.config import load_config_file

    return load_config_file(Path(path or DEFAULT_CONFIG), overrides, config_schema(),
                            ("env", "ppo", "env_runners", "policy", "eval", "checkpoint", "ray"), "RLlib config")


# -- RLlib -------------------------------------------------------------------------------------------
def _make_train_env(env_config):
    """RLlib's env creator: the training-split env (env runners call it with the ``env_config``)."""
    return make_env(env_kwargs(dict(env_config), split="train"))


def build_algo_config(cfg: dict):
    """The ``PPOConfig`` of a resolved config (new API stack, torch, the landmark-set RLModule)."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec
    from ray.tune.registry import register_env

    from agents.rllib_model import LandmarkSetPPOModule, SearchMetricsCallback

    register_env(ENV_NAME, _make_train_env)
    pol = cfg["policy"]
    model_config = {"extractor": dict(pol.get("extractor") or {}), "net_arch": pol.get("net_arch"),
                    "activation": pol.get("activation", "Tanh"), "ortho_init": bool(pol.get("ortho_init", True))}
    # env_config: plain values (lists, not tuples) so it travels to the env runners as is
    return (PPOConfig()
            .api_stack(enable_rl_module_and_learner=True, enable_env_runner_and_connector_v2=True)
            .framework("torch")
            .environment(ENV_NAME, env_config=dict(cfg["env"]))
            .env_runners(**cfg["env_runners"])
            .learners(**{"num_learners": 0, **cfg.get("learners", {})})  # 0: the learner in this process, as SB3
            .training(**cfg["ppo"])
            .rl_module(rl_module_spec=RLModuleSpec(module_class=LandmarkSetPPOModule, model_config=model_config))
            .callbacks(SearchMetricsCallback)
            .debugging(seed=int(cfg["seed"]), log_level="ERROR"))


def init_ray(ray_cfg: dict, address: str | None = None) -> None:
    """A local Ray (``num_cpus``) or, with ``address``, the existing cluster; no-op when already up."""
    import ray

    if ray.is_initialized():
        return
    address = address or ray_cfg.get("address")
    kw = {"log_to_driver": bool(ray_cfg.get("log_to_driver", False)), "configure_logging": True,
          "logging_level": "ERROR"}
    if address:
        ray.init(address=address, **kw)
    else:
        ray.init(num_cpus=ray_cfg.get("num_cpus"), include_dashboard=bool(ray_cfg.get("include_dashboard", False)),
                 **kw)


def last_checkpoint(folder: Path) -> tuple[Path | None, int]:
    """The newest complete ``checkpoints/step_<n>`` folder and its step count."""
    found = [(int(m.group(1)), p) for p in folder.glob("step_*") if p.is_dir() and (m := CKPT_RE.match(p.name))]
    if not found:
        return None, 0
    steps, p = max(found)
    return p, steps


def save_checkpoint(algo, path: Path) -> Path:
    """``algo.save_to_path`` into a temporary folder beside ``path``, then renamed to ``path`` (an
    existing ``path`` is replaced), so a checkpoint folder is never half written."""
    tmp = path.with_name(f".partial_{path.name}")
    shutil.rmtree(tmp, ignore_errors=True)
    algo.save_to_path(str(tmp.resolve()))
    if path.exists():
        old = path.with_name(f".old_{path.name}")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(path, old)
        os.replace(tmp, path)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, path)
    return path


def _scalars(tree, prefix: str = ""):
    """(tag, float) of every finite numeric leaf of a nested result dict."""
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from _scalars(v, f"{prefix}/{k}" if prefix else str(k))
    elif isinstance(tree, (int, float)) and not isinstance(tree, bool) and math.isfinite(tree):
        yield prefix, float(tree)


def _eval_entry(agent, env, seeds, deterministic: bool, timestep: int, name: str = "ppo") -> dict:
    return {"agent": name, "timestep": int(timestep), **summarise(evaluate_agent(agent, env, seeds, deterministic))}


# -- main --------------------------------------------------------------------------------------------
def train(cfg: dict, out: str | os.PathLike, resume: bool = False, address: str | None = None,
          command: str | None = None) -> dict:
    """Train with a resolved config; returns {"checkpoint": path, "evals": [...], "summary": {...}}."""
    os.environ.setdefault("OMP_NUM_THREADS", str(cfg.get("torch_threads", 1)))  # env runners inherit it
    import torch
    from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, LEARNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME
    from torch.utils.tensorboard import SummaryWriter

    from agents.baselines import RandomAgent
    from agents.rllib_model import RLlibPolicy

    torch.set_num_threads(int(cfg.get("torch_threads", 1)))
    out = Path(out)
    ckpt_dir = out / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    cfg = copy.deepcopy(cfg)
    cfg["command"] = command
    atomic_write_text(out / "config.yaml", yaml.safe_dump(cfg, sort_keys=False))
    total, seed = int(cfg["total_timesteps"]), int(cfg["seed"])

    init_ray(cfg["ray"], address)
    algo = build_algo_config(cfg).build_algo()
    ckpt, done_steps = last_checkpoint(ckpt_dir) if resume else (None, 0)
    evals: list[dict] = []
    if ckpt is not None:
        algo.restore_from_path(str(ckpt.resolve()))
        if (out / "evals.json").is_file():
            evals = json.loads((out / "evals.json").read_text())
        print(f"resuming from {ckpt}", flush=True)
    elif resume:
        print(f"--resume: no checkpoint in {ckpt_dir}, starting from scratch", flush=True)

    eval_env = make_env(env_kwargs(cfg["env"], split="eval"))
    seeds = episode_seeds(int(cfg["eval"]["episodes"]), int(cfg["eval"]["seed"]))
    det = bool(cfg["eval"].get("deterministic", True))
    policy = RLlibPolicy(algo.get_module(), "live")  # the learner's module: evaluated in this process
    tb = SummaryWriter(str(out / "tb"))
    if not any(e["agent"] == "random" for e in evals):
        evals.append(_eval_entry(RandomAgent(seed=seed), eval_env, seeds, True, 0, "random"))
    steps = done_steps
    if ckpt is None:
        evals.append(_eval_entry(policy, eval_env, seeds, det, 0))
    next_eval = steps + int(cfg["eval"]["freq"])
    next_ckpt = steps + int(cfg["checkpoint"]["freq"])
    t0, steps0, iters, offset = time.perf_counter(), steps, 0, None
    interrupted = False
    try:
        while steps < total:
            result = algo.train()
            iters += 1
            runners = result.get(ENV_RUNNER_RESULTS, {})
            life = int(runners.get(NUM_ENV_STEPS_SAMPLED_LIFETIME, 0))
            if offset is None:  # RLlib's lifetime counter is restored from the checkpoint or starts at 0
                offset = 0 if life > done_steps else done_steps
            steps = offset + life
            for tag, v in _scalars({ENV_RUNNER_RESULTS: runners,
                                    LEARNER_RESULTS: result.get(LEARNER_RESULTS, {})}):
                tb.add_scalar(f"rllib/{tag}", v, steps)
            for src, name in (("success", "success_rate"), ("spl", "spl"), ("soft_spl", "soft_spl")):
                if src in runners:
                    tb.add_scalar(f"train_episodes/{name}", float(runners[src]), steps)
            if steps >= next_eval or steps >= total:
                e = _eval_entry(policy, eval_env, seeds, det, steps)
                evals.append(e)
                for k in ("success", "spl", "soft_spl", "distance_to_goal", "episode_length", "return"):
                    tb.add_scalar(f"eval/{'success_rate' if k == 'success' else k}", e[k]["mean"], steps)
                atomic_write_text(out / "evals.json", json.dumps(evals, indent=2))
                next_eval = steps + int(cfg["eval"]["freq"])
                print(f"[{steps} steps] eval success {e['success']['mean']:.2f} spl {e['spl']['mean']:.3f}",
                      flush=True)
            if steps >= next_ckpt:
                save_checkpoint(algo, ckpt_dir / f"step_{steps}")
                next_ckpt = steps + int(cfg["checkpoint"]["freq"])
    except KeyboardInterrupt:  # keep what was learnt: a checkpoint --resume continues from
        interrupted = True
        p = save_checkpoint(algo, ckpt_dir / f"step_{steps}")
        print(f"interrupted: saved {p}; continue with --resume", flush=True)
    wall = time.perf_counter() - t0
    final = save_checkpoint(algo, out / "checkpoint")
    atomic_write_text(out / "evals.json", json.dumps(evals, indent=2))
    fe = next((e for e in reversed(evals) if e["agent"] == "ppo"), None)
    re_ = next((e for e in evals if e["agent"] == "random"), None)
    ran = steps - steps0
    import ray

    summary = {"engine": "rllib", "ray": ray.__version__, "timesteps": steps, "iterations": iters,
               "wall_s": round(wall, 1), "steps_per_s": round(ran / wall, 1) if wall > 0 and ran > 0 else None,
               "num_env_runners": cfg["env_runners"].get("num_env_runners"), "interrupted": interrupted,
               "checkpoint": str(final), "final_eval": fe, "random_eval": re_}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    tb.close()
    eval_env.close()
    logdir = getattr(algo, "logdir", None)
    algo.stop()
    if logdir:  # the empty ~/ray_results/<date> folder every Algorithm (a Ray Tune Trainable) makes
        try:
            os.rmdir(logdir)
        except OSError:
            pass
    print(f"done: {steps} steps in {wall:.0f} s ({summary['steps_per_s']} steps/s); eval success "
          f"{fe['success']['mean'] if fe else math.nan:.2f} vs random {re_['success']['mean']:.2f}; wrote {out}",
          flush=True)
    return {"checkpoint": final, "out": out, "evals": evals, "summary": summary}


def main(argv: list[str] | None = None) -> int:
    """The ``agents/train_rllib.py`` command line; 0 when training finished."""
    ap = argparse.ArgumentParser(description="Train PPO on VFEObjectSearch-v0 with Ray RLlib (see the module "
                                             "docstring).")
    ap.add_argument("--config", default=str(DEFAULT_CONFIG))
    ap.add_argument("overrides", nargs="*", help="dotted key=value, value parsed as YAML")
    ap.add_argument("--address", default=None, help="an existing Ray cluster (default: start a local Ray)")
    ap.add_argument("--num-env-runners", type=int, default=None)
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--out", default=None)
    ap.add_argument("--resume", action="store_true", help="continue from the last checkpoint in OUT/checkpoints")
    args = ap.parse_args(argv)
    try:
        from agents.rllib_model import require_rllib

        require_rllib()
    except ImportError as err:
        ap.error(str(err))
    from vfe.config import ConfigError

    try:
        cfg = load_config(args.config, args.overrides)
    except (ConfigError, FileNotFoundError) as err:
        ap.error(str(err))
    if args.num_env_runners is not None:
        cfg["env_runners"]["num_env_runners"] = args.num_env_runners
    if args.seed is not None:
        cfg["seed"] = args.seed
    out = args.out or cfg.get("out") or "runs/rllib/default"
    cfg["out"] = str(out)
    train(cfg, out, resume=args.resume, address=args.address,
          command=" ".join([Path(sys.argv[0]).name, *sys.argv[1:]]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
