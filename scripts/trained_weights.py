"""Copy a ``train.ema`` checkpoint with its trained weights as the model (the average set aside).

A run with ``train.ema`` > 0 saves the moving average as ``model`` (what evaluation and bundling read)
and the trained weights as ``train_model`` (what ``--resume`` continues). To score the two weight sets of
one run against each other with the project's own commands::

    python scripts/trained_weights.py runs/vae/RUN/last.pt runs/vae/RUN/last_trained.pt
    python -m vfe.evaluate --checkpoint runs/vae/RUN/last_trained.pt --data FILE --split val ...

The copy evaluates and bundles; it does not resume (no optimizer state, no RNG).
"""
from __future__ import annotations

import argparse
import sys

from vfe.checkpoint import CheckpointError, trained_weights_checkpoint


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("src", help="checkpoint of a run with train.ema > 0 (last.pt or best.pt)")
    ap.add_argument("dst", help="the copy to write (a new file)")
    args = ap.parse_args(argv)
    try:
        out = trained_weights_checkpoint(args.src, args.dst)
    except (CheckpointError, OSError, ValueError, KeyError, RuntimeError) as err:  # one line, not a traceback
        ap.error(str(err))
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
