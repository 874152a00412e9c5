"""Effective learning gain L of one learning session of the run-to-run learner.

The gain ``L`` by which one session of
:class:`~piezo_opt.learning.learner.RunToRunLearner` moves its feedforward towards the run's
residual, from the network's Jacobian and the learner's rates η; the convergence check
(:mod:`piezo_opt.learning.convergence`) combines it with the loop's complementary
sensitivity.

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
On a periodic trajectory G is a matrix in the two-sided harmonic basis
``exp(j 2π ν t)`` (ν = 0, ±f₀, ±2f₀, …): :class:`LearningGains` ``coupling``, whose
diagonal is L and whose off-diagonal terms are the leakage of the learned change of one
harmonic into the others.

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

The network output is taken linear in θ over one session, with the Jacobian of the start
network (see the approximations in :mod:`piezo_opt.learning.convergence`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from piezo_opt.io import json_ready
from piezo_opt.learning.law import auto_rates
from piezo_opt.models.network import RBFNetwork
from piezo_opt.rbf.core import (
    N_FEATURES,
    network_jacobian,
    per_group,
)
from piezo_opt.training.dataset import learning_samples
from piezo_opt.validation import finite_array, finite_positive, positive_int

__all__ = [
    "MAX_HALVINGS",
    "LearningGains",
    "at_basis",
    "effective_learning_gain",
    "freq_array",
    "json_list",
    "learning_gains",
    "two_sided_basis",
]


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


# -- frequencies and JSON (shared with the check) ------------------------------------------
def freq_array(name: str, freqs: Any, fs_hz: float) -> np.ndarray:
    """Return ``freqs`` (Hz) as a finite 1-D array in [0, fs_hz/2); raise naming ``name``."""
    f = finite_array(name, np.atleast_1d(np.asarray(freqs, dtype=float)), ndim=1).real
    bad = np.flatnonzero((f < 0) | (f >= 0.5 * fs_hz))
    if bad.size:
        raise ValueError(f"{name} must lie in [0, fs/2 = {0.5 * fs_hz:g} Hz), got {f[bad[0]]!r} Hz")
    return f


def json_list(a: Any) -> list[float | None]:
    """Return ``a`` flattened as a JSON-ready list of floats (non-finite entries as ``None``)."""
    return json_ready(np.asarray(a, dtype=float).ravel())


# -- gains at the harmonics of a trajectory ------------------------------------------------
def two_sided_basis(freqs_hz: np.ndarray) -> np.ndarray:
    """Sorted basis ``[−f_n, …, −f_1, (0,) f_1, …, f_n]`` of the distinct frequencies (Hz)."""
    f = np.unique(np.asarray(freqs_hz, dtype=float))
    pos = f[f > 0]
    return np.concatenate([-pos[::-1], f[f == 0], pos])


def at_basis(basis_hz: np.ndarray, freqs_hz: np.ndarray, values: np.ndarray) -> np.ndarray:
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
            "freqs_hz": json_list(self.freqs_hz),
            "L": json_list(self.L),
            "eta": json_list(self.eta),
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
        if getattr(learner, "target", "paper") != "paper":
            raise ValueError(
                f"only target='paper' (the total control u_ff + u_fb) is modelled here, got "
                f"target={learner.target!r}: the filtered target's contraction is predicted by "
                "its learning filter (design_learning_filter's report)"
            )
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
        Frequencies (Hz), e.g. :func:`~piezo_opt.learning.convergence.harmonic_freqs` of the
        trajectory.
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
    f = freq_array("freqs_hz", freqs_hz, trajectory.fs_hz)
    idx = learning_samples(trajectory, settings["skip_periods"], settings["samples_per_run"])
    X = trajectory.features()[idx]
    t = np.asarray(trajectory.t, dtype=float)[idx]
    theta, x = _scaled_features(network, X)
    jac = network_jacobian(theta, x)
    basis = two_sided_basis(f)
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
