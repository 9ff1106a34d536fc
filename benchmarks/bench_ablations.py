"""Feature ablation: PPO with features="vfe", "geometry", "oracle", same budget and seeds; prints JSON.

    python benchmarks/bench_ablations.py [--config configs/ppo/default.yaml] [--timesteps 16000]
        [--seeds 0 1 2] [--features vfe geometry oracle] [--episodes 50] [--eval-seed 200000]
        [--n-envs 2] [--checkpoint C] [--baselines] [--features-override F:KEY=VALUE ...]
        [--out runs/ablations] [key=value ...]

For every (features, seed) it trains ``agents/train_ppo.py``'s :func:`train` with the config plus
``env.features=<f> total_timesteps=<T> seed=<s>`` into ``OUT/<f>/seed<s>/``, then evaluates the final
policy with :mod:`agents.rollout`'s functions on the **eval split**, on the same ``--episodes`` seeded
episodes for every run (sampled or argmax actions as the config's ``eval.deterministic``). Per
features mode it reports the pooled episodes (mean and 95 % interval, as evaluate.py: Wilson for
success, Student-t for the others) and the per-seed success rates with their across-seed t-interval.
``--baselines`` adds the random and heuristic agents under each features mode (the heuristic reads
``landmark_target``, so it can only explore with ``geometry``). Because every run plays the same
episodes, it also reports the paired differences ``ppo (vfe)`` − every other row
(``agents.stats.paired_differences``) and the fraction of the oracle − geometry gap in success and
SPL that vfe closes. Across training runs it reports, per features mode and for success and SPL, the
interquartile mean (IQM) and the mean of the runs × episodes score matrix with stratified-bootstrap
95 % intervals, and the probability that vfe improves on geometry and on oracle (the aggregates of
rliable, :func:`agents.stats.aggregate_across_runs` / :func:`~agents.stats.probability_of_improvement`).
Writes ``OUT/ablations.json`` and ``OUT/ablations.md``. Slow (minutes per run):
not run in CI.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from agents.report import markdown_table, paired_table
from agents.rollout import env_kwargs, evaluate_agents, load_policy, make_agent
from agents.stats import (
    CI_DESCRIPTION,
    aggregate_across_runs,
    confidence_interval,
    gap_closed,
    paired_differences,
    probability_of_improvement,
    summarise,
)
from agents.train_ppo import DEFAULT_CONFIG, load_config, train
from vfe.fileio import atomic_write_text

_SAME = ("env", "ppo", "policy", "bc", "seed", "total_timesteps", "n_envs")


def reused_run(run_dir: Path, cfg: dict) -> dict:
    """A finished train_ppo.py run standing in for training ``cfg`` again (see ``--reuse``)."""
    import yaml

    done = yaml.safe_load((run_dir / "config.yaml").read_text())
    diff = [k for k in _SAME if done.get(k) != cfg.get(k)]
    if diff:
        raise SystemExit(f"reusing {run_dir}: its config differs from this ablation's in {diff}")
    summary = json.loads((run_dir / "summary.json").read_text())
    if summary.get("interrupted"):
        raise SystemExit(f"{run_dir}: that run was interrupted before its budget (resume it with "
                         f"agents/train_ppo.py --resume first)")
    return {"model": run_dir / "model.zip", "summary": summary}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(DEFAULT_CONFIG))
    ap.add_argument("--timesteps", type=int, default=None, help="training budget per run (default: the config's)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--features", nargs="+", default=["vfe", "geometry", "oracle"])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--eval-seed", type=int, default=200000)
    ap.add_argument("--n-envs", type=int, default=None)
    ap.add_argument("--checkpoint", default=None, help="encoder checkpoint for vfe/oracle (default: bundled)")
    ap.add_argument("--baselines", action="store_true")
    ap.add_argument("--features-override", action="append", default=[], metavar="FEATURES:KEY=VALUE",
                    help="an override for one features mode only, e.g. geometry:bc.teacher.belief_threshold=0.05 "
                         "(repeatable)")
    ap.add_argument("--reuse", action="append", default=[], metavar="FEATURES=DIR",
                    help="evaluate the finished run in DIR (model.zip + config.yaml written by train_ppo.py) "
                         "instead of training that features mode again; its config must match this one "
                         "(same env, PPO, BC sections, budget and seed), else it is an error. One seed only")
    ap.add_argument("--skip-done", action="store_true",
                    help="reuse OUT/<features>/seed<s>/ where a finished run with this config is already "
                         "there (model.zip + summary.json), e.g. to add seeds to an ablation")
    ap.add_argument("--out", default="runs/ablations")
    ap.add_argument("overrides", nargs="*", help="dotted key=value for the PPO config")
    args = ap.parse_args(argv)
    per_feature: dict[str, list[str]] = {}
    for item in args.features_override:
        feat, sep, ov = item.partition(":")
        if not sep or "=" not in ov or feat not in ("vfe", "geometry", "oracle"):
            ap.error(f"--features-override {item!r} must look like FEATURES:KEY=VALUE with FEATURES one of "
                     f"vfe, geometry, oracle")
        per_feature.setdefault(feat, []).append(ov)
    reuse = {}
    for item in args.reuse:
        feat, sep, d = item.partition("=")
        if not sep or feat not in ("vfe", "geometry", "oracle"):
            ap.error(f"--reuse {item!r} must look like FEATURES=DIR")
        reuse[feat] = Path(d)
    if reuse and len(args.seeds) != 1:
        ap.error("--reuse needs a single --seeds value")
    out = Path(args.out)
    rows, runs, run_scores = {}, {}, {}
    t_start = time.perf_counter()
    for feat in args.features:
        pooled, per_seed = [], []
        for seed in args.seeds:
            ov = [*args.overrides, *per_feature.get(feat, []), f"env.features={feat}"]
            if args.timesteps is not None:
                ov.append(f"total_timesteps={args.timesteps}")
            if args.checkpoint and feat != "geometry":
                ov.append(f"env.checkpoint={args.checkpoint}")
            cfg = load_config(args.config, ov)
            cfg["seed"] = seed
            if args.n_envs is not None:
                cfg["n_envs"] = args.n_envs
            run_dir = out / feat / f"seed{seed}"
            t0 = time.perf_counter()
            if feat in reuse:
                res = reused_run(reuse[feat], cfg)
                run_dir = reuse[feat]
            elif args.skip_done and (run_dir / "model.zip").is_file() and (run_dir / "summary.json").is_file():
                res = reused_run(run_dir, cfg)
                print(f"{feat}/seed{seed}: reusing the finished run in {run_dir}", file=sys.stderr)
            else:
                res = train(cfg, run_dir, command=f"bench_ablations.py features={feat} seed={seed}")
            kw = env_kwargs(cfg["env"], split="eval")
            det = bool(cfg["eval"].get("deterministic", True))  # as the run's own evaluations
            ev = evaluate_agents({f"{feat}/seed{seed}": load_policy(res["model"])}, kw, args.episodes,
                                 args.eval_seed, deterministic=det)
            eps = next(iter(ev.values()))["episodes"]
            pooled += eps
            for m in ("success", "spl"):
                run_scores.setdefault(m, {}).setdefault(feat, []).append([float(e[m]) for e in eps])
            s = summarise(eps)
            per_seed.append(s["success"]["mean"])
            runs[f"{feat}/seed{seed}"] = {"summary": s, "train": res["summary"],
                                         "wall_s": round(time.perf_counter() - t0, 1), "dir": str(run_dir)}
            if args.baselines and seed == args.seeds[0]:
                refs = {b: make_agent(b, seed) for b in ("random", "heuristic", "heuristic_scan")}
                for name, r in evaluate_agents(refs, kw,
                                               args.episodes, args.eval_seed).items():
                    rows[f"{name} ({feat})"] = {"summary": r["summary"], "episodes": r["episodes"]}
        mean, lo, hi = confidence_interval(per_seed)
        lo, hi = max(lo, 0.0), min(hi, 1.0)
        rows[f"ppo ({feat})"] = {"summary": summarise(pooled), "episodes": pooled,
                                 "success_across_seeds": {"per_seed": per_seed, "mean": mean, "ci_low": lo,
                                                          "ci_high": hi}}
    meta = {"config": args.config, "timesteps": args.timesteps, "seeds": args.seeds, "episodes": args.episodes,
            "eval_seed": args.eval_seed, "split": "eval", "overrides": args.overrides,
            "features_overrides": per_feature,
            "ci": f"over pooled episodes: {CI_DESCRIPTION}; across seeds: 95% Student-t interval of the "
                  "per-seed success rates",
            "wall_s": round(time.perf_counter() - t_start, 1)}
    paired, gap = {}, {}
    if "ppo (vfe)" in rows and len(rows) > 1:
        # every run and baseline played the same seeded episodes (pooled in the same seed order)
        paired = paired_differences(rows, reference="ppo (vfe)")
        if "ppo (geometry)" in rows and "ppo (oracle)" in rows:
            for m, g in gap_closed(rows, "ppo (vfe)", "ppo (geometry)", "ppo (oracle)").items():
                gap[m] = {"oracle_minus_geometry": g["oracle_minus_geometry"], "fraction_closed_by_vfe": g["fraction"],
                          "ci_low": g["ci_low"], "ci_high": g["ci_high"], "undefined_share": g["undefined_share"]}
    across, improve = across_runs(run_scores)
    payload = {"meta": meta, "runs": runs, "paired": paired, "gap_closed": gap, "across_runs": across,
               "probability_of_improvement": improve,
               "results": {k: {kk: vv for kk, vv in v.items() if kk != "episodes"} for k, v in rows.items()}}
    atomic_write_text(out / "ablations.json", json.dumps(payload, indent=2))
    seeds_md = "\n".join(f"- {k}: success per seed {v['success_across_seeds']['per_seed']} -> "
                         f"{v['success_across_seeds']['mean']:.3f} [{v['success_across_seeds']['ci_low']:.3f}, "
                         f"{v['success_across_seeds']['ci_high']:.3f}]"
                         for k, v in rows.items() if "success_across_seeds" in v)
    md = (f"# Feature ablation (eval split, {args.episodes} episodes x {len(args.seeds)} seeds, "
          f"budget {args.timesteps or 'config'} steps)\n\nmean [95% interval over pooled episodes: Wilson for "
          "Success, Student-t for the others]\n\n"
          + markdown_table(rows) + "\nAcross seeds (95% t-interval):\n\n" + seeds_md + "\n")
    if paired:
        md += ("\nPaired differences on the same episodes (mean [95% t-interval], paired t-test p):\n\n"
               + paired_table(paired))
    for m, g in gap.items():
        frac = g["fraction_closed_by_vfe"]
        ci = ("" if g["ci_low"] is None else
              f" [{g['ci_low']:.2f}, {g['ci_high']:.2f}] (paired bootstrap over the pooled episodes, given these runs)")
        if g.get("undefined_share"):
            ci = f" (no interval: the gap is ≤ 0 in {100 * g['undefined_share']:.1f} % of the bootstrap resamples)"
        md += (f"\n{m}: oracle − geometry = {g['oracle_minus_geometry']:+.3f}; fraction of it closed by vfe: "
               + ("n/a (oracle not above geometry)" if frac is None else f"{frac:.2f}{ci}") + "\n")
    md += across_runs_markdown(across, improve)
    atomic_write_text(out / "ablations.md", md)
    print(json.dumps(payload["results"], indent=2))


def across_runs(run_scores: dict) -> tuple[dict, dict]:
    """{metric: {features: [per-run episode scores]}} -> (IQM / mean with stratified-bootstrap intervals
    per metric and features mode, P(vfe > other) per metric)."""
    across, improve = {}, {}
    for m, by_feat in run_scores.items():
        if any(len(v) < 2 for v in by_feat.values()):  # one run: a bootstrap over runs has nothing to draw
            continue
        across[m] = {f: aggregate_across_runs(v) for f, v in by_feat.items()}
        if "vfe" in by_feat:
            for other in by_feat:
                if other != "vfe":
                    improve.setdefault(f"vfe > {other}", {})[m] = probability_of_improvement(by_feat["vfe"],
                                                                                           by_feat[other])
    return across, improve


def across_runs_markdown(across: dict, improve: dict) -> str:
    if not across:
        return "\nAcross training runs: n/a (the IQM and its bootstrap need at least 2 runs per features mode).\n"
    fmt = lambda d: f"{d['mean']:.3f} [{d['ci_low']:.3f}, {d['ci_high']:.3f}]"  # noqa: E731
    md = ("\nAcross training runs (rliable's aggregates over runs × episodes; stratified-bootstrap 95 % "
          "intervals):\n\n| features | runs | success IQM | success mean | SPL IQM | SPL mean |\n"
          "|---|---|---|---|---|---|\n")
    for f in across.get("success", {}):
        s, p = across["success"][f], across.get("spl", {}).get(f)
        md += (f"| {f} | {s['runs']} | {fmt(s['iqm'])} | {fmt(s['mean'])} | "
               + (f"{fmt(p['iqm'])} | {fmt(p['mean'])} |" if p else "| |") + "\n")
    for pair, by_m in improve.items():
        md += f"\nP({pair}): " + ", ".join(f"{m} {fmt(v)}" for m, v in by_m.items()) + "\n"
    return md


if __name__ == "__main__":
    main()
