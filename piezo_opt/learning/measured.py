"""Measured against predicted run-to-run learning.

The measured contraction of a learning curve (:func:`measured_contraction`,
:func:`measured_verdict`), the harmonic content of a run's error (:func:`error_harmonics`),
the predicted error ratio of the next run (:func:`predicted_error_ratio`), their comparison
with a :class:`~piezo_opt.learning.convergence.ConvergenceCheck`
(:func:`compare_contraction`), and the whole experiment on a plant: a warm-started network
(:func:`warm_start`), the prediction and the measured session (:func:`predict_and_measure`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from piezo_opt.closed_loop import simulate
from piezo_opt.io import json_ready
from piezo_opt.learning.convergence import ConvergenceCheck, convergence_check
from piezo_opt.learning.gains import at_basis, freq_array, json_list, two_sided_basis
from piezo_opt.learning.learner import RunToRunLearner
from piezo_opt.models.network import RBFNetwork
from piezo_opt.validation import finite_array, finite_positive

__all__ = [
    "ContractionComparison",
    "compare_contraction",
    "error_harmonics",
    "measured_contraction",
    "measured_verdict",
    "predict_and_measure",
    "predicted_error_ratio",
    "warm_start",
]


# -- measured against predicted -----------------------------------------------------------------
def measured_contraction(curve: Any) -> np.ndarray:
    """Run-to-run ratios ``e_rms[k+1] / e_rms[k]`` of a learning curve.

    Parameters
    ----------
    curve : LearningCurve
        A session of :class:`~piezo_opt.learning.learner.RunToRunLearner`.

    Returns
    -------
    numpy.ndarray, shape (n_runs − 1,)
        Measured contraction factors (dimensionless); runs after a stop of learning give 1
        (or the jump of a restored network).
    """
    e = np.asarray(curve.e_rms_um, dtype=float)
    if e.size < 2:
        raise ValueError(f"the curve has {e.size} run(s); ratios need at least 2")
    if np.any(e <= 0) or not np.all(np.isfinite(e)):
        raise ValueError("the curve's e_rms must be finite and > 0 µm")
    return e[1:] / e[:-1]


def measured_verdict(ratios: Sequence[float] | np.ndarray, tol: float = 1e-3) -> str:
    """Verdict of measured run-to-run ratios.

    'diverges' when the last ratio exceeds 1 + tol (the error grows at the end of the
    session: the asymptotic behaviour ``ConvergenceCheck.verdict`` predicts), 'stalls' when
    every ratio is within tol of 1, else 'contracts' (the error fell and does not grow at
    the end; a ratio near 1 at the end is the floor of what cannot be learned).

    Parameters
    ----------
    ratios : sequence of float
        e.g. :func:`measured_contraction` of a curve.
    tol : float, default 1e-3
        Margin on 1.

    Returns
    -------
    str
        'contracts', 'diverges' or 'stalls'.
    """
    r = finite_array("ratios", np.atleast_1d(ratios), ndim=1).real
    tol = finite_positive("tol", tol)
    if r[-1] > 1.0 + tol:
        return "diverges"
    if np.all(np.abs(r - 1.0) <= tol):
        return "stalls"
    return "contracts"


def _window_phasors(
    result: Any, basis_hz: np.ndarray, signal: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two-sided phasors of a signal on the run's window: (c, Φ_w, signal_w)."""
    w = np.asarray(result.window, dtype=bool)
    t = np.asarray(result.t, dtype=float)[w]
    phi = np.exp(2j * np.pi * np.outer(t, basis_hz))
    if np.linalg.matrix_rank(phi) < basis_hz.size:
        raise ValueError(
            f"the run's metric window ({t.size} samples) cannot resolve {basis_hz.size} "
            "harmonic components: use fewer frequencies"
        )
    sig = np.asarray(signal, dtype=float)[w]
    coef = np.linalg.lstsq(phi, sig.astype(complex), rcond=None)[0]
    return coef, phi, sig


def error_harmonics(
    result: Any, freqs_hz: Sequence[float] | np.ndarray
) -> tuple[np.ndarray, float]:
    """Phasors of the tracking error at given frequencies over the metric window.

    Least-squares fit ``e ≈ Σ_f Re(E_f exp(j 2π f t))`` on the run's window (true position
    error where the plant knows it).

    Parameters
    ----------
    result : TrackingResult
        The run.
    freqs_hz : sequence of float
        Frequencies (Hz, 0 = DC), distinct.

    Returns
    -------
    phasors : numpy.ndarray of complex
        ``E_f`` (µm), in the order of ``freqs_hz``; the mean-square contribution is
        ``|E_f|²/2`` (``E_0²`` at DC) over whole periods.
    rest_ms_um2 : float
        Mean square of the error left unexplained (µm²).
    """
    f = freq_array("freqs_hz", freqs_hz, result.trajectory.fs_hz)
    if np.unique(f).size != f.size:
        raise ValueError("freqs_hz must be distinct")
    basis = two_sided_basis(f)
    coef, phi, e = _window_phasors(result, basis, result.e)
    rest = e - (phi @ coef).real
    lookup = dict(zip(basis.tolist(), coef, strict=True))
    phasors = np.array([lookup[fk] if fk == 0 else 2.0 * lookup[fk] for fk in f.tolist()])
    return phasors, float(np.mean(rest * rest))


def predicted_error_ratio(check: ConvergenceCheck, result: Any) -> float:
    """Predicted ``e_rms`` ratio of the next run from the content of this run.

    With the harmonic coupling (a check from a network) the learned change is
    ``Δu_ff = G r`` with r the run's feedback phasors, and ``Δe = −SP Δu_ff``; without it
    each error harmonic is scaled by ``1 − L T``. The rest of the error (non-periodic parts,
    frequencies not in the check) is assumed unchanged::

        ratio² = mean((e_h + Δe_h)² + rest²) / mean(e_h² + rest²)    over the window

    Parameters
    ----------
    check : ConvergenceCheck
        Prediction for the learner's session after ``result``.
    result : TrackingResult
        The run the learner learns from (made with the check's network).

    Returns
    -------
    float
        Predicted ``e_rms^{k+1} / e_rms^k`` (dimensionless).
    """
    f = check.trajectory_freqs_hz
    basis = check.basis_hz if check.coupling is not None else two_sided_basis(f)
    e_c, phi, e = _window_phasors(result, basis, result.e)
    if check.coupling is not None:
        r_c, _, _ = _window_phasors(result, basis, np.asarray(result.u) - np.asarray(result.u_ff))
        sp = at_basis(basis, f, check.SP_trajectory)
        e_next = e_c - sp * (check.coupling @ r_c)
    else:
        factor = 1.0 - at_basis(basis, f, check.L_trajectory * check.T_trajectory)
        e_next = e_c * factor
    rest = e - (phi @ e_c).real
    before = float(np.mean(((phi @ e_c).real + rest) ** 2))
    if before <= 0:
        raise ValueError("the run's error is zero: no ratio to predict")
    after = float(np.mean(((phi @ e_next).real + rest) ** 2))
    return math.sqrt(after / before)


def _steps_at_rates(curve: Any, rates: Sequence[float] | None, n_ratios: int) -> int:
    """Leading ratios of a curve made by learning sessions at the given rates (±25 %)."""
    if rates is None:
        return n_ratios
    ref = np.asarray(rates, dtype=float)
    n = 0
    for rec in list(curve.runs)[:n_ratios]:
        if not rec.learned or rec.eta is None:
            break
        used = np.asarray(rec.eta, dtype=float)
        if used.shape != ref.shape or not np.allclose(used, ref, rtol=0.25, atol=0.0):
            break
        n += 1
    return n


@dataclass(frozen=True)
class ContractionComparison:
    """Predicted against measured run-to-run contraction (:func:`compare_contraction`).

    Attributes
    ----------
    predicted_verdict : str
        The check's verdict ('contracts', 'diverges', 'stalls').
    contraction : float or None
        The check's contraction ρ (-; None if not finite).
    coupled_contraction : float or None
        Its harmonic-coupled form (-; None if the check has none or it is not finite).
    predicted_rates : list of float or None
        The rates η of the check's emulated session (None if it does not know them).
    measured_e_rms_um : list of float
        e_rms of every run of the curve (µm).
    measured_ratios : list of float
        Run-to-run ratios of the curve (-).
    ratios_at_predicted_rates : int
        Leading ratios made at the predicted rates (0: unknown, all ratios judged).
    measured_verdict : str
        The verdict of the ratios judged.
    agree : bool
        Whether the two verdicts agree.
    predicted_first_ratio : float or None
        Predicted e_rms ratio of run 2 to run 1 (-; NaN if not finite), None when no run was
        given.
    """

    predicted_verdict: str
    contraction: float | None
    coupled_contraction: float | None
    predicted_rates: Any
    measured_e_rms_um: list[float | None]
    measured_ratios: list[float | None]
    ratios_at_predicted_rates: int
    measured_verdict: str
    agree: bool
    predicted_first_ratio: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """Plain data (JSON; NaN as None); ``predicted_first_ratio`` only when computed."""
        out = {
            "predicted_verdict": self.predicted_verdict,
            "contraction": self.contraction,
            "coupled_contraction": self.coupled_contraction,
            "predicted_rates": self.predicted_rates,
            "measured_e_rms_um": self.measured_e_rms_um,
            "measured_ratios": self.measured_ratios,
            "ratios_at_predicted_rates": self.ratios_at_predicted_rates,
            "measured_verdict": self.measured_verdict,
            "agree": self.agree,
        }
        if self.predicted_first_ratio is not None:
            out["predicted_first_ratio"] = json_ready(self.predicted_first_ratio)
        return out


def compare_contraction(
    check: ConvergenceCheck, curve: Any, *, result: Any = None, tol: float | None = None
) -> ContractionComparison:
    """Predicted against measured run-to-run contraction.

    The check predicts the iteration at the rates of its (emulated) learning session.
    When the learner's loss check later halves η, the iteration changes; the measured
    verdict therefore uses the leading ratios made at the predicted rates (all ratios when
    the check does not know the rates).

    Parameters
    ----------
    check : ConvergenceCheck
        The prediction.
    curve : LearningCurve
        The measured session.
    result : TrackingResult, optional
        The run the prediction's session learns from, i.e. the curve's first run (adds the
        predicted first ratio).
    tol : float, optional
        Margin of the measured verdict; default the check's.

    Returns
    -------
    ContractionComparison
        The two verdicts and their figures; with ``result``, the predicted first ratio.
    """
    ratios = measured_contraction(curve)
    rates = check.details.get("learning_gains", {}).get("eta")
    n_same = _steps_at_rates(curve, rates, ratios.size)
    judged = ratios[:n_same] if n_same else ratios
    verdict = measured_verdict(judged, check.tol if tol is None else tol)
    return ContractionComparison(
        predicted_verdict=check.verdict,
        contraction=json_ready(float(check.contraction)),
        coupled_contraction=(
            None
            if check.coupled_contraction is None
            else json_ready(float(check.coupled_contraction))
        ),
        predicted_rates=rates,
        measured_e_rms_um=json_list(curve.e_rms_um),
        measured_ratios=json_list(ratios),
        ratios_at_predicted_rates=int(n_same),
        measured_verdict=verdict,
        agree=verdict == check.verdict,
        predicted_first_ratio=(
            None if result is None else float(predicted_error_ratio(check, result))
        ),
    )


# -- prediction and measurement on a plant ------------------------------------------------------
def warm_start(
    plant: Any, trajectory: Any, feedback: Any, *, seed: int = 0, epochs: int = 300
) -> tuple[RBFNetwork, Any]:
    """Network after the learner's first run, and the run made with it.

    Run 1 of a session from feedback only initialises the network by least squares on the
    run's control (``L ≈ 1`` whatever η is) and applies one learning session; later
    sessions are the gradient steps the convergence check models. Starting a learner from this
    network (``RunToRunLearner(network=...)``) makes every run of its curve such a step.

    Parameters
    ----------
    plant : Plant
        The plant (the built-in stage runs compiled).
    trajectory : Trajectory
        The reference.
    feedback : Feedback
        Feedback law, e.g. ``design_for_stage(stage).controller()``.
    seed : int, default 0
        Seed of the learner's initialisation and of the runs' noise.
    epochs : int, default 300
        Steps of the first learning session.

    Returns
    -------
    network : RBFNetwork
        The network after the first run.
    result : TrackingResult
        A closed-loop run with that network (the next run of the session).
    """
    first = RunToRunLearner(target="paper", n_runs=1, epochs=epochs, seed=seed, fresh_noise=False)
    first.run(plant, trajectory, feedback, seed=seed)
    if first.network_ is None:
        raise RuntimeError("the first run did not produce a network")
    return first.network_, simulate(plant, trajectory, first.network_, feedback, seed=seed)


def predict_and_measure(
    plant: Any,
    feedback: Any,
    trajectory: Any,
    learner: Any,
    *,
    model: Any = None,
    controller: Any = None,
    seed: int = 0,
    n_harmonics: int = 10,
    safeguard: bool = True,
) -> tuple[ConvergenceCheck, Any, ContractionComparison]:
    """Predict a learner's run-to-run contraction, run it, and compare.

    Parameters
    ----------
    plant : Plant
        The plant the learner runs on.
    feedback : DiscretePID or Feedback
        Feedback law of the runs (also the controller of the check when it is a
        ``DiscretePID``).
    trajectory : Trajectory
        The periodic reference.
    learner : RunToRunLearner
        The learner, started from a network (``learner.network``, e.g. from
        :func:`warm_start`); its settings give L. For a measurement of the iteration as it
        is, switch its stops off (e.g. ``rise_tol=1e9, rtol=0.0``).
    model : control LTI or PiezoStage, optional
        Linear model of the plant for the check; default the plant itself (a PiezoStage).
    controller : PIDGains or control LTI, optional
        Linear controller for the check; default the gains of ``feedback``.
    seed : int, default 0
        Noise seed of every run.
    n_harmonics : int, default 10
        Harmonics of the trajectory in the check.
    safeguard : bool, default True
        Emulate the learner's loss check in the prediction.

    Returns
    -------
    check : ConvergenceCheck
        The prediction for the learner's first session.
    curve : LearningCurve
        The measured session.
    comparison : ContractionComparison
        :func:`compare_contraction` of the two, with the predicted first ratio.
    """
    network = getattr(learner, "network", None)
    if not isinstance(network, RBFNetwork):
        raise ValueError(
            "learner must start from a network (RunToRunLearner(network=...)): the check "
            "linearises the network a learning session starts from"
        )
    if controller is None:
        controller = getattr(feedback, "gains", feedback)
    first = simulate(plant, trajectory, network, feedback, seed=seed)
    check = convergence_check(
        plant if model is None else model,
        controller,
        network=network,
        trajectory=trajectory,
        learner=learner,
        result=first,
        n_harmonics=n_harmonics,
        safeguard=safeguard,
    )
    curve = learner.run(plant, trajectory, feedback, seed=seed)
    return check, curve, compare_contraction(check, curve, result=first)
