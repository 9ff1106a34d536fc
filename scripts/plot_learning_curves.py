"""Learning curves of one or more ``vfe.train`` runs from their ``metrics.csv``; writes one PNG.

    python scripts/plot_learning_curves.py --run runs/vae/A --run runs/vae/B --out docs/results/curves.png

Four panels against the global step: the training KL and the reconstruction's binary cross-entropy
(the logged ``bce``, per sample; L^rc itself, with the paper's [−1, 2] targets, is unbounded below
and negative), log scale; the reconstruction IoU of the training batches, and the validation MLE accuracy and IoU
(one point per epoch). A run is labelled by its folder name (``NAME=DIR`` sets the label).
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path


def read_metrics(run: Path) -> tuple[list[dict], list[dict]]:
    """(train rows, val rows) of ``run/metrics.csv``, numbers as floats (empty cells dropped)."""
    path = Path(run) / "metrics.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist (is {run} a vfe.train run folder?)")
    train, val = [], []
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            vals = {k: float(v) for k, v in row.items() if k != "kind" and v not in ("", None)}
            (val if row.get("kind") == "val" else train).append(vals)
    return train, val


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", action="append", required=True, metavar="[NAME=]DIR")
    ap.add_argument("--out", required=True, help="PNG file")
    args = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vfe.fileio import atomic_path

    fig, axes = plt.subplots(1, 4, figsize=(18, 4))
    for spec in args.run:
        name, _, d = spec.rpartition("=")
        d = Path(d)
        try:
            train, val = read_metrics(d)
        except FileNotFoundError as err:
            ap.error(str(err))
        name = name or d.name
        steps = [r["step"] for r in train]
        for key, style in (("kl", "-"), ("bce", "--")):
            ys = [r.get(key) for r in train]
            axes[0].plot(steps, ys, style, label=f"{name} {key}")
        axes[1].plot(steps, [r.get("iou") for r in train], label=name)
        vs = [r["step"] for r in val]
        axes[2].plot(vs, [r.get("val_acc") for r in val], "o-", label=name)
        axes[3].plot(vs, [r.get("val_iou") for r in val], "o-", label=name)
    axes[0].set_yscale("log")
    titles = ("training KL (—) and reconstruction BCE (– –)", "training IoU", "validation MLE accuracy",
              "validation IoU")
    for ax, title in zip(axes, titles):
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(args.out, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=90)
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
