"""``piezo-opt design-pid``: the loop design of the built-in stage and its figure."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from piezo_opt.control.design import design_for_stage, stage_model_set
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.plotting.loop import plot_loop
from piezo_opt.progress import task

__all__ = [
    "register",
]


def _run(args: argparse.Namespace) -> int:
    """Design the loop, write ``feedback.json`` and ``loop.png`` and print the margins."""
    out = Path(args.out)
    stage = PiezoStage()
    with task("designing the feedback loop (python-control)", quiet=args.quiet):
        design = design_for_stage(stage)
    design.save(out / "feedback.json")
    models = stage_model_set(stage)
    plot_loop(design, list(models.values()), labels=list(models), path=out / "loop.png")
    print(
        f"bandwidth {design.bandwidth_hz:.1f} Hz, GM {design.gain_margin_db:.1f} dB, "
        f"PM {design.phase_margin_deg:.1f} deg, Ms {design.sensitivity_peak_db:.2f} dB"
    )
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``design-pid`` subcommand to ``parser.add_subparsers()`` and return its parser."""
    p = subparsers.add_parser("design-pid", help="design the feedback loop of the built-in stage")
    p.add_argument("--out", default="results/design-pid", help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.set_defaults(func=_run)
    return p
