"""Learning convergence check of the run-to-run learner (Algorithm 2 seen as an ILC).

The paper names the missing stability analysis of its learning law as its main limitation.
This module predicts, from the linearised loop and the learner's settings, whether the
run-to-run iteration of :class:`~piezo_opt.learning.learner.RunToRunLearner` contracts; the
learning gain L comes from :mod:`piezo_opt.learning.gains`, the comparison with measured
learning curves is :mod:`piezo_opt.learning.measured`.

Derivation
----------
The loop of :func:`piezo_opt.closed_loop.simulate` is ``e = r − y``, ``u_fb = C e``,
``u = u_ff + u_fb`` and ``y = P u``, where the plant model ``P(z)`` includes the sample of
delay between applying ``u[k]`` and measuring its effect (``PiezoStage.linear_model``). With
``S = 1/(1 + PC)`` and ``T = PC/(1 + PC)``::

    u_fb^k = C S r − T u_ff^k,        e^k = S r − S P u_ff^k = −S P (u_ff^k − u*),

with ``u* = r/P`` the control that tracks exactly. The learner trains the network on the
*applied* total control ``U^k = u_ff^k + u_fb^k`` (``Dataset.from_result``: targets
``result.u``, features of the reference, so the network output is ``u_ff^k`` on the same
samples and the residual it sees is ``U^k − u_ff^k = u_fb^k`` as long as nothing
saturates). If one learning session moves the feedforward by a fraction ``L`` of that
residual, ``u_ff^{k+1} = u_ff^k + L u_fb^k``, then::

    u_ff^{k+1} − u* = (1 − L T)(u_ff^k − u*),        e^{k+1} = (1 − L T) e^k,

so the error component at frequency ω contracts from run to run iff
``ρ(ω) = |1 − L(ω) T(e^{jωTs})| < 1`` (ILC theory; with ``L = 1`` this is ``|S| < 1``).

The learning gain L
-------------------
One learning session moves the network output by ``G ε`` for a residual ε, ``G`` from the
linearised session with the learner's rates η and its loss check (which halves η while the
loss rises); the effective gain on a direction is the Rayleigh quotient of G
(:func:`~piezo_opt.learning.gains.effective_learning_gain`,
:func:`~piezo_opt.learning.gains.learning_gains`; derivation in
:mod:`piezo_opt.learning.gains`).

Harmonic coupling
-----------------
On a periodic trajectory the network is a function of the phase, so the learned change is
periodic too. In the two-sided harmonic basis ``exp(j 2π ν t)`` (ν = 0, ±f₀, ±2f₀, …) G
is a matrix (:class:`~piezo_opt.learning.gains.LearningGains` ``coupling``; its diagonal
is L) and the run-to-run map of the feedforward error is ``I − G diag(T)``. Its spectral
radius (``ConvergenceCheck.coupled_contraction``) includes the leakage of the learned change
of one harmonic into the others, which matters when the session does not fit to convergence
(few epochs): 15 nodes placed by k-means++ do not make G diagonal. The one-run prediction
:func:`~piezo_opt.learning.measured.predicted_error_ratio` uses the same matrix with the
run's own feedback phasors.

Approximations: the network output is linear in θ over one learning session (exact for the
weights, first order for centres and widths) and its Jacobian is that of the start network
(it drifts as learning goes on); the width projection and the regulariser λ ⊙ θ (1e-6 by
default) are neglected; the plant is its small-signal linear model (hysteresis by its mean
slope, rate dependence dropped); nothing saturates; harmonics beyond the ones analysed are
dropped. Only ``mode='per-run'`` with reference features is modelled.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import control
import numpy as np

from piezo_opt.control.design import FeedbackDesign
from piezo_opt.control.pid import DiscretePID, PIDGains, controller_tf
from piezo_opt.io import json_ready
from piezo_opt.learning.gains import at_basis, freq_array, json_list, learning_gains
from piezo_opt.models.network import RBFNetwork
from piezo_opt.plant.protocol import ModelledPlant
from piezo_opt.validation import finite_array, finite_positive, positive_int

__all__ = [
    "VERDICTS",
    "ConvergenceCheck",
    "convergence_check",
    "harmonic_freqs",
]


#: Verdicts: some factor < 1 and none > 1; some factor > 1; every factor ≈ 1 (within tol).
VERDICTS = ("contracts", "diverges", "stalls")


def harmonic_freqs(
    f0_hz: float, n_harmonics: int = 10, *, fs_hz: float | None = None, include_dc: bool = True
) -> np.ndarray:
    """Frequencies ``[0,] f0, 2 f0, …, n f0`` (Hz), those below Nyquist.

    Parameters
    ----------
    f0_hz : float
        Fundamental (Hz), e.g. the sine's frequency.
    n_harmonics : int, default 10
        Highest harmonic.
    fs_hz : float, optional
        Sample rate (Hz); harmonics at or above ``fs_hz/2`` are dropped.
    include_dc : bool, default True
        Start with 0 Hz (the mean of the error).

    Returns
    -------
    numpy.ndarray
        The frequencies (Hz).
    """
    f0 = finite_positive("f0_hz", f0_hz)
    n = positive_int("n_harmonics", n_harmonics)
    f = f0 * np.arange(1, n + 1, dtype=float)
    if fs_hz is not None:
        f = f[f < 0.5 * finite_positive("fs_hz", fs_hz)]
    return np.concatenate([[0.0], f]) if include_dc else f


# -- the check -----------------------------------------------------------------------------
def _json_complex(a: Any) -> dict[str, list[float | None]]:
    a = np.asarray(a, dtype=complex).ravel()
    return {"re": json_list(a.real), "im": json_list(a.imag)}


@dataclass(frozen=True)
class ConvergenceCheck:
    """Predicted run-to-run contraction ``ρ(ω) = |1 − L(ω) T(e^{jωTs})|`` of a learner.

    Attributes
    ----------
    freqs_hz : numpy.ndarray
        Analysis grid (Hz, log-spaced to just below Nyquist).
    T : numpy.ndarray of complex
        Complementary sensitivity ``PC/(1 + PC)`` on the grid.
    L : numpy.ndarray
        Learning gain on the grid (given, or interpolated between the trajectory
        frequencies: for the figure only).
    rho : numpy.ndarray
        ``|1 − L T|`` on the grid.
    trajectory_freqs_hz : numpy.ndarray
        Frequencies of the tracked trajectory (Hz, 0 = DC) the verdict uses.
    T_trajectory : numpy.ndarray of complex
        T at those frequencies.
    SP_trajectory : numpy.ndarray of complex
        Process sensitivity ``P/(1 + PC)`` at those frequencies (µm/V): the error change
        per feedforward change, ``Δe = −SP Δu_ff``.
    L_trajectory, rho_trajectory : numpy.ndarray
        L and the predicted contraction factor ρ = |1 − L T| at those frequencies.
    contraction : float
        Largest ρ at the trajectory frequencies (harmonics treated one by one).
    coupled_contraction : float or None
        Spectral radius of the run-to-run map ``I − G diag(T)`` in the two-sided harmonic
        basis, harmonic coupling of the learned change included (None when L was given as
        numbers): the asymptotic run-to-run factor of the feedforward error.
    verdict : str
        'diverges' (a mode with |λ| > 1 + tol), 'contracts' (some |λ| < 1 − tol, none
        > 1 + tol) or 'stalls' (every |λ| within tol of 1: nothing is learned); λ the
        eigenvalues of the coupled map when available, else the ρ at the trajectory
        frequencies.
    bands_hz : tuple of (float, float)
        Grid intervals where ρ < 1 (Hz).
    fs_hz : float
        Sample rate of the loop (Hz).
    tol : float
        Tolerance of the verdict.
    gain_source : str
        Where L comes from ('given', 'network', 'fit to convergence (L = 1)').
    basis_hz : numpy.ndarray or None
        Two-sided basis of ``coupling`` (Hz).
    coupling : numpy.ndarray or None
        G in that basis (see :class:`~piezo_opt.learning.gains.LearningGains`).
    details : dict
        Extra plain data (the learner's rates after the loss check, …).
    """

    freqs_hz: np.ndarray
    T: np.ndarray
    L: np.ndarray
    rho: np.ndarray
    trajectory_freqs_hz: np.ndarray
    T_trajectory: np.ndarray
    SP_trajectory: np.ndarray
    L_trajectory: np.ndarray
    rho_trajectory: np.ndarray
    contraction: float
    coupled_contraction: float | None
    verdict: str
    bands_hz: tuple[tuple[float, float], ...]
    fs_hz: float
    tol: float
    gain_source: str
    basis_hz: np.ndarray | None = None
    coupling: np.ndarray | None = None
    details: dict[str, Any] = field(default_factory=dict)

    @property
    def band_hz(self) -> tuple[float, float] | None:
        """The contraction band that starts at the lowest grid frequency (Hz), if any."""
        if self.bands_hz and self.bands_hz[0][0] <= self.freqs_hz[0]:
            return self.bands_hz[0]
        return None

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON-ready; complex values as ``{re, im}``, no NaN)."""
        out: dict[str, Any] = {
            "verdict": self.verdict,
            "contraction": json_ready(float(self.contraction)),
            "coupled_contraction": (
                None
                if self.coupled_contraction is None
                else json_ready(float(self.coupled_contraction))
            ),
            "bands_hz": [[json_ready(float(a)), json_ready(float(b))] for a, b in self.bands_hz],
            "fs_hz": float(self.fs_hz),
            "tol": float(self.tol),
            "gain_source": self.gain_source,
            "trajectory_freqs_hz": json_list(self.trajectory_freqs_hz),
            "T_trajectory": _json_complex(self.T_trajectory),
            "SP_trajectory_um_per_v": _json_complex(self.SP_trajectory),
            "L_trajectory": json_list(self.L_trajectory),
            "rho_trajectory": json_list(self.rho_trajectory),
            "freqs_hz": json_list(self.freqs_hz),
            "T": _json_complex(self.T),
            "L": json_list(self.L),
            "rho": json_list(self.rho),
            "details": self.details,
        }
        if self.coupling is not None and self.basis_hz is not None:
            out["basis_hz"] = json_list(self.basis_hz)
            out["coupling"] = {
                "re": [json_list(row) for row in self.coupling.real],
                "im": [json_list(row) for row in self.coupling.imag],
            }
        return out

    def summary(self) -> str:
        """Return ρ at the trajectory frequencies as a small text table."""
        lines = [f"{'f (Hz)':>9} {'|T|':>7} {'∠T (°)':>8} {'L':>9} {'ρ':>8}"]
        for f, t, g, r in zip(
            self.trajectory_freqs_hz,
            self.T_trajectory,
            self.L_trajectory,
            self.rho_trajectory,
            strict=True,
        ):
            lines.append(
                f"{f:>9.4g} {abs(t):>7.4f} {math.degrees(np.angle(t)):>8.2f} {g:>9.4g} {r:>8.4f}"
            )
        coupled = (
            "" if self.coupled_contraction is None else f", coupled {self.coupled_contraction:.4g}"
        )
        lines.append(f"contraction {self.contraction:.4g}{coupled}: {self.verdict}")
        return "\n".join(lines)


def _check_lti(name: str, sys: Any) -> float:
    if not isinstance(sys, (control.TransferFunction, control.StateSpace)):
        raise TypeError(
            f"{name} must be a python-control TransferFunction or StateSpace, "
            f"got {type(sys).__name__}"
        )
    if sys.ninputs != 1 or sys.noutputs != 1:
        raise ValueError(f"{name} must be SISO, got {sys.ninputs} inputs, {sys.noutputs} outputs")
    dt = sys.dt
    if dt is None or isinstance(dt, bool) or not float(dt) > 0:
        raise ValueError(f"{name} must be discrete-time with dt > 0 s, got dt={dt!r}")
    return float(dt)


def _plant_model(plant: Any, slope_um_per_v: float | None) -> Any:

    if isinstance(plant, ModelledPlant):
        return plant.linear_model(slope_um_per_v)
    if slope_um_per_v is not None:
        raise ValueError(
            "slope_um_per_v applies to a plant that knows its model (a PiezoStage) only, "
            "not to a given model"
        )
    _check_lti("plant", plant)
    return plant


def _controller_model(controller: Any) -> Any:

    if isinstance(controller, FeedbackDesign):
        controller = controller.gains
    if isinstance(controller, DiscretePID):
        controller = controller.gains
    if isinstance(controller, PIDGains):
        return controller_tf(controller)
    _check_lti("controller", controller)
    return controller


def _response(sys: Any, f_hz: np.ndarray) -> np.ndarray:
    """Complex frequency response at f (Hz), in the order given.

    ``control.frequency_response`` sorts its frequencies; they are evaluated sorted and
    mapped back.
    """
    f = np.asarray(f_hz, dtype=float)
    uniq, inverse = np.unique(f, return_inverse=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        resp = control.frequency_response(sys, 2.0 * np.pi * uniq)
    return np.asarray(resp.complex, dtype=complex).reshape(-1)[inverse]


def _bands(f: np.ndarray, below: np.ndarray) -> tuple[tuple[float, float], ...]:
    out = []
    k = 0
    while k < f.size:
        if below[k]:
            start = k
            while k + 1 < f.size and below[k + 1]:
                k += 1
            out.append((float(f[start]), float(f[k])))
        k += 1
    return tuple(out)


def _verdict(moduli: np.ndarray, tol: float) -> str:
    if moduli.size and np.max(moduli) > 1.0 + tol:
        return "diverges"
    if moduli.size and np.min(moduli) < 1.0 - tol:
        return "contracts"
    return "stalls"


def _coupled_map(
    coupling: np.ndarray, basis_hz: np.ndarray, f_traj: np.ndarray, T_traj: np.ndarray
) -> np.ndarray:
    """Run-to-run map ``I − G diag(T)`` of the feedforward error in the harmonic basis."""
    t_basis = at_basis(basis_hz, f_traj, T_traj)
    return np.eye(basis_hz.size) - coupling * t_basis[None, :]


def convergence_check(
    plant: Any,
    controller: Any,
    *,
    learning_gain: float | Sequence[float] | Callable[[np.ndarray], Any] | None = None,
    network: RBFNetwork | None = None,
    trajectory: Any = None,
    trajectory_freqs_hz: Sequence[float] | None = None,
    n_harmonics: int = 10,
    learner: Any = None,
    eta: str | float | Sequence[float] | None = None,
    epochs: int | None = None,
    result: Any = None,
    safeguard: bool = True,
    slope_um_per_v: float | None = None,
    n_freq: int = 600,
    f_min_hz: float = 1.0,
    tol: float = 1e-3,
) -> ConvergenceCheck:
    """Predict whether run-to-run learning contracts on a linearised loop.

    Builds ``T = PC/(1 + PC)`` with ``control.feedback`` at the loop's sample rate,
    evaluates it with ``control.frequency_response`` and returns ``ρ = |1 − L T|``.

    Parameters
    ----------
    plant : PiezoStage or control.StateSpace or control.TransferFunction
        The built-in stage or any ``PiezoStage(params=...)`` (its ``linear_model``, which
        includes the one-sample measurement delay), or a discrete SISO model u (V) → y (µm)
        of the plant as the feedback law sees it.
    controller : DiscretePID, PIDGains, FeedbackDesign or control LTI
        The feedback law e (µm) → u_fb (V), discrete with the plant's dt.
    learning_gain : float, sequence or callable, optional
        L: one value for every frequency, one value per trajectory frequency, or a function
        of f (Hz). Exclusive with ``network``. Default (neither given) 1: a learner that
        fits each run's control to convergence.
    network : RBFNetwork, optional
        Network a learning session starts from: L and the harmonic coupling are computed
        with :func:`learning_gains` (needs ``trajectory``).
    trajectory : Trajectory, optional
        The tracked reference; its harmonics are the default trajectory frequencies.
    trajectory_freqs_hz : sequence of float, optional
        Frequencies the verdict uses (Hz, 0 = DC); default :func:`harmonic_freqs` of the
        trajectory's period up to ``n_harmonics``, with DC.
    n_harmonics : int, default 10
        Harmonics of a periodic trajectory considered.
    learner : RunToRunLearner, optional
        Learner settings for ``network`` (eta, epochs, step_fraction, samples_per_run,
        skip_periods).
    eta, epochs : optional
        Override the learner's rates (C, b, w) and per-run steps.
    result : TrackingResult, optional
        A run made with ``network``; its residual feeds the emulated loss check.
    safeguard : bool, default True
        Emulate the learner's loss check (halving η).
    slope_um_per_v : float, optional
        Hysteresis slope of the stage's linear model (µm/V); default its mean slope.
    n_freq : int, default 600
        Points of the log grid.
    f_min_hz : float, default 1
        Lowest grid frequency (Hz).
    tol : float, default 1e-3
        Margin of the verdict on ρ (and on the coupled eigenvalues).

    Returns
    -------
    ConvergenceCheck
        T, L, ρ on the grid and at the trajectory frequencies, the contraction factors and
        the verdict.
    """
    P = _plant_model(plant, slope_um_per_v)
    C = _controller_model(controller)
    ts = float(P.dt)
    if not math.isclose(float(C.dt), ts, rel_tol=1e-9):
        raise ValueError(f"controller dt = {C.dt!r} s does not match the plant's dt = {ts!r} s")
    fs = 1.0 / ts
    n_freq, f_min, tol = _grid_settings(n_freq, f_min_hz, tol, fs)
    if network is not None and learning_gain is not None:
        raise ValueError("give either learning_gain or network, not both")
    if network is None and any(v is not None for v in (learner, eta, epochs, result)):
        raise ValueError("learner, eta, epochs and result need a network to compute L from")
    f_traj = _trajectory_freqs(trajectory, trajectory_freqs_hz, n_harmonics, fs)

    T_sys = control.feedback(control.series(C, P), 1)
    SP_sys = control.feedback(P, C)
    radius = _stable_radius(T_sys)
    f_grid = np.logspace(math.log10(f_min), math.log10(0.5 * fs * (1 - 1e-4)), n_freq)
    T_grid = _response(T_sys, f_grid)
    T_traj = _response(T_sys, f_traj)
    SP_traj = _response(SP_sys, f_traj)

    details: dict[str, Any] = {"closed_loop_pole_radius": radius}
    basis = coupling = None
    if network is not None:
        if trajectory is None:
            raise ValueError("network needs the trajectory it learns (trajectory=...)")
        gains = learning_gains(
            network, trajectory, f_traj, learner=learner, eta=eta, epochs=epochs,
            result=result, safeguard=safeguard,
        )  # fmt: skip
        L_traj, basis, coupling, source = gains.L, gains.basis_hz, gains.coupling, "network"
        L_grid = _interp_gain(f_grid, f_traj, L_traj)
        details["learning_gains"] = gains.to_dict()
    else:
        L_traj, L_grid, source = _given_gains(learning_gain, f_traj, f_grid)
    with np.errstate(invalid="ignore", over="ignore"):
        rho_grid = np.abs(1.0 - L_grid * T_grid)
        rho_traj = np.abs(1.0 - L_traj * T_traj)
    moduli, coupled = _coupled_moduli(rho_traj, coupling, basis, f_traj, T_traj)
    return ConvergenceCheck(
        freqs_hz=f_grid,
        T=T_grid,
        L=L_grid,
        rho=rho_grid,
        trajectory_freqs_hz=f_traj,
        T_trajectory=T_traj,
        SP_trajectory=SP_traj,
        L_trajectory=np.asarray(L_traj, dtype=float),
        rho_trajectory=rho_traj,
        contraction=float(np.max(rho_traj)),
        coupled_contraction=coupled,
        verdict=_verdict(moduli, tol),
        bands_hz=_bands(f_grid, rho_grid < 1.0),
        fs_hz=fs,
        tol=tol,
        gain_source=source,
        basis_hz=basis,
        coupling=coupling,
        details=details,
    )


def _coupled_moduli(
    rho_traj: np.ndarray,
    coupling: np.ndarray | None,
    basis: np.ndarray | None,
    f_traj: np.ndarray,
    T_traj: np.ndarray,
) -> tuple[np.ndarray, float | None]:
    """Moduli the verdict reads (the coupled map's eigenvalues with a network) and their max."""
    if coupling is None or basis is None:
        return rho_traj, None
    if np.all(np.isfinite(coupling)):
        moduli = np.abs(np.linalg.eigvals(_coupled_map(coupling, basis, f_traj, T_traj)))
    else:  # the inner iteration overflowed (no safeguard): divergence beyond doubt
        moduli = np.array([math.inf])
    return moduli, float(np.max(moduli))


def _grid_settings(n_freq: int, f_min_hz: float, tol: float, fs: float) -> tuple[int, float, float]:
    """Validate the grid size, its lowest frequency (Hz) and the verdict's margin."""
    n_freq = positive_int("n_freq", n_freq)
    if n_freq < 2:
        raise ValueError(f"n_freq must be >= 2, got {n_freq}")
    f_min = finite_positive("f_min_hz", f_min_hz)
    if f_min >= 0.5 * fs:
        raise ValueError(f"f_min_hz must be below fs/2 = {0.5 * fs:g} Hz, got {f_min_hz!r}")
    return n_freq, f_min, finite_positive("tol", tol)


def _trajectory_freqs(
    trajectory: Any, freqs_hz: Sequence[float] | None, n_harmonics: int, fs: float
) -> np.ndarray:
    """Return the frequencies the verdict uses (Hz): given, or the harmonics with DC."""
    if trajectory is not None and not math.isclose(trajectory.fs_hz, fs, rel_tol=1e-9):
        raise ValueError(
            f"trajectory sampled at {trajectory.fs_hz:g} Hz, the loop runs at {fs:g} Hz"
        )
    if freqs_hz is None:
        if trajectory is None:
            raise ValueError("give trajectory_freqs_hz or a trajectory")
        if trajectory.period_s is None:
            raise ValueError("the trajectory is not periodic: give trajectory_freqs_hz")
        freqs_hz = harmonic_freqs(1.0 / trajectory.period_s, n_harmonics, fs_hz=fs)
    return freq_array("trajectory_freqs_hz", freqs_hz, fs)


def _stable_radius(T_sys: Any) -> float:
    """Largest closed-loop pole modulus; raises if the loop is unstable."""
    poles = np.asarray(T_sys.poles())
    radius = float(np.max(np.abs(poles))) if poles.size else 0.0
    if radius >= 1.0:
        raise ValueError(
            f"the closed loop is unstable (largest pole modulus {radius:.4g}): learning "
            "convergence is only defined around a stable feedback loop"
        )
    return radius


def _given_gains(
    learning_gain: Any, f_traj: np.ndarray, f_grid: np.ndarray
) -> tuple[np.ndarray, np.ndarray, str]:
    """L at the trajectory frequencies and on the grid from ``learning_gain``, and its source."""
    if learning_gain is None:
        return np.ones(f_traj.size), np.ones(f_grid.size), "fit to convergence (L = 1)"
    if callable(learning_gain):
        L_traj = _gain_values(learning_gain(f_traj), f_traj.size)
        return L_traj, _gain_values(learning_gain(f_grid), f_grid.size), "given"
    values = finite_array("learning_gain", np.atleast_1d(learning_gain), ndim=1).real
    if values.size == 1:
        return np.full(f_traj.size, values[0]), np.full(f_grid.size, values[0]), "given"
    if values.size == f_traj.size:
        return values, _interp_gain(f_grid, f_traj, values), "given"
    raise ValueError(
        f"learning_gain has {values.size} values; give one, or one per trajectory "
        f"frequency ({f_traj.size})"
    )


def _gain_values(values: Any, n: int) -> np.ndarray:
    try:
        arr = np.broadcast_to(np.asarray(values), (n,))
    except ValueError:
        raise ValueError(
            f"learning_gain(f) must return one value or one per frequency ({n})"
        ) from None
    return finite_array("learning_gain(f)", arr, ndim=1).real


def _interp_gain(f_grid: np.ndarray, f_pts: np.ndarray, gains: np.ndarray) -> np.ndarray:
    """L on the grid: linear in f between the points, constant beyond them."""
    order = np.argsort(f_pts)
    return np.interp(f_grid, f_pts[order], np.asarray(gains, dtype=float)[order])
