"""Rollout throughput: env steps/s of SB3 ``SubprocVecEnv`` workers vs RLlib env runners, one run, JSON.

    python benchmarks/bench_rollouts.py [--workers 1 2 ...] [--steps 400] [--config configs/ppo/default.yaml]
                                        [--features geometry] [--out results.json]

Needs the ``scale`` extra (Ray RLlib). Both engines collect rollouts of ``VFEObjectSearch-v0`` (the env of
``--config``, training split) with their untrained landmark-set policy sampling actions, as in PPO's
collection phase; learning is not timed. At each worker count N (default 1, 2, ... up to the core count):

* **sb3**: ``SubprocVecEnv`` of N spawned workers, the policy in the driver (``model.predict`` of a batch
  of N observations, then ``venv.step``), as ``agents/train_ppo.py`` collects;
* **rllib**: N remote ``SingleAgentEnvRunner`` actors on a local Ray (``num_cpus=N``), each with its
  own copy of :class:`agents.rllib_model.LandmarkSetPPOModule`, sampling ``steps / N`` env steps in
  parallel (``foreach_env_runner(sample)``, what PPO's ``training_step`` does), as
  ``agents/train_rllib.py`` collects.

After one untimed warm-up round (process and actor start, first resets), ``--repeats`` rounds of
``--steps`` env steps in total are timed per engine and N; the median round is reported.
``rllib_overhead`` = sb3 steps/s / rllib steps/s at the same N (> 1: RLlib is slower). Numbers on a
shared machine are noisy: run it on an idle one for figures to quote.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _env_cfg(config: Path, features: str | None) -> dict:
    from vfe.config import load_yaml

    env = dict(load_yaml(config).get("env") or {})
    if features:
        env["features"] = features
    return env


def _timed(collect, k: int) -> tuple[int, float]:
    t0 = time.perf_counter()
    done = collect(k)
    return done, time.perf_counter() - t0


def _entry(engine: str, n: int, rounds: list[tuple[int, float]]) -> dict:
    """One engine at ``n`` workers: the median steps/s over the timed rounds (and each round's)."""
    import statistics

    rates = [d / w for d, w in rounds]
    return {"engine": engine, "workers": n, "steps_per_round": rounds[0][0],
            "steps_per_s": round(statistics.median(rates), 1), "rounds_steps_per_s": [round(r, 1) for r in rates]}


def bench_sb3(env_cfg: dict, policy_cfg: dict, n: int, steps: int, seed: int, repeats: int = 3) -> dict:
    """Steps/s of a ``SubprocVecEnv`` of ``n`` workers with the SB3 policy acting in the driver."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from agents.extractors import LandmarkSetExtractor
    from agents.rollout import ENV_ENTRY, env_kwargs

    ext = {k: tuple(v) if isinstance(v, list) else v for k, v in (policy_cfg.get("extractor") or {}).items()}
    venv = make_vec_env(ENV_ENTRY, n_envs=n, seed=seed, env_kwargs=env_kwargs(env_cfg, split="train"),
                        vec_env_cls=SubprocVecEnv, vec_env_kwargs={"start_method": "spawn"})
    try:
        model = PPO("MultiInputPolicy", venv, seed=seed, device="cpu", n_steps=max(steps // n, 2),
                    policy_kwargs={"features_extractor_class": LandmarkSetExtractor, "features_extractor_kwargs": ext,
                                   "net_arch": policy_cfg.get("net_arch"), "activation_fn": torch.nn.Tanh})
        obs = venv.reset()

        def collect(k: int) -> int:
            nonlocal obs
            done = 0
            while done < k:
                actions, _ = model.predict(obs, deterministic=False)
                obs, _, _, _ = venv.step(actions)
                done += n
            return done

        collect(4 * n)  # warm-up
        rounds = [_timed(collect, steps) for _ in range(repeats)]
    finally:
        venv.close()
    return _entry("sb3", n, rounds)


def bench_rllib(env_cfg: dict, policy_cfg: dict, n: int, steps: int, seed: int, repeats: int = 3) -> dict:
    """Steps/s of ``n`` RLlib env runners sampling in parallel (the policy in each runner)."""
    from agents.train_rllib import build_algo_config, load_config

    cfg = load_config(REPO / "configs" / "rllib" / "default.yaml")
    cfg["env"], cfg["policy"], cfg["seed"] = env_cfg, policy_cfg, seed
    per_runner = max(steps // n, 1)
    cfg["env_runners"].update(num_env_runners=n, rollout_fragment_length=per_runner)
    cfg["ppo"]["train_batch_size_per_learner"] = per_runner * n
    cfg["ppo"]["minibatch_size"] = min(cfg["ppo"]["minibatch_size"], per_runner * n)
    algo = build_algo_config(cfg).build_algo()
    try:
        group = algo.env_runner_group

        def collect(k: int) -> int:
            counts = group.foreach_env_runner(lambda r: sum(len(e) for e in r.sample(num_timesteps=k, explore=True)),
                                              local_env_runner=False)
            return int(sum(counts))

        collect(4)  # warm-up
        rounds = [_timed(collect, per_runner) for _ in range(repeats)]
    finally:
        logdir = getattr(algo, "logdir", None)
        algo.stop()
        if logdir:
            try:
                os.rmdir(logdir)  # the empty ~/ray_results/<date> folder of every Algorithm
            except OSError:
                pass
    return _entry("rllib", n, rounds)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workers", type=int, nargs="+", default=None, help="worker counts (default 1..cores)")
    ap.add_argument("--steps", type=int, default=400, help="timed env steps per engine and worker count")
    ap.add_argument("--config", default=str(REPO / "configs" / "ppo" / "default.yaml"), help="its env section")
    ap.add_argument("--features", default=None, help="override the env's features (vfe|oracle|geometry)")
    ap.add_argument("--repeats", type=int, default=3, help="timed rounds per engine and N (the median is reported)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    from agents.rllib_model import require_rllib

    try:
        require_rllib()
    except ImportError as err:
        ap.error(str(err))
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import ray
    import torch

    from vfe.config import load_yaml

    torch.set_num_threads(1)
    cores = os.cpu_count() or 1
    workers = args.workers or list(range(1, cores + 1))
    env_cfg = _env_cfg(Path(args.config), args.features)
    policy_cfg = dict(load_yaml(REPO / "configs" / "rllib" / "default.yaml")["policy"])
    ray.init(num_cpus=max(workers), include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    runs = []
    try:
        for n in workers:
            runs.append(bench_sb3(env_cfg, policy_cfg, n, args.steps, args.seed, args.repeats))
            runs.append(bench_rllib(env_cfg, policy_cfg, n, args.steps, args.seed, args.repeats))
    finally:
        ray.shutdown()
    sps = {(r["engine"], r["workers"]): r["steps_per_s"] for r in runs}
    out = {"env": env_cfg, "steps": args.steps, "repeats": args.repeats, "cores": cores, "ray": ray.__version__,
           "load_avg_1min": round(os.getloadavg()[0], 2), "runs": runs,
           "rllib_overhead": {str(n): round(sps[("sb3", n)] / sps[("rllib", n)], 3) for n in workers}}
    text = json.dumps(out, indent=2)
    if args.out:
        from vfe.fileio import atomic_write_text

        atomic_write_text(Path(args.out), text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
