"""``piezo-opt memory``: fit the memory feedforward to feedforward tables, play it on a reference.

``memory fit`` fits :class:`~piezo_opt.models.memory.MemoryRBFNetwork` to tables written by
``piezo-opt learn --table`` (one period of a periodic reference each, e.g. the tables a
learning loop on the stage converged to) and saves it as JSON; ``memory play`` writes the
table of one period of another reference that a controller plays (``t_s,r_um,u_ff_v``).
The library calls are :func:`piezo_opt.learning.tables.fit_memory_tables` and
:func:`~piezo_opt.learning.tables.memory_feedforward_table`.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from piezo_opt.cli.argtypes import nonnegative_int, positive_int
from piezo_opt.learning.recorded import read_feedforward_csv
from piezo_opt.learning.tables import (
    TARGET_COLUMNS,
    fit_memory_tables,
    memory_feedforward_table,
    read_reference_csv,
    write_memory_table_csv,
)
from piezo_opt.models.memory import MemoryRBFNetwork

__all__ = [
    "register",
]


def _fit(args: argparse.Namespace) -> int:
    """Fit the memory feedforward to the tables and save it; return the exit code."""
    try:
        tables = [read_feedforward_csv(p) for p in args.table]
        model = fit_memory_tables(
            tables,
            column=args.column,
            names=[str(p) for p in args.table],
            n_hidden=args.hidden,
            max_iter=args.max_iter,
            seed=args.seed,
        )
        out = model.save(args.out)
    except (ValueError, RuntimeError, OSError) as exc:
        print(f"piezo-opt memory fit: error: {exc}", file=sys.stderr)
        return 2
    net = "tail only" if model.network_ is None else model.fit_report_.summary()
    print(
        f"memory feedforward from {len(tables)} tables: {len(model.tail_.coef)} tail "
        f"coefficients (play thresholds "
        + ", ".join(f"{h:.3g}" for h in model.tail_.thresholds_um)
        + f" µm), residual network: {net}"
    )
    print(f"wrote {out}")
    return 0


def _play(args: argparse.Namespace) -> int:
    """Write the memory feedforward's table for one period of a reference."""
    try:
        model = MemoryRBFNetwork.load(args.model)
        t, r = read_reference_csv(args.reference)
        table = memory_feedforward_table(model, t, r, name=str(args.reference))
        out = write_memory_table_csv(args.out, table)
    except (ValueError, TypeError, OSError) as exc:
        print(f"piezo-opt memory play: error: {exc}", file=sys.stderr)
        return 2
    u = table[:, 2]
    print(f"feedforward of {u.size} samples, {u.min():.4g}–{u.max():.4g} V; wrote {out}")
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``memory fit`` and ``memory play`` to ``parser.add_subparsers()``; return the parser."""
    memory = subparsers.add_parser(
        "memory",
        help="the memory feedforward: fit it to feedforward tables, play it on a reference",
        description=(
            "The memory feedforward (a linear tail over play operators of the reference, plus "
            "an optional residual RBF network) carries a learned feedforward to references it "
            "never saw. 'fit' fits it to tables of 'piezo-opt learn --table'; 'play' writes "
            "the table of one period of another reference."
        ),
    )
    sub = memory.add_subparsers(dest="action", required=True)
    fit = sub.add_parser("fit", help="fit the memory feedforward to feedforward tables (CSV)")
    fit.add_argument(
        "--table",
        required=True,
        action="append",
        metavar="TABLE.csv",
        help="feedforward table (t_s, r_um, u_ff_v, u_target_v; one period); repeat for several",
    )
    fit.add_argument("--out", required=True, metavar="MEMORY.json", help="model JSON to write")
    fit.add_argument(
        "--column",
        choices=TARGET_COLUMNS,
        default="u_target_v",
        help="feedforward fitted: the learned target (default) or the played u_ff_v",
    )
    fit.add_argument(
        "--hidden",
        type=nonnegative_int,
        default=0,
        help="nodes of the residual RBF network (default 0: the tail alone)",
    )
    fit.add_argument(
        "--max-iter", type=positive_int, default=150, help="IPOPT iterations of the residual fit"
    )
    fit.add_argument("--seed", type=int, default=0, help="initialisation seed (default 0)")
    fit.set_defaults(func=_fit)
    play = sub.add_parser("play", help="the memory feedforward over one period of a reference")
    play.add_argument("--model", required=True, metavar="MEMORY.json", help="from 'memory fit'")
    play.add_argument(
        "--reference",
        required=True,
        metavar="REF.csv",
        help="one period of a periodic reference: CSV whose first columns are t_s,r_um",
    )
    play.add_argument(
        "--out", required=True, metavar="FF.csv", help="table to write (t_s, r_um, u_ff_v)"
    )
    play.set_defaults(func=_play)
    return memory
