"""Learning curves: one record per run of a run-to-run learning session (µm, V)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["LearningCurve", "RunRecord"]


@dataclass(frozen=True)
class RunRecord:
    """One run of a learning curve.

    Attributes
    ----------
    run : int
        Run number (1-based).
    e_max_um, e_rms_um : float
        Maximum and RMS tracking error over the metric window (µm, true position where
        the plant tells it).
    e_max_measured_um, e_rms_measured_um : float
        The same for the measured position (µm).
    n_saturated : int
        Samples with a saturated total command.
    learned : bool
        Whether the network learned from this run (the next run uses the result).
    epochs : int
        Per-run steps (mode 'per-run') or passes over the run (mode 'per-sample') applied.
    loss_before_v2, loss_after_v2 : float or None
        Mean ½ (U − U_n)² over the run's samples before and after learning (V²).
    eta : tuple of float or None
        Learning rates (C, b, w) used: per sample for 'per-sample', on the *mean* gradient
        for 'per-run' (the law receives η / N for its sum).
    status : int or None
        Status of the last update (0 applied, 1 or 2: non-finite, θ kept).
    """

    run: int
    e_max_um: float
    e_rms_um: float
    e_max_measured_um: float
    e_rms_measured_um: float
    n_saturated: int
    learned: bool = False
    epochs: int = 0
    loss_before_v2: float | None = None
    loss_after_v2: float | None = None
    eta: tuple[float, float, float] | None = None
    status: int | None = None

    @classmethod
    def of_run(cls, run: int, result: Any, *, learned: bool = False) -> RunRecord:
        """Return the record of run ``run`` from its TrackingResult (µm, saturated samples)."""
        return cls(
            run=run,
            e_max_um=result.e_max_um,
            e_rms_um=result.e_rms_um,
            e_max_measured_um=result.e_max_measured_um,
            e_rms_measured_um=result.e_rms_measured_um,
            n_saturated=int(result.n_saturated),
            learned=learned,
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON)."""
        out = dict(self.__dict__)
        out["eta"] = None if self.eta is None else list(self.eta)
        return out


@dataclass(frozen=True)
class LearningCurve:
    """Tracking error per run of a run-to-run learning session.

    Attributes
    ----------
    runs : tuple of RunRecord
        One record per run, in order.
    trajectory : str
        Name of the tracked reference.
    mode : str
        'per-run' or 'per-sample'.
    features : str
        'reference' or 'output'.
    triggered_at_run : int or None
        Run whose error started the learning (None: never triggered).
    stopped_at_run : int or None
        Run after which learning stopped (None: it did not stop before the last run).
    stop_reason : str
        'converged' (e_rms change below the tolerance), 'diverging' (e_rms rose above the
        best run by more than the allowed fraction: the best network was restored),
        'n_runs' (all runs done) or 'not_triggered'.
    best_run : int
        Run with the lowest e_rms.
    wall_time_s : float
        Wall time of the session (s).
    settings : dict
        The learner's hyper-parameters.
    """

    runs: tuple[RunRecord, ...]
    trajectory: str
    mode: str
    features: str
    triggered_at_run: int | None
    stopped_at_run: int | None
    stop_reason: str
    best_run: int
    wall_time_s: float
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def e_rms_um(self) -> np.ndarray:
        """RMS error per run (µm)."""
        return np.array([r.e_rms_um for r in self.runs])

    @property
    def e_max_um(self) -> np.ndarray:
        """Maximum error per run (µm)."""
        return np.array([r.e_max_um for r in self.runs])

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON-ready; no NaN)."""
        return {
            "trajectory": self.trajectory,
            "mode": self.mode,
            "features": self.features,
            "triggered_at_run": self.triggered_at_run,
            "stopped_at_run": self.stopped_at_run,
            "stop_reason": self.stop_reason,
            "best_run": self.best_run,
            "wall_time_s": self.wall_time_s,
            "e_max_um": self.e_max_um.tolist(),
            "e_rms_um": self.e_rms_um.tolist(),
            "runs": [r.to_dict() for r in self.runs],
            "settings": self.settings,
        }

    def summary(self) -> str:
        """Return the curve as a small text table (µm)."""
        lines = [f"{'run':>4} {'e_max (µm)':>11} {'e_rms (µm)':>11}  learned"]
        for r in self.runs:
            lines.append(
                f"{r.run:>4} {r.e_max_um:>11.4g} {r.e_rms_um:>11.4g}  {'yes' if r.learned else ''}"
            )
        lines.append(f"stop: {self.stop_reason} (best run {self.best_run})")
        return "\n".join(lines)
