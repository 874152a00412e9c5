"""Learning convergence: predicted against measured run-to-run contraction of the learner.

A thin script over :mod:`piezo_opt.learning.convergence` and
:mod:`piezo_opt.learning.measured`. On the built-in stage with the
designed PI + notch it starts the run-to-run learner from the network of its first run
(:func:`~piezo_opt.learning.measured.warm_start`) at each sine frequency and, for three
settings of the learning rate, predicts the contraction ``ρ = |1 − L T|`` (and its harmonic-coupled
form) with :func:`~piezo_opt.learning.convergence.convergence_check`, then measures the
learning curve with the learner's stops switched off:

* ``default``: η 'auto' (step fraction 0.5), 300 epochs per run;
* ``too large, 1 epoch``: step fraction 1.25 (2.5× the default rates), one epoch: the step
  overshoots the fit but lowers the run's loss, so the learner's loss check accepts it;
* ``far too large``: η = 1000 on every group, 300 epochs: the inner iteration diverges and
  the learner's loss check halves η six times and then keeps the network.

It writes ``convergence.json`` (every check and comparison) and ``convergence.png`` (ρ
against frequency, the measured ratios at the fundamental) to ``--out`` and prints the
predicted against the measured ratios (column n: the leading ratios made at the predicted
rates, before the learner's loss check halves η; the measured verdict uses those).

Run: ``python studies/learning_convergence.py [--out results/learning_convergence]``.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from matplotlib.figure import Figure

from piezo_opt.control.design import design_for_stage
from piezo_opt.io import save_figure, write_json
from piezo_opt.learning.learner import RunToRunLearner
from piezo_opt.learning.measured import measured_contraction, predict_and_measure, warm_start
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.plotting.learning import plot_convergence
from piezo_opt.signals import trajectories

#: Learner settings compared (besides network, n_runs and the switched-off stops).
CASES: dict[str, dict[str, Any]] = {
    "default": {},
    "too large, 1 epoch": {"epochs": 1, "step_fraction": 1.25},
    "far too large": {"eta": (1e3, 1e3, 1e3)},
}


def _freqs(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected e.g. 10,100 (Hz), got {text!r}") from None
    if not values or min(values) <= 0 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"frequencies must be finite and > 0 Hz, got {text!r}")
    return values


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def main(argv: Sequence[str] | None = None) -> int:
    """Run the study; return the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/learning_convergence", help="output folder")
    parser.add_argument("--seed", type=int, default=0, help="seed of the learner and the noise")
    parser.add_argument(
        "--runs", type=_positive, default=6, help="runs per learning curve (default 6)"
    )
    parser.add_argument(
        "--freqs", type=_freqs, default=(10.0, 100.0), help="sine frequencies in Hz (10,100)"
    )
    parser.add_argument(
        "--periods", type=_positive, default=3, help="periods of each run (default 3)"
    )
    args = parser.parse_args(argv)
    if args.runs < 2:
        parser.error("--runs must be >= 2 (a ratio needs two runs)")
    if args.periods < 2:
        parser.error("--periods must be >= 2 (the learner skips the first period)")
    out = Path(args.out)

    stage = PiezoStage(seed=args.seed)
    design = design_for_stage(stage)
    pid = design.controller()
    records: list[dict[str, Any]] = []
    fig = Figure(figsize=(6.4, 3.6 * len(args.freqs)), layout="constrained")
    axes = fig.subplots(len(args.freqs), 1, squeeze=False)[:, 0]
    header = (
        f"{'f (Hz)':>7}  {'case':<20} {'ρ max':>7} {'coupled':>8} {'predicted':>10} "
        f"{'1st ratio':>9} | {'measured ratios':<36} {'n':>2} {'measured':>10}"
    )
    print(header)
    print("-" * len(header))
    for f_hz, ax in zip(args.freqs, axes, strict=True):
        traj = trajectories.sine(f_hz, n_periods=args.periods, fs_hz=stage.fs)
        network, _ = warm_start(stage, traj, pid, seed=args.seed)
        checks, measured = {}, {}
        for name, settings in CASES.items():
            learner = RunToRunLearner(
                target="paper",
                network=network,
                n_runs=args.runs,
                rise_tol=1e9,  # the divergence guard off (finite: the curve stays JSON)
                rtol=0.0,
                seed=args.seed,
                **settings,
            )
            check, curve, comparison = predict_and_measure(
                stage, pid, traj, learner, seed=args.seed
            )
            ratios = measured_contraction(curve)
            checks[name], measured[name] = check, ratios
            records.append(
                {
                    "freq_hz": f_hz,
                    "case": name,
                    "settings": {
                        k: list(v) if isinstance(v, tuple) else v for k, v in settings.items()
                    },
                    "comparison": comparison,
                    "curve": curve.to_dict(),
                    "check": check.to_dict(),
                }
            )
            print(
                f"{f_hz:>7g}  {name:<20} {check.contraction:>7.3f} "
                f"{check.coupled_contraction:>8.3f} {check.verdict:>10} "
                f"{comparison['predicted_first_ratio']:>9.3f} | "
                f"{' '.join(f'{r:.3f}' for r in ratios):<36} "
                f"{comparison['ratios_at_predicted_rates']:>2} {comparison['measured_verdict']:>10}"
            )
        plot_convergence(checks, measured, title=f"{f_hz:g} Hz sine, {args.periods} periods", ax=ax)
    settings = {
        "seed": args.seed,
        "runs": args.runs,
        "periods": args.periods,
        "freqs_hz": list(args.freqs),
        "feedback": design.to_dict(),
    }
    write_json(
        out / "convergence.json", {"settings": settings, "cases": records}, kind="convergence"
    )
    save_figure(fig, out / "convergence.png")
    print(f"wrote {out / 'convergence.json'} and {out / 'convergence.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
