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
from dataclasses import dataclass, replace
from functools import cached_property

import casadi as ca
import control
import numpy as np

from piezo_opt.compiled import ChunkedRunner, StepEvaluator
from piezo_opt.plant.dynamics import first_order_pole, mode_zoh
from piezo_opt.plant.hysteresis import deadzone_superposition, play_update
from piezo_opt.plant.params import StageParams, param_layout, unpack_params
from piezo_opt.plant.whole_run import closed_loop_runner, unit_noise

__all__ = [
    "PiezoStage",
    "StageResponse",
]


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
    q = unpack_params(p, structure)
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
    n_par = sum(n for _, n in param_layout(structure))
    x = ca.SX.sym("x", nx)
    w = ca.SX.sym("w", 2)
    p = ca.SX.sym("p", n_par)
    q = unpack_params(p, structure)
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
