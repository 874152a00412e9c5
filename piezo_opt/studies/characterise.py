"""Characterisation of the built-in stage and of its designed PID loop.

:func:`characterise_stage` measures the quasi-static stroke, the hysteresis loop width, the
creep and the small-signal resonance of a :class:`~piezo_opt.plant.stage.PiezoStage`,
designs its feedback loop and tabulates the PID-only tracking errors of the Table III sines
(docs/design.md §4 lists the values the stage is built to show).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from piezo_opt.closed_loop import simulate
from piezo_opt.control.design import FeedbackDesign, design_for_stage
from piezo_opt.control.frf import measure_response, resonance_hz
from piezo_opt.paper import TABLE3_FREQS_HZ
from piezo_opt.plant.characterise import creep_per_decade, hysteresis_loop
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.progress import task
from piezo_opt.signals import trajectories

__all__ = [
    "StageCharacterisation",
    "characterise_stage",
]


@dataclass(frozen=True)
class StageCharacterisation:
    """What :func:`characterise_stage` measured.

    Attributes
    ----------
    seed : int
        Noise seed of the stage.
    stroke_um : dict
        Stroke (µm) at 0.1 Hz and 1 Hz, keyed ``'0.1'`` and ``'1'``.
    loop_width_percent : dict
        Hysteresis loop width (% of the stroke) per frequency, keyed by ``f'{f:g}'`` (Hz).
    creep_percent_per_decade : float
        Creep (% per time decade, 0.1 s to 10 s).
    resonance_hz : float
        Small-signal resonance (Hz).
    design : FeedbackDesign
        The designed feedback loop.
    pid_only : dict
        Per frequency (``f'{f:g}'``, Hz): ``e_max_um``, ``e_rms_um`` (µm) and
        ``n_saturated`` of PID-only tracking of the Table III sine.
    """

    seed: int
    stroke_um: dict[str, float]
    loop_width_percent: dict[str, float]
    creep_percent_per_decade: float
    resonance_hz: float
    design: FeedbackDesign
    pid_only: dict[str, dict[str, Any]]

    def to_dict(self) -> dict[str, Any]:
        """Return plain data (the content of ``characterise.json``)."""
        return {
            "seed": self.seed,
            "stroke_um": self.stroke_um,
            "loop_width_percent": self.loop_width_percent,
            "creep_percent_per_decade": self.creep_percent_per_decade,
            "resonance_hz": self.resonance_hz,
            "feedback": self.design.to_dict(),
            "pid_only": self.pid_only,
        }


def characterise_stage(
    freqs_hz: Sequence[float] = TABLE3_FREQS_HZ, *, seed: int = 0, quiet: bool = False
) -> StageCharacterisation:
    """Measure the built-in stage, design its feedback loop and run it PID-only.

    Parameters
    ----------
    freqs_hz : sequence of float, default (1, 10, 50, 100)
        Frequencies (Hz) of the loop-width measurement and of the PID-only tracking.
    seed : int, default 0
        Noise seed of the stage.
    quiet : bool, default False
        No progress messages on standard error.

    Returns
    -------
    StageCharacterisation
        The measurements, the design and the PID-only errors.
    """
    stage = PiezoStage(seed=seed)
    with task("quasi-static stroke (0.1 Hz, 1 Hz)", quiet=quiet):
        stroke = {f"{f:g}": hysteresis_loop(stage, f, n_periods=2).stroke_um for f in (0.1, 1.0)}
    with task("hysteresis loop width", quiet=quiet):
        width = {f"{f:g}": 100.0 * hysteresis_loop(stage, f).loop_width for f in freqs_hz}
    with task("creep and small-signal resonance", quiet=quiet):
        creep = 100.0 * creep_per_decade(stage)
        # 0.3 V multisine at 5 V, lines 500-4000 Hz every 10 Hz
        period = round(stage.fs / 10.0)
        small = measure_response(stage, 5.0, 0.3, period, np.arange(50, 401), u_start_v=0.0)
        resonance = resonance_hz(small.f_hz, small.response)
    with task("designing the feedback loop (python-control)", quiet=quiet):
        design = design_for_stage(stage)
    pid_only = {}
    with task(f"PID-only tracking at {len(freqs_hz)} frequencies", quiet=quiet):
        for f in freqs_hz:
            res = simulate(
                stage, trajectories.sine(f, fs_hz=stage.fs), feedback=design.controller()
            )
            pid_only[f"{f:g}"] = {
                "e_max_um": res.e_max_um,
                "e_rms_um": res.e_rms_um,
                "n_saturated": res.n_saturated,
            }
    return StageCharacterisation(seed, stroke, width, creep, resonance, design, pid_only)
