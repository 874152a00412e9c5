"""The default flexure-amplified piezo stage, modelled symbolically in CasADi.

Signal chain for one sample (docs/design.md §4), control input u in V:

1. saturation of u to ``[u_min_v, u_max_v]`` (the number of saturated samples is reported);
2. amplifier: gain ``amplifier_gain`` with a first-order lag at ``amplifier_bandwidth_hz``;
   the hysteresis works on its output expressed in control volts (amplifier volts divided
   by the gain), called ``v`` below;
3. rate dependence: the backward-difference rate of ``v`` (V/s), low-passed at
   ``rate_filter_hz``, widens every play threshold by the factor
   ``1 + rate_gain · tanh(|v̇_f| / rate_scale_v_per_s)``;
4. MPI hysteresis (play operators, dead zones) giving Γ (V), and the stack displacement
   ``x_h = flexure_ratio · stack_gain_um · (Γ − Γ_0)`` in µm at the stage, zero in the relaxed
   state;
5. creep: ``x_c = (x_h + γ Σ_i c_i) / (1 + n γ)``, each ``c_i`` a first-order lag of ``x_h``
   with time constant τ_i (unit DC gain, instantaneous gain ``1/(1 + nγ)``);
6. structural mode at ``mode_freq_hz`` with damping ``mode_damping`` (unit DC gain, zero-order
   hold); its position is the stage position in µm;
7. capacitive sensor: ``sensor_gain_um_per_v`` with white noise of σ ``sensor_noise_um``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from functools import cached_property

import casadi as ca
import control
import numpy as np

from piezo_opt.compiled import ChunkedRunner, StepEvaluator
from piezo_opt.plant.dynamics import first_order_pole, mode_zoh
from piezo_opt.plant.hysteresis import deadzone_superposition, play_update
from piezo_opt.plant.whole_run import closed_loop_runner, unit_noise

__all__ = [
    "PiezoStage",
    "StageParams",
    "StageResponse",
]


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
        """Numeric parameter vector of the symbolic model (layout of ``_unpack``)."""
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


def _param_layout(structure: tuple[int, int, int]) -> list[tuple[str, int]]:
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


def _unpack(p: ca.SX, structure: tuple[int, int, int]) -> dict[str, ca.SX]:
    """Split the symbolic parameter vector into named pieces."""
    out, i = {}, 0
    for name, n in _param_layout(structure):
        out[name] = p[i : i + n]
        i += n
    return out


def _state_size(structure: tuple[int, int, int]) -> int:
    n_play, _, n_creep = structure
    return 2 + n_play + n_creep + 2


def tanh_nonnegative(x: ca.SX) -> ca.SX:
    """Return tanh(x) for x ≥ 0 as ``(1 − e) / (1 + e)`` with ``e = exp(−2x)``.

    Agrees with ``tanh`` to a few 1e-16 in absolute terms (the rate widening adds
    ``rate_gain · tanh`` to 1, so the absolute error is what counts) and compiles to one
    ``exp`` and one division, which on the simulation's dependency chain is about half the
    time of the C library's ``tanh``.

    Parameters
    ----------
    x : casadi.SX
        Argument, ≥ 0 (dimensionless).

    Returns
    -------
    casadi.SX
        tanh(x) in [0, 1).
    """
    e = ca.exp(-2 * x)
    return (1 - e) / (1 + e)


def _stage_update(x: ca.SX, u: ca.SX, p: ca.SX, structure: tuple[int, int, int]) -> ca.SX:
    """Symbolic state update for a saturated input ``u`` (V); returns the next state."""
    n_play, _, n_creep = structure
    q = _unpack(p, structure)
    v, v_rate = x[0], x[1]
    z = x[2 : 2 + n_play]
    c = x[2 + n_play : 2 + n_play + n_creep]
    m = x[2 + n_play + n_creep :]
    v_next = q["a_amp"] * v + (1 - q["a_amp"]) * u
    rate_next = q["a_rate"] * v_rate + (1 - q["a_rate"]) * (v_next - v) * q["fs"]
    widen = 1 + q["rate_gain"] * tanh_nonnegative(ca.fabs(rate_next) * q["inv_rate_scale"])
    z_next = play_update(z, v_next, q["r"] * widen)
    gamma = deadzone_superposition(ca.dot(q["w"], z_next), q["d"], q["ws"])
    x_h = q["k_out"] * (gamma - q["gamma0"])
    c_next = q["a_creep"] * c + (1 - q["a_creep"]) * x_h
    # reciprocals of parameters come with the parameter vector: a division on the
    # sample-to-sample dependency chain costs more than the whole creep chain
    x_c = (x_h + q["gamma"] * ca.sum1(c_next)) * q["inv_creep_norm"]
    a_m = ca.reshape(q["a_mode"], 2, 2).T
    m_next = ca.mtimes(a_m, m) + q["b_mode"] * x_c
    return ca.vertcat(v_next, rate_next, z_next, c_next, m_next)


def _position(x: ca.SX, structure: tuple[int, int, int]) -> ca.SX:
    """Noise-free stage position (µm) of a state: the mode's position."""
    return x[_state_size(structure) - 2]


def stage_step_function(structure: tuple[int, int, int]) -> ca.Function:
    """Parametric stage step used by the whole-run simulator.

    Parameters
    ----------
    structure : tuple of int
        (play operators, dead zones, creep lags), see ``StageParams.structure``.

    Returns
    -------
    casadi.Function
        ``piezo_stage_run_step(x, w, p) -> (x_next, out)`` with ``w = [u (V), noise (σ=1)]``
        and ``out = [y_meas (µm), y_true (µm), u_applied (V), saturated (0/1)]``, both
        positions after the sample.

    """
    nx = _state_size(structure)
    n_par = sum(n for _, n in _param_layout(structure))
    x = ca.SX.sym("x", nx)
    w = ca.SX.sym("w", 2)
    p = ca.SX.sym("p", n_par)
    q = _unpack(p, structure)
    u_sat = ca.fmin(ca.fmax(w[0], q["u_min"]), q["u_max"])
    saturated = ca.logic_or(w[0] < q["u_min"], w[0] > q["u_max"])
    x_next = _stage_update(x, u_sat, p, structure)
    y_true = _position(x_next, structure)
    out = ca.vertcat(y_true + q["sigma"] * w[1], y_true, u_sat, saturated)
    return ca.Function(
        "piezo_stage_run_step", [x, w, p], [x_next, out], ["x", "w", "p"], ["x_next", "out"]
    )


@dataclass(frozen=True)
class StageResponse:
    """Result of an open-loop run of the stage.

    Attributes
    ----------
    y_um : numpy.ndarray
        Measured position after each sample (µm), with sensor noise.
    y_true_um : numpy.ndarray
        Noise-free position after each sample (µm).
    u_v : numpy.ndarray
        Applied (saturated) control voltage (V).
    n_saturated : int
        Number of samples whose requested u was outside the voltage range.
    x_final : numpy.ndarray
        Model state after the last sample.

    """

    y_um: np.ndarray
    y_true_um: np.ndarray
    u_v: np.ndarray
    n_saturated: int
    x_final: np.ndarray


def check_signal(u: object, name: str = "u", unit: str = "V") -> np.ndarray:
    """Return ``u`` as a finite 1-D float array or raise a ``ValueError`` naming the problem.

    Parameters
    ----------
    u : array_like
        Signal to check.
    name, unit : str
        Name and unit used in the error message.

    Returns
    -------
    numpy.ndarray
        The signal as float64.

    """
    arr = np.asarray(u, dtype=float)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array of samples ({unit}), got shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name} is empty")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise ValueError(
            f"{name} contains {bad.size} non-finite value(s) (NaN or inf), first at sample "
            f"{bad[0]}: {arr[bad[0]]}"
        )
    return arr


class PiezoStage:
    """Flexure-amplified piezo stage: a Plant with a symbolic CasADi model.

    Implements the Plant protocol (``fs``, ``reset(seed)``, ``step(u) -> y``) and a fast
    whole-run ``simulate(u)``; both evaluate the same CasADi expressions.

    Parameters
    ----------
    params : StageParams, optional
        Model parameters; default the built-in stage (docs/design.md §4).
    seed : int, optional
        Seed of the sensor noise; ``reset()`` without a seed reuses it.
    use_compiler : bool, default True
        Compile the model to C with the system compiler when one is present.

    """

    def __init__(
        self,
        params: StageParams | None = None,
        *,
        seed: int | None = 0,
        use_compiler: bool = True,
    ) -> None:
        self.params = params if params is not None else StageParams()
        if not isinstance(self.params, StageParams):
            raise TypeError(f"params must be a StageParams, got {type(self.params).__name__}")
        self.seed = seed
        self.use_compiler = use_compiler
        self._p = self.params.vector()
        self._stepper: StepEvaluator | None = None
        self.n_saturated = 0
        self.reset(seed)

    def __getstate__(self) -> dict[str, object]:
        """Return the state to pickle: without the loaded compiled evaluators (rebuilt on use)."""
        state = self.__dict__.copy()
        state.pop("_runner", None)
        state["_stepper"] = None
        return state

    # -- model description ------------------------------------------------------------
    @property
    def fs(self) -> float:
        """Sample rate (Hz)."""
        return self.params.fs_hz

    @property
    def u_range_v(self) -> tuple[float, float]:
        """Control input range (V) at which the stage saturates: ``(u_min_v, u_max_v)``."""
        return (self.params.u_min_v, self.params.u_max_v)

    @property
    def n_states(self) -> int:
        """Number of model states."""
        return _state_size(self.params.structure)

    @property
    def x0(self) -> np.ndarray:
        """Relaxed initial state (all plays at ``z_i = r_i``, everything else at rest)."""
        n_play = self.params.structure[0]
        x = np.zeros(self.n_states)
        x[2 : 2 + n_play] = self.params.play_thresholds_v
        return x

    @cached_property
    def run_step_function(self) -> ca.Function:
        """Parametric step ``(x, w, p) -> (x_next, out)``; see ``stage_step_function``."""
        return stage_step_function(self.params.structure)

    @cached_property
    def step_function(self) -> ca.Function:
        """Discrete-time step of this stage as a named SX ``casadi.Function``.

        Returns
        -------
        casadi.Function
            ``piezo_stage_step(x, u) -> (x_next, y)``: ``u`` the requested control (V,
            saturated inside), ``y`` the noise-free position after the sample (µm).

        """
        x = ca.SX.sym("x", self.n_states)
        u = ca.SX.sym("u")
        x_next, out = self.run_step_function(x, ca.vertcat(u, 0), ca.DM(self._p))
        return ca.Function(
            "piezo_stage_step", [x, u], [x_next, out[1]], ["x", "u"], ["x_next", "y"]
        )

    # -- Plant protocol -----------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """Return to the relaxed initial state and reseed the sensor noise.

        Parameters
        ----------
        seed : int, optional
            Noise seed; None reuses the seed given to the constructor.

        """
        self._x = self.x0
        self._rng = np.random.default_rng(self.seed if seed is None else seed)
        self.n_saturated = 0

    @property
    def sensor_noise_um(self) -> float:
        """Standard deviation of the white sensor noise (µm)."""
        return self.params.sensor_noise_um

    def run_closed_loop(
        self,
        feedback: object,
        r_um: np.ndarray,
        u_ff_v: np.ndarray,
        seed: int | None,
        y_initial_um: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
        """Run the closed loop over a whole record in one compiled call.

        Parameters
        ----------
        feedback : object
            A feedback law with ``casadi_function()`` (the ``pid_step`` signature) and
            ``params_vector()``, and optionally ``state`` (its initial state).
        r_um, u_ff_v : numpy.ndarray
            Reference (µm) and feedforward (V) per sample.
        seed : int or None
            Seed of the sensor noise; None uses the stage's.
        y_initial_um : float
            Measured position before the first sample (µm).

        Returns
        -------
        tuple
            ``(y, y_true, u_fb, u, n_saturated)``: measured and true position (µm), feedback
            and applied control (V), the number of saturated samples.
        """
        fb_fun = feedback.casadi_function()
        runner = closed_loop_runner(self, fb_fun)
        n = np.asarray(r_um).size
        w = np.empty((n, 3))
        w[:, 0] = r_um
        w[:, 1] = u_ff_v
        w[:, 2] = unit_noise(self.seed if seed is None else seed, n)
        xc0 = np.zeros(fb_fun.size1_in(0))
        if hasattr(feedback, "state"):
            xc0[:] = np.asarray(feedback.state, dtype=float)
        x0 = np.concatenate([self.x0, xc0, [y_initial_um]])
        p = np.concatenate([self._p, np.asarray(feedback.params_vector(), dtype=float)])
        out, _ = runner.run(x0, w, p)
        return out[:, 0], out[:, 1], out[:, 2], out[:, 3], int(out[:, 4].sum())

    @property
    def true_position_um(self) -> float:
        """Noise-free position of the current state (µm)."""
        return float(self._x[self.n_states - 2])

    @property
    def state(self) -> np.ndarray:
        """Copy of the current model state."""
        return self._x.copy()

    def step(self, u: float) -> float:
        """Apply ``u`` (V) for one sample and return the measured position (µm).

        Parameters
        ----------
        u : float
            Requested control voltage (V); saturated to the stage's range (counted in
            ``n_saturated``).

        Returns
        -------
        float
            Measured position after the sample (µm), with sensor noise.

        """
        u = float(u)
        if not math.isfinite(u):
            raise ValueError(f"u must be finite, got {u}")
        if self._stepper is None:
            self._stepper = StepEvaluator(self.run_step_function, use_compiler=self.use_compiler)
            self._stepper.p[:] = self._p
        ev = self._stepper
        ev.x[:] = self._x
        ev.w[0] = u
        ev.w[1] = self._rng.standard_normal()
        ev()
        self._x = ev.x_next.copy()
        self.n_saturated += int(ev.out[3])
        return float(ev.out[0])

    # -- whole runs -----------------------------------------------------------------------
    @cached_property
    def _runner(self) -> ChunkedRunner:
        return ChunkedRunner(self.run_step_function, use_compiler=self.use_compiler)

    def simulate(
        self, u: np.ndarray, *, seed: int | None = None, x0: np.ndarray | None = None
    ) -> StageResponse:
        """Run the stage open loop over a whole control signal.

        Gives exactly what ``reset(seed)`` followed by ``step(u[k])`` for every k returns,
        at a fraction of the cost (one compiled record loop). The stage's own stepping state
        is not touched.

        Parameters
        ----------
        u : numpy.ndarray, shape (N,)
            Requested control voltage (V).
        seed : int, optional
            Noise seed; None uses the constructor's seed.
        x0 : numpy.ndarray, optional
            Initial state; default the relaxed state.

        Returns
        -------
        StageResponse
            Measured and true positions after each sample (µm), applied voltage (V), the
            number of saturated samples and the final state.

        """
        u = check_signal(u)
        rng = np.random.default_rng(self.seed if seed is None else seed)
        w = np.column_stack([u, rng.standard_normal(u.size)])
        x_start = self.x0 if x0 is None else np.asarray(x0, dtype=float)
        if x_start.shape != (self.n_states,):
            raise ValueError(f"x0 must have shape ({self.n_states},), got {x_start.shape}")
        out, x_final = self._runner.run(x_start, w, self._p)
        return StageResponse(
            y_um=out[:, 0].copy(),
            y_true_um=out[:, 1].copy(),
            u_v=out[:, 2].copy(),
            n_saturated=int(out[:, 3].sum()),
            x_final=x_final,
        )

    # -- linear small-signal model -------------------------------------------------------
    def linear_model(self, slope_um_per_v: float | None = None) -> control.StateSpace:
        """Small-signal discrete model from u(k) (V) to the measured position y(k) (µm).

        The hysteresis is replaced by its local slope; amplifier lag, creep chain and mode
        are kept exactly (zero-order hold at ``fs``); the rate dependence is neglected. The
        model includes the one-sample delay between applying u(k) and the controller seeing
        its effect (``step`` returns the position after the sample), so it is the plant
        that a discrete feedback law sees.

        Parameters
        ----------
        slope_um_per_v : float, optional
            Local slope of the hysteresis (µm/V). Default: the mean slope of a major loop,
            stroke / voltage range (see ``slope_range_um_per_v``).

        Returns
        -------
        control.StateSpace
            Discrete-time model with ``dt = 1/fs``.

        """
        prm = self.params
        if slope_um_per_v is None:
            slope_um_per_v = self.slope_range_um_per_v()[2]
        if not (math.isfinite(slope_um_per_v) and slope_um_per_v > 0):
            raise ValueError(f"slope_um_per_v must be > 0 µm/V, got {slope_um_per_v}")
        dt = 1.0 / prm.fs_hz
        # Each block maps its input at sample k to its output after the sample (k + 1),
        # as in ``_stage_update``; states are the block states at sample k.
        a_amp = float(first_order_pole(prm.amplifier_bandwidth_hz, prm.fs_hz))
        amp = control.ss([[a_amp]], [[1 - a_amp]], [[a_amp]], [[1 - a_amp]], dt)
        tau = np.asarray(prm.creep_time_constants_s)
        a_c = first_order_pole(1.0 / (2.0 * np.pi * tau), prm.fs_hz)
        n_c, g = tau.size, prm.creep_gamma
        creep = control.ss(
            np.diag(a_c),
            (1 - a_c).reshape(-1, 1),
            (g * a_c / (1 + n_c * g)).reshape(1, -1),
            [[(1 + g * np.sum(1 - a_c)) / (1 + n_c * g)]],
            dt,
        )
        a_m, b_m = mode_zoh(prm.mode_freq_hz, prm.mode_damping, prm.fs_hz)
        mode = control.ss(a_m, b_m.reshape(2, 1), a_m[:1, :], [[b_m[0]]], dt)
        slope = control.ss([], [], [], [[slope_um_per_v]], dt)
        delay = control.ss([[0.0]], [[1.0]], [[1.0]], [[0.0]], dt)
        return delay * mode * creep * slope * amp

    def design_models(self, resonance_shift: float = 0.10) -> dict[str, control.StateSpace]:
        """Linear models a robust feedback design must cover, nominal first.

        Parameters
        ----------
        resonance_shift : float, default 0.10
            Relative shift of the mode frequency to cover (±), e.g. 0.10 for ±10 %.

        Returns
        -------
        dict of str to control.StateSpace
            Label → model: the mean hysteresis slope (nominal), the smallest and the
            largest slope, and the mean slope with the mode at
            ``(1 ± resonance_shift) · mode_freq_hz``.
        """
        lo, hi, mean = self.slope_range_um_per_v()
        models = {
            f"nominal ({mean:.1f} µm/V)": self.linear_model(mean),
            f"min slope ({lo:.1f} µm/V)": self.linear_model(lo),
            f"max slope ({hi:.1f} µm/V)": self.linear_model(hi),
        }
        for sign in (-1.0, 1.0):
            f_n = self.params.mode_freq_hz * (1.0 + sign * resonance_shift)
            shifted = PiezoStage(replace(self.params, mode_freq_hz=f_n), use_compiler=False)
            models[f"mode {f_n:.0f} Hz"] = shifted.linear_model(mean)
        return models

    def slope_range_um_per_v(self) -> tuple[float, float, float]:
        """Local hysteresis slopes (µm/V): (smallest, largest, mean over a major loop).

        The smallest slope is at a reversal near 0 V (only the linear play moves), the
        largest on a long ascent near the top (all plays and dead zones active).
        """
        prm = self.params
        w = np.asarray(prm.play_weights)
        ws = np.asarray(prm.deadzone_weights)
        k = prm.output_gain_um
        lo = k * w[0] * ws[0]
        hi = k * w.sum() * ws.sum()
        mean = (self.stroke_um()) / (prm.u_max_v - prm.u_min_v)
        return lo, hi, mean

    def stroke_um(self) -> float:
        """Return the static stroke at full voltage with creep settled (µm)."""
        prm = self.params
        r = np.asarray(prm.play_thresholds_v)
        z_top = np.maximum(prm.u_max_v - r, np.minimum(prm.u_max_v + r, r))
        p_top = float(np.dot(prm.play_weights, z_top))
        g_top = deadzone_superposition(p_top, prm.deadzone_thresholds_v, prm.deadzone_weights)
        return prm.output_gain_um * (g_top - prm.gamma0())
