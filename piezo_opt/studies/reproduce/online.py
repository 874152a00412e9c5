"""The online studies of Figs. 8 and 9, returned as :class:`OnlineStudies`.

Fig. 8: online learning at the highest Table III frequency; Fig. 9: the unknown trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from piezo_opt.closed_loop import TrackingResult, simulate
from piezo_opt.learning.ilc import PeriodicILC
from piezo_opt.learning.sessions import run_sessions
from piezo_opt.studies.reproduce.context import StudyContext, settled_periods
from piezo_opt.studies.reproduce.learning import Filters, filter_summary, online_session
from piezo_opt.studies.reproduce.references import reference_polynomial, reference_sine
from piezo_opt.studies.reproduce.settings import Progress, say
from piezo_opt.studies.reproduce.table3 import metrics_of

__all__ = [
    "SINE_SESSIONS",
    "OnlineStudies",
    "curve_metrics",
    "online_studies",
]

#: The sessions on the sine of Fig. 8: key → (from the offline feedforward, target).
SINE_SESSIONS = {
    "online_100hz": (True, "filtered"),
    "online_100hz_from_pid_only": (False, "filtered"),
    "online_100hz_paper": (True, "paper"),
    "online_100hz_paper_from_pid_only": (False, "paper"),
}


def curve_metrics(curve: Any) -> dict[str, dict[str, float]]:
    """``{run: {e_max_um, e_rms_um}}`` (µm) of a learning curve."""
    return {str(r.run): {"e_max_um": r.e_max_um, "e_rms_um": r.e_rms_um} for r in curve.runs}


@dataclass(frozen=True)
class OnlineStudies:
    """Results of Figs. 8 and 9: the learning curves and the runs their figures draw.

    Attributes
    ----------
    freq_hz : float
        Frequency of the Fig. 8 sine (Hz), the highest of Table III.
    n_runs : int
        Runs of each learning session.
    curves : dict
        Learning curves on the sine (e_max, e_rms µm per run): the keys of
        :data:`SINE_SESSIONS` and ``'ilc_100hz'`` (plain ILC+FB).
    unknown_trajectory : LearningCurve
        The curve on the polynomial profile (Fig. 9), learning from ``trigger_um`` on.
    learning_filter : dict
        Summary of the sine's learning filter (γ, Q cut-off Hz, contraction).
    trigger_um : float
        e_rms (µm) above which learning starts on the unknown trajectory.
    offline_sine, offline_poly : TrackingResult
        The offline network with the PID on the sine and on the profile.
    final_poly : TrackingResult
        The last run of online learning on the profile.
    memory_sine, memory_poly : TrackingResult or None
        The memory feedforward with the PID on them (None without one).
    """

    freq_hz: float
    n_runs: int
    curves: dict[str, Any]
    unknown_trajectory: Any
    learning_filter: dict[str, Any]
    trigger_um: float
    offline_sine: TrackingResult
    offline_poly: TrackingResult
    final_poly: TrackingResult
    memory_sine: TrackingResult | None = None
    memory_poly: TrackingResult | None = None

    def to_dict(self) -> dict[str, Any]:
        """Return the entries of ``metrics.json`` of the online studies.

        One learning curve per key of :attr:`curves`, ``unknown_trajectory`` and
        ``online_settings`` (the filter, the offline levels, the trigger and stop reasons).
        """
        out: dict[str, Any] = {key: curve_metrics(c) for key, c in self.curves.items()}
        out["unknown_trajectory"] = curve_metrics(self.unknown_trajectory)
        out["online_settings"] = self._settings()
        return out

    def _settings(self) -> dict[str, Any]:
        poly = self.unknown_trajectory
        memory = self.memory_sine is not None and self.memory_poly is not None
        return {
            "freq_hz": float(self.freq_hz),
            "n_runs": self.n_runs,
            "learning_filter": self.learning_filter,
            "offline_only_sine": metrics_of(self.offline_sine),
            "offline_only_polynomial": metrics_of(self.offline_poly),
            "online_start": "memory tail" if self.memory_poly is not None else "offline network",
            **(
                {
                    "memory_only_sine": metrics_of(self.memory_sine),
                    "memory_only_polynomial": metrics_of(self.memory_poly),
                }
                if memory
                else {}
            ),
            "unknown_trajectory_trigger_um": self.trigger_um,
            "unknown_trajectory_triggered_at_run": poly.triggered_at_run,
            "unknown_trajectory_learning_filter": poly.settings.get("filter_q_cutoff_hz"),
            "stop_reasons": {
                **{key: c.stop_reason for key, c in self.curves.items()},
                "polynomial": poly.stop_reason,
            },
        }


def online_studies(
    ctx: StudyContext,
    freq_hz: float,
    progress: Progress | None = None,
    *,
    trigger_um: float,
    filters: Filters,
) -> OnlineStudies:
    """Fig. 8 (online learning at ``freq_hz``) and Fig. 9 (the unknown trajectory).

    Parameters
    ----------
    ctx : StudyContext
        The study.
    freq_hz : float
        Frequency of the sine (Hz); the profile's period is twice the sine's (its velocity
        and jerk stay near the trained range).
    progress : callable, optional
        Receives one line per step.
    trigger_um : float
        Learning on the unknown trajectory starts after a run with e_rms above it (µm).
    filters : dict
        Table III's learning filters by frequency key; the sine's is the one at ``freq_hz``
        (it depends on the period only).

    Returns
    -------
    OnlineStudies
        The curves and the runs of the figures.
    """
    plant, n_runs = ctx.plant, ctx.settings.online_runs
    n_periods = ctx.settings.online_periods
    say(
        progress,
        f"online learning at {freq_hz:g} Hz ({n_runs} runs, filtered and paper targets) and on "
        f"the unknown trajectory (4th-order polynomial profile, {n_runs} runs)",
    )
    sine = reference_sine(plant, freq_hz, n_periods=settled_periods(ctx, freq_hz, n_periods))
    filt, report = filters[f"{freq_hz:g}"]
    offline_sine = simulate(plant, sine, ctx.network, ctx.pid(), seed=ctx.seed)
    poly_period_s = 2.0 / freq_hz
    poly = reference_polynomial(
        plant, poly_period_s, settled_periods(ctx, 1.0 / poly_period_s, n_periods)
    )
    offline_poly = simulate(plant, poly, ctx.network, ctx.pid(), seed=ctx.seed)
    memory_sine = memory_poly = None
    if ctx.memory_network is not None:
        memory_sine = simulate(plant, sine, ctx.memory_network, ctx.pid(), seed=ctx.seed)
        memory_poly = simulate(plant, poly, ctx.memory_network, ctx.pid(), seed=ctx.seed)
    trigger = float(trigger_um)
    # the five sessions are independent: they run together (the longest, the profile's, first)
    keys, jobs = ["polynomial"], [online_session(ctx, poly, n_runs=n_runs, trigger_um=trigger)]
    for key, (from_offline, target) in SINE_SESSIONS.items():
        keys.append(key)
        jobs.append(
            online_session(
                ctx,
                sine,
                n_runs=n_runs,
                from_offline=from_offline,
                target=target,
                learning_filter=filt,
            )
        )
    learners = dict(zip(keys, run_sessions(jobs, workers=ctx.workers), strict=True))
    learner_poly = learners.pop("polynomial")
    curves = {key: lrn.curve_ for key, lrn in learners.items()}
    ilc = PeriodicILC(n_runs, learning_filter=filt, fresh_noise=False)
    curves["ilc_100hz"] = ilc.run(plant, sine, ctx.pid(), seed=ctx.seed)
    return OnlineStudies(
        freq_hz=freq_hz,
        n_runs=n_runs,
        curves=curves,
        unknown_trajectory=learner_poly.curve_,
        learning_filter=filter_summary(filt, report),
        trigger_um=trigger,
        offline_sine=offline_sine,
        offline_poly=offline_poly,
        final_poly=learner_poly.last_result_,
        memory_sine=memory_sine,
        memory_poly=memory_poly,
    )
