"""Hammerstein model (static MPI hysteresis + linear dynamics), its inverse and identification.

Model, with the data convention of :func:`piezo_opt.closed_loop.simulate` (y[k] is the
position before u[k] acts, so a static map pairs u[k] with y[k + delay_samples])::

    x_s[k]              = MPI(u)[k]                                     static part (µm)
    y[k + delay_samples] = G[x_s][k],   G(s) = e^{−sT} ω_n² / (s² + 2ζ ω_n s + ω_n²)

The linear part has unit DC gain (the static MPI sets the gain) and a dead time T that may
be negative (a lead: with the closed-loop convention the sample-and-hold makes the
"position after the sample" lead its held input by about half a sample).

Identification (:func:`identify_linear_dynamics`): the static part is identified first
(:func:`piezo_opt.baselines.mpi_fit.identify_mpi`, slow large-signal data); then x_s is computed
from a small-signal broadband record (periodic multisine or chirp), the frequency response
``Y/X_s`` is estimated by :func:`piezo_opt.control.frf.record_response` (per-period DFT
with drift removed at the excited lines, or Welch H1 with a coherence test for a record
without a period) and the second-order model with dead time is fitted to it by
nonlinear least squares on log-magnitude and phase. A gain factor K is fitted alongside as
a nuisance (mismatch of the small-signal slope of the static model and the high-frequency
creep gain) and reported, but not used: the static part defines the gain.

Inverse (:meth:`HammersteinModel.inverse`): the exact derivative form of the
inverse of the linear part, using the trajectory's analytic derivatives,
``G⁻¹(s) = e^{sτ} (1 + 2ζ s/ω_n + s²/ω_n²)`` with ``τ = T + delay_samples/fs``, expanded to
third order::

    x_des = r + c_1 v + c_2 a + c_3 jerk
    c_1 = τ + 2ζ/ω_n,  c_2 = τ²/2 + 2ζτ/ω_n + 1/ω_n²,  c_3 = τ³/6 + ζτ²/ω_n + τ/ω_n²

(the neglected fourth-order term is ``(ωτ)⁴/24`` relative, below 1e-6 at 100 Hz), followed by
the analytic inverse hysteresis. The feedforward controller
(:class:`piezo_opt.baselines.feedforward.HammersteinFeedforward`) clips it to ``[0, 10]`` V.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import signal
from scipy.optimize import least_squares

from piezo_opt.baselines.mpi import MPIModel
from piezo_opt.baselines.mpi_fit import MPIFit, identify_mpi
from piezo_opt.control.frf import record_response
from piezo_opt.signals.trajectories import Trajectory

__all__ = [
    "HammersteinFit",
    "HammersteinModel",
    "LinearDynamics",
    "LinearFit",
    "identify_hammerstein",
    "identify_linear_dynamics",
]


@dataclass(frozen=True)
class LinearDynamics:
    """Unit-DC-gain second-order mode with dead time, ``e^{−sT} ω²/(s² + 2ζωs + ω²)``.

    Parameters
    ----------
    freq_hz : float
        Natural frequency ω/2π (Hz), > 0.
    damping : float
        Damping ratio ζ (dimensionless), > 0.
    delay_s : float
        Dead time T (s); negative values are a lead.

    """

    freq_hz: float
    damping: float
    delay_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("freq_hz", "damping", "delay_s"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise ValueError(f"LinearDynamics.{name} must be finite, got {value}")
            object.__setattr__(self, name, value)
        if self.freq_hz <= 0:
            raise ValueError(f"LinearDynamics.freq_hz must be > 0 Hz, got {self.freq_hz}")
        if self.damping <= 0:
            raise ValueError(f"LinearDynamics.damping must be > 0, got {self.damping}")

    @property
    def omega(self) -> float:
        """Natural frequency (rad/s)."""
        return 2.0 * math.pi * self.freq_hz

    def frequency_response(self, f_hz: Any) -> np.ndarray:
        """Complex response at frequencies ``f_hz`` (Hz), dimensionless."""
        s = 2j * np.pi * np.asarray(f_hz, dtype=float)
        w = self.omega
        return np.exp(-s * self.delay_s) * w**2 / (s**2 + 2 * self.damping * w * s + w**2)

    def inverse_coefficients(self, extra_delay_s: float = 0.0) -> tuple[float, float, float]:
        """Coefficients (c_1 s, c_2 s², c_3 s³) of the inverse in derivative form.

        Parameters
        ----------
        extra_delay_s : float, default 0.0
            Additional preview (s) added to the dead time (the data's sample shift).

        Returns
        -------
        tuple of float
            ``(c_1, c_2, c_3)`` in s, s², s³ (see the module notes).

        """
        tau = self.delay_s + float(extra_delay_s)
        w, z = self.omega, self.damping
        c1 = tau + 2 * z / w
        c2 = tau**2 / 2 + 2 * z * tau / w + 1 / w**2
        c3 = tau**3 / 6 + z * tau**2 / w + tau / w**2
        return c1, c2, c3

    def inverse(self, trajectory: Trajectory, extra_delay_s: float = 0.0) -> np.ndarray:
        """Input of the linear part that makes its output follow the trajectory (µm).

        Parameters
        ----------
        trajectory : Trajectory
            Reference with analytic derivatives (µm, µm/s, µm/s², µm/s³).
        extra_delay_s : float, default 0.0
            Additional preview (s).

        Returns
        -------
        numpy.ndarray
            ``x_des = r + c_1 v + c_2 a + c_3 jerk`` (µm).

        """
        c1, c2, c3 = self.inverse_coefficients(extra_delay_s)
        return trajectory.r + c1 * trajectory.v + c2 * trajectory.a + c3 * trajectory.jerk

    def simulate(self, x: Any, fs_hz: float) -> np.ndarray:
        """Response to a sampled input (same unit as x), zero initial state at ``x[0]``.

        The mode is discretised with Tustin prewarped at ω_n; the dead time is an integer
        sample delay plus linear interpolation for the fraction (a lead below one sample
        is extrapolated linearly).

        Parameters
        ----------
        x : array_like
            Input samples.
        fs_hz : float
            Sample rate (Hz).

        Returns
        -------
        numpy.ndarray
            Output samples, same length.

        """
        x = np.asarray(x, dtype=float)
        ts = 1.0 / float(fs_hz)
        w = self.omega
        if w * ts / 2 < math.pi / 2 * 0.999:
            wp = 2.0 / ts * math.tan(w * ts / 2)
        else:
            wp = w
        # prewarped continuous mode with ω_n replaced so that Tustin is exact at ω_n
        num = [wp**2]
        den = [1.0, 2 * self.damping * wp, wp**2]
        b, a, _ = signal.cont2discrete((num, den), ts, method="bilinear")
        b = np.ravel(b)
        x0 = x[0]
        zi = signal.lfilter_zi(b, a) * 0.0
        yl, _ = signal.lfilter(b, a, x - x0, zi=zi)
        yl = yl + x0
        shift = self.delay_s * fs_hz
        n = math.floor(shift)
        frac = shift - n
        idx = np.arange(x.size) - n
        y0 = _take(yl, idx)
        y1 = _take(yl, idx - 1)
        return (1 - frac) * y0 + frac * y1

    def to_dict(self) -> dict[str, Any]:
        """Return the parameters as plain data (Hz, s)."""
        return {"freq_hz": self.freq_hz, "damping": self.damping, "delay_s": self.delay_s}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LinearDynamics:
        """Build from :meth:`to_dict` output."""
        missing = [k for k in ("freq_hz", "damping", "delay_s") if k not in data]
        if missing:
            raise ValueError(f"linear dynamics is missing {', '.join(missing)}")
        return cls(float(data["freq_hz"]), float(data["damping"]), float(data["delay_s"]))


def _take(y: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``y[idx]`` with edge values held outside the range."""
    return y[np.clip(idx, 0, y.size - 1)]


@dataclass(frozen=True)
class HammersteinModel:
    """Static MPI hysteresis followed by linear dynamics.

    Parameters
    ----------
    mpi : MPIModel
        Static part, V → µm.
    linear : LinearDynamics
        Linear part (unit DC gain).
    delay_samples : int, default 1
        Sample shift of the data convention: y[k + delay_samples] = G[x_s][k].

    """

    mpi: MPIModel
    linear: LinearDynamics
    delay_samples: int = 1

    def __post_init__(self) -> None:
        if not isinstance(self.mpi, MPIModel):
            raise TypeError(f"mpi must be an MPIModel, got {type(self.mpi).__name__}")
        if not isinstance(self.linear, LinearDynamics):
            raise TypeError(f"linear must be LinearDynamics, got {type(self.linear).__name__}")
        object.__setattr__(self, "delay_samples", int(self.delay_samples))
        if self.delay_samples < 0:
            raise ValueError(f"delay_samples must be >= 0, got {self.delay_samples}")

    def predict(self, u_v: Any, fs_hz: float) -> np.ndarray:
        """Predicted measured positions for an applied input (µm).

        The play state starts relaxed (a descent to 0 V) and the linear part at rest.

        Parameters
        ----------
        u_v : array_like
            Applied input (V).
        fs_hz : float
            Sample rate (Hz).

        Returns
        -------
        numpy.ndarray
            y[k] (µm), with the convention's sample shift.

        """
        u = np.asarray(u_v, dtype=float)
        xs = self.mpi.forward(u)
        y = self.linear.simulate(xs, fs_hz)
        d = self.delay_samples
        if d == 0:
            return y
        return np.concatenate([np.full(d, y[0]), y[:-d]])[: u.size]

    def inverse(self, trajectory: Trajectory) -> np.ndarray:
        """Unclipped input (V) that makes the model follow the trajectory."""
        x_des = self.linear.inverse(trajectory, self.delay_samples / trajectory.fs_hz)
        return self.mpi.inverse(x_des)

    def to_dict(self) -> dict[str, Any]:
        """Return the model as plain JSON-ready data."""
        return {
            "type": "hammerstein",
            "mpi": self.mpi.to_dict(),
            "linear": self.linear.to_dict(),
            "delay_samples": self.delay_samples,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> HammersteinModel:
        """Build from :meth:`to_dict` output, checking the keys."""
        if not isinstance(data, dict) or data.get("type", "hammerstein") != "hammerstein":
            raise ValueError("not a Hammerstein model")
        missing = [k for k in ("mpi", "linear", "delay_samples") if k not in data]
        if missing:
            raise ValueError(f"Hammerstein model is missing {', '.join(missing)}")
        return cls(
            MPIModel.from_dict(data["mpi"]),
            LinearDynamics.from_dict(data["linear"]),
            int(data["delay_samples"]),
        )


# ------------------------------------------------------------------------------------------
# identification
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class LinearFit:
    """Result of :func:`identify_linear_dynamics`.

    Attributes
    ----------
    linear : LinearDynamics
        Fitted linear part.
    frf_gain : float
        Nuisance gain K of the measured response relative to the static model
        (dimensionless; reported, not used).
    f_hz, frf : numpy.ndarray
        Measured response ``Y/X_s`` at the fitted frequencies (Hz; complex).
    frf_rms_error : float
        RMS of the complex log error ``log(G_model K / G_meas)`` (≈ relative error).

    """

    linear: LinearDynamics
    frf_gain: float
    f_hz: np.ndarray
    frf: np.ndarray
    frf_rms_error: float

    def report(self) -> dict[str, Any]:
        """Plain-data report."""
        return {
            "linear": self.linear.to_dict(),
            "frf_gain": self.frf_gain,
            "frf_rms_log_error": self.frf_rms_error,
            "n_frequencies": int(self.f_hz.size),
            "f_range_hz": [float(self.f_hz.min()), float(self.f_hz.max())],
        }


def _fit_second_order(f: np.ndarray, g: np.ndarray, fs_hz: float) -> tuple[np.ndarray, float]:
    """Fit ``K e^{−sT} ω²/(s² + 2ζωs + ω²)`` to FRF points; θ = (log f_n, log ζ, T fs, log K)."""
    mag = np.abs(g)
    n_low = max(1, f.size // 5)
    k0 = float(np.median(mag[:n_low]))
    i_pk = int(np.argmax(mag))
    if mag[i_pk] > 1.5 * k0:
        fn0s = [float(f[i_pk])]
        zeta0 = [max(1e-3, min(0.5, 0.5 * k0 / mag[i_pk])), 0.1]
        below = f < 0.5 * f[i_pk]
    else:
        fn0s = [2.0 * float(f.max()), 5.0 * float(f.max())]
        zeta0 = [0.05, 0.3, 0.7]
        below = np.ones(f.size, dtype=bool)
    fn0s = [min(v, 0.49 * fs_hz) for v in fn0s]
    if below.sum() < 2:
        below = np.ones(f.size, dtype=bool)
    # dead time (in samples) from a grid search on the phase well below the resonance
    grid = np.arange(-4.0, 40.0, 0.05)
    ph = np.angle(g[below])
    w_b = 2 * np.pi * f[below] / fs_hz
    cost = [np.sum(np.angle(np.exp(1j * (ph + w_b * tg))) ** 2) for tg in grid]
    t0 = float(grid[int(np.argmin(cost))])

    def resid(th: np.ndarray) -> np.ndarray:
        lin = LinearDynamics(math.exp(th[0]), math.exp(th[1]), th[2] / fs_hz)
        ratio = math.exp(th[3]) * lin.frequency_response(f) / g
        lr = np.log(ratio)
        return np.concatenate([lr.real, np.angle(ratio)])

    lo = [math.log(max(f.min(), 1e-3) * 0.5), math.log(1e-4), -5.0, math.log(1e-3)]
    hi = [math.log(0.499 * fs_hz), math.log(5.0), 50.0, math.log(1e3)]
    best = None
    for fn0 in fn0s:
        for z0 in zeta0:
            th0 = np.array([math.log(fn0), math.log(z0), t0, math.log(max(k0, 1e-3))])
            th0 = np.clip(th0, np.array(lo) + 1e-9, np.array(hi) - 1e-9)
            sol = least_squares(resid, th0, bounds=(lo, hi), x_scale="jac")
            if best is None or sol.cost < best.cost:
                best = sol
    assert best is not None
    r = resid(best.x)
    return best.x, float(np.sqrt(np.mean(r**2)))


def identify_linear_dynamics(
    u_v: Any,
    y_um: Any,
    fs_hz: float,
    mpi: MPIModel,
    *,
    delay_samples: int = 1,
    skip_samples: int = 0,
    period_samples: int | None = None,
    f_range_hz: tuple[float, float] | None = None,
    min_coherence: float = 0.9,
) -> LinearFit:
    """Identify the linear part of a Hammerstein model behind a known static MPI.

    Parameters
    ----------
    u_v, y_um : array_like
        Applied input (V) and measured position (µm) of a broadband record.
    fs_hz : float
        Sample rate (Hz).
    mpi : MPIModel
        Identified static part.
    delay_samples : int, default 1
        Data convention: y[k + delay_samples] pairs with u[k].
    skip_samples : int, default 0
        Leading samples (of u) left out of the frequency-response estimate (transients).
    period_samples : int, optional
        Period of a periodic excitation (see :func:`piezo_opt.control.frf.record_response`).
    f_range_hz : tuple of float, optional
        Frequency band of the fit (Hz).
    min_coherence : float, default 0.9
        Coherence threshold for a non-periodic record.

    Returns
    -------
    LinearFit
        Fitted linear part, the nuisance gain and the measured response.

    Raises
    ------
    ValueError
        If fewer than three frequencies are usable (too little dynamic content).

    """
    u = np.asarray(u_v, dtype=float)
    y = np.asarray(y_um, dtype=float)
    if u.shape != y.shape or u.ndim != 1:
        raise ValueError(f"u and y must be 1-D of equal length, got {u.shape} and {y.shape}")
    d = int(delay_samples)
    xs = mpi.forward(u)
    x_fit = xs[: xs.size - d][skip_samples:]
    y_fit = y[d:][skip_samples:]
    f, g = record_response(
        x_fit,
        y_fit,
        fs_hz,
        period_samples=period_samples,
        min_coherence=min_coherence,
        f_range_hz=f_range_hz,
    )
    if f.size < 3:
        raise ValueError(
            f"only {f.size} usable frequencies in the record: too little dynamic content for "
            "the linear part; record a chirp or multisine (small amplitude, up to above the "
            "first resonance)"
        )
    th, err = _fit_second_order(f, g, fs_hz)
    lin = LinearDynamics(math.exp(th[0]), math.exp(th[1]), th[2] / fs_hz)
    return LinearFit(linear=lin, frf_gain=math.exp(th[3]), f_hz=f, frf=g, frf_rms_error=err)


@dataclass(frozen=True, eq=False)
class HammersteinFit:
    """Result of :func:`identify_hammerstein`.

    Attributes
    ----------
    model : HammersteinModel
        The identified model.
    static : MPIFit
        Identification of the static part.
    dynamic : LinearFit
        Identification of the linear part.
    fit_rmse_um : float
        RMS prediction error of the whole model on the dynamic record (µm), after the
        skipped samples.

    """

    model: HammersteinModel
    static: MPIFit
    dynamic: LinearFit
    fit_rmse_um: float

    def report(self) -> dict[str, Any]:
        """Plain-data report."""
        return {
            "model": self.model.to_dict(),
            "fit_rmse_um": self.fit_rmse_um,
            "static": self.static.report(),
            "dynamic": self.dynamic.report(),
        }


def identify_hammerstein(
    u_static_v: Any,
    y_static_um: Any,
    fs_hz: float,
    *,
    u_dynamic_v: Any = None,
    y_dynamic_um: Any = None,
    delay_samples: int = 1,
    skip_samples: int = 0,
    period_samples: int | None = None,
    f_range_hz: tuple[float, float] | None = None,
    mpi_fit: MPIFit | None = None,
    **mpi_options: Any,
) -> HammersteinFit:
    """Identify a Hammerstein model: static MPI first, then the linear dynamics.

    Parameters
    ----------
    u_static_v, y_static_um : array_like
        Slow large-signal record for the static part (V, µm).
    fs_hz : float
        Sample rate (Hz).
    u_dynamic_v, y_dynamic_um : array_like, optional
        Broadband record for the linear part. Default: the static record itself; the
        static part is then identified twice, the second time with its fit equation
        low-passed at a fifth of the identified mode frequency (``lowpass_hz`` of
        :func:`~piezo_opt.baselines.mpi_fit.identify_mpi`), so that the resonance excited by
        the broadband content does not bias it.
    delay_samples : int, default 1
        Data convention (see :func:`~piezo_opt.baselines.mpi_fit.identify_mpi`).
    skip_samples : int, default 0
        Leading samples of the dynamic record left out (transients).
    period_samples : int, optional
        Period of a periodic dynamic excitation.
    f_range_hz : tuple of float, optional
        Frequency band of the linear fit (Hz).
    mpi_fit : MPIFit, optional
        An already identified static part (skips its identification).
    **mpi_options
        Passed to :func:`~piezo_opt.baselines.mpi_fit.identify_mpi` (``n_play``, ``n_dz``, …).

    Returns
    -------
    HammersteinFit
        Model, both identification results and the prediction RMSE (µm).

    """
    single = u_dynamic_v is None
    if single:
        u_dynamic_v, y_dynamic_um = u_static_v, y_static_um

    def linear_for(fit: MPIFit) -> LinearFit:
        return identify_linear_dynamics(
            u_dynamic_v,
            y_dynamic_um,
            fs_hz,
            fit.model,
            delay_samples=delay_samples,
            skip_samples=skip_samples,
            period_samples=period_samples,
            f_range_hz=f_range_hz,
        )

    if mpi_fit is None:
        mpi_fit = identify_mpi(u_static_v, y_static_um, delay_samples=delay_samples, **mpi_options)
        lin_fit = linear_for(mpi_fit)
        if single and "lowpass_hz" not in mpi_options:
            # one record for both parts: refit the static part on the fit equation
            # low-passed well below the identified mode, then the linear part again
            f_c = min(lin_fit.linear.freq_hz / 5.0, 0.2 * fs_hz)
            mpi_fit = identify_mpi(
                u_static_v,
                y_static_um,
                delay_samples=delay_samples,
                lowpass_hz=f_c,
                fs_hz=fs_hz,
                **mpi_options,
            )
            lin_fit = linear_for(mpi_fit)
    else:
        lin_fit = linear_for(mpi_fit)
    model = HammersteinModel(mpi_fit.model, lin_fit.linear, delay_samples)
    y_dyn = np.asarray(y_dynamic_um, dtype=float)
    pred = model.predict(u_dynamic_v, fs_hz)
    first = skip_samples + delay_samples
    rmse = float(np.sqrt(np.mean((pred[first:] - y_dyn[first:]) ** 2)))
    return HammersteinFit(model=model, static=mpi_fit, dynamic=lin_fit, fit_rmse_um=rmse)
