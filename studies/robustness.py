"""Robustness over unit-to-unit stage variation (a thin script over piezo_opt.studies.robustness).

Every Table III controller is designed and trained once on the nominal built-in stage and
evaluated on ``--n`` perturbed stages (resonance ±20 %, damping ×0.5–2, hysteresis weights
±10 %, creep γ 0.01–0.02, amplifier corner ×0.5–1.5, load mass 0–30 %); each unit also
learns run to run (10 runs) through one robust learning filter designed on the nominal
loop: the filtered network learner from the nominal network and plain ILC+FB, and at the
highest online frequency the paper's target and γ = 2. Writes ``robustness.csv`` (one row
per stage × controller × frequency, with the drawn parameters), ``robustness_summary.json``
and the figures to ``--out``; prints the median / 95th-percentile e_rms table, the
learners' success rates (e_rms halved from run 1) and the confusion matrix of the
predicted against the measured learning verdicts.

Same as ``piezo-opt sweep robustness``. Run:
``python studies/robustness.py [--n 200] [--workers 2] [--out results/robustness]``.
"""

from __future__ import annotations

import sys

from piezo_opt.cli import main

if __name__ == "__main__":
    sys.exit(main(["sweep", "robustness", *sys.argv[1:]]))
