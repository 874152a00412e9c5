"""``piezo-opt codegen``: write (and optionally build) the C code of the learning law.

With a memory model (``--model`` of kind ``memory_rbf_network``) also the C code of the
memory feedforward.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from piezo_opt.cli.argtypes import positive_int
from piezo_opt.codegen.builder import build
from piezo_opt.codegen.generator import PRECISIONS, generate

__all__ = [
    "register",
]


def _run(args: argparse.Namespace) -> int:
    """Generate (and optionally build) the C code; return the exit code."""
    try:
        gen = generate(args.out, n_hidden=args.hidden, precision=args.precision, model=args.model)
        lib = build(args.out) if args.build else None
    except (ValueError, RuntimeError, OSError) as exc:
        print(f"piezo-opt codegen: error: {exc}", file=sys.stderr)
        return 2
    what = "trained model" if gen.has_model else "demo parameters"
    memory = (
        ""
        if gen.memory is None
        else f"; memory feedforward: {gen.memory['n_play']} play operators, "
        f"{gen.memory['n_hidden']} residual nodes"
    )
    print(
        f"wrote {len(gen.files)} files to {gen.out_dir} (J = {gen.n_hidden}, {gen.precision}, "
        f"{what}){memory}" + (f"; built {lib}" if lib is not None else "")
    )
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``codegen`` subcommand to ``parser.add_subparsers()`` and return its parser."""
    p = subparsers.add_parser(
        "codegen",
        help="generate C code for the RBF feedforward and its online update law",
        description=(
            "Write C code (CasADi code generation) for the per-sample online update law "
            "and the network evaluation, with a Makefile, CMakeLists.txt, an example loop "
            "and a README; with --model the trained parameters go into rbf_params.h. A "
            "memory model (MemoryRBFNetwork.save) also gives memory_feedforward.c/.h and "
            "memory_params.h."
        ),
    )
    p.add_argument("--out", required=True, help="folder to write the code into")
    p.add_argument(
        "--precision", choices=PRECISIONS, default="double", help="floating type (default double)"
    )
    p.add_argument("--hidden", type=positive_int, default=15, help="hidden nodes J without --model")
    p.add_argument(
        "--model",
        default=None,
        metavar="MODEL.json",
        help="trained RBFNetwork or MemoryRBFNetwork (JSON)",
    )
    p.add_argument("--build", action="store_true", help="also run the build (make or gcc)")
    p.set_defaults(func=_run)
    return p
