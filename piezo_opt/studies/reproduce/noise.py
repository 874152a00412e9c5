"""Table III's ILC+FB with fresh noise every run, beside the noise floor (docs/design.md §8).

The Table III rows of :mod:`~piezo_opt.studies.reproduce.table3` keep release 0.2's protocol:
every learning run of a session sees one noise realisation. :func:`fresh_noise_table` runs
plain ILC+FB the way a real sensor would have it: every run with its own noise
(:func:`~piezo_opt.seeding.run_seed`), the session's table scored on a realisation no run saw
(:func:`~piezo_opt.seeding.scoring_seed`), by the noise-aware rule
(:class:`~piezo_opt.learning.harmonic_session.HarmonicRule` over the identified loop) and by
the fixed filter of the Table III rows; beside them the floor ``|T|·σ`` that sensor noise
alone leaves (:func:`~piezo_opt.learning.harmonic.noise_floor_um`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from piezo_opt.learning.harmonic import noise_floor_um
from piezo_opt.learning.harmonic_session import HarmonicRule
from piezo_opt.learning.ilc import PeriodicILC
from piezo_opt.learning.periodic import period_samples
from piezo_opt.plant.protocol import sensor_noise_um
from piezo_opt.studies.reproduce.context import StudyContext, table3_reference
from piezo_opt.studies.reproduce.learning import Filters
from piezo_opt.studies.reproduce.settings import Progress, say

__all__ = ["FreshNoiseTable", "fresh_noise_table"]


@dataclass(frozen=True)
class FreshNoiseTable:
    """ILC+FB with fresh noise per Table III frequency (µm), and the floor.

    Attributes
    ----------
    rows : dict
        Per frequency key (``'1'``, ``'10'``, …): ``floor_um`` (|T|·σ), ``harmonic_e_rms_um``,
        ``harmonic_e_max_um`` (the noise-aware rule), ``filter_e_rms_um`` (the Table III rows'
        fixed filter, on the same protocol), ``monitor_events``.
    n_runs : int
        Learning runs per session.
    noise_um : float
        The sensor-noise σ the rule and the floor use (µm).
    """

    rows: dict[str, dict[str, Any]]
    n_runs: int
    noise_um: float

    def to_dict(self) -> dict[str, Any]:
        """Plain data (the ``table3_fresh_noise`` entry of ``metrics.json``)."""
        return {"rows": self.rows, "n_runs": self.n_runs, "noise_um": self.noise_um}


def fresh_noise_table(
    ctx: StudyContext,
    freqs_hz: Sequence[float],
    filters: Filters,
    *,
    n_runs: int | None = None,
    progress: Progress | None = None,
) -> FreshNoiseTable:
    """Run ILC+FB with fresh noise at each Table III frequency (module docstring).

    Parameters
    ----------
    ctx : StudyContext
        The study (its plant, feedback, identified loop ``learning_loop`` and seed).
    freqs_hz : sequence of float
        Table III frequencies (Hz).
    filters : dict
        The Table III rows' fixed filters by frequency key.
    n_runs : int, optional
        Learning runs per session; default the study's ``online_runs``.
    progress : callable, optional
        Progress messages.
    """
    runs = ctx.settings.online_runs if n_runs is None else int(n_runs)
    loop = ctx.learning_loop
    if loop is None:
        raise ValueError("the study context has no identified loop (learning_loop)")
    sigma = sensor_noise_um(ctx.plant)
    sigma = float(loop.step.noise_um) if not sigma else sigma
    say(progress, f"Table III with fresh noise every run: ILC+FB, {runs} runs, σ {sigma:g} µm")
    rule = HarmonicRule(loop=loop, noise_um=sigma)
    rows: dict[str, dict[str, Any]] = {}
    for f in freqs_hz:
        key = f"{f:g}"
        traj = table3_reference(ctx, f)
        n = period_samples(traj)
        floor = noise_floor_um(loop.nominal.model(), ctx.pid(), traj.fs_hz, n, sigma)
        harmonic = _scored(ctx, traj, PeriodicILC(runs, rule=rule))
        fixed = _scored(ctx, traj, PeriodicILC(runs, learning_filter=filters[key][0]))
        rows[key] = {
            "floor_um": floor,
            "harmonic_e_rms_um": harmonic[0].e_rms_um,
            "harmonic_e_max_um": harmonic[0].e_max_um,
            "filter_e_rms_um": fixed[0].e_rms_um,
            "monitor_events": len(harmonic[1].learning_.events),
        }
        row = rows[key]
        say(
            progress,
            f"  {key} Hz: floor {1e3 * floor:.3g} nm, noise-aware "
            f"{1e3 * row['harmonic_e_rms_um']:.3g} nm, fixed filter "
            f"{1e3 * row['filter_e_rms_um']:.3g} nm",
        )
    return FreshNoiseTable(rows, runs, sigma)


def _scored(ctx: StudyContext, traj: Any, ilc: PeriodicILC) -> tuple[Any, PeriodicILC]:
    """Learn a session with fresh noise; track its table once more on unseen noise."""
    ilc.run(ctx.plant, traj, ctx.pid(), seed=ctx.seed)
    return ilc.score(ctx.plant, traj, ctx.pid(), seed=ctx.seed), ilc
