"""Robust loop structures for the built-in stage (a thin script over piezo_opt.studies.robust_loop).

Designs I, PI, PI + low-pass, PI + notch, PI + notch + low-pass and two damping loops (PPF,
IRC) over the variation model set, evaluates each on ``--n`` drawn units at both hysteresis
slope extremes and in saturated full-stroke steps on ``--steps`` units; prints the table and
writes ``robust_loop.json`` to ``--out``. Run:
``python studies/robust_loop.py [--n 200] [--steps 20] [--out results/robust_loop]``.
"""

from __future__ import annotations

import argparse

from piezo_opt.studies.robust_loop import compare_structures, format_table

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200, help="drawn units for the margins")
    parser.add_argument("--steps", type=int, default=20, help="units for the step test")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/robust_loop")
    args = parser.parse_args()
    result = compare_structures(
        n_units=args.n, n_step_units=args.steps, seed=args.seed, out=args.out
    )
    print(format_table(result))
