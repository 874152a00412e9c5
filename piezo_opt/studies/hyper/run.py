"""The hyper-parameter sweep: :func:`run_hyper` maps the cases, writes table, summary, figures."""

from __future__ import annotations

import dataclasses
import functools
import numbers
from collections.abc import Callable
from pathlib import Path
from typing import Any

from piezo_opt.io import json_ready, save_figure, write_json
from piezo_opt.plotting.hyper import plot_closed_loop, plot_cv_sse
from piezo_opt.studies.hyper.case import HyperBundle, build_bundle, hyper_case, hyper_cases
from piezo_opt.studies.hyper.grid import QUICK_GRID, QUICK_SETTINGS, HyperGrid, HyperSettings
from piezo_opt.studies.hyper.summary import summarise
from piezo_opt.sweep.journal import code_fingerprint
from piezo_opt.sweep.results import SweepResult
from piezo_opt.sweep.runner import run_sweep

__all__ = ["run_hyper"]


#: Version of the study's rows and summary; part of the sweep configuration.
STUDY_VERSION = 1


_SUMMARY_KIND = "hyper_summary"


def _check_flag(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise TypeError(f"{name} must be True or False, got {value!r}")
    return value


def run_hyper(
    out_dir: str | Path,
    *,
    grid: HyperGrid | None = None,
    settings: HyperSettings | None = None,
    seed: int = 0,
    quick: bool = False,
    workers: int | None = None,
    scheduler: Any = None,
    resume: bool = False,
    progress: Callable[[int, int, str, str], None] | None = None,
    say: Callable[[str], None] | None = None,
) -> SweepResult:
    """Run the hyper-parameter sweep and write its table, summary and figures.

    Parameters
    ----------
    out_dir : str or pathlib.Path
        Output folder: ``hyper_journal.jsonl`` (append-only, for ``resume``),
        ``hyper.csv``, ``hyper_summary.json``, ``hyper_cv_sse.png``,
        ``hyper_closed_loop.png``.
    grid : HyperGrid, optional
        Default ``HyperGrid()`` (11 × 3 cases × 3 step fractions), or :data:`QUICK_GRID`
        with ``quick``.
    settings : HyperSettings, optional
        Default ``HyperSettings()`` (2000 samples per frequency, 3 folds, 150 IPOPT
        iterations, 5 online runs), or :data:`QUICK_SETTINGS` with ``quick``.
    seed : int, default 0
        Seed of the noise, folds and initialisations: the same seed gives the same table
        (wall times aside).
    quick : bool, default False
        The quick grid and sizes (smoke runs, tests).
    workers : int, optional
        Local worker processes (default all cores).
    scheduler : str or dask.distributed.Client, optional
        Dask scheduler address (``tcp://host:port``) instead of local processes.
    resume : bool, default False
        Continue the sweep of an existing journal (same grid, settings, seed and bundle).
    progress : callable, optional
        Per-case progress ``progress(done, total, case_id, status)``, e.g.
        :class:`piezo_opt.sweep.ProgressBar`.
    say : callable, optional
        Receives one line per step of building the bundle.

    Returns
    -------
    SweepResult
        All rows (one per (n_hidden, λ, η); one failed row per failed case), counts and
        wall time (s).

    Raises
    ------
    TypeError
        For a ``grid`` or ``settings`` of the wrong type or a non-bool flag.
    ValueError
        For a non-integer seed, or both ``workers`` and ``scheduler``; on resume, if the
        journal was written by another configuration.
    FileExistsError
        If the journal exists and ``resume`` is False.
    """
    quick = _check_flag("quick", quick)
    resume = _check_flag("resume", resume)
    if workers is not None and scheduler is not None:
        raise ValueError("give either workers (local processes) or scheduler (dask), not both")
    seed, grid, settings = _checked_study(seed, quick, grid, settings)
    out = Path(out_dir)
    bundle = build_bundle(seed=seed, settings=settings, step_fractions=grid.step_fraction, say=say)
    config = _sweep_config(seed, quick, grid, settings, bundle)
    if say is not None:
        say(
            f"{grid.n_cases} cases (n_hidden × λ) × {len(grid.step_fraction)} step fractions "
            f"on {bundle.U.size} training samples"
        )
    result = run_sweep(
        functools.partial(hyper_case, bundle),
        hyper_cases(grid),
        out / "hyper_journal.jsonl",
        workers=workers,
        scheduler=scheduler,
        resume=resume,
        config=config,
        progress=progress,
    )
    _write_outputs(out, result, config, bundle)
    return result


def _checked_study(
    seed: int, quick: bool, grid: HyperGrid | None, settings: HyperSettings | None
) -> tuple[int, HyperGrid, HyperSettings]:
    """Check the seed; default the grid and sizes (quick or full) and check their types."""
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    if grid is None:
        grid = QUICK_GRID if quick else HyperGrid()
    if settings is None:
        settings = QUICK_SETTINGS if quick else HyperSettings()
    if not isinstance(grid, HyperGrid):
        raise TypeError(f"grid must be a HyperGrid, got {type(grid).__name__}")
    if not isinstance(settings, HyperSettings):
        raise TypeError(f"settings must be a HyperSettings, got {type(settings).__name__}")
    return int(seed), grid, settings


def _sweep_config(
    seed: int, quick: bool, grid: HyperGrid, settings: HyperSettings, bundle: HyperBundle
) -> dict[str, Any]:
    """Return the configuration of the sweep (its journal is checked against it on resume)."""
    return {
        "study": "hyper",
        "version": STUDY_VERSION,
        "seed": seed,
        "quick": quick,
        "grid": grid.to_dict(),
        "settings": settings.to_dict(),
        "n_samples": int(bundle.U.size),
        "bundle_sha256": bundle.fingerprint(),
        "code": code_fingerprint(),
    }


def _write_outputs(out: Path, result: SweepResult, config: dict, bundle: HyperBundle) -> None:
    """Write ``hyper.csv``, ``hyper_summary.json`` and the figures."""
    result.write_csv(out / "hyper.csv")
    summary = dataclasses.replace(
        summarise(result.rows),
        wall_time_s=result.wall_time_s,
        n_resumed=result.n_skipped,
        config=json_ready(config),
        feedback_gains=bundle.gains.to_dict(),
    )
    write_json(out / "hyper_summary.json", summary.to_dict(), kind=_SUMMARY_KIND)
    save_figure(plot_cv_sse(result.rows), out / "hyper_cv_sse.png")
    save_figure(plot_closed_loop(result.rows), out / "hyper_closed_loop.png")
