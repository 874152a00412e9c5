"""A stage whose mode, damping and gain move between runs: load, temperature.

A piezo stage's resonance moves several percent with load and temperature between the
identification its learning filter was designed from and the runs that use it.
:class:`StageDrift` says how: a step that holds from the first run on (the stage changed
after identification) and a linear ramp over a number of runs (a slow drift), on the mode
frequency, its damping and the static gain. :class:`DriftingStage` is the built-in stage
with that drift: every closed-loop run (one :meth:`~DriftingStage.run_closed_loop` call, or
one ``reset`` of the step path) is the next run, with the parameters
:meth:`StageDrift.params_at` gives it. Identify the loop on the undrifted stage first
(``PiezoStage(params)``), then run the learning on the drifting one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from piezo_opt.plant.params import StageParams
from piezo_opt.plant.stage import PiezoStage

__all__ = ["DriftingStage", "StageDrift"]


@dataclass(frozen=True)
class StageDrift:
    """Relative changes of a stage's mode frequency, damping and gain over runs.

    At run ``k`` (1-based) the mode frequency is ``f_n·(1 + mode_step + mode_ramp·ρ_k)``,
    ``ρ_k = min(k − 1, ramp_runs) / ramp_runs`` (0 at run 1, 1 from run ``ramp_runs + 1``
    on); the damping is ``ζ·damping_factor`` and the static gain (the stack's) is scaled by
    ``gain_factor``, both from run 1 on.

    Parameters
    ----------
    mode_step : float, default 0
        Relative mode-frequency change from run 1 on (e.g. −0.05).
    mode_ramp : float, default 0
        Relative mode-frequency change reached by the ramp (e.g. −0.10).
    ramp_runs : int, default 1
        Runs over which the ramp reaches ``mode_ramp``.
    damping_factor : float, default 1
        Factor on the mode's damping ratio (> 0).
    gain_factor : float, default 1
        Factor on the stack's gain (> 0).
    """

    mode_step: float = 0.0
    mode_ramp: float = 0.0
    ramp_runs: int = 1
    damping_factor: float = 1.0
    gain_factor: float = 1.0

    def __post_init__(self) -> None:
        for name in ("mode_step", "mode_ramp", "damping_factor", "gain_factor"):
            v = getattr(self, name)
            if not math.isfinite(float(v)):
                raise ValueError(f"{name} must be finite, got {v!r}")
        if not (isinstance(self.ramp_runs, (int, np.integer)) and self.ramp_runs >= 1):
            raise ValueError(f"ramp_runs must be an integer >= 1, got {self.ramp_runs!r}")
        for name in ("damping_factor", "gain_factor"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if not (1.0 + self.mode_step + min(self.mode_ramp, 0.0)) > 0.0:
            raise ValueError("the mode frequency must stay positive over the drift")

    def mode_scale(self, run: int) -> float:
        """Return the mode-frequency factor of run ``run`` (1-based, -)."""
        rho = min(max(int(run) - 1, 0), self.ramp_runs) / self.ramp_runs
        return 1.0 + self.mode_step + self.mode_ramp * rho

    def params_at(self, params: StageParams, run: int) -> StageParams:
        """Return the stage parameters of run ``run`` (1-based) from the undrifted ones."""
        return replace(
            params,
            mode_freq_hz=params.mode_freq_hz * self.mode_scale(run),
            mode_damping=params.mode_damping * self.damping_factor,
            stack_gain_um=params.stack_gain_um * self.gain_factor,
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form."""
        return {
            "mode_step": self.mode_step,
            "mode_ramp": self.mode_ramp,
            "ramp_runs": int(self.ramp_runs),
            "damping_factor": self.damping_factor,
            "gain_factor": self.gain_factor,
        }


class DriftingStage(PiezoStage):
    """The built-in stage with a :class:`StageDrift`: each closed-loop run is the next run.

    Parameters
    ----------
    params : StageParams, optional
        The undrifted parameters (the unit as identified); default the built-in stage.
    drift : StageDrift, optional
        The drift; default none.
    seed : int, optional
        Seed of the sensor noise, as :class:`~piezo_opt.plant.stage.PiezoStage`.
    use_compiler : bool, default True
        As :class:`~piezo_opt.plant.stage.PiezoStage`.

    Attributes
    ----------
    run : int
        Runs started so far (0 before the first).
    base_params : StageParams
        The undrifted parameters.
    """

    def __init__(
        self,
        params: StageParams | None = None,
        drift: StageDrift | None = None,
        *,
        seed: int | None = 0,
        use_compiler: bool = True,
    ) -> None:
        self.base_params = params if params is not None else StageParams()
        self.drift = drift if drift is not None else StageDrift()
        self.run = 0
        super().__init__(self.base_params, seed=seed, use_compiler=use_compiler)
        self.run = 0  # the constructor's reset is not a run

    def _next_run(self) -> None:
        self.run += 1
        self.params = self.drift.params_at(self.base_params, self.run)
        self._p = self.params.vector()
        self._stepper = None

    def reset(self, seed: int | None = None) -> None:
        """Start the next run (step path): move to its parameters, then reset."""
        self._next_run()
        super().reset(seed)

    def run_closed_loop(
        self,
        feedback: object,
        r_um: np.ndarray,
        u_ff_v: np.ndarray,
        seed: int | None,
        y_initial_um: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
        """Run the next run's closed loop (whole-run path) with its drifted parameters."""
        self._next_run()
        return super().run_closed_loop(feedback, r_um, u_ff_v, seed, y_initial_um)
