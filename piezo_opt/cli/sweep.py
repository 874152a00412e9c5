"""``piezo-opt sweep``: design studies at scale, on local processes or a Dask cluster.

``piezo-opt sweep robustness`` evaluates every Table III controller (designed and trained
once on the nominal stage) on N perturbed stages, with each unit's own run-to-run learning
(filtered network learner, ILC+FB) and the confusion matrix of the predicted against the
measured learning verdicts (:mod:`piezo_opt.studies.robustness`);
``piezo-opt sweep hyper`` sweeps the network's hidden nodes × λ × η
(:mod:`piezo_opt.studies.hyper`). Both write their cases as they finish to a journal in ``--out``:
``--resume`` continues an interrupted sweep, and a failing case is a row with its error.
``--workers N`` runs N local processes (default all cores); ``--scheduler tcp://host:port``
submits the same cases to an existing ``dask.distributed`` cluster instead.

:func:`register` adds the subcommand to a parser.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from piezo_opt.cli.argtypes import frequency_list, nonnegative_int, positive_int
from piezo_opt.paper import TABLE3_FREQS_HZ
from piezo_opt.progress import timestamped
from piezo_opt.studies.hyper import format_summary, run_hyper
from piezo_opt.studies.robustness import RobustnessConfig, markdown_summary, run_robustness
from piezo_opt.sweep.runner import ProgressBar

__all__ = [
    "register",
]


def _progress(args: argparse.Namespace) -> ProgressBar | None:
    return None if args.quiet else ProgressBar()


def _run_robustness(args: argparse.Namespace) -> int:
    """Run the robustness sweep and print its summary."""
    config = RobustnessConfig(
        n_stages=args.n,
        seed=args.seed,
        freqs_hz=tuple(args.freqs),
        online_runs=args.online_runs,
        online_freqs_hz=tuple(args.online_freqs),
        quick=args.quick,
    )
    result, summary = run_robustness(
        args.out,
        config,
        workers=args.workers,
        scheduler=args.scheduler,
        resume=args.resume,
        progress=_progress(args),
        say=timestamped(quiet=args.quiet),
    )
    print(markdown_summary(summary, config.freqs_hz))
    print(
        f"(e_rms over {result.n_ok} stages, {result.n_failed} failed, "
        f"{result.n_skipped} from the journal; {result.wall_time_s:.1f} s) "
        f"wrote {Path(args.out) / 'robustness.csv'} and robustness_summary.json"
    )
    return 0


def _run_hyper(args: argparse.Namespace) -> int:
    """Run the hyper-parameter sweep and print its table, best settings and counts."""
    result = run_hyper(
        args.out,
        seed=args.seed,
        quick=args.quick,
        workers=args.workers,
        scheduler=args.scheduler,
        resume=args.resume,
        progress=_progress(args),
        say=timestamped(quiet=args.quiet),
    )
    print(format_summary(result.rows))
    print(
        f"{result.n_ok} cases ok, {result.n_failed} failed, {result.n_skipped} from the "
        f"journal ({result.wall_time_s:.1f} s); wrote {Path(args.out) / 'hyper.csv'}, "
        "hyper_summary.json, hyper_cv_sse.png and hyper_closed_loop.png"
    )
    return 0


def _common(p: argparse.ArgumentParser, out: str) -> None:
    p.add_argument("--out", default=out, help=f"output folder (default {out})")
    p.add_argument("--seed", type=int, default=0, help="seed of every random choice (default 0)")
    p.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        help="local worker processes (default: all cores)",
    )
    p.add_argument(
        "--scheduler",
        default=None,
        help="dask.distributed scheduler address, e.g. tcp://host:8786 (instead of --workers)",
    )
    p.add_argument(
        "--resume", action="store_true", help="continue the sweep whose journal is in --out"
    )
    p.add_argument("--quick", action="store_true", help="reduced nominal training (smoke runs)")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``sweep robustness`` and ``sweep hyper`` to an ``argparse`` subparsers object.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        Result of ``parser.add_subparsers()``.

    Returns
    -------
    argparse.ArgumentParser
        The new ``sweep`` subparser (each study's ``func`` returns the exit code).
    """
    sweep = subparsers.add_parser("sweep", help="design studies at scale (robustness, hyper)")
    studies = sweep.add_subparsers(dest="study", required=True)

    rob = studies.add_parser(
        "robustness", help="Table III controllers on N perturbed stages (unit-to-unit variation)"
    )
    rob.add_argument("--n", type=positive_int, default=200, help="perturbed stages (default 200)")
    rob.add_argument(
        "--freqs",
        type=frequency_list,
        default=list(TABLE3_FREQS_HZ),
        help="Table III frequencies in Hz (default 1,10,50,100)",
    )
    rob.add_argument(
        "--online-runs",
        type=nonnegative_int,
        default=10,
        help="runs of each unit's own online learning (default 10; 0: none)",
    )
    rob.add_argument(
        "--online-freqs",
        type=frequency_list,
        default=[50.0, 100.0],
        help=(
            "frequencies of the online learning in Hz (default 50,100); the confusion "
            "matrix (paper target, gamma 2) is at the highest"
        ),
    )
    _common(rob, "results/robustness")
    rob.set_defaults(func=_run_robustness)

    hyp = studies.add_parser("hyper", help="hidden nodes x lambda x eta grid of the RBF network")
    _common(hyp, "results/hyper")
    hyp.set_defaults(func=_run_hyper)
    return sweep
