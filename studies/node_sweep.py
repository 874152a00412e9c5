"""Hidden-node sweep: k-fold cross-validated SSE of the RBF network over 7–17 nodes (eq. 2).

A thin example over :func:`piezo_opt.studies.node_sweep.run_node_sweep` (the study and its
files are described there): writes ``node_sweep.csv`` and ``node_sweep.png`` to ``--out`` and
prints the scores per node count.

Run: ``python studies/node_sweep.py [--quick] [--out results/node_sweep]``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from piezo_opt.studies.node_sweep import FULL, QUICK, format_node_sweep, run_node_sweep
from piezo_opt.training.dataset import FEATURE_SOURCES


def _candidates(text: str) -> tuple[int, ...]:
    """Parse ``'7-17'`` or ``'7,9,15'``."""
    try:
        if "-" in text:
            lo, hi = (int(v) for v in text.split("-"))
            values = tuple(range(lo, hi + 1))
        else:
            values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected e.g. 7-17 or 7,9,15, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"node counts must be >= 1, got {text!r}")
    return values


def main(argv: Sequence[str] | None = None) -> int:
    """Run the sweep; return the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/node_sweep", help="output folder")
    parser.add_argument(
        "--quick", action="store_true", help="2 candidates, 2 folds, 15 iterations, 300 samples"
    )
    parser.add_argument("--candidates", type=_candidates, default=None, help="e.g. 7-17")
    parser.add_argument("--k-folds", type=int, default=None, help="folds (default 5)")
    parser.add_argument("--max-iter", type=int, default=None, help="IPOPT iterations per fit")
    parser.add_argument(
        "--samples-per-freq", type=int, default=None, help="training samples per frequency"
    )
    parser.add_argument("--features", choices=FEATURE_SOURCES, default="reference")
    parser.add_argument("--seed", type=int, default=0, help="noise, fold and init seed")
    args = parser.parse_args(argv)
    cfg = dict(QUICK if args.quick else FULL)
    given = {
        "candidates": args.candidates,
        "k_folds": args.k_folds,
        "max_iter": args.max_iter,
        "samples": args.samples_per_freq,
    }
    cfg.update({k: v for k, v in given.items() if v is not None})
    sweep, csv_path, png_path = run_node_sweep(
        args.out,
        candidates=cfg["candidates"],
        k_folds=cfg["k_folds"],
        max_iter=cfg["max_iter"],
        samples_per_freq=cfg["samples"],
        features=args.features,
        seed=args.seed,
    )
    print(f"{format_node_sweep(sweep)}; wrote {csv_path} and {png_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
