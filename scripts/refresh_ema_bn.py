"""Give a ``train.ema`` checkpoint's average BatchNorm statistics of its own weights.

Runs written before session 29 saved the average with *averaged* BatchNorm statistics, which do not fit the
averaged weights early in a run (``vfe.train.refresh_batch_norm``); this writes a copy whose statistics are
recomputed on the training batches a run of this version uses::

    python scripts/refresh_ema_bn.py runs/vae/RUN/last.pt runs/vae/RUN/last_bn.pt [--data FILE]
"""
from __future__ import annotations

import argparse
import sys

from vfe.checkpoint import CheckpointError
from vfe.train import refresh_checkpoint_batch_norm


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("src", help="checkpoint of a run with train.ema > 0")
    ap.add_argument("dst", help="the copy to write")
    ap.add_argument("--data", default=None, help="dataset file (default: the checkpoint config's data.path)")
    args = ap.parse_args(argv)
    try:
        print(refresh_checkpoint_batch_norm(args.src, args.dst, args.data))
    except (CheckpointError, OSError, ValueError, KeyError, RuntimeError) as err:  # one line, not a traceback
        ap.error(str(err))
    return 0


if __name__ == "__main__":
    sys.exit(main())
