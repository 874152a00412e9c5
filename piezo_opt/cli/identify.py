"""``piezo-opt identify``: identify an MPI or Hammerstein model from a recorded run."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from piezo_opt.baselines.recorded import MODEL_KINDS, identify_recorded
from piezo_opt.cli.argtypes import nonnegative_int, positive_float, positive_int
from piezo_opt.io import write_json
from piezo_opt.paper import U_RANGE_V

__all__ = [
    "register",
]


def _run(args: argparse.Namespace) -> int:
    """Identify a model from a recorded run and write it as JSON; return the exit code."""
    try:
        result = identify_recorded(
            args.data,
            model=args.model,
            validate=args.validate,
            dynamics_data=args.dynamics_data,
            n_play=args.n_play,
            n_dz=args.n_dz,
            delay_samples=args.delay_samples,
            lowpass_hz=args.lowpass_hz,
            u_limits_v=tuple(args.u_limits_v),
            quiet=args.quiet,
        )
        out = write_json(args.out, result.to_dict(), kind=MODEL_KINDS[args.model])
    except (ValueError, RuntimeError, OSError) as exc:
        print(f"piezo-opt identify: error: {exc}", file=sys.stderr)
        return 2
    text = f"{args.model} model: fit RMSE {result.fit_rmse_um:.4g} µm"
    if result.validation_rmse_um is not None:
        text += f", validation RMSE {result.validation_rmse_um:.4g} µm ({args.validate})"
    print(f"{text}; wrote {out}")
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``identify`` subcommand to ``parser.add_subparsers()`` and return its parser."""
    p = subparsers.add_parser(
        "identify",
        help="identify an MPI or Hammerstein model from a recorded run (CSV)",
        description=(
            "Identify a static MPI hysteresis model or a Hammerstein model (MPI + linear "
            "dynamics) from a recorded run (CSV with t_s, r_um, u_ff_v, u_fb_v, y_um; "
            "u = u_ff + u_fb). Thresholds come from the data range and any output offset is "
            "absorbed. Writes the model as JSON with fit_rmse_um (and validation_rmse_um "
            "with --validate)."
        ),
    )
    p.add_argument(
        "--data", required=True, help="recorded run CSV (t_s, r_um, u_ff_v, u_fb_v, y_um)"
    )
    p.add_argument(
        "--model",
        choices=tuple(MODEL_KINDS),
        default="mpi",
        help="model type (default mpi: static hysteresis)",
    )
    p.add_argument("--out", required=True, help="model JSON file to write")
    p.add_argument(
        "--validate",
        default=None,
        metavar="OTHER.csv",
        help="another recorded run: report the model's RMSE on it",
    )
    p.add_argument(
        "--dynamics-data",
        default=None,
        metavar="FILE.csv",
        help="hammerstein only: broadband record for the linear part (default --data)",
    )
    p.add_argument("--n-play", type=positive_int, default=7, help="play operators (default 7)")
    p.add_argument("--n-dz", type=positive_int, default=3, help="dead zones (default 3)")
    p.add_argument(
        "--delay-samples",
        type=nonnegative_int,
        default=1,
        help="samples between u and its effect in y (default 1: y[k] is measured before "
        "u[k] acts, as recorded by piezo-opt)",
    )
    p.add_argument(
        "--lowpass-hz",
        type=positive_float,
        default=None,
        help="low-pass the static fit equation at this frequency in Hz (records with "
        "dynamics; default none, automatic for a single-record hammerstein)",
    )
    p.add_argument(
        "--u-limits-v",
        type=float,
        nargs=2,
        default=U_RANGE_V,
        metavar=("LOW", "HIGH"),
        help="admissible range of u_ff + u_fb in V (default 0 10)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.set_defaults(func=_run)
    return p
