"""Per-class MLE accuracies of a ``vfe.evaluate`` report, re-weighted to another class mix.

    python scripts/class_mix_accuracy.py vfe/checkpoints/modelnet10/val.json [more.json ...]

The validation split is a 10 % draw of each train class, so its overall accuracy weights the classes
as train does (889 chairs, 106 bathtubs). The official ModelNet10 test split is nearly balanced. This
prints, per report, the overall accuracy, the mean class accuracy and the accuracy with the per-class
accuracies weighted by the official test split's class sizes (``MODELNET10_TEST``: ModelNet10's
published split sizes, the count of models per class, not any result on it). An estimate of what the
class mix alone does to the number, not a measurement on test.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

#: models per class in the official ModelNet10 test split (908 in all)
MODELNET10_TEST = {"bathtub": 50, "bed": 100, "chair": 100, "desk": 86, "dresser": 86, "monitor": 100,
                   "night_stand": 86, "sofa": 100, "table": 100, "toilet": 100}


def reweighted(per_class: dict, weights: dict) -> float:
    """The per-class accuracies ``per_class`` averaged with the class weights ``weights``."""
    missing = sorted(c for c in weights if not isinstance(per_class.get(c), (int, float)))
    if missing:  # vfe.evaluate writes null for a class with no views
        raise ValueError(f"the report has no accuracy for {missing}")
    return sum(per_class[c] * w for c, w in weights.items()) / sum(weights.values())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("reports", nargs="+", help="metrics.json / val.json of vfe.evaluate")
    args = ap.parse_args(argv)
    rows = []
    for path in args.reports:
        try:
            mle = json.loads(Path(path).read_text())["mle"]
            row = {"report": path, "accuracy": mle["accuracy"], "mean_class_accuracy": mle["mean_class_accuracy"],
                   "test_mix_accuracy": reweighted(mle["per_class"], MODELNET10_TEST)}
        except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            sys.exit(f"class_mix_accuracy.py: {path}: not a vfe.evaluate report with per-class MLE accuracies ({e})")
        rows.append(row)
        print(f"{path}: overall {100 * row['accuracy']:.2f} %, mean class {100 * row['mean_class_accuracy']:.2f} %, "
              f"test-mix weighted {100 * row['test_mix_accuracy']:.2f} %")
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
