"""``piezo-opt learn``: one learning step from a run recorded on a stage with its own controller."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from typing import Any

from piezo_opt.cli.argtypes import nonnegative_int, positive_float, positive_int
from piezo_opt.io import read_run_csv
from piezo_opt.learning.loop_file import LearningLoop
from piezo_opt.learning.recorded import learn_from_recorded, write_feedforward_csv
from piezo_opt.models.network import RBFNetwork
from piezo_opt.paper import U_RANGE_V
from piezo_opt.plant.stage import PiezoStage

__all__ = [
    "register",
]


def _error(message: str) -> int:
    print(f"piezo-opt learn: error: {message}", file=sys.stderr)
    return 2


def _write_loop(args: argparse.Namespace) -> int:
    loop = LearningLoop.for_stage(PiezoStage(seed=args.seed), seed=args.seed)
    out = loop.save(args.write_loop)
    print(
        f"learning loop of the built-in stage: {len(loop.plant_models)} identified models, "
        f"the designed controller, dt = {loop.dt_s:g} s; wrote {out}"
    )
    return 0


def _run(args: argparse.Namespace) -> int:
    """Take one learning step (or write the built-in stage's loop); return the exit code."""
    try:
        if args.write_loop is not None:
            return _write_loop(args)
        missing = [f"--{k}" for k in ("run", "loop", "out") if getattr(args, k) is None]
        if missing:
            return _error(f"{', '.join(missing)} required (or --write-loop LOOP.json)")
        limits = tuple(args.u_limits_v)
        if not limits[0] < limits[1]:
            return _error(f"--u-limits-v must be LOW HIGH with LOW < HIGH, got {limits}")
        run = read_run_csv(args.run, u_limits_v=limits)
        run = dataclasses.replace(run, name=str(args.run))
        loop = LearningLoop.load(args.loop)
        network = None if args.model is None else RBFNetwork.load(args.model)
        step = learn_from_recorded(
            run,
            loop,
            network,
            period_s=args.period_s,
            band_hz=args.reference_band_hz,
            n_hidden=args.n_hidden,
            epochs=args.epochs,
            samples_per_run=args.samples_per_run,
            skip_periods=args.skip_periods,
            u_range_v=limits,
            seed=args.seed,
        )
        # everything is computed: only now are files replaced, each atomically
        written = []
        if args.table is not None:
            written.append(str(write_feedforward_csv(args.table, step)))
        written.insert(0, str(step.network.save(args.out)))
    except (ValueError, RuntimeError, OSError) as exc:
        return _error(str(exc))
    s = step.summary()
    print(
        f"run {args.run}: e_rms {s['e_rms_um']:.4g} µm, e_max {s['e_max_um']:.4g} µm "
        f"(measured, last period of {s['n_period']} samples); filter γ = "
        f"{s['filter_gamma']:g}, Q cut-off {s['filter_q_cutoff_hz']:.4g} Hz; "
        f"{s['n_hidden']} nodes, loss {s['loss_before_v2']:.3g} → {s['loss_after_v2']:.3g} V²; "
        f"wrote {', '.join(written)}"
    )
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``learn`` subcommand to ``parser.add_subparsers()`` and return its parser."""
    p = subparsers.add_parser(
        "learn",
        help="one learning step from a run recorded with your own controller",
        description=(
            "One run-to-run learning step from a recorded run (CSV with t_s, r_um, u_ff_v, "
            "u_fb_v, y_um; the reference periodic with a whole number of samples per period): "
            "the next period Q·(u_ff + L·e) + mean(u_fb) of the learning filter designed over "
            "LOOP.json, learned by the network (the in-process learner's target 'filtered'). "
            "Writes the next network (--out) and, with --table, the next feedforward of one "
            "period as CSV (t_s, r_um, u_ff_v, u_target_v; row j is played at the samples "
            "k ≡ j mod N counted from the run's first row). Nothing is written on an error."
        ),
    )
    p.add_argument(
        "--run", metavar="RUN.csv", help="recorded run (t_s, r_um, u_ff_v, u_fb_v, y_um)"
    )
    p.add_argument(
        "--model",
        metavar="MODEL.json",
        help="the network that produced the run's u_ff (RBFNetwork.save); omit after a run "
        "with feedback only: a network of --n-hidden nodes is initialised on the run",
    )
    p.add_argument(
        "--loop",
        metavar="LOOP.json",
        help="the loop's discrete models and controller (kind learning_loop; see --write-loop)",
    )
    p.add_argument("--out", metavar="NEXT.json", help="next network to write")
    p.add_argument("--table", metavar="NEXT_FF.csv", help="next feedforward table to write")
    p.add_argument(
        "--write-loop",
        metavar="LOOP.json",
        help="write the built-in stage's loop (identified models, designed controller) and exit",
    )
    p.add_argument(
        "--period-s",
        type=positive_float,
        help="the reference's period in s (default: found from r_um)",
    )
    p.add_argument(
        "--reference-band-hz",
        type=positive_float,
        help="differentiate the reference's harmonics only up to this frequency in Hz (a "
        "reference recorded with quantisation noise; default all below Nyquist)",
    )
    p.add_argument(
        "--n-hidden",
        type=positive_int,
        default=15,
        help="nodes of the first step's network (default 15; ignored with --model)",
    )
    p.add_argument(
        "--epochs", type=positive_int, default=300, help="update-law steps (default 300)"
    )
    p.add_argument(
        "--samples-per-run",
        type=positive_int,
        default=2000,
        help="samples learned from, evenly spread (default 2000)",
    )
    p.add_argument(
        "--skip-periods",
        type=nonnegative_int,
        default=1,
        help="leading periods left out as transient (default 1)",
    )
    p.add_argument(
        "--u-limits-v",
        type=float,
        nargs=2,
        default=U_RANGE_V,
        metavar=("LOW", "HIGH"),
        help="input range in V: u_ff + u_fb of the run and the target (default 0 10)",
    )
    p.add_argument("--seed", type=int, default=0, help="initialisation seed (default 0)")
    p.set_defaults(func=_run)
    return p
