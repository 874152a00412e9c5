"""``run_reproduce``: every study on one plant, written as ``report.md``, ``metrics.json``, PNGs."""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from piezo_opt.closed_loop import TrackingResult
from piezo_opt.io import write_json
from piezo_opt.paper import TABLE3_FREQS_HZ
from piezo_opt.plant.protocol import Plant
from piezo_opt.studies.reproduce.context import StudyContext, prepare
from piezo_opt.studies.reproduce.figures import online_figures, table3_figures
from piezo_opt.studies.reproduce.learning import Filters, filter_summary, learning_filter
from piezo_opt.studies.reproduce.noise import fresh_noise_table
from piezo_opt.studies.reproduce.online import online_studies
from piezo_opt.studies.reproduce.references import reference_sine
from piezo_opt.studies.reproduce.report import write_report
from piezo_opt.studies.reproduce.result import ReproduceResult
from piezo_opt.studies.reproduce.saving import save_models
from piezo_opt.studies.reproduce.settings import Progress, say
from piezo_opt.studies.reproduce.table3 import (
    ilc_then_track,
    online_then_track,
    saturated_fractions,
    table3,
    table3_metrics,
)
from piezo_opt.studies.reproduce.unseen import generalisation_study
from piezo_opt.studies.reproduce.warnings import saturation_warnings

__all__ = [
    "default_out_dir",
    "finite_metrics",
    "run_reproduce",
]


def run_reproduce(
    out_dir: str | Path,
    *,
    plant: Plant | None = None,
    plant_name: str = "built-in PiezoStage",
    freqs_hz: Sequence[float] | None = None,
    seed: int = 0,
    quick: bool = False,
    workers: int | None = None,
    progress: Progress | None = None,
) -> ReproduceResult:
    """Run every study and write ``report.md``, ``metrics.json`` and PNG figures.

    Parameters
    ----------
    out_dir : str or pathlib.Path
        Output folder.
    plant : Plant, optional
        Default the built-in stage; goes through ``as_plant`` once, in :func:`prepare`.
    plant_name : str
        How the report names the plant.
    freqs_hz : sequence of float, optional
        Table III frequencies (Hz); the online study uses the highest. Default the plant's
        ``reference_freqs_hz`` if it declares the frequencies it is valid for, else
        :data:`~piezo_opt.paper.TABLE3_FREQS_HZ`.
    seed : int
        Seed of every random choice (same seed, same metrics).
    quick : bool
        Reduced settings (fewer samples, iterations and runs).
    workers : int, optional
        Processes for the independent fits and learning sessions (default: the CPUs the
        other processes leave idle); ``metrics.json`` does not depend on it.
    progress : callable, optional
        Receives one line per step.

    Returns
    -------
    ReproduceResult
        The results; ``to_dict()`` is what ``metrics.json`` holds.
    """
    out = Path(out_dir)
    if freqs_hz is None:
        freqs_hz = tuple(getattr(plant, "reference_freqs_hz", None) or TABLE3_FREQS_HZ)
    timings: dict[str, float] = {}
    with _timed(timings, "prepare"):
        ctx = prepare(
            plant, freqs_hz=freqs_hz, seed=seed, quick=quick, workers=workers, progress=progress
        )
    result = _studies(ctx, out, freqs_hz, progress, timings)
    write_json(result.metrics_path, result.to_dict(), kind="reproduce_metrics")
    write_report(ctx, result, plant_name)
    return result


def _studies(
    ctx: StudyContext,
    out: Path,
    freqs_hz: Sequence[float],
    progress: Progress | None,
    timings: dict[str, float],
) -> ReproduceResult:
    """Table III (and with fresh noise), the online and generalisation studies, figures, models."""
    with _timed(timings, "table3"):
        say(progress, "Table III: every controller at every frequency")
        filters: Filters = {
            f"{f:g}": learning_filter(ctx, reference_sine(ctx.plant, f)) for f in freqs_hz
        }
        extra = {
            "ILC+FB": ilc_then_track(ctx, filters),
            "OnlineRBFNN+FB": online_then_track(ctx, filters, freqs_hz),
        }
        results = table3(ctx, freqs_hz, extra=extra)
        saturated = saturated_fractions(results)
    with _timed(timings, "fresh_noise"):
        fresh = fresh_noise_table(ctx, freqs_hz, filters, progress=progress)
    with _timed(timings, "online"):
        online = online_studies(
            ctx,
            max(freqs_hz),
            progress,
            trigger_um=_unknown_trajectory_trigger_um(results, freqs_hz),
            filters=filters,
        )
    with _timed(timings, "generalisation"):
        generalisation = generalisation_study(ctx, freqs_hz, progress=progress)
    say(progress, f"writing {out}")
    with _timed(timings, "figures"):
        figures = table3_figures(out, results) + online_figures(out, online)
    return ReproduceResult(
        table3=table3_metrics(results),
        runs=results,
        learning_filter={f: filter_summary(filt, rep) for f, (filt, rep) in filters.items()},
        saturated_fraction=saturated,
        online=online,
        generalisation=generalisation,
        fresh_noise=fresh,
        feedback=ctx.design,
        loop_design=ctx.loop,
        warnings=(*ctx.warnings, *saturation_warnings(saturated)),
        training=ctx.training,
        seed=ctx.seed,
        quick=ctx.quick,
        freqs_hz=tuple(float(f) for f in freqs_hz),
        models=save_models(out, ctx),
        out_dir=out,
        figures=tuple(figures),
        timings_s=timings,
    )


@contextmanager
def _timed(timings: dict[str, float], name: str) -> Iterator[None]:
    """Add the wall time (s) of the block to ``timings[name]``."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0


def _unknown_trajectory_trigger_um(
    results: dict[str, dict[str, TrackingResult]], freqs_hz: Sequence[float]
) -> float:
    """e_rms (µm) above which learning starts on the unknown trajectory.

    Twice what online learning reached on the known sine of the highest frequency.
    """
    return 2.0 * results["OnlineRBFNN+FB"][f"{max(freqs_hz):g}"].e_rms_um


def finite_metrics(data: Any) -> bool:
    """Return True if every number in a nested metrics structure is finite."""
    if isinstance(data, dict):
        return all(finite_metrics(v) for v in data.values())
    if isinstance(data, (list, tuple)):
        return all(finite_metrics(v) for v in data)
    if isinstance(data, (int, float, np.floating)):
        return bool(np.isfinite(data))
    return True


def default_out_dir() -> Path:
    """Default output folder of ``piezo-opt reproduce`` (``results/reproduce``)."""
    return Path("results") / "reproduce"
