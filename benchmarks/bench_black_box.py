"""Loop design of black-box plants: identified model, structure, bandwidth, time, Table III lead.

Run: ``python benchmarks/bench_black_box.py [--plants LagPlant,ModePlant] [--no-reproduce]
[--quick] [--out benchmarks/results]``. Prints a table and writes ``bench_black_box.json``.

Workload: every test-plant class of ``tests/plants.py`` (default constructor, seed 0):
:func:`~piezo_opt.control.loop_design.design_black_box` identifies it, chooses and designs
the loop and measures its bandwidth in closed loop on the plant; ``SwitchingGainPlant`` is
expected to be refused (no linear model explains it). Then
``run_reproduce(out_dir, plant=...)`` runs the study (10 learning runs; ``--quick``: the quick
study, 4 runs) and the table takes PID, IFF+FB, ILC+FB and OnlineRBFNN+FB e_rms at the plant's
highest valid reference frequency (its ``reference_freqs_hz``, else 1-100 Hz) and the
fraction of saturated samples of PID and OnlineRBFNN+FB there (a reference beyond the plant's
stroke is limited by saturation, not by the controller).

Design time: the plant is wrapped in a proxy that adds up the wall time spent inside its
``reset``/``step`` calls (``time.perf_counter`` around each call); the computation time is
the wall time of ``design_black_box`` minus that plant time (identification, structure
choice, verification and the closed-loop check; the controller's own steps in the check
count as computation). ``design_time_s`` of the result (identification and structure
choice only, the plant time of the identification excluded) is listed beside it. Targets:
computation ≤ 10 s per plant, measured bandwidth within 20 % of the designed one,
PID/OnlineRBFNN+FB ≥ 10× at the highest frequency.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests.plants

from piezo_opt.control.loop_design import design_black_box
from piezo_opt.io import write_json
from piezo_opt.paper import TABLE3_FREQS_HZ
from piezo_opt.studies.reproduce import run_reproduce
from tests import plants

PLANTS = (
    "LagPlant",
    "FeedthroughPlant",
    "ModePlant",
    "SmallStrokeLagPlant",
    "LongStrokeModePlant",
    "DelayPlant",
    "SwitchingGainPlant",
)
REFUSED = ("SwitchingGainPlant",)


class _TimedPlant:
    """A plant proxy that adds up the wall time spent inside the plant's calls (s)."""

    def __init__(self, plant: Any) -> None:
        self._plant = plant
        self.fs = plant.fs
        self.u_range_v = getattr(plant, "u_range_v", (0.0, 10.0))
        refs = getattr(plant, "reference_freqs_hz", None)
        if refs is not None:
            self.reference_freqs_hz = refs
        self.plant_s = 0.0
        self.calls = 0

    def reset(self, seed: int | None = None) -> None:
        t0 = time.perf_counter()
        self._plant.reset(seed)
        self.plant_s += time.perf_counter() - t0

    def step(self, u: float) -> float:
        t0 = time.perf_counter()
        y = self._plant.step(u)
        self.plant_s += time.perf_counter() - t0
        self.calls += 1
        return y


def _design_row(name: str) -> dict[str, Any]:
    timed = _TimedPlant(getattr(plants, name)())
    t0 = time.perf_counter()
    try:
        bb = design_black_box(timed)
    except RuntimeError as exc:
        wall = time.perf_counter() - t0
        return {"refused": str(exc), "wall_s": wall, "plant_s": timed.plant_s,
                "compute_s": wall - timed.plant_s}  # fmt: skip
    wall = time.perf_counter() - t0
    return {
        "model": bb.identification.nominal.describe(),
        "structure": bb.structure,
        "relaxation_step": bb.relaxation_step,
        "bandwidth_hz": bb.design.bandwidth_hz,
        "measured_bandwidth_hz": bb.measured_bandwidth_hz,
        "bandwidth_ratio": bb.measured_bandwidth_hz / bb.design.bandwidth_hz,
        "wall_s": wall,
        "plant_s": timed.plant_s,
        "plant_steps": timed.calls,
        "compute_s": wall - timed.plant_s,
        "design_time_s": bb.design_time_s,
    }


def _reproduce_row(name: str, quick: bool) -> dict[str, Any]:
    plant = getattr(plants, name)()
    freqs = tuple(getattr(plant, "reference_freqs_hz", None) or TABLE3_FREQS_HZ)
    f = f"{max(freqs):g}"
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        m = run_reproduce(out, plant=plant, plant_name=name, quick=quick).to_dict()
    tab = m["table3"]
    e = {c: tab[c][f]["e_rms_um"] for c in ("PID", "IFF+FB", "ILC+FB", "OnlineRBFNN+FB")}
    return {
        "freq_hz": float(f),
        "e_rms_um": e,
        "saturated_fraction": {c: m["saturated_fraction"][c][f] for c in e},
        "learning_filter": m["learning_filter"][f],
        "pid_over_online": e["PID"] / e["OnlineRBFNN+FB"],
        "warnings": m["warnings"],
        "reproduce_s": time.perf_counter() - t0,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plants", default=",".join(PLANTS), help="comma-separated classes")
    parser.add_argument("--no-reproduce", action="store_true", help="loop design only")
    parser.add_argument(
        "--quick", action="store_true", help="quick reproduce (4 learning runs instead of 10)"
    )
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    names = [n.strip() for n in args.plants.split(",") if n.strip()]
    rows: dict[str, dict[str, Any]] = {}
    for name in names:
        row = _design_row(name)
        row["expected_refused"] = name in REFUSED
        if "refused" not in row and not args.no_reproduce:
            row["reproduce"] = _reproduce_row(name, args.quick)
        rows[name] = row
    print(
        f"{'plant':>20} {'structure':>10} {'relax':>5} {'BW Hz':>7} {'meas. Hz':>8} "
        f"{'ratio':>5} {'comp. s':>7} {'plant s':>7} {'f Hz':>6} {'PID µm':>8} "
        f"{'IFF+FB µm':>9} {'ILC+FB µm':>9} {'Online µm':>9} {'PID/Onl':>7} {'sat. PID/Onl':>12}"
    )
    for name, r in rows.items():
        if "refused" in r:
            tag = "refused (expected)" if r["expected_refused"] else "REFUSED"
            print(f"{name:>20} {tag}: {r['refused'][:70]}… comp. {r['compute_s']:.2f} s")
            continue
        line = (
            f"{name:>20} {r['structure']:>10} {r['relaxation_step']:>5} "
            f"{r['bandwidth_hz']:7.1f} {r['measured_bandwidth_hz']:8.1f} "
            f"{r['bandwidth_ratio']:5.2f} {r['compute_s']:7.2f} {r['plant_s']:7.2f}"
        )
        rep = r.get("reproduce")
        if rep is not None:
            e, sat = rep["e_rms_um"], rep["saturated_fraction"]
            line += (
                f" {rep['freq_hz']:6g} {e['PID']:8.4f} {e['IFF+FB']:9.4f} {e['ILC+FB']:9.4f} "
                f"{e['OnlineRBFNN+FB']:9.4f} {rep['pid_over_online']:7.1f} "
                f"{sat['PID']:5.1%}/{sat['OnlineRBFNN+FB']:5.1%}"
            )
        print(line)
    for name, r in rows.items():
        if "model" in r:
            print(f"  {name}: {r['model']}")
    result = {
        "workload": {
            "plants": names,
            "seed": 0,
            "reproduce": None if args.no_reproduce else f"run_reproduce(quick={args.quick})",
            "timing": "compute_s = wall time of design_black_box minus the time inside the "
            "plant's reset/step calls",
        },
        "results": rows,
        "machine": {
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(),
        },
    }
    out = write_json(Path(args.out) / "bench_black_box.json", result, kind="benchmark")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
