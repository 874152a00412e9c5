"""Learning on an honest stage: fresh noise every run, mode steps and a ramp after identification.

Run: ``python benchmarks/bench_noise_drift.py [--runs 10] [--drift-runs 20] [--out DIR]``
(default ``benchmarks/results``). Prints the tables and writes ``bench_noise_drift.json``.

Workload: :func:`piezo_opt.studies.noise_drift.noise_drift_study` on the built-in stage,
seed 0: the loop identified once (mode set ±1 %), plain ILC+FB at every Table III frequency
with fresh noise every run, scored on a realisation no run saw, beside the floor |T|·σ and
the fixed filter of release 0.2 (``method='filter'``); at 100 Hz the mode stepped by −5, +5,
−10, +10 % after identification, and a ramp of −10 % over 50 runs. Targets of the issue:
1 Hz ≤ 1.0 nm, 100 Hz ≤ 2.5 nm, every frequency within 5× its floor; ±5 % steps ≤ 1.5× the
undrifted unit after 10 runs, ±10 % ≤ 5× after 10 and ≤ 1.5× after 20; no run above run 1;
the ramp ≤ 3× the undrifted unit at every run after run 10; and a sweep of ``--units``
drawn units (:func:`~piezo_opt.studies.noise_drift.drift_sweep`: per-unit identification, a
random mode step up to ±5 % after it): ≥ 95 % halve e_rms within 10 runs, none diverges.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

from piezo_opt.io import write_json
from piezo_opt.plant.params import StageParams
from piezo_opt.studies.noise_drift import NoiseDriftResult, drift_sweep, noise_drift_study

#: A second unit, fixed before anything was measured on it (the rule was designed on the
#: built-in stage): a lower, better damped mode, twice the sensor noise, more creep and rate
#: dependence.
SECOND_UNIT = StageParams(
    mode_freq_hz=1650.0,
    mode_damping=0.035,
    sensor_noise_um=0.005,
    creep_gamma=0.02,
    rate_gain=0.4,
)


def _nm(v: float) -> str:
    return f"{1e3 * v:.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10, help="runs per Table III session")
    parser.add_argument("--drift-runs", type=int, default=20, help="runs per mode-step session")
    parser.add_argument("--units", type=int, default=200, help="units of the sweep (0: none)")
    parser.add_argument("--workers", type=int, default=None, help="sweep processes")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    t0 = time.perf_counter()
    units = {
        "built-in stage": noise_drift_study(n_runs=args.runs, drift_runs=args.drift_runs),
        "second unit": noise_drift_study(
            params=SECOND_UNIT, n_runs=args.runs, drift_runs=args.drift_runs
        ),
    }
    sweep = drift_sweep(args.units, workers=args.workers) if args.units else None
    wall = time.perf_counter() - t0
    for name, res in units.items():
        _print(name, res, args.runs)
    if sweep is not None:
        finals = sorted(u.runs_um[-1] for u in sweep.units)
        print(
            f"\nSweep: {len(sweep.units)} drawn units, mode step U(±{sweep.max_step:.0%}) after "
            f"each unit's identification, {sweep.freq_hz:g} Hz, {sweep.n_runs} runs: "
            f"{sweep.halved_fraction:.1%} halve e_rms, {sweep.n_diverged} diverge (a run > 2x "
            f"run 1); run {sweep.n_runs} median {_nm(finals[len(finals) // 2])} nm, worst "
            f"{_nm(finals[-1])} nm"
        )
    out = Path(args.out)
    data = {
        "benchmark": "bench_noise_drift",
        "python": platform.python_version(),
        "wall_time_s": wall,
        "units": {name: res.to_dict() for name, res in units.items()},
        "sweep": None if sweep is None else sweep.to_dict(),
        "second_unit": {
            "mode_freq_hz": SECOND_UNIT.mode_freq_hz,
            "mode_damping": SECOND_UNIT.mode_damping,
            "sensor_noise_um": SECOND_UNIT.sensor_noise_um,
            "creep_gamma": SECOND_UNIT.creep_gamma,
            "rate_gain": SECOND_UNIT.rate_gain,
        },
    }
    write_json(out / "bench_noise_drift.json", data, kind="bench_noise_drift")
    print(f"wall {wall:.1f} s; wrote {out / 'bench_noise_drift.json'}")


def _print(name: str, res: NoiseDriftResult, n_runs: int) -> None:
    print(f"== {name}")
    print("Table III, ILC+FB with fresh noise every run (true e_rms, nm)")
    print(f"{'f Hz':>6} {'floor':>8} {'harmonic':>9} {'x floor':>8} {'fixed filter':>13}")
    for r in res.rows:
        ratio = r.harmonic_scored_um / r.floor_um
        print(
            f"{r.freq_hz:>6g} {_nm(r.floor_um):>8} {_nm(r.harmonic_scored_um):>9} "
            f"{ratio:>8.2f} {_nm(r.filter_scored_um):>13}"
        )
    undrifted = next(r for r in res.rows if r.freq_hz == res.drift_freq_hz).harmonic_scored_um
    print(
        f"\nDrift at {res.drift_freq_hz:g} Hz (undrifted unit after {n_runs} runs: "
        f"{_nm(undrifted)} nm)"
    )
    for c in res.cases:
        after10 = c.runs_um[10] if len(c.runs_um) > 10 else c.scored_um
        worst = max(c.runs_um[1:]) / c.runs_um[0]
        refits = [round(e["mode_hz"], 1) for e in c.events if e["mode_hz"] is not None]
        print(
            f"  {c.name:<30} run 11 {_nm(after10):>8} nm ({after10 / undrifted:.2f}x), final "
            f"{_nm(c.scored_um)} nm ({c.scored_um / undrifted:.2f}x), max run/run 1 "
            f"{worst:.3f}, refits {refits}"
        )


if __name__ == "__main__":
    main()
