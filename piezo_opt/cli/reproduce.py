"""``piezo-opt reproduce``: the paper's studies (Table III, Figs. 3–9)."""

from __future__ import annotations

import argparse
from typing import Any

from piezo_opt.cli.argtypes import frequency_list, positive_int
from piezo_opt.plant.loading import load_plant
from piezo_opt.progress import timestamped
from piezo_opt.studies.reproduce import run_reproduce

__all__ = [
    "register",
]


def _run(args: argparse.Namespace) -> int:
    """Run the studies, write the report and print Table III."""
    plant = load_plant(args.plant) if args.plant else None
    progress = timestamped(quiet=args.quiet)
    result = run_reproduce(
        args.out,
        plant=plant,
        plant_name=args.plant or "built-in PiezoStage",
        freqs_hz=args.freqs,
        seed=args.seed,
        quick=args.quick,
        workers=args.workers,
        progress=progress,
    )
    table = result.table3.to_dict()
    width = max(18, *(len(name) + 1 for name in table))
    freqs = next(iter(table.values()))
    print(f"{'controller':<{width}}" + "".join(f"{f + ' Hz':>20}" for f in freqs))
    for name, per in table.items():
        cells = "".join(f"{m['e_max_um']:>9.4f} /{m['e_rms_um']:>8.4f}" for m in per.values())
        print(f"{name:<{width}}{cells}")
    print(f"(e_max / e_rms in µm) wrote {result.report_path} and metrics.json")
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``reproduce`` subcommand to ``parser.add_subparsers()`` and return its parser."""
    p = subparsers.add_parser("reproduce", help="run the paper's studies (Table III, Figs. 3-9)")
    p.add_argument("--quick", action="store_true", help="reduced settings for a smoke run")
    p.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        help="processes for the independent fits and learning sessions (default: the idle "
        "CPUs); the results do not depend on it",
    )
    p.add_argument("--out", default="results/reproduce", help="output folder")
    p.add_argument(
        "--plant",
        default=None,
        help=(
            "a Plant as module:attr or path/to/file.py:attr (instance, class or "
            "zero-argument factory)"
        ),
    )
    p.add_argument(
        "--freqs",
        type=frequency_list,
        default=None,
        help=(
            "Table III frequencies in Hz (default: the plant's reference_freqs_hz if it "
            "declares them, else 1,10,50,100)"
        ),
    )
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.set_defaults(func=_run)
    return p
