"""``piezo-opt train``: fit the RBF feedforward network offline from recorded runs.

Each ``--data`` file is a CSV as read by :func:`piezo_opt.io.read_run_csv` (columns ``t_s,
r_um, u_ff_v, u_fb_v, y_um``). The targets are the applied control U = u_ff + u_fb (V);
the features are the reference's [r, v, a, jerk] (the paper) or, with ``--features
output``, those of the measured position (direct inverse learning), see
:class:`piezo_opt.training.dataset.Dataset`. The network is fitted by IPOPT
(:meth:`piezo_opt.rbf.network.RBFNetwork.fit`) with its progress on standard error, and saved
as JSON
(:meth:`~piezo_opt.rbf.network.RBFNetwork.save`; read it back with ``RBFNetwork.load``).

:func:`register_train` adds the subcommand to a parser.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

from piezo_opt.cli.argtypes import positive_int
from piezo_opt.io import read_run_csv
from piezo_opt.progress import task
from piezo_opt.rbf.network import RBFNetwork
from piezo_opt.training.dataset import FEATURE_SOURCES, Dataset
from piezo_opt.training.problem import HESSIANS

__all__ = [
    "register_train",
]


#: IPOPT iterations between two progress lines.
PROGRESS_EVERY = 10


def _progress_printer(stream: TextIO, every: int = PROGRESS_EVERY) -> Callable[[int, float], None]:
    """Return an IPOPT progress callback printing every ``every`` iterations."""

    def show(iteration: int, objective: float) -> None:
        if iteration % every == 0:
            print(
                f"  IPOPT iteration {iteration:4d}: objective ½SSE + ½λ‖θ‖² = {objective:.6g} V²",
                file=stream,
                flush=True,
            )

    return show


def _train(args: argparse.Namespace) -> tuple[RBFNetwork, Path]:
    """Read the data, fit and save the network; return it and the written path."""
    quiet = args.quiet
    parts = []
    for path in args.data:
        with task(f"reading {path}", quiet=quiet):
            run = read_run_csv(path)
            parts.append(Dataset.from_recorded(run, features=args.features))
    data = Dataset.concatenate(parts)
    net = RBFNetwork(args.hidden, max_iter=args.max_iter, seed=args.seed, hessian=args.hessian)
    if not quiet:
        print(
            f"fitting {args.hidden} nodes to {data.n_samples} samples from {len(parts)} "
            f"run(s), {args.features} features (IPOPT, {args.hessian} Hessian, at most "
            f"{args.max_iter} iterations)",
            file=sys.stderr,
            flush=True,
        )
    init = None
    if args.init is not None:
        with task(f"reading the starting model {args.init}", quiet=quiet):
            init = RBFNetwork.load(args.init)
    progress = None if quiet else _progress_printer(sys.stderr)
    net.fit(data.X, data.U, init=init, progress=progress)
    out = net.save(args.out)
    return net, out


def _cmd_train(args: argparse.Namespace) -> int:
    """Train a network from recorded runs and save it; return the exit code."""
    try:
        net, out = _train(args)
    except (ValueError, RuntimeError, OSError) as exc:
        print(f"piezo-opt train: error: {exc}", file=sys.stderr)
        return 2
    print(net.fit_report_.summary())
    print(f"wrote {out}")
    return 0


def register_train(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``train`` subcommand to an ``argparse`` subparsers object.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        Result of ``parser.add_subparsers()``.

    Returns
    -------
    argparse.ArgumentParser
        The new subparser (``func`` set to the command, which returns the exit code: 0, or
        2 with a message on standard error for unreadable or invalid data and failed fits).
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
    p.set_defaults(func=_cmd_train)
    return p
