"""Hyper-parameter sweep of the RBF feedforward: hidden nodes × λ × online step fraction.

A thin script over :func:`piezo_opt.studies.hyper.run_hyper`. On the built-in stage with the
designed PI + notch loop it records the training set once, then for every (n_hidden, λ) of
the grid cross-validates the IPOPT fit, fits the whole set, tracks the Table III sines with
the network (OfflineRBFNN+FB) and learns online run to run at the highest frequency for
every step fraction. It writes ``hyper.csv`` (one row per (n_hidden, λ, η)),
``hyper_summary.json`` (best settings by CV SSE and by closed-loop error), the figures
``hyper_cv_sse.png`` and ``hyper_closed_loop.png`` and the journal
``hyper_journal.jsonl`` (for ``--resume``) to ``--out``, and prints the summary table.

Run: ``python studies/hyper_sweep.py [--quick] [--out results/hyper] [--workers 2]``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from piezo_opt.cli.argtypes import positive_int
from piezo_opt.progress import timestamped
from piezo_opt.studies.hyper import format_summary, run_hyper
from piezo_opt.sweep import ProgressBar


def main(argv: Sequence[str] | None = None) -> int:
    """Run the sweep; return the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/hyper", help="output folder")
    parser.add_argument("--seed", type=int, default=0, help="noise, fold and init seed")
    parser.add_argument(
        "--quick", action="store_true", help="2 × 2 cases × 2 step fractions, tiny sizes"
    )
    parser.add_argument(
        "--workers", type=positive_int, default=None, help="local processes (default all cores)"
    )
    parser.add_argument(
        "--scheduler", default=None, help="dask scheduler, e.g. tcp://host:8786 (not --workers)"
    )
    parser.add_argument("--resume", action="store_true", help="continue the journal in --out")
    parser.add_argument("--quiet", action="store_true", help="no progress output")
    args = parser.parse_args(argv)
    if args.workers is not None and args.scheduler is not None:
        parser.error("give either --workers or --scheduler, not both")
    say = timestamped(quiet=args.quiet)
    out = Path(args.out)
    result = run_hyper(
        out,
        seed=args.seed,
        quick=args.quick,
        workers=args.workers,
        scheduler=args.scheduler,
        resume=args.resume,
        progress=None if args.quiet else ProgressBar(),
        say=say,
    )
    print(format_summary(result.rows))
    print(
        f"{result.n_ok} cases ok, {result.n_failed} failed, {result.n_skipped} from the "
        f"journal ({result.wall_time_s:.1f} s); wrote {out / 'hyper.csv'}, "
        "hyper_summary.json, hyper_cv_sse.png and hyper_closed_loop.png"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
