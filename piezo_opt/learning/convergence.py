"""Learning convergence check of the run-to-run learner (Algorithm 2 seen as an ILC).

The paper names the missing stability analysis of its learning law as its main limitation.
This module predicts, from the linearised loop and the learner's settings, whether the
run-to-run iteration of :class:`~piezo_opt.learning.learner.RunToRunLearner` contracts, and
compares the prediction with measured learning curves.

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
After each run the learner applies ``n = epochs`` steps of the per-run law on the mean loss
``½ mean (U − U_n)²`` with one rate per parameter group (C, b, w): ``θ ← θ − η ⊙ ∇``
(the compiled law receives ``η/N`` for its sum over the N samples, i.e. a step of ``η`` on the
mean gradient). Linearising the output in θ (``J = ∂U_n/∂θ``, N × 6J) one step changes the
residual ``ε = U − U_n`` by ``ε ← (I − M) ε`` with ``M = J H Jᵀ / N``, ``H = diag(η)``, so
after n steps the output has moved by ``G ε`` with::

    G = I − (I − M)^n = Σ_i (1 − (1 − μ_i)^n) q_i q_iᵀ,

``μ_i, q_i`` the eigenpairs of M (computed from the SVD of ``J H^½ / √N``). The effective
gain on a direction d (the observed residual, or a harmonic ``exp(j h ω₀ t)`` of a periodic
trajectory) is the Rayleigh quotient ``L_d = Re(dᴴ G d) / (dᴴ d)``. For ``0 < μ_i < 2`` and
many epochs every direction the network can represent is fitted (``L ≈ 1``); directions it
cannot represent (high harmonics for 15 nodes on a sine) get ``L ≈ 0``; one or a few epochs
with ``1 < μ < 2`` overshoot (``1 < L < 2``); ``μ > 2`` makes the inner iteration itself
diverge (``|1 − μ|^n`` grows, ``L`` far outside [0, 2]).

Harmonic coupling
-----------------
On a periodic trajectory the network is a function of the phase, so the learned change is
periodic too. In the two-sided harmonic basis ``exp(j 2π ν t)`` (ν = 0, ±f₀, ±2f₀, …) G
is a matrix (:class:`LearningGains` ``coupling``; its diagonal is L) and the run-to-run
map of the feedforward error is ``I − G diag(T)``. Its spectral radius
(``ConvergenceCheck.coupled_contraction``) includes the leakage of the learned change of
one harmonic into the others, which matters when the session does not fit to convergence
(few epochs): 15 nodes placed by k-means++ do not make G diagonal. The one-run prediction
:func:`predicted_error_ratio` uses the same matrix with the run's own feedback phasors.

The learner's safeguard
-----------------------
``RunToRunLearner._learn`` compares the loss after the n steps with the loss before and
halves η (up to 6 tries, then keeps θ) when it rose. :func:`effective_learning_gain` and
:func:`learning_gains` emulate this on the linearised loss ``‖(I − M)^n ε‖²`` against
``‖ε‖²`` (``safeguard=True``). Consequence, measured on the built-in stage: a too-large η
with many epochs does *not* make the run-to-run iteration diverge; η is halved until the
inner iteration is stable (``L ≈ 1``), or, if 6 halvings do not suffice, nothing is learned
(``L = 0``, the error stalls). Only an overshoot that lowers the run's loss passes the check:
``1 < L < 2`` on the directions that dominate the residual (diverging where the loop's phase
makes ``|1 − L T| > 1``), or ``L > 2`` on directions that carry little of it; those grow
from run to run until they dominate the loss and η is halved.

Approximations: the network output is linear in θ over one learning session (exact for the
weights, first order for centres and widths) and its Jacobian is that of the start network
(it drifts as learning goes on); the width projection and the regulariser λ ⊙ θ (1e-6 by
default) are neglected; the plant is its small-signal linear model (hysteresis by its mean
slope, rate dependence dropped); nothing saturates; harmonics beyond the ones analysed are
dropped. Only ``mode='per-run'`` with reference features is modelled.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import control
import numpy as np

from piezo_opt.io import json_ready
from piezo_opt.learning.law import auto_rates
from piezo_opt.rbf.core import (
    N_FEATURES,
    network_jacobian,
    per_group,
)
from piezo_opt.rbf.network import RBFNetwork
from piezo_opt.validation import finite_array, finite_positive, positive_int

__all__ = [
    "MAX_HALVINGS",
    "VERDICTS",
    "ConvergenceCheck",
    "LearningGains",
    "compare_contraction",
    "convergence_check",
    "effective_learning_gain",
    "error_harmonics",
    "harmonic_freqs",
    "learning_gains",
    "learning_samples",
    "measured_contraction",
    "measured_verdict",
    "predict_and_measure",
    "predicted_error_ratio",
    "warm_start",
]


#: Verdicts: some factor < 1 and none > 1; some factor > 1; every factor ≈ 1 (within tol).
VERDICTS = ("contracts", "diverges", "stalls")


#: Tries of the learner's loss check (η, η/2, …, η/32; then θ is kept), as ``_learn``.
MAX_HALVINGS = 6


#: Defaults of :class:`~piezo_opt.learning.learner.RunToRunLearner` used without a learner.
_LEARNER_DEFAULTS = {
    "eta": "auto",
    "epochs": 300,
    "step_fraction": 0.5,
    "samples_per_run": 2000,
    "skip_periods": 1,
    "mode": "per-run",
    "features": "reference",
}


# -- input checks -------------------------------------------------------------------------
def _eta_setting(eta: Any) -> str | np.ndarray:
    """``'auto'`` or three finite rates ≥ 0 (one value is used for every group)."""
    if isinstance(eta, str):
        if eta != "auto":
            raise ValueError(f"eta must be 'auto' or rates >= 0, got {eta!r}")
        return eta
    try:
        rates = np.broadcast_to(np.asarray(eta, dtype=float), (3,)).copy()
    except (TypeError, ValueError):
        raise ValueError(
            f"eta must be 'auto', one rate or three rates (C, b, w), got {eta!r}"
        ) from None
    if not np.all(np.isfinite(rates)):
        raise ValueError(f"eta must be finite, got {eta!r}")
    if np.any(rates < 0):
        raise ValueError(f"eta must be >= 0 (a learning rate), got {eta!r}")
    return rates


class _Session:
    """One linearised learning session: ``G = I − (I − J H Jᵀ/N)^n`` in eigen form."""

    def __init__(self, jac: np.ndarray, rates: np.ndarray, epochs: int) -> None:
        h = per_group(rates, jac.shape[1] // 6)
        a = jac * np.sqrt(h) / math.sqrt(jac.shape[0])
        q, s, _ = np.linalg.svd(a, full_matrices=False)
        self.q = q
        self.mu = s * s
        with np.errstate(over="ignore", invalid="ignore"):
            self.decay = np.power(1.0 - self.mu, epochs)
        self.fitted = 1.0 - self.decay

    @property
    def mu_max(self) -> float:
        """Largest eigenvalue of ``M = J H Jᵀ / N`` (> 2: the inner iteration diverges)."""
        return float(self.mu.max()) if self.mu.size else 0.0

    def gain(self, d: np.ndarray) -> float:
        """Rayleigh quotient ``Re(dᴴ G d) / dᴴ d`` (real, complex d allowed)."""
        c2 = np.abs(self.q.T @ d) ** 2
        with np.errstate(over="ignore", invalid="ignore"):
            num = float(np.sum(np.where(c2 > 0, self.fitted * c2, 0.0)))
        return num / float(np.real(np.vdot(d, d)))

    def loss_ratio(self, r: np.ndarray) -> float:
        """Linearised loss after / before the session for residual r (inf on overflow)."""
        c = self.q.T @ r
        total = float(r @ r)
        outside = max(total - float(c @ c), 0.0)
        with np.errstate(over="ignore", invalid="ignore"):
            after = float(np.sum((self.decay * c) ** 2)) + outside
        return after / total if math.isfinite(after) else math.inf


@dataclass(frozen=True)
class _Fit:
    """Result of the emulated safeguard: the session used and its rates."""

    session: _Session | None
    rates: np.ndarray
    halvings: int
    accepted: bool


def _fit_session(
    jac: np.ndarray,
    eta: str | np.ndarray,
    epochs: int,
    step_fraction: float,
    residual: np.ndarray | None,
    safeguard: bool,
) -> _Fit:
    """Rates (given or 'auto'), halved as the learner's loss check would."""
    j = jac.shape[1] // 6
    rates = auto_rates(jac, j, step_fraction) if isinstance(eta, str) else np.asarray(eta)
    if not safeguard or residual is None:
        return _Fit(_Session(jac, rates, epochs), rates, 0, True)
    for k in range(MAX_HALVINGS):
        session = _Session(jac, rates, epochs)
        if session.loss_ratio(residual) <= 1.0:
            return _Fit(session, rates, k, True)
        rates = rates / 2
    return _Fit(None, rates, MAX_HALVINGS, False)


def _scaled_features(network_or_theta: Any, X: Any) -> tuple[np.ndarray, np.ndarray]:
    """Return (θ, scaled x) from a fitted network and raw X, or from θ and scaled x."""
    X = finite_array("X", X, ndim=2).real
    if X.shape[1] != N_FEATURES:
        raise ValueError(f"X must have {N_FEATURES} columns, got shape {X.shape}")
    if isinstance(network_or_theta, RBFNetwork):
        net = network_or_theta
        return net.theta_, np.asarray(net.scaler_.transform(X), dtype=float)
    theta = finite_array("network_or_theta", network_or_theta, ndim=1).real
    return theta, X


def effective_learning_gain(
    network_or_theta: RBFNetwork | np.ndarray,
    X: np.ndarray,
    residual: np.ndarray,
    eta: str | float | Sequence[float] = "auto",
    epochs: int = 300,
    *,
    direction: np.ndarray | None = None,
    step_fraction: float = 0.5,
    safeguard: bool = True,
) -> float:
    """Effective learning gain L of one learning session on a residual direction.

    Linearises the network output in θ and returns ``L = Re(dᴴ G d)/(dᴴ d)`` with
    ``G = I − (I − J H Jᵀ/N)^epochs`` (see the module notes): the fraction of the residual
    direction d that ``epochs`` per-run steps with rates η move the output by.

    Parameters
    ----------
    network_or_theta : RBFNetwork or numpy.ndarray
        A fitted network (then ``X`` holds raw features r (µm), v (µm/s), a (µm/s²),
        jerk (µm/s³)) or its parameter vector θ (then ``X`` holds scaled features).
    X : numpy.ndarray, shape (N, 4)
        Features of the N learning samples.
    residual : numpy.ndarray, shape (N,)
        Observed residual ``U − U_n`` on the samples (V), e.g. the run's feedback u_fb.
        The loss check of the safeguard is applied to it.
    eta : 'auto', float or (float, float, float), default 'auto'
        Rates (C, b, w) on the mean gradient, or 'auto' = ``step_fraction / λ_max`` of each
        group's block of ``JᵀJ/N`` (the learner's default).
    epochs : int, default 300
        Per-run steps of the session.
    direction : numpy.ndarray, shape (N,), optional
        Direction whose gain is returned (real or complex, e.g. ``exp(j ω t)``); default
        the residual.
    step_fraction : float, default 0.5
        α of the 'auto' rates.
    safeguard : bool, default True
        Emulate the learner's loss check (halve η while the linearised loss rises; 0 if
        6 tries fail).

    Returns
    -------
    float
        L (dimensionless): ≈ 1 fitted, ≈ 0 not learned, in (1, 2) overshoot, outside
        [0, 2] the inner iteration diverged (only without the safeguard).
    """
    theta, x = _scaled_features(network_or_theta, X)
    eta_s = _eta_setting(eta)
    epochs = positive_int("epochs", epochs)
    step_fraction = finite_positive("step_fraction", step_fraction)
    r = finite_array("residual", residual, ndim=1).real
    if r.size != x.shape[0]:
        raise ValueError(f"residual has {r.size} samples, X has {x.shape[0]}")
    if not np.any(r):
        raise ValueError("residual is zero everywhere: it has no direction")
    d = r if direction is None else finite_array("direction", direction, ndim=1)
    if d.size != x.shape[0]:
        raise ValueError(f"direction has {d.size} samples, X has {x.shape[0]}")
    if not np.any(d):
        raise ValueError("direction is zero everywhere")
    jac = network_jacobian(theta, x)
    fit = _fit_session(jac, eta_s, epochs, step_fraction, r, safeguard)
    return 0.0 if fit.session is None else fit.session.gain(d)


# -- gains at the harmonics of a trajectory ------------------------------------------------
def _two_sided(freqs_hz: np.ndarray) -> np.ndarray:
    """Sorted basis ``[−f_n, …, −f_1, (0,) f_1, …, f_n]`` of the distinct frequencies (Hz)."""
    f = np.unique(np.asarray(freqs_hz, dtype=float))
    pos = f[f > 0]
    return np.concatenate([-pos[::-1], f[f == 0], pos])


def _at_basis(basis_hz: np.ndarray, freqs_hz: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Values given at freqs ≥ 0 on a two-sided basis (complex conjugate at −f)."""
    lookup = {float(f): complex(v) for f, v in zip(freqs_hz, values, strict=True)}
    out = np.array([lookup[abs(float(f))] for f in basis_hz])
    return np.where(basis_hz < 0, out.conj(), out)


@dataclass(frozen=True)
class LearningGains:
    """Effective learning gains of one learning session at a trajectory's frequencies.

    Attributes
    ----------
    freqs_hz : numpy.ndarray
        Frequencies (Hz; 0 = DC), as requested.
    L : numpy.ndarray
        Effective gain at each frequency (dimensionless): the Rayleigh quotient of G on
        ``exp(j 2π f t)``.
    basis_hz : numpy.ndarray
        Two-sided harmonic basis ``[−f_n … −f_1, 0, f_1 … f_n]`` (Hz) of ``coupling``.
    coupling : numpy.ndarray of complex, shape (K, K)
        G in that basis: column k holds the phasors (least squares on the learning samples)
        of the learned change for a unit residual ``exp(j 2π ν_k t)``. Its diagonal is L;
        the off-diagonal terms are the leakage of one harmonic into the others.
    eta : numpy.ndarray
        Rates (C, b, w) of the session after the emulated loss check.
    halvings : int
        Times the loss check halved η (``MAX_HALVINGS``: nothing learned).
    accepted : bool
        False when every try raised the loss (θ kept, L = 0).
    epochs : int
        Per-run steps of the session.
    mu_max : float
        Largest eigenvalue of ``J H Jᵀ/N`` at the rates used (> 2: inner iteration unstable).
    n_samples : int
        Learning samples N.
    residual_source : str
        'result' (the run's own residual) or 'harmonics' (the probe directions summed).
    """

    freqs_hz: np.ndarray
    L: np.ndarray
    basis_hz: np.ndarray
    coupling: np.ndarray
    eta: np.ndarray
    halvings: int
    accepted: bool
    epochs: int
    mu_max: float
    n_samples: int
    residual_source: str

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON; non-finite numbers become None)."""
        return {
            "freqs_hz": _json_list(self.freqs_hz),
            "L": _json_list(self.L),
            "eta": _json_list(self.eta),
            "halvings": int(self.halvings),
            "accepted": bool(self.accepted),
            "epochs": int(self.epochs),
            "mu_max": json_ready(float(self.mu_max)),
            "n_samples": int(self.n_samples),
            "residual_source": self.residual_source,
        }


def _learner_settings(learner: Any, overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Return the settings of a RunToRunLearner (or the defaults), with overrides."""
    settings = dict(_LEARNER_DEFAULTS)
    if learner is not None:
        for key in settings:
            if not hasattr(learner, key):
                raise TypeError(f"learner must be a RunToRunLearner (it has no {key!r})")
            settings[key] = getattr(learner, key)
    settings.update({k: v for k, v in overrides.items() if v is not None})
    if settings["mode"] != "per-run":
        raise ValueError(
            f"only mode='per-run' is modelled, got mode={settings['mode']!r} (the per-sample "
            "law streams over the samples and is not a step on the mean gradient)"
        )
    if settings["features"] != "reference":
        raise ValueError(
            f"only features='reference' is modelled, got {settings['features']!r} (with output "
            "features the learned map is not a function of the trajectory phase)"
        )
    settings["eta"] = _eta_setting(settings["eta"])
    settings["epochs"] = positive_int("epochs", settings["epochs"])
    settings["step_fraction"] = finite_positive("step_fraction", settings["step_fraction"])
    settings["samples_per_run"] = positive_int("samples_per_run", settings["samples_per_run"])
    skip = settings["skip_periods"]
    if isinstance(skip, bool) or not isinstance(skip, (int, np.integer)) or skip < 0:
        raise ValueError(f"skip_periods must be an integer >= 0, got {skip!r}")
    return settings


def learning_samples(trajectory: Any, skip_periods: int = 1, max_samples: int = 2000) -> np.ndarray:
    """Return the indices of the samples a learner trains on (as ``Dataset.from_result``).

    Parameters
    ----------
    trajectory : Trajectory
        The tracked reference.
    skip_periods : int, default 1
        Leading periods of a periodic reference left out.
    max_samples : int, default 2000
        At most this many samples, evenly spread.

    Returns
    -------
    numpy.ndarray of int
        Sample indices into the trajectory.
    """
    t = np.asarray(trajectory.t, dtype=float)
    keep = np.ones(t.size, dtype=bool)
    if trajectory.period_s is not None and skip_periods > 0:
        keep = t >= skip_periods * trajectory.period_s - 0.5 / trajectory.fs_hz
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        raise ValueError(
            f"the trajectory has no samples after skip_periods={skip_periods} periods "
            "(make it longer)"
        )
    if idx.size > max_samples:
        idx = idx[np.linspace(0, idx.size - 1, max_samples).round().astype(int)]
    return idx


def _probe_residual(
    network: RBFNetwork,
    trajectory: Any,
    result: Any,
    idx: np.ndarray,
    X: np.ndarray,
    phi: np.ndarray,
) -> tuple[np.ndarray | None, str]:
    """Residual the emulated loss check sees (V; None if zero) and where it comes from.

    A run's ``u − U_n`` on the learning samples, or else the probe directions summed.
    """
    if result is not None:
        if np.asarray(result.u).size != trajectory.n_samples:
            raise ValueError(
                f"result has {np.asarray(result.u).size} samples, the trajectory "
                f"{trajectory.n_samples}"
            )
        residual: np.ndarray | None = np.asarray(result.u, dtype=float)[idx] - network.predict(X)
        source = "result"
    else:
        residual = phi.real.sum(axis=1)
        source = "harmonics"
    return (residual if np.any(residual) else None), source


def _session_gains(
    session: _Session | None, t: np.ndarray, f: np.ndarray, phi: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """Gains L at the frequencies ``f`` (Hz), coupling matrix on the basis ``phi``, μ_max.

    All zero when the safeguard rejected the session (``session`` None); the coupling is
    NaN when the learned directions overflowed.
    """
    n_basis = phi.shape[1]
    if session is None:
        return np.zeros(f.size), np.zeros((n_basis, n_basis), dtype=complex), 0.0
    probes = np.exp(2j * np.pi * np.outer(t, f))
    gains = np.array([session.gain(probes[:, i]) for i in range(f.size)])
    with np.errstate(over="ignore", invalid="ignore"):
        learned = session.q @ (session.fitted[:, None] * (session.q.T @ phi))
    if np.all(np.isfinite(learned)):
        coupling = np.linalg.lstsq(phi, learned, rcond=None)[0]
    else:
        coupling = np.full((n_basis, n_basis), np.nan, dtype=complex)
    return gains, coupling, session.mu_max


def learning_gains(
    network: RBFNetwork,
    trajectory: Any,
    freqs_hz: Sequence[float] | np.ndarray,
    *,
    learner: Any = None,
    eta: str | float | Sequence[float] | None = None,
    epochs: int | None = None,
    result: Any = None,
    safeguard: bool = True,
) -> LearningGains:
    """Effective learning gains of a learner's session at frequencies of a trajectory.

    The direction at frequency f is ``exp(j 2π f t)`` on the learning samples (``1`` for
    f = 0); its gain is :func:`effective_learning_gain` at the network's θ. The coupling
    matrix holds G in the two-sided harmonic basis.

    Parameters
    ----------
    network : RBFNetwork
        The network the session starts from (its Jacobian is used).
    trajectory : Trajectory
        The tracked reference (the features the network learns from).
    freqs_hz : sequence of float
        Frequencies (Hz), e.g. :func:`harmonic_freqs` of the trajectory.
    learner : RunToRunLearner, optional
        Learner settings (eta, epochs, step_fraction, samples_per_run, skip_periods);
        default the learner's defaults.
    eta, epochs : optional
        Override the learner's rates and steps.
    result : TrackingResult, optional
        A run made with ``network``: its residual ``u − U_n`` on the learning samples feeds
        the emulated loss check. Without it the check sees the probe directions summed.
    safeguard : bool, default True
        Emulate the learner's loss check.

    Returns
    -------
    LearningGains
        L at each frequency, the coupling matrix and the rates actually used.
    """
    if not isinstance(network, RBFNetwork):
        raise TypeError(f"network must be a fitted RBFNetwork, got {type(network).__name__}")
    settings = _learner_settings(learner, {"eta": eta, "epochs": epochs})
    f = _freq_array("freqs_hz", freqs_hz, trajectory.fs_hz)
    idx = learning_samples(trajectory, settings["skip_periods"], settings["samples_per_run"])
    X = trajectory.features()[idx]
    t = np.asarray(trajectory.t, dtype=float)[idx]
    theta, x = _scaled_features(network, X)
    jac = network_jacobian(theta, x)
    basis = _two_sided(f)
    phi = np.exp(2j * np.pi * np.outer(t, basis))
    if np.linalg.matrix_rank(phi) < basis.size:
        raise ValueError(
            f"the {idx.size} learning samples cannot resolve {basis.size} harmonic components: "
            "use fewer frequencies or a longer trajectory"
        )
    residual, source = _probe_residual(network, trajectory, result, idx, X, phi)
    fit = _fit_session(
        jac, settings["eta"], settings["epochs"], settings["step_fraction"], residual, safeguard
    )
    gains, coupling, mu_max = _session_gains(fit.session, t, f, phi)
    return LearningGains(
        freqs_hz=f,
        L=gains,
        basis_hz=basis,
        coupling=coupling,
        eta=np.asarray(fit.rates, dtype=float),
        halvings=fit.halvings,
        accepted=fit.accepted,
        epochs=settings["epochs"],
        mu_max=mu_max,
        n_samples=int(idx.size),
        residual_source=source,
    )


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
def _json_list(a: Any) -> list[float | None]:
    return json_ready(np.asarray(a, dtype=float).ravel())


def _json_complex(a: Any) -> dict[str, list[float | None]]:
    a = np.asarray(a, dtype=complex).ravel()
    return {"re": _json_list(a.real), "im": _json_list(a.imag)}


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
        G in that basis (see :class:`LearningGains`).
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
            "trajectory_freqs_hz": _json_list(self.trajectory_freqs_hz),
            "T_trajectory": _json_complex(self.T_trajectory),
            "SP_trajectory_um_per_v": _json_complex(self.SP_trajectory),
            "L_trajectory": _json_list(self.L_trajectory),
            "rho_trajectory": _json_list(self.rho_trajectory),
            "freqs_hz": _json_list(self.freqs_hz),
            "T": _json_complex(self.T),
            "L": _json_list(self.L),
            "rho": _json_list(self.rho),
            "details": self.details,
        }
        if self.coupling is not None and self.basis_hz is not None:
            out["basis_hz"] = _json_list(self.basis_hz)
            out["coupling"] = {
                "re": [_json_list(row) for row in self.coupling.real],
                "im": [_json_list(row) for row in self.coupling.imag],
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


def _freq_array(name: str, freqs: Any, fs_hz: float) -> np.ndarray:
    f = finite_array(name, np.atleast_1d(np.asarray(freqs, dtype=float)), ndim=1).real
    bad = np.flatnonzero((f < 0) | (f >= 0.5 * fs_hz))
    if bad.size:
        raise ValueError(f"{name} must lie in [0, fs/2 = {0.5 * fs_hz:g} Hz), got {f[bad[0]]!r} Hz")
    return f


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
    from piezo_opt.plant.stage import PiezoStage

    if isinstance(plant, PiezoStage):
        return plant.linear_model(slope_um_per_v)
    if slope_um_per_v is not None:
        raise ValueError("slope_um_per_v applies to a PiezoStage only, not to a given model")
    _check_lti("plant", plant)
    return plant


def _controller_model(controller: Any) -> Any:
    from piezo_opt.control.design import FeedbackDesign
    from piezo_opt.control.pid import DiscretePID, PIDGains, controller_tf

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
    t_basis = _at_basis(basis_hz, f_traj, T_traj)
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
    n_freq = positive_int("n_freq", n_freq)
    if n_freq < 2:
        raise ValueError(f"n_freq must be >= 2, got {n_freq}")
    f_min = finite_positive("f_min_hz", f_min_hz)
    if f_min >= 0.5 * fs:
        raise ValueError(f"f_min_hz must be below fs/2 = {0.5 * fs:g} Hz, got {f_min_hz!r}")
    tol = finite_positive("tol", tol)
    if network is not None and learning_gain is not None:
        raise ValueError("give either learning_gain or network, not both")
    if network is None and any(v is not None for v in (learner, eta, epochs, result)):
        raise ValueError("learner, eta, epochs and result need a network to compute L from")
    if trajectory is not None and not math.isclose(trajectory.fs_hz, fs, rel_tol=1e-9):
        raise ValueError(
            f"trajectory sampled at {trajectory.fs_hz:g} Hz, the loop runs at {fs:g} Hz"
        )
    if trajectory_freqs_hz is None:
        if trajectory is None:
            raise ValueError("give trajectory_freqs_hz or a trajectory")
        if trajectory.period_s is None:
            raise ValueError("the trajectory is not periodic: give trajectory_freqs_hz")
        trajectory_freqs_hz = harmonic_freqs(1.0 / trajectory.period_s, n_harmonics, fs_hz=fs)
    f_traj = _freq_array("trajectory_freqs_hz", trajectory_freqs_hz, fs)

    T_sys = control.feedback(control.series(C, P), 1)
    SP_sys = control.feedback(P, C)
    poles = np.asarray(T_sys.poles())
    radius = float(np.max(np.abs(poles))) if poles.size else 0.0
    if radius >= 1.0:
        raise ValueError(
            f"the closed loop is unstable (largest pole modulus {radius:.4g}): learning "
            "convergence is only defined around a stable feedback loop"
        )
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
            network,
            trajectory,
            f_traj,
            learner=learner,
            eta=eta,
            epochs=epochs,
            result=result,
            safeguard=safeguard,
        )
        L_traj = gains.L
        L_grid = _interp_gain(f_grid, f_traj, L_traj)
        basis, coupling = gains.basis_hz, gains.coupling
        source = "network"
        details["learning_gains"] = gains.to_dict()
    elif learning_gain is None:
        L_traj = np.ones(f_traj.size)
        L_grid = np.ones(f_grid.size)
        source = "fit to convergence (L = 1)"
    elif callable(learning_gain):
        L_traj = _gain_values(learning_gain(f_traj), f_traj.size)
        L_grid = _gain_values(learning_gain(f_grid), f_grid.size)
        source = "given"
    else:
        values = finite_array("learning_gain", np.atleast_1d(learning_gain), ndim=1).real
        if values.size == 1:
            L_traj = np.full(f_traj.size, values[0])
            L_grid = np.full(f_grid.size, values[0])
        elif values.size == f_traj.size:
            L_traj = values
            L_grid = _interp_gain(f_grid, f_traj, values)
        else:
            raise ValueError(
                f"learning_gain has {values.size} values; give one, or one per trajectory "
                f"frequency ({f_traj.size})"
            )
        source = "given"
    with np.errstate(invalid="ignore", over="ignore"):
        rho_grid = np.abs(1.0 - L_grid * T_grid)
        rho_traj = np.abs(1.0 - L_traj * T_traj)
    coupled = None
    moduli = rho_traj
    if coupling is not None and basis is not None:
        if np.all(np.isfinite(coupling)):
            moduli = np.abs(np.linalg.eigvals(_coupled_map(coupling, basis, f_traj, T_traj)))
        else:  # the inner iteration overflowed (no safeguard): divergence beyond doubt
            moduli = np.array([math.inf])
        coupled = float(np.max(moduli))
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
    f = _freq_array("freqs_hz", freqs_hz, result.trajectory.fs_hz)
    if np.unique(f).size != f.size:
        raise ValueError("freqs_hz must be distinct")
    basis = _two_sided(f)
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
    basis = check.basis_hz if check.coupling is not None else _two_sided(f)
    e_c, phi, e = _window_phasors(result, basis, result.e)
    if check.coupling is not None:
        r_c, _, _ = _window_phasors(result, basis, np.asarray(result.u) - np.asarray(result.u_ff))
        sp = _at_basis(basis, f, check.SP_trajectory)
        e_next = e_c - sp * (check.coupling @ r_c)
    else:
        factor = 1.0 - _at_basis(basis, f, check.L_trajectory * check.T_trajectory)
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


def compare_contraction(
    check: ConvergenceCheck, curve: Any, *, result: Any = None, tol: float | None = None
) -> dict[str, Any]:
    """Predicted against measured run-to-run contraction, as plain data.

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
    dict
        ``predicted_verdict``, ``contraction``, ``coupled_contraction``,
        ``predicted_rates``, ``measured_e_rms_um``, ``measured_ratios``,
        ``ratios_at_predicted_rates``, ``measured_verdict``, ``agree`` and, with
        ``result``, ``predicted_first_ratio``.
    """
    ratios = measured_contraction(curve)
    rates = check.details.get("learning_gains", {}).get("eta")
    n_same = _steps_at_rates(curve, rates, ratios.size)
    judged = ratios[:n_same] if n_same else ratios
    verdict = measured_verdict(judged, check.tol if tol is None else tol)
    out: dict[str, Any] = {
        "predicted_verdict": check.verdict,
        "contraction": json_ready(float(check.contraction)),
        "coupled_contraction": (
            None
            if check.coupled_contraction is None
            else json_ready(float(check.coupled_contraction))
        ),
        "predicted_rates": rates,
        "measured_e_rms_um": _json_list(curve.e_rms_um),
        "measured_ratios": _json_list(ratios),
        "ratios_at_predicted_rates": int(n_same),
        "measured_verdict": verdict,
        "agree": verdict == check.verdict,
    }
    if result is not None:
        out["predicted_first_ratio"] = json_ready(float(predicted_error_ratio(check, result)))
    return out


# -- prediction and measurement on a plant ------------------------------------------------------
def warm_start(
    plant: Any, trajectory: Any, feedback: Any, *, seed: int = 0, epochs: int = 300
) -> tuple[RBFNetwork, Any]:
    """Network after the learner's first run, and the run made with it.

    Run 1 of a session from feedback only initialises the network by least squares on the
    run's control (``L ≈ 1`` whatever η is) and applies one learning session; later
    sessions are the gradient steps this module models. Starting a learner from this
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
    from piezo_opt.closed_loop import simulate
    from piezo_opt.learning.learner import RunToRunLearner

    first = RunToRunLearner(n_runs=1, epochs=epochs, seed=seed)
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
) -> tuple[ConvergenceCheck, Any, dict[str, Any]]:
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
    comparison : dict
        :func:`compare_contraction` of the two, with the predicted first ratio.
    """
    from piezo_opt.closed_loop import simulate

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
