"""The robustness study: :func:`robustness_sweep` of the units, :func:`run_robustness` (files)."""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any

from piezo_opt.io import save_figure, write_json
from piezo_opt.plotting.robustness import (
    plot_error_distributions,
    plot_error_vs_parameter,
    plot_online_recovery,
)
from piezo_opt.studies.robustness.bundle import NominalBundle, nominal_bundle
from piezo_opt.studies.robustness.config import LEARNING_CONTROLLERS, RobustnessConfig
from piezo_opt.studies.robustness.summary import RobustnessSummary, summarise
from piezo_opt.studies.robustness.unit import evaluate_stage, stage_cases
from piezo_opt.sweep.journal import code_fingerprint
from piezo_opt.sweep.results import SweepResult
from piezo_opt.sweep.runner import run_sweep

__all__ = ["robustness_sweep", "run_robustness"]


def robustness_sweep(
    bundle: NominalBundle,
    config: RobustnessConfig,
    journal_path: str | Path,
    *,
    workers: int | None = None,
    scheduler: Any = None,
    resume: bool = False,
    progress: Callable[[int, int, str, str], None] | None = None,
) -> SweepResult:
    """Evaluate the bundle on every drawn stage with the sweep runner, journalled.

    Maps :func:`evaluate_stage` over :func:`stage_cases` with
    :func:`~piezo_opt.sweep.runner.run_sweep`; the journal's configuration is the study's
    settings, the bundle's fingerprint and the code's, so a resumed sweep uses the same
    controllers and code.

    Parameters
    ----------
    bundle : NominalBundle
        The nominal controllers (:func:`nominal_bundle`).
    config : RobustnessConfig
        Study settings.
    journal_path : str or pathlib.Path
        The sweep's journal.
    workers, scheduler, resume, progress
        As in :func:`~piezo_opt.sweep.runner.run_sweep`.

    Returns
    -------
    SweepResult
        All rows, counts and wall time (s).
    """
    sweep_config = {
        "study": "robustness",
        **config.to_dict(),
        "controllers": bundle.fingerprint(),
        "code": code_fingerprint(),
    }
    return run_sweep(
        functools.partial(evaluate_stage, bundle=bundle, config=config),
        stage_cases(config),
        journal_path,
        workers=workers,
        scheduler=scheduler,
        resume=resume,
        config=sweep_config,
        progress=progress,
    )


def run_robustness(
    out_dir: str | Path,
    config: RobustnessConfig | None = None,
    *,
    workers: int | None = None,
    scheduler: Any = None,
    resume: bool = False,
    progress: Callable[[int, int, str, str], None] | None = None,
    say: Callable[[str], None] | None = None,
) -> tuple[SweepResult, RobustnessSummary]:
    """Run the robustness sweep and write its table, summary and figures.

    Parameters
    ----------
    out_dir : str or pathlib.Path
        Output folder: ``robustness_journal.jsonl`` (append-only, for ``resume``),
        ``robustness.csv``, ``robustness_summary.json``, ``robustness_errors.png``,
        ``robustness_vs_parameter.png`` and, with online learning, ``robustness_online.png``.
    config : RobustnessConfig, optional
        Default ``RobustnessConfig()`` (200 stages).
    workers : int, optional
        Local worker processes (default all cores).
    scheduler : str or dask.distributed.Client, optional
        Dask scheduler address (``tcp://host:port``) instead of local processes.
    resume : bool, default False
        Continue an interrupted sweep with the same configuration.
    progress : callable, optional
        Per-case progress, e.g. :class:`piezo_opt.sweep.ProgressBar`.
    say : callable, optional
        Receives one line per step of the nominal design and training.

    Returns
    -------
    result : SweepResult
        All rows, counts and wall time (s).
    summary : RobustnessSummary
        :func:`~piezo_opt.studies.robustness.summary.summarise` of the rows with the run's
        wall time (s), resumed cases, settings and nominal-stage errors (what
        ``robustness_summary.json`` holds).
    """
    config = RobustnessConfig() if config is None else config
    out = Path(out_dir)
    bundle = nominal_bundle(config, progress=say)
    result = robustness_sweep(
        bundle,
        config,
        out / "robustness_journal.jsonl",
        workers=workers,
        scheduler=scheduler,
        resume=resume,
        progress=progress,
    )
    result.write_csv(out / "robustness.csv")
    summary = dataclasses.replace(
        summarise(result.rows, bundle),
        wall_time_s=result.wall_time_s,
        n_resumed=result.n_skipped,
        config=config.to_dict(),
        nominal=bundle.nominal_metrics,
    )
    write_json(out / "robustness_summary.json", summary.to_dict(), kind="robustness_summary")
    _write_figures(out, [r for r in result.rows if r.get("status") == "ok"], summary, bundle)
    return result, summary


def _write_figures(
    out: Path, rows: list[dict], summary: RobustnessSummary, bundle: NominalBundle
) -> None:
    """Write the figures of the ok rows (none when no case finished)."""
    if not rows:
        return
    nominal = bundle.nominal_metrics
    save_figure(plot_error_distributions(rows, nominal), out / "robustness_errors.png")
    save_figure(plot_error_vs_parameter(rows, summary), out / "robustness_vs_parameter.png")
    if any(r["controller"] in LEARNING_CONTROLLERS for r in rows):
        save_figure(plot_online_recovery(rows, nominal), out / "robustness_online.png")
