"""Bundle a trained VFE checkpoint into the package: ``vfe/checkpoints/<name>/``.

    python scripts/bundle_checkpoint.py --run runs/vae/procedural --name procedural \
        --data data/procedural_12v.npz --command "python -m vfe.train --config ..."

Writes, atomically each: ``model.pt`` (weights, model config, dataset meta and last metrics; no
optimizer state, so it stays a few MB), ``config.yaml`` (the resolved training config),
``command.txt`` (the commands that made it) and ``eval.json`` (``python -m vfe.evaluate`` on the
dataset's test split, with its PNGs beside it; ``--baseline NAME=CKPT`` adds softmax baselines;
``--eval-only`` re-evaluates an already bundled checkpoint). ``--recon-threshold val`` first evaluates
the checkpoint on the validation split (``val.json``) and stores the occupancy threshold of the best
mean IoU there in the checkpoint (``meta["recon_threshold"]``, :func:`vfe.evaluate.choose_recon_threshold`),
so that the test split is read once, at a threshold it did not choose. ``--refit-class-priors spread``
first refits the class prior means with the encoder held fixed (:func:`vfe.priors.refit_class_priors`,
on the run's train views; validation MLE before and after in ``meta["class_priors_refit"]``), so that
the threshold choice and both evaluations see the priors that ship.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from pathlib import Path

from vfe.checkpoint import load_checkpoint, load_model, save_checkpoint
from vfe.evaluate import choose_recon_threshold, evaluate, parse_baselines, summary_line
from vfe.fileio import atomic_write_text, write_json
from vfe.splits import split_names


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
                    help="re-evaluate the bundled vfe/checkpoints/NAME/model.pt into its eval.json (weights "
                         "and config untouched; with --recon-threshold the threshold in model.pt's meta is "
                         "set anew and the call is appended to command.txt)")
    ap.add_argument("--recon-threshold", default=None, metavar="val|T",
                    help="occupancy threshold stored in the checkpoint for its completed shapes and "
                         "reconstruction IoU: 'val' = the best mean IoU on the run's validation split "
                         "(written to val.json), or a number in (0, 1). Default: a fresh bundle has none "
                         "(0.5); --eval-only keeps the bundled one")
    ap.add_argument("--refit-class-priors", choices=("spread", "hinge"), default=None,
                    help="refit the class prior means with the encoder fixed (vfe.priors): 'spread' holds only "
                         "their mean distance at δ^c, so they are not pinned at the hinge; not with --eval-only")
    args = ap.parse_args()
    if args.eval_only and args.refit_class_priors:
        ap.error("--refit-class-priors changes the weights: bundle from --run, not with --eval-only")
    if not args.eval_only and not args.run:
        ap.error("--run is required (or --eval-only to re-evaluate a bundled checkpoint)")
    if args.recon_threshold not in (None, "val"):
        try:
            t = float(args.recon_threshold)
        except ValueError:
            t = float("nan")
        if not 0.0 < t < 1.0:
            ap.error(f"--recon-threshold expects 'val' or a number in (0, 1), got {args.recon_threshold!r}")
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
        if args.refit_class_priors:
            keep = refit_priors(run / args.which, keep, args.refit_class_priors, args.data)
        save_checkpoint(dest / "model.pt", keep)
        atomic_write_text(dest / "config.yaml", (run / "config.yaml").read_text())
        atomic_write_text(dest / "command.txt", "\n".join(args.command) + "\n")
        if args.recon_threshold != "val" and (dest / "val.json").exists():
            (dest / "val.json").unlink()  # an earlier bundle's threshold choice, not this checkpoint's
    if args.recon_threshold is not None:
        set_recon_threshold(dest, args.recon_threshold, args.data)
        if args.eval_only:
            line = " ".join(["python scripts/bundle_checkpoint.py --eval-only", f"--name {args.name}",
                             f"--data {args.data}", f"--recon-threshold {args.recon_threshold}"])
            atomic_write_text(dest / "command.txt", (dest / "command.txt").read_text() + line + "\n")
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


def refit_priors(source: Path, state: dict, mode: str, data: str) -> dict:
    """``state`` with its class prior means refitted by :func:`vfe.priors.refit_class_priors` on
    ``data`` (the fit reads the checkpoint file ``source``), the report in ``meta["class_priors_refit"]``."""
    from vfe.priors import refit_class_priors, set_prior_means

    means, report = refit_class_priors(source, data, mode=mode)
    model, _ = load_model(source)
    report["residual"] = set_prior_means(model, "class", means)
    b, a = report["before"]["val_mle_accuracy"], report["after"]["val_mle_accuracy"]
    print(f"class priors refitted ({mode}): validation MLE {b:.4f} -> {a:.4f}, pairs within 0.1 of δ^c "
          f"{report['before']['pairs_within_0.1_of_delta']} -> {report['after']['pairs_within_0.1_of_delta']}")
    return {**state, "model": model.state_dict(), "meta": {**(state.get("meta") or {}), "class_priors_refit": report}}


def set_recon_threshold(dest: Path, how: str, data: str) -> float:
    """Store the occupancy threshold in ``dest/model.pt``'s meta: ``how`` = "val" (chosen on the
    validation split of ``data`` that the checkpoint's training config held out, whose evaluation goes
    to ``dest/val.json``) or a number. ``model.pt`` is written once, at the end: a failed validation
    run leaves it as it was."""
    state = load_checkpoint(dest / "model.pt")
    meta = {k: v for k, v in (state.get("meta") or {}).items()
            if k not in ("recon_threshold", "recon_threshold_source")}
    state["meta"] = meta
    if how == "val":
        dcfg = (state.get("config") or {}).get("data") or {}
        split_kw = {k: dcfg[k] for k in ("val_fraction", "val_seed") if dcfg.get(k) is not None}
        # the validation run decodes a copy without a threshold, so it reports every one of the grid
        fd, tmp = tempfile.mkstemp(suffix=".pt", prefix=".val.", dir=dest)
        os.close(fd)
        try:
            save_checkpoint(tmp, state)
            # the split it held out: the random draw, or the shape clusters of data.val: val_shift
            val = evaluate(tmp, data, split=split_names(dcfg)[1], **split_kw)
        finally:
            Path(tmp).unlink(missing_ok=True)
        val["checkpoint"] = str(dest / "model.pt")
        by_thr = val["reconstruction_iou"]["by_threshold"]
        t = choose_recon_threshold(by_thr)
        source = (f"val: the best mean IoU on {val['samples']} validation views "
                  f"({by_thr[str(t)]:.4f} at {t}, {by_thr['0.5']:.4f} at 0.5)")
        write_json(dest / "val.json", {"summary": summary_line(val), **val})
    else:
        t, source = float(how), "given: scripts/bundle_checkpoint.py --recon-threshold"
    meta.update(recon_threshold=t, recon_threshold_source=source)
    save_checkpoint(dest / "model.pt", state)
    print(f"recon_threshold = {t} ({source})")
    return t


if __name__ == "__main__":
    main()
