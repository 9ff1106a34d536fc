"""Environment speed per task configuration, one process and N worker processes: prints JSON.

    python benchmarks/bench_env.py [--task default --task small_room --task multiroom] [--workers 1 2]
        [--steps 300] [--features vfe|oracle|geometry] [--checkpoint C] [--out FILE]

For each task of ``configs/tasks/`` (``vfe_env.load_task``) and each worker count N, N processes each
step their own ``VFEObjectSearch-v0`` under a random policy for ``--steps`` steps (one torch thread
each, as ``agents/train_ppo.py``'s SubprocVecEnv workers); ``steps_per_s`` is the steps of all workers
over the wall time of the slowest, all starting together once every env is built (resets included),
``steps_per_s_excluding_resets`` the same from the per-step timings. The per-step breakdown (mean
over workers) of the env's own timings: render (PyBullet TinyRenderer depth + segmentation),
voxelize (single views of the visible objects), encode (one batched encoder call), associate (EM
data association + sliding-window optimisation), map (the map memory's occupancy update, with
``--include-map``), rest (motion, reward, observation). On a machine
with C cores, N > C only measures contention.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time

import numpy as np

STAGES = ("render", "voxelize", "encode", "associate", "map", "rest", "total")
_BARRIER = None  # set in each pool worker: every worker starts its clock together


def _init_worker(barrier) -> None:
    global _BARRIER
    _BARRIER = barrier


def _worker(args: tuple) -> dict:
    """One process's benchmark: (task, kwargs, steps, seed) -> its timings."""
    task, kw, steps, seed = args
    import gymnasium as gym
    import torch

    import vfe_env

    torch.set_num_threads(1)
    env = gym.make(vfe_env.ENV_ID, **vfe_env.load_task(task, **kw))
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    if _BARRIER is not None:  # env built and reset in every worker: now all step at once
        _BARRIER.wait()
    stages = {k: [] for k in STAGES}
    dets, lms = [], []
    episodes = 1
    t0 = time.perf_counter()
    for _ in range(steps):
        a = int(rng.choice([1, 1, 1, 2, 3]))  # no STOP: keep episodes long, as a searching agent does
        _, _, term, trunc, info = env.step(a)
        for k in stages:
            stages[k].append(env.unwrapped.timings.get(k, 0.0))
        dets.append(info["n_detections"])
        lms.append(info["n_landmarks"])
        if term or trunc:
            env.reset(seed=int(rng.integers(1 << 30)))
            episodes += 1
    wall = time.perf_counter() - t0
    cam = f"{env.unwrapped.camera.width}x{env.unwrapped.camera.height}"
    env.close()
    return {"wall_s": wall, "episodes": episodes, "ms": {k: 1000 * float(np.mean(v)) for k, v in stages.items()},
            "detections": float(np.mean(dets)), "landmarks": float(np.mean(lms)), "camera": cam}


def bench(task: str, kw: dict, steps: int, workers: int, seed: int) -> dict:
    """Run ``workers`` processes (spawned; in this process when 1) on ``task`` and summarise."""
    jobs = [(task, kw, steps, seed + 1000 * w) for w in range(workers)]
    t0 = time.perf_counter()
    if workers == 1:
        res = [_worker(jobs[0])]
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, initializer=_init_worker, initargs=(ctx.Barrier(workers),)) as pool:
            res = pool.map(_worker, jobs, chunksize=1)
    wall = max(r["wall_s"] for r in res)
    ms = {k: round(float(np.mean([r["ms"][k] for r in res])), 3) for k in STAGES}
    pm = ms["voxelize"] + ms["encode"] + ms["associate"] + ms["map"]
    return {
        "workers": workers, "steps_per_worker": steps, "episodes": sum(r["episodes"] for r in res),
        "steps_per_s": round(workers * steps / wall, 1),
        "steps_per_s_excluding_resets": round(workers * 1000 / ms["total"], 1),
        "ms_per_step": ms,
        "perception_and_mapping_ms": round(pm, 3),
        "perception_and_mapping_over_render": round(pm / max(ms["render"], 1e-9), 3),
        "mean_detections_per_step": round(float(np.mean([r["detections"] for r in res])), 2),
        "mean_landmarks": round(float(np.mean([r["landmarks"] for r in res])), 2),
        "camera": res[0]["camera"], "wall_including_spawn_s": round(time.perf_counter() - t0, 1),
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", action="append", default=None,
                    help="task name of configs/tasks/ or a YAML file (repeatable; default: default)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1], help="worker counts to measure")
    ap.add_argument("--steps", type=int, default=300, help="steps per worker")
    ap.add_argument("--features", default="vfe")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--include-map", action="store_true", help="with the map memory observation (include_map=True)")
    ap.add_argument("--out", default=None, help="also write the JSON here (atomically)")
    args = ap.parse_args(argv)
    if any(n < 1 for n in args.workers) or args.steps < 1:
        ap.error("--workers and --steps must be >= 1")
    kw = {"features": args.features}
    if args.checkpoint:
        kw["checkpoint"] = args.checkpoint
    if args.include_map:
        kw["include_map"] = True
    import vfe_env

    for task in args.task or ["default"]:  # a bad task: one line here, not a child's traceback
        try:
            vfe_env.load_task(task, **kw)
        except (FileNotFoundError, ValueError) as err:
            ap.error(f"--task {task}: {err}")
    out = {"features": args.features, "include_map": args.include_map, "cpu_count": os.cpu_count(), "tasks": {}}
    for task in args.task or ["default"]:
        out["tasks"][task] = [bench(task, kw, args.steps, n, args.seed) for n in args.workers]
    print(json.dumps(out, indent=2))
    if args.out:
        from vfe.fileio import write_json

        write_json(args.out, out)
    return out


if __name__ == "__main__":
    main()
