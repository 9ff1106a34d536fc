"""Fit the class-conditional size likelihood p(size | c) (vfe.size_prior) on the env's training split.

    python scripts/fit_size_likelihood.py --task multiroom --episodes 120 --workers 2 \
        --out vfe/size_models/procedural.json

The frontier baseline (agents/frontier.py) plays ``--episodes`` episodes of ``--task`` on the
**train** split (object instances disjoint from the eval split's; seeds ``--seed``, ``--seed`` + 1, …),
and every complete view the env gives class evidence for (``semantic_views="complete"``: not cut by the
image border, not occluded) yields its visible size (:func:`vfe.voxel.visible_size`: height above the
floor, horizontal span) and the true class of its body. A Gaussian in log size per class is fitted
on them (:meth:`vfe.size_prior.SizeLikelihood.fit`) and written atomically as JSON with its
provenance. The views follow the frontier agent's viewpoints, the ones an object-search agent sees.

``--eval-episodes N`` also plays N eval-split episodes (seeds ``--eval-seed`` + i) and reports the
per-view class accuracy of the encoder alone, the size likelihood alone and both (the env's
``size_likelihood`` rule) on them: a held-out check, not used by the fit.
"""

from __future__ import annotations

import sys
import time

import numpy as np


def _views(env, play) -> tuple:
    """(sizes (n, 2), true classes (n,), encoder class log-likelihoods (n, C), classes) of the complete
    views of the episodes :func:`agents.rollout.frontier_rollouts` plays in this process."""
    u = env.unwrapped
    sizes, labels, logliks = [], [], []

    def on_step():
        per = u.perception
        if per.last_loglik is None:
            return
        cls = {o.body: o.class_id for o in u.room.objects}
        for view, ll in zip(per.last_views, per.last_loglik):
            if view.body in cls:
                sizes.append(view.size)
                labels.append(cls[view.body])
                logliks.append(ll)

    play(on_step)
    c = len(u.classes)
    return (np.array(sizes, np.float64).reshape(-1, 2), np.array(labels, np.int64),
            np.array(logliks, np.float64).reshape(-1, c), tuple(u.classes))


def collect(env_kw: dict, split: str, seed: int, episodes: int, workers: int):
    """Views of ``episodes`` seeded episodes of ``split``, over ``workers`` processes."""
    from agents.rollout import frontier_rollouts

    # complete views only (the ones the env adds the size term to), and the encoder's evidence alone
    kw = {**env_kw, "split": split, "size_likelihood": None, "semantic_views": "complete"}
    parts = frontier_rollouts(_views, kw, range(seed, seed + episodes), workers)
    return (*(np.concatenate([p[i] for p in parts]) for i in range(3)), parts[0][3])


def main(argv: list[str] | None = None) -> int:
    from agents.evaluate import check_rollout_args, rollout_parser, task_env_or_exit

    ap = rollout_parser(__doc__, episodes=120, seed=300000, workers=2,
                        env_help="env overrides, e.g. n_objects=8 (modelnet_root is refused: one mesh size per class)")
    ap.add_argument("--eval-episodes", type=int, default=0, help="eval-split episodes for the held-out check")
    ap.add_argument("--eval-seed", type=int, default=310000, help="first eval-split episode seed of the check")
    ap.add_argument("--outlier", type=float, default=0.05, help="ε, the outlier weight (vfe.size_prior)")
    ap.add_argument("--out", required=True, help="the JSON file to write")
    args = ap.parse_args(argv)
    check_rollout_args(ap, args)
    if args.eval_episodes < 0:
        ap.error("--eval-episodes must be >= 0")
    from vfe.size_prior import SizeLikelihood
    from vfe_env.env import EnvConfig

    env_kw, overrides = task_env_or_exit(ap, args.task, args.env)
    if env_kw.get("features", EnvConfig.features) != "vfe":
        ap.error(f"the env must use features='vfe' (the encoder's evidence), got {env_kw.get('features')!r}")
    if env_kw.get("modelnet_root") is not None:
        ap.error("--env modelnet_root: ModelNet meshes are scaled to one nominal size per class "
                 "(vfe.catalogue.NOMINAL_SIZE), so a size likelihood fitted on them would give the class away; "
                 "the env refuses size_likelihood with modelnet_root for the same reason")
    t0 = time.time()
    sizes, labels, logliks, classes = collect(env_kw, "train", args.seed, args.episodes, args.workers)
    meta = {"task": args.task, "split": "train", "episodes": args.episodes, "seed": args.seed,
            "env_overrides": overrides, "views": int(len(labels)), "agent": "frontier",
            "command": "python scripts/fit_size_likelihood.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    try:
        model = SizeLikelihood.fit(sizes, labels, classes, outlier=args.outlier, meta=meta)
    except ValueError as err:
        sys.exit(f"fit_size_likelihood.py: {err}")
    print(f"{len(labels)} train-split views from {args.episodes} episodes in {time.time() - t0:.0f} s")
    for k, name in enumerate(classes):
        h, w = np.exp(model.mean[k])
        sh, sw = np.sqrt(np.diag(model.cov[k]))
        print(f"  {name:12s} {model.counts[k]:5d} views  height {h:.2f} m (log sd {sh:.2f})  "
              f"span {w:.2f} m (log sd {sw:.2f})")
    if args.eval_episodes:
        s, y, ll, _ = collect(env_kw, "eval", args.eval_seed, args.eval_episodes, args.workers)
        sl = model.log_likelihood(s)
        acc = {"encoder": float((ll.argmax(1) == y).mean()), "size": float((sl.argmax(1) == y).mean()),
               "encoder+size": float(((ll + sl).argmax(1) == y).mean())}
        model.meta["eval_check"] = {"episodes": args.eval_episodes, "seed": args.eval_seed, "views": int(len(y)),
                                    "per_view_accuracy": acc}
        print(f"eval split, {len(y)} views of {args.eval_episodes} episodes: per-view accuracy "
              + ", ".join(f"{k} {v:.3f}" for k, v in acc.items()))
    model.save(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
