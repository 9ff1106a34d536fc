"""Bundle a trained VFE checkpoint into the package: ``vfe/checkpoints/<name>/``.

    python scripts/bundle_checkpoint.py --run runs/vae/procedural --name procedural \
        --data data/procedural_12v.npz --command "python -m vfe.train --config ..."

Writes, atomically each: ``model.pt`` (weights, model config, dataset meta and last metrics; no
optimizer state, so it stays a few MB), ``config.yaml`` (the resolved training config),
``command.txt`` (the commands that made it) and ``eval.json`` (``python -m vfe.evaluate`` on the
dataset's test split, with its PNGs beside it; ``--baseline NAME=CKPT`` adds softmax baselines;
``--eval-only`` re-evaluates an already bundled checkpoint).
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from vfe.checkpoint import load_checkpoint, save_checkpoint
from vfe.evaluate import evaluate, parse_baselines, summary_line
from vfe.fileio import atomic_write_text, write_json


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", help="training out_dir (holds last.pt / best.pt / config.yaml)")
    ap.add_argument("--which", default="last.pt", help="checkpoint file in the run folder")
    ap.add_argument("--name", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--command", action="append", default=[], help="command that made it (repeatable)")
    ap.add_argument("--baseline", action="append", default=[], metavar="NAME=CKPT",
                    help="softmax baseline (python -m vfe.classifier) evaluated into eval.json (repeatable)")
    ap.add_argument("--eval-only", action="store_true",
                    help="re-evaluate the bundled vfe/checkpoints/NAME/model.pt into its eval.json (weights, "
                         "config and command.txt untouched)")
    args = ap.parse_args()
    if not args.eval_only and not args.run:
        ap.error("--run is required (or --eval-only to re-evaluate a bundled checkpoint)")
    baselines = parse_baselines(ap, args.baseline)
    dest = Path(__file__).resolve().parents[1] / "vfe" / "checkpoints" / args.name
    if args.eval_only:
        if not (dest / "model.pt").is_file():
            ap.error(f"--eval-only: {dest / 'model.pt'} does not exist")
    else:
        run = Path(args.run)
        state = load_checkpoint(run / args.which)
        dest.mkdir(parents=True, exist_ok=True)
        keep = {k: state[k] for k in ("model", "model_config", "config", "epoch", "step", "meta", "metrics")
                if k in state}
        save_checkpoint(dest / "model.pt", keep)
        atomic_write_text(dest / "config.yaml", (run / "config.yaml").read_text())
        atomic_write_text(dest / "command.txt", "\n".join(args.command) + "\n")
    # the figures go to a fresh folder that replaces eval/ only once the evaluation succeeded: an earlier
    # bundle's figures (e.g. of baselines not evaluated now) do not stay beside these, and a failed
    # evaluation leaves the earlier eval/ and eval.json as they were
    tmp = dest / "eval.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    result = evaluate(dest / "model.pt", args.data, out=tmp, baselines=baselines)
    if (dest / "eval").exists():
        shutil.rmtree(dest / "eval")
    tmp.rename(dest / "eval")
    write_json(dest / "eval.json", {"summary": summary_line(result), **result})
    print(summary_line(result))


if __name__ == "__main__":
    main()
