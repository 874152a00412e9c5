"""Tracking accuracy of the identified model-based baselines (Table III): IFF, IFF+FB, PID.

Run: ``python benchmarks/bench_baselines.py [--seed 0] [--out benchmarks/results]``.
Prints a table and writes ``bench_baselines.json``.

Workload: the built-in stage tracking the Table III sines r = 50 − 40 cos(2π f t) µm at
f = 1, 10, 50, 100 Hz (``trajectories.sine(f)``: 2, 2, 5 and 10 periods from the relaxed
state); e_max and e_rms over the last period, from the true (noise-free) position.

Controllers, all identified from simulated measurements by
:func:`piezo_opt.baselines.identification.identify_baselines` (never from the stage's parameters):

* IFF: inverse Hammerstein feedforward (MPI with 7 plays and 3 dead zones + 2nd-order mode
  with dead time), open loop;
* IFF+FB: inverse MPI feedforward plus the loop of ``design_for_stage``;
* PID: that feedback alone.

Identification data: a 4 s, 1 Hz full-range cosine with a shrinking amplitude (80 000
samples) for the MPI and a 0.6 s small-signal multisine (20 Hz–4 kHz, 12 000 samples) for the
linear part, measured with the stage's sensor noise (σ = 2.5 nm).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

from piezo_opt.baselines.identification import identify_baselines
from piezo_opt.control.design import design_for_stage
from piezo_opt.io import write_json
from piezo_opt.paper import TABLE3_FREQS_HZ
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.signals import trajectories

FREQS_HZ = TABLE3_FREQS_HZ


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="identification seed")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()

    stage = PiezoStage(seed=0)
    t0 = time.perf_counter()
    design = design_for_stage(stage)
    design_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    baselines = identify_baselines(stage, seed=args.seed, feedback=design)
    identify_s = time.perf_counter() - t0
    rows: dict[str, dict[str, dict[str, float | int]]] = {}
    for f in FREQS_HZ:
        traj = trajectories.sine(f, fs_hz=stage.fs)
        rows[f"{f:g}"] = {}
        for name, ctl in baselines.controllers().items():
            res = ctl.simulate(stage, traj, seed=100)
            rows[f"{f:g}"][name] = {
                "e_max_um": res.e_max_um,
                "e_rms_um": res.e_rms_um,
                "n_saturated": res.n_saturated,
            }
    rep = baselines.report
    ident = {
        "static_experiment": rep["static_experiment"],
        "dynamic_experiment": rep["dynamic_experiment"],
        "mpi_fit_rmse_um": rep["mpi"]["fit_rmse_um"],
        "mpi_rmse_on_dynamic_record_um": rep["mpi_rmse_on_dynamic_um"],
        "hammerstein_rmse_on_dynamic_record_um": rep["hammerstein"]["fit_rmse_um"],
        "mpi_model": rep["mpi"]["model"],
        "linear_part": rep["hammerstein"]["dynamic"]["linear"],
        "frf_gain_nuisance": rep["hammerstein"]["dynamic"]["frf_gain"],
        "seed": args.seed,
    }
    result = {
        "workload": {
            "trajectory": "r = 50 − 40 cos(2π f t) µm, trajectories.sine(f) defaults",
            "freqs_hz": list(FREQS_HZ),
            "metric_window": "last period, true position",
            "fs_hz": stage.fs,
            "evaluation_noise_seed": 100,
        },
        "identification": ident,
        "feedback": {
            "structure": design.structure,
            "bandwidth_hz": design.bandwidth_hz,
            "gain_margin_db": design.gain_margin_db,
            "phase_margin_deg": design.phase_margin_deg,
        },
        "results": rows,
        "timing_s": {"design_pid": design_s, "identify_baselines": identify_s},
        "machine": {
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(),
        },
    }
    st, dy = ident["static_experiment"], ident["dynamic_experiment"]
    print(
        f"identification: static {st['duration_s']:g} s ({st['n_samples']} samples), dynamic "
        f"{dy['duration_s']:g} s ({dy['n_samples']} samples), noise: {st['noise']}; "
        f"took {identify_s:.2f} s"
    )
    print(
        f"MPI fit RMSE {ident['mpi_fit_rmse_um']:.3f} µm; Hammerstein on the multisine record "
        f"{ident['hammerstein_rmse_on_dynamic_record_um']:.3f} µm; linear part "
        f"f_n = {ident['linear_part']['freq_hz']:.0f} Hz, ζ = {ident['linear_part']['damping']:.4f}"
        f", T = {1e6 * ident['linear_part']['delay_s']:.1f} µs"
    )
    names = list(baselines.controllers())
    print(f"{'f (Hz)':>7} " + " ".join(f"{n + ' e_max/e_rms (µm)':>26}" for n in names))
    for f, row in rows.items():
        cells = " ".join(f"{row[n]['e_max_um']:>15.4f} / {row[n]['e_rms_um']:<8.4f}" for n in names)
        print(f"{f:>7} {cells}")
    out = write_json(Path(args.out) / "bench_baselines.json", result, kind="benchmark")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
