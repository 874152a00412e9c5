"""Robustness over unit-to-unit stage variation (a thin script over piezo_opt.studies.robustness).

Every Table III controller is designed and trained once on the nominal built-in stage and
evaluated on ``--n`` perturbed stages (resonance ±20 %, damping ×0.5–2, hysteresis weights
±10 %, creep γ 0.01–0.02, amplifier corner ×0.5–1.5, load mass 0–30 %); each unit also
learns online from the nominal network. Writes ``robustness.csv`` (one row per stage ×
controller × frequency, with the drawn parameters), ``robustness_summary.json`` and the
figures to ``--out``; prints the median / 95th-percentile e_rms table.

Same as ``piezo-opt sweep robustness``. Run:
``python studies/robustness.py [--n 200] [--workers 2] [--out results/robustness]``.
"""

from __future__ import annotations

import sys

from piezo_opt.cli import main

if __name__ == "__main__":
    sys.exit(main(["sweep", "robustness", *sys.argv[1:]]))
