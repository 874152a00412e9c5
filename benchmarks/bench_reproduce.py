"""Wall time of ``piezo-opt reproduce`` (full, built-in stage), per stage, on 1 and 2 workers.

Run: ``python benchmarks/bench_reproduce.py [--workers 1,2] [--quick] [--out
benchmarks/results]``. Prints a table and writes ``bench_reproduce.json``.

Workload: :func:`piezo_opt.studies.reproduce.run_reproduce` on the built-in stage at seed 0
(full settings unless ``--quick``), once per worker count, in this order, each into its own
temporary folder; the compile cache is warmed by a quick run first (not timed), which also
fills the process's own caches (the stage's loop design is then not recomputed: a fresh
``piezo-opt reproduce`` takes about 4 s more). A stage is
the time from one top-level progress line to the next (the loop design, the baselines and
the learning filter's loop; the refined data; the capacity cross-validation; the two fits;
the memory feedforward; Table III with its online learning; Fig. 8 with the unknown
trajectory; the generalisation study; writing). The 1-worker run is the reference of the
speed-up; the metrics of every run are compared, entry by entry, wall and fit times left
out. Target: ≤ 60 s on 2 workers.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

from piezo_opt.io import write_json
from piezo_opt.studies.reproduce import run_reproduce

#: Keys of metrics.json entries that hold times (left out of the comparison).
_TIME_KEYS = ("wall_time", "time_s", "fit_time")


def _timed_run(out: Path, workers: int, quick: bool) -> tuple[float, list[tuple[float, str]]]:
    """Run reproduce; return its wall time (s) and the (time, line) of its progress."""
    lines: list[tuple[float, str]] = []
    t0 = time.perf_counter()

    def progress(text: str) -> None:
        lines.append((time.perf_counter() - t0, text))

    run_reproduce(out, seed=0, quick=quick, workers=workers, progress=progress)
    return time.perf_counter() - t0, lines


def _stages(lines: list[tuple[float, str]], wall: float) -> list[tuple[str, float]]:
    """Durations of the top-level progress lines (the next top-level line ends a stage)."""
    tops = [(t, text) for t, text in lines if not text.startswith(" ")]
    out = []
    for k, (t, text) in enumerate(tops):
        end = tops[k + 1][0] if k + 1 < len(tops) else wall
        name = "writing" if text.startswith("writing") else text.split(":")[0][:60]
        out.append((name, end - t))
    return out


def _strip(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if not any(t in k for t in _TIME_KEYS)}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", default="1,2", help="worker counts (default 1,2)")
    parser.add_argument("--quick", action="store_true", help="the quick study")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    counts = [int(w) for w in args.workers.split(",")]
    runs: dict[int, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        run_reproduce(Path(tmp) / "warm", seed=0, quick=True, workers=1)  # compile cache
        for w in counts:
            out = Path(tmp) / f"w{w}"
            wall, lines = _timed_run(out, w, args.quick)
            metrics = json.loads((out / "metrics.json").read_text())
            runs[w] = {"wall_s": wall, "stages": _stages(lines, wall), "metrics": metrics}
    ref = runs[counts[0]]
    same = {w: _strip(r["metrics"]) == _strip(ref["metrics"]) for w, r in runs.items()}
    print(f"piezo-opt reproduce ({'quick' if args.quick else 'full'}, built-in stage, seed 0)")
    print(f"{'stage':<62}" + "".join(f"{f'{w} worker(s) s':>16}" for w in counts))
    for k, (name, _) in enumerate(ref["stages"]):
        cells = "".join(f"{runs[w]['stages'][k][1]:>16.1f}" for w in counts)
        print(f"{name:<62}{cells}")
    print(f"{'total':<62}" + "".join(f"{runs[w]['wall_s']:>16.1f}" for w in counts))
    for w in counts[1:]:
        print(f"speed-up {counts[0]} → {w} workers: {ref['wall_s'] / runs[w]['wall_s']:.2f}×")
    print("metrics identical to the first run: " + ", ".join(f"{w}: {s}" for w, s in same.items()))
    best = min(r["wall_s"] for r in runs.values())
    target = best <= 60.0 if not args.quick else None
    if target is not None:
        print(f"target ≤ 60 s: {'met' if target else 'NOT met'} ({best:.1f} s)")
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    write_json(
        Path(args.out) / "bench_reproduce.json",
        {
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "load": load},
            "quick": args.quick,
            "runs": {
                str(w): {"wall_s": r["wall_s"], "stages": r["stages"]} for w, r in runs.items()
            },
            "metrics_identical": {str(w): s for w, s in same.items()},
            "target_le_60_s": target,
        },
        kind="bench_reproduce",
    )
    print(f"wrote {Path(args.out) / 'bench_reproduce.json'}")


if __name__ == "__main__":
    main()
