"""Environment speed at the default config, one process: prints JSON.

    python benchmarks/bench_env.py [--steps 300] [--features vfe|oracle|geometry] [--checkpoint C]

Steps/s of ``VFEObjectSearch-v0`` under a random policy (resets included in the total but not in
the per-step breakdown), with the mean per-step cost of each stage: render (PyBullet TinyRenderer
depth + segmentation), voxelize (single views of the visible objects), encode (one batched encoder
call), associate (EM data association + sliding-window optimisation), rest (motion, reward,
observation).
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import numpy as np

import vfe_env


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--features", default="vfe")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    kw = {"features": args.features}
    if args.checkpoint:
        kw["checkpoint"] = args.checkpoint
    env = gym.make(vfe_env.ENV_ID, **kw)
    rng = np.random.default_rng(args.seed)
    env.reset(seed=args.seed)
    stages = {k: [] for k in ("render", "voxelize", "encode", "associate", "rest", "total")}
    dets, lms = [], []
    t0 = time.perf_counter()
    episodes = 1
    for _ in range(args.steps):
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
    ms = {k: round(1000 * float(np.mean(v)), 3) for k, v in stages.items()}
    out = {
        "features": args.features, "steps": args.steps, "episodes": episodes,
        "steps_per_s": round(args.steps / wall, 1),
        "steps_per_s_excluding_resets": round(1000 / ms["total"], 1),
        "ms_per_step": ms,
        "perception_and_mapping_ms": round(ms["voxelize"] + ms["encode"] + ms["associate"], 3),
        "perception_and_mapping_over_render": round((ms["voxelize"] + ms["encode"] + ms["associate"]) /
                                                    max(ms["render"], 1e-9), 3),
        "mean_detections_per_step": round(float(np.mean(dets)), 2),
        "mean_landmarks": round(float(np.mean(lms)), 2),
        "camera": f"{env.unwrapped.camera.width}x{env.unwrapped.camera.height}",
    }
    env.close()
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
