"""The share of the geometry → oracle gap that VFE features close, from one agents/evaluate.py report.

    python scripts/gap_closure.py --results runs/eval_s20/relaxed_geometry/results.json \
        --vfe frontier_relaxed --geometry frontier_relaxed+geometry --oracle frontier_relaxed+oracle \
        --out docs/results/gap_closure_multiroom_frontier_relaxed.json

The three rows must have played the same seeded episodes (agents/evaluate.py ``--add-results`` merges
runs of one task, seed and episode count). Per metric (success, SPL) it prints the three means, the gap
oracle − geometry and the fraction (vfe − geometry) / (oracle − geometry), with a paired percentile
bootstrap interval over episodes (:func:`agents.stats.gap_closed`). For trained agents with several
seeds, ``benchmarks/bench_ablations.py`` reports the same fraction over its pooled runs.
"""

from __future__ import annotations

import argparse
import json
import sys

from agents.stats import gap_closed
from vfe.fileio import write_json


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--results", required=True, help="results.json of agents/evaluate.py")
    ap.add_argument("--vfe", required=True, help="row name of the agent with VFE features")
    ap.add_argument("--geometry", required=True, help="row name of the same agent with geometry features")
    ap.add_argument("--oracle", required=True, help="row name of the same agent with oracle features")
    ap.add_argument("--reps", type=int, default=5000, help="bootstrap resamples")
    ap.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    ap.add_argument("--out", help="write the JSON here (atomically) as well as to stdout")
    args = ap.parse_args(argv)
    try:
        with open(args.results) as fh:
            payload = json.load(fh)
        results = payload["results"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as err:
        ap.error(f"--results {args.results}: not a readable agents/evaluate.py results.json ({err})")
    try:
        gaps = gap_closed(results, args.vfe, args.geometry, args.oracle, reps=args.reps, seed=args.seed)
    except ValueError as err:
        ap.error(f"--results {args.results}: {err}")
    meta = payload.get("meta", {})
    out = {"results": args.results, "rows": {"vfe": args.vfe, "geometry": args.geometry, "oracle": args.oracle},
           "task": meta.get("task"), "seed": meta.get("seed"), "episodes": meta.get("episodes"),
           "agent_options": {k: v for k, v in (meta.get("agent_options") or {}).items()
                             if k in (args.vfe, args.geometry, args.oracle)},
           "bootstrap": {"reps": args.reps, "seed": args.seed, "interval": "95% percentile, paired over episodes"},
           "gap_closed": gaps}
    if args.out:
        write_json(args.out, out)
    json.dump(out, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
