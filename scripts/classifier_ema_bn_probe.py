"""Does a classifier's weight average (``vfe.classifier --ema``) score differently with BatchNorm statistics
of its own weights? (session 29: averaged statistics broke the VAE's average early in its run.)

For each ``model_ema.pt``: its held-out accuracy as saved (averaged statistics), and after
:func:`vfe.train.refresh_batch_norm` on 32 batches of 64 training samples of the same split, stretched as the
run trained (fixed seed). Prints one JSON object::

    python scripts/classifier_ema_bn_probe.py --data data/modelnet10_12v.npz runs/study/RUN/model_ema.pt ...
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from vfe.classifier import load_classifier
from vfe.dataset import VoxelDataset
from vfe.protocol import test_samples
from vfe.splits import VAL_FRACTION, VAL_SEED, split_indices, split_names
from vfe.train import EMA_BN_BATCHES, refresh_batch_norm


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("models", nargs="+", help="model_ema.pt files of vfe.classifier runs (with their metrics.json)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    ds = VoxelDataset.load(args.data)
    out = {}
    for path in map(Path, args.models):
        m = json.loads((path.parent / "metrics.json").read_text())
        split, stretch = m["val_split"], float(m.get("augment_stretch") or 1.0)
        frac, vseed = m.get("val_fraction", VAL_FRACTION), m.get("val_seed", VAL_SEED)
        held = test_samples(ds, split, val_fraction=frac, val_seed=vseed)
        train_idx = split_indices(ds, split_names({"val": split})[0], frac, vseed)
        clf = load_classifier(path)
        rng = np.random.default_rng([0, 29])
        idx = rng.choice(train_idx, EMA_BN_BATCHES * 64, replace=False)
        batches = []
        for lo in range(0, len(idx), 64):
            sel = np.sort(idx[lo:lo + 64])
            v = ds.stretched(sel, rng, stretch)[0] if stretch > 1.0 else ds.single_views(sel)
            batches.append(torch.from_numpy(np.ascontiguousarray(v)).float()[:, None])
        truth = ds.label_class[held]
        before = float((clf.predict(ds.single_views(held)) == truth).mean())
        refresh_batch_norm(clf.model, batches)
        clf.model.eval()
        after = float((clf.predict(ds.single_views(held)) == truth).mean())
        out[str(path)] = {"split": split, "samples": int(len(held)), "saved_metrics_ema": m["ema"]["val_accuracy"],
                          "averaged_bn": before, "refreshed_bn": after, "difference": after - before}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
