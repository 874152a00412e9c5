"""Every number of the piezo stage model (:class:`StageParams`) and its vector layout.

:meth:`StageParams.vector` is the numeric parameter vector of the symbolic model of
:mod:`piezo_opt.plant.stage`; :func:`param_layout` names its pieces and
:func:`unpack_params` splits the symbolic vector into them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import casadi as ca
import numpy as np

from piezo_opt.plant.dynamics import first_order_pole, mode_zoh
from piezo_opt.plant.hysteresis import deadzone_superposition

__all__ = ["StageParams", "param_layout", "unpack_params"]


def _tuple(values: object) -> tuple[float, ...]:
    return tuple(float(v) for v in np.atleast_1d(np.asarray(values, dtype=float)))


@dataclass(frozen=True)
class StageParams:
    """Every number of the piezo stage model, validated on construction.

    Parameters
    ----------
    fs_hz : float
        Sample rate of the discrete model (Hz).
    u_min_v, u_max_v : float
        Control voltage limits (V); u is saturated to this range.
    amplifier_gain : float
        Voltage gain of the drive amplifier (0–10 V in gives 0–150 V out).
    amplifier_bandwidth_hz : float
        Corner frequency of the amplifier's first-order lag (Hz).
    flexure_ratio : float
        Displacement amplification of the flexure mechanism.
    stack_gain_um : float
        Stack displacement per unit MPI output Γ (µm/V, in control volts).
    play_thresholds_v : tuple of float
        Play-operator thresholds r_i in control volts, ``r_0 = 0`` and increasing.
    play_weights : tuple of float
        Play-operator weights w_i (dimensionless); ``w_0 > 0``, all ``≥ 0``.
    deadzone_thresholds_v : tuple of float
        One-sided dead-zone thresholds d_j (V), increasing, ``d_0 = 0``.
    deadzone_weights : tuple of float
        Dead-zone weights ws_j (dimensionless), ``ws_0 > 0``, all ``≥ 0``.
    rate_gain : float
        Maximum relative widening of the thresholds at high input rate (dimensionless).
    rate_scale_v_per_s : float
        Input rate (V/s) at which the widening reaches ``tanh(1)`` of its maximum.
    rate_filter_hz : float
        Corner of the low-pass on the input rate (Hz).
    creep_gamma : float
        Creep per time decade, per lag of the chain (dimensionless, ≈ 0.01–0.02).
    creep_time_constants_s : tuple of float
        Time constants of the creep chain (s).
    mode_freq_hz : float
        Natural frequency of the structural mode (Hz).
    mode_damping : float
        Damping ratio of the structural mode.
    sensor_gain_um_per_v : float
        Capacitive sensor sensitivity (µm/V).
    sensor_noise_um : float
        Standard deviation of the sensor's white noise (µm).

    """

    fs_hz: float = 20_000.0
    u_min_v: float = 0.0
    u_max_v: float = 10.0
    amplifier_gain: float = 15.0
    amplifier_bandwidth_hz: float = 5_000.0
    flexure_ratio: float = 6.1
    stack_gain_um: float = 1.77
    play_thresholds_v: tuple[float, ...] = field(
        default=(0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5)
    )
    play_weights: tuple[float, ...] = field(
        default=(0.60, 0.0989, 0.0770, 0.0600, 0.0467, 0.0364, 0.0283, 0.0221, 0.0172, 0.0134)
    )
    deadzone_thresholds_v: tuple[float, ...] = field(default=(0.0, 2.5, 5.0, 7.5))
    deadzone_weights: tuple[float, ...] = field(default=(1.0, 0.05, 0.05, 0.05))
    rate_gain: float = 0.3
    rate_scale_v_per_s: float = 2.0 * math.pi * 100.0 * 5.0
    rate_filter_hz: float = 1_000.0
    creep_gamma: float = 0.015
    creep_time_constants_s: tuple[float, ...] = field(default=(0.1, 1.0, 10.0, 100.0))
    mode_freq_hz: float = 2_100.0
    mode_damping: float = 0.02
    sensor_gain_um_per_v: float = 20.0
    sensor_noise_um: float = 0.0025

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, tuple) or isinstance(f.default, tuple):
                value = _tuple(value)
                object.__setattr__(self, f.name, value)
                arr = np.asarray(value)
            else:
                try:
                    object.__setattr__(self, f.name, float(value))
                except (TypeError, ValueError):
                    raise ValueError(
                        f"StageParams.{f.name} must be a number, got {value!r}"
                    ) from None
                arr = np.asarray([getattr(self, f.name)])
            if arr.size == 0 or not np.all(np.isfinite(arr)):
                raise ValueError(f"StageParams.{f.name} must be finite and non-empty, got {value}")
        self._check()

    def _fail(self, name: str, why: str) -> None:
        raise ValueError(f"StageParams.{name} = {getattr(self, name)}: {why}")

    def _check(self) -> None:
        nyq = self.fs_hz / 2.0
        for name in (
            "fs_hz",
            "amplifier_gain",
            "flexure_ratio",
            "stack_gain_um",
            "rate_scale_v_per_s",
            "mode_damping",
            "sensor_gain_um_per_v",
        ):
            if getattr(self, name) <= 0:
                self._fail(name, "must be > 0")
        for name in ("amplifier_bandwidth_hz", "rate_filter_hz", "mode_freq_hz"):
            if not 0 < getattr(self, name) < nyq:
                self._fail(name, f"must be in (0, fs/2 = {nyq:g} Hz)")
        for name in ("rate_gain", "creep_gamma", "sensor_noise_um"):
            if getattr(self, name) < 0:
                self._fail(name, "must be >= 0")
        if self.u_max_v <= self.u_min_v:
            self._fail("u_max_v", f"must exceed u_min_v = {self.u_min_v} V")
        r = np.asarray(self.play_thresholds_v)
        if r[0] != 0.0 or np.any(np.diff(r) <= 0):
            self._fail("play_thresholds_v", "must start at 0 V and increase strictly")
        w = np.asarray(self.play_weights)
        if w.shape != r.shape:
            self._fail("play_weights", f"needs {r.size} values, one per play threshold")
        if w[0] <= 0 or np.any(w < 0):
            self._fail("play_weights", "the first weight must be > 0 and all >= 0")
        d = np.asarray(self.deadzone_thresholds_v)
        if d[0] != 0.0 or np.any(np.diff(d) <= 0):
            self._fail("deadzone_thresholds_v", "must start at 0 V and increase strictly")
        ws = np.asarray(self.deadzone_weights)
        if ws.shape != d.shape:
            self._fail("deadzone_weights", f"needs {d.size} values, one per dead zone")
        if ws[0] <= 0 or np.any(ws < 0):
            self._fail("deadzone_weights", "the first weight must be > 0 and all >= 0")
        if np.any(np.asarray(self.creep_time_constants_s) <= 0):
            self._fail("creep_time_constants_s", "must all be > 0 s")

    @property
    def output_gain_um(self) -> float:
        """Stage displacement per unit MPI output, flexure × stack gain (µm/V)."""
        return self.flexure_ratio * self.stack_gain_um

    @property
    def structure(self) -> tuple[int, int, int]:
        """Sizes that fix the compiled model: (play operators, dead zones, creep lags)."""
        return (
            len(self.play_thresholds_v),
            len(self.deadzone_thresholds_v),
            len(self.creep_time_constants_s),
        )

    def gamma0(self) -> float:
        """MPI output Γ in the relaxed state, all plays at ``z_i = r_i`` (V)."""
        p0 = float(np.dot(self.play_weights, self.play_thresholds_v))
        return deadzone_superposition(p0, self.deadzone_thresholds_v, self.deadzone_weights)

    def vector(self) -> np.ndarray:
        """Numeric parameter vector of the symbolic model (layout of :func:`param_layout`)."""
        a_m, b_m = mode_zoh(self.mode_freq_hz, self.mode_damping, self.fs_hz)
        tau = np.asarray(self.creep_time_constants_s)
        return np.concatenate(
            [
                [self.u_min_v, self.u_max_v, self.fs_hz],
                [first_order_pole(self.amplifier_bandwidth_hz, self.fs_hz)],
                [first_order_pole(self.rate_filter_hz, self.fs_hz)],
                [self.rate_gain, 1.0 / self.rate_scale_v_per_s],
                self.play_thresholds_v,
                self.play_weights,
                self.deadzone_thresholds_v,
                self.deadzone_weights,
                [self.output_gain_um, self.gamma0(), self.creep_gamma],
                [1.0 / (1.0 + len(self.creep_time_constants_s) * self.creep_gamma)],
                first_order_pole(1.0 / (2.0 * np.pi * tau), self.fs_hz),
                a_m.ravel(),
                b_m,
                [self.sensor_noise_um],
            ]
        )


def param_layout(structure: tuple[int, int, int]) -> list[tuple[str, int]]:
    """Names and sizes of the parameter vector, in the order of ``StageParams.vector``."""
    n_play, n_dz, n_creep = structure
    return [
        ("u_min", 1),
        ("u_max", 1),
        ("fs", 1),
        ("a_amp", 1),
        ("a_rate", 1),
        ("rate_gain", 1),
        ("inv_rate_scale", 1),
        ("r", n_play),
        ("w", n_play),
        ("d", n_dz),
        ("ws", n_dz),
        ("k_out", 1),
        ("gamma0", 1),
        ("gamma", 1),
        ("inv_creep_norm", 1),
        ("a_creep", n_creep),
        ("a_mode", 4),
        ("b_mode", 2),
        ("sigma", 1),
    ]


def unpack_params(p: ca.SX, structure: tuple[int, int, int]) -> dict[str, ca.SX]:
    """Split the symbolic parameter vector into named pieces."""
    out, i = {}, 0
    for name, n in param_layout(structure):
        out[name] = p[i : i + n]
        i += n
    return out
