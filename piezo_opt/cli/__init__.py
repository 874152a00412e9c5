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
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from piezo_opt.cli.argtypes import frequency_list, positive_float
from piezo_opt.cli.characterise import _cmd_characterise
from piezo_opt.cli.codegen import register_codegen
from piezo_opt.cli.design_pid import _cmd_design_pid
from piezo_opt.cli.identify import register_identify
from piezo_opt.cli.reproduce import _cmd_reproduce
from piezo_opt.cli.simulate import CONTROLLERS, _cmd_simulate
from piezo_opt.cli.sweep import register_sweep
from piezo_opt.cli.train import register_train
from piezo_opt.paper import TABLE3_FREQS_HZ

__all__ = [
    "main",
]


def build_parser() -> argparse.ArgumentParser:
    """Return the ``piezo-opt`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="piezo-opt",
        description="Model-free RBF feedforward design for piezoelectric stages.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("simulate", help="track a sine on the built-in stage")
    sim.add_argument(
        "--freq", type=positive_float, default=10.0, help="sine frequency in Hz (default 10)"
    )
    sim.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default="pid",
        help="controller (default pid: feedback only)",
    )
    sim.add_argument(
        "--periods",
        type=int,
        default=None,
        help="number of periods (default: at least 2 and 0.1 s)",
    )
    sim.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    sim.add_argument("--out", default="results/simulate", help="output folder")
    sim.add_argument("--quiet", action="store_true", help="no progress messages")
    sim.set_defaults(func=_cmd_simulate)

    pid = sub.add_parser("design-pid", help="design the feedback loop of the built-in stage")
    pid.add_argument("--out", default="results/design-pid", help="output folder")
    pid.add_argument("--quiet", action="store_true", help="no progress messages")
    pid.set_defaults(func=_cmd_design_pid)

    cha = sub.add_parser("characterise", help="measure the built-in stage and its PID loop")
    cha.add_argument(
        "--freqs",
        type=frequency_list,
        default=list(TABLE3_FREQS_HZ),
        help="comma-separated frequencies in Hz (default 1,10,50,100)",
    )
    cha.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    cha.add_argument("--out", default="results/characterise", help="output folder")
    cha.add_argument("--quiet", action="store_true", help="no progress messages")
    cha.set_defaults(func=_cmd_characterise)

    register_identify(sub)
    register_train(sub)
    register_codegen(sub)

    rep = sub.add_parser("reproduce", help="run the paper's studies (Table III, Figs. 3-9)")
    rep.add_argument(
        "--quick", action="store_true", help="reduced settings for a smoke run (under a minute)"
    )
    rep.add_argument("--out", default="results/reproduce", help="output folder")
    rep.add_argument(
        "--plant",
        default=None,
        help=(
            "a Plant as module:attr or path/to/file.py:attr (instance, class or "
            "zero-argument factory)"
        ),
    )
    rep.add_argument(
        "--freqs",
        type=frequency_list,
        default=list(TABLE3_FREQS_HZ),
        help="Table III frequencies in Hz (default 1,10,50,100)",
    )
    rep.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    rep.add_argument("--quiet", action="store_true", help="no progress messages")
    rep.set_defaults(func=_cmd_reproduce)
    register_sweep(sub)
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


if __name__ == "__main__":
    sys.exit(main())
