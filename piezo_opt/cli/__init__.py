"""Command-line interface: ``piezo-opt <command>``.

Commands
--------
simulate
    Track the Table III sine r = 50 − 40 cos(2π f t) µm on the built-in stage with a
    controller and write ``metrics.json`` and figures.
design-pid
    Design the feedback loop for the built-in stage and write its report and Bode plot.
train
    Train the RBF network offline (IPOPT) from recorded CSV runs.
learn
    One run-to-run learning step from a run recorded with the user's own controller: the
    next network and the next feedforward table of one period.
memory
    The memory feedforward: ``memory fit`` to feedforward tables, ``memory play`` on one
    period of another reference.
codegen
    Export the online update law and the feedforward as C code for an embedded controller.
identify
    Identify an MPI or Hammerstein model from a recorded CSV (model-based baselines).
reproduce
    Run the paper's studies (Table III, Figs. 3–9) on the built-in stage or any Plant and
    write ``report.md``, ``metrics.json`` and figures.
sweep
    Design studies at scale: ``sweep robustness`` (controllers on N perturbed stages) and
    ``sweep hyper`` (hidden nodes × λ × η), on local processes or a Dask cluster.
characterise
    Measure the built-in stage (stroke, hysteresis, creep, resonance), design its feedback
    loop and tabulate PID-only tracking errors; writes ``characterise.json``.

Each command is a module of this package with ``register(subparsers)``, which adds its
parser and sets its handler; the handler parses the arguments, calls the library, prints
and returns the exit code: 0, or 2 with a message on standard error for bad input (a
missing file, NaN in the data, a voltage out of range, a failed fit).
``piezo-opt --version`` prints the package version.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from piezo_opt import __version__
from piezo_opt.cli import (
    characterise,
    codegen,
    design_pid,
    identify,
    learn,
    memory,
    reproduce,
    simulate,
    sweep,
    train,
)

__all__ = [
    "build_parser",
    "main",
]


#: The subcommand modules, in the order of ``piezo-opt --help``.
COMMANDS = (
    simulate,
    design_pid,
    characterise,
    identify,
    train,
    learn,
    memory,
    codegen,
    reproduce,
    sweep,
)


def build_parser() -> argparse.ArgumentParser:
    """Return the ``piezo-opt`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="piezo-opt",
        description="Model-free RBF feedforward design for piezoelectric stages.",
    )
    parser.add_argument("--version", action="version", version=f"piezo-opt {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; return the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, RuntimeError, OSError, ImportError) as exc:
        print(f"piezo-opt {args.command}: error: {exc}", file=sys.stderr)
        return 2
