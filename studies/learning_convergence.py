"""Learning convergence: predicted against measured run-to-run contraction of the learner.

A thin example over :func:`piezo_opt.studies.learning_convergence.run_learning_convergence`
(the study, its cases and its files are described there): prints the predicted against the
measured ratios as each case finishes and writes ``convergence.json`` and
``convergence.png`` to ``--out``.

Run: ``python studies/learning_convergence.py [--out results/learning_convergence]``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from piezo_opt.cli.argtypes import frequency_list, positive_int
from piezo_opt.studies.learning_convergence import (
    TABLE_HEADER,
    format_case,
    run_learning_convergence,
)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the study; return the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/learning_convergence", help="output folder")
    parser.add_argument("--seed", type=int, default=0, help="seed of the learner and the noise")
    parser.add_argument(
        "--runs", type=positive_int, default=6, help="runs per learning curve (default 6)"
    )
    parser.add_argument(
        "--freqs",
        type=frequency_list,
        default=(10.0, 100.0),
        help="sine frequencies in Hz (10,100)",
    )
    parser.add_argument(
        "--periods", type=positive_int, default=3, help="periods of each run (default 3)"
    )
    args = parser.parse_args(argv)
    if args.runs < 2:
        parser.error("--runs must be >= 2 (a ratio needs two runs)")
    if args.periods < 2:
        parser.error("--periods must be >= 2 (the learner skips the first period)")
    out = Path(args.out)
    print(TABLE_HEADER)
    print("-" * len(TABLE_HEADER))
    run_learning_convergence(
        out,
        seed=args.seed,
        runs=args.runs,
        freqs_hz=args.freqs,
        periods=args.periods,
        progress=lambda case: print(format_case(case)),
    )
    print(f"wrote {out / 'convergence.json'} and {out / 'convergence.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
