"""``piezo-opt train``: fit the RBF feedforward network offline from recorded runs.

The fit is :func:`piezo_opt.models.recorded.fit_recorded_runs`; the model is saved as
JSON (:meth:`~piezo_opt.models.network.RBFNetwork.save`; read it back with
``RBFNetwork.load``).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from piezo_opt.cli.argtypes import positive_int
from piezo_opt.models.recorded import fit_recorded_runs
from piezo_opt.training.dataset import FEATURE_SOURCES
from piezo_opt.training.problem import HESSIANS
from piezo_opt.training.solve import FitInterrupted

__all__ = [
    "register",
]


def _run(args: argparse.Namespace) -> int:
    """Train a network from recorded runs and save it; return the exit code."""
    try:
        net = fit_recorded_runs(
            args.data,
            n_hidden=args.hidden,
            features=args.features,
            max_iter=args.max_iter,
            hessian=args.hessian,
            seed=args.seed,
            init=args.init,
            quiet=args.quiet,
        )
        out = net.save(args.out)
    except FitInterrupted as exc:
        out = exc.network.save(args.out)
        print(exc.report.summary())
        print(
            f"piezo-opt train: interrupted; saved the best model so far to {out}",
            file=sys.stderr,
        )
        return 130
    except (ValueError, RuntimeError, OSError) as exc:
        print(f"piezo-opt train: error: {exc}", file=sys.stderr)
        return 2
    print(net.fit_report_.summary())
    print(f"wrote {out}")
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``train`` subcommand to ``parser.add_subparsers()`` and return its parser.

    Its handler also returns 130 on Ctrl-C, after saving the best model so far.
    """
    p = subparsers.add_parser(
        "train",
        help="fit the RBF feedforward network to recorded runs (CSV)",
        description=(
            "Fit the RBF network feedforward offline (IPOPT) to one or more recorded runs "
            "(CSV with t_s, r_um, u_ff_v, u_fb_v, y_um); the target is u_ff + u_fb (V). "
            "Writes the model as JSON (RBFNetwork.load reads it)."
        ),
    )
    p.add_argument(
        "--data",
        required=True,
        action="append",
        metavar="FILE.csv",
        help="recorded run CSV (t_s, r_um, u_ff_v, u_fb_v, y_um); repeat for several runs",
    )
    p.add_argument("--out", required=True, metavar="MODEL.json", help="model JSON file to write")
    p.add_argument(
        "--hidden", type=positive_int, default=15, help="hidden nodes (default 15, the paper)"
    )
    p.add_argument(
        "--features",
        choices=FEATURE_SOURCES,
        default="reference",
        help="features from the reference r (default, the paper) or the measured output y",
    )
    p.add_argument(
        "--max-iter", type=positive_int, default=500, help="IPOPT iteration limit (default 500)"
    )
    p.add_argument(
        "--hessian",
        choices=HESSIANS,
        default="least-squares",
        help="Hessian given to IPOPT (default least-squares)",
    )
    p.add_argument("--seed", type=int, default=0, help="initialisation seed (default 0)")
    p.add_argument(
        "--init",
        default=None,
        metavar="MODEL.json",
        help="start from this saved model (same --hidden; its feature scaling is kept), "
        "e.g. to refine it on newly recorded runs",
    )
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.set_defaults(func=_run)
    return p
