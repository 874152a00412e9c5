"""Feedback loop design under margin constraints.

The PI(D) + notch optimiser and the design for the built-in stage (V in, µm out); the design
for a black-box plant is :mod:`piezo_opt.control.loop_design`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import control
import numpy as np
import scipy.optimize

from piezo_opt.compiled import memoize
from piezo_opt.control.feedback_design import (
    FEEDBACK_DESIGN_KIND,
    VARIATION_STRUCTURES,
    FeedbackDesign,
)
from piezo_opt.control.frequency import (
    bandwidth_from_grid,
    check_model,
    controller_freqresp_zi,
    eval_at,
    freqresp,
    frequency_grid,
)
from piezo_opt.control.loop import LoopReport, analyse_loop
from piezo_opt.control.pid import STRUCTURES, PIDGains, controller_tf
from piezo_opt.control.robust import analysis_grid, loop_figures, ss_freqresp, variation_model_set
from piezo_opt.control.shaping import MarginLimits, gain_limit, optimise_shape
from piezo_opt.control.structures import design_robust
from piezo_opt.plant.params import StageParams
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.plant.variation import StageVariation

__all__ = [
    "FEEDBACK_DESIGN_KIND",
    "STAGE_STRUCTURE",
    "VARIATION_STRUCTURES",
    "FeedbackDesign",
    "design_for_stage",
    "design_over_variation",
    "design_pid",
]

# FEEDBACK_DESIGN_KIND, VARIATION_STRUCTURES and FeedbackDesign live in
# piezo_opt.control.feedback_design and stay importable from here.


def _find_resonance_hz(model: Any, omega: np.ndarray) -> float:
    ts = float(model.dt)
    mag = np.abs(freqresp(model, omega))
    k = int(np.argmax(mag))
    if k == 0 or k == omega.size - 1 or mag[k] < 1.05 * mag[0]:
        raise ValueError(
            "could not locate a resonance peak of |G| in the nominal model; pass notch_hz"
        )
    res = scipy.optimize.minimize_scalar(
        lambda w: -abs(eval_at(model, w, ts)),
        bounds=(omega[k - 1], omega[k + 1]),
        method="bounded",
        options={"xatol": 1e-8 * omega[k]},
    )
    return float(res.x / (2.0 * np.pi))


class _Problem:
    """Vectorised evaluation of candidate controllers on all models."""

    def __init__(
        self,
        g_resp: np.ndarray,
        omega: np.ndarray,
        fs_hz: float,
        limits: MarginLimits,
        base: dict[str, Any],
        variables: list[str],
        pi_zero_min_ratio: float,
    ) -> None:
        self.g_resp = g_resp  # (n_models, n_freq + 1), last column at z = −1
        self.omega = omega
        self.f_hz = omega / (2.0 * np.pi)
        self.fs_hz = fs_hz
        self.zi = np.exp(-1j * np.append(omega, np.pi * fs_hz) / fs_hz)
        self.limits = limits
        self.base = base
        self.variables = variables
        self.pi_zero_min_ratio = pi_zero_min_ratio
        self._cache: dict[tuple[float, ...], tuple[float, float]] = {}

    def gains_for(self, theta: Sequence[float], scale: float) -> PIDGains:
        """Gains from the shape vector theta and the integral-gain scale (ki)."""
        kw = dict(self.base)
        for name, val in zip(self.variables, theta, strict=True):
            kw[name] = val
        f_i = 10.0 ** kw.pop("log_fi")
        ki = scale
        kp = ki / (2.0 * math.pi * f_i)
        kd = 0.0
        if "log_fd" in kw:
            f_d = 10.0 ** kw.pop("log_fd")
            kd = kp / (2.0 * math.pi * f_d)
            kw["derivative_filter_hz"] = min(8.0 * f_d, 0.4 * self.fs_hz)
        if "log_zp" in kw:
            kw["notch_width"] = 10.0 ** kw.pop("log_zp")
        if "log_flp" in kw:
            kw["lowpass_hz"] = 10.0 ** kw.pop("log_flp")
        return PIDGains(kp=kp, ki=ki, kd=kd, fs_hz=self.fs_hz, **kw)

    def evaluate(self, theta: Sequence[float]) -> tuple[float, float]:
        """Return (nominal bandwidth [Hz], max scale) for shape theta."""
        key = tuple(round(float(t), 12) for t in theta)
        if key in self._cache:
            return self._cache[key]
        g_unit = self.gains_for(theta, 1.0)
        c = controller_freqresp_zi(g_unit, self.zi)
        l0 = self.g_resp * c[None, :]
        scale = gain_limit(l0, self.limits)
        if not math.isfinite(scale) or scale <= 0.0:
            out = (0.0, 0.0)
        else:
            l_nom = l0[0, :-1]
            bw = self._bandwidth(l_nom, scale)
            f_i = 10.0 ** theta[self.variables.index("log_fi")]
            if self.pi_zero_min_ratio > 0.0 and bw * self.pi_zero_min_ratio > f_i:
                # proportional-dominated loop: lower the gain until f_i >= ratio · bandwidth
                lo, hi = 0.0, scale
                for _ in range(40):
                    mid = 0.5 * (lo + hi)
                    if self._bandwidth(l_nom, mid) * self.pi_zero_min_ratio > f_i:
                        hi = mid
                    else:
                        lo = mid
                scale = lo
                bw = self._bandwidth(l_nom, scale) if scale > 0.0 else 0.0
            out = (bw, scale)
        self._cache[key] = out
        return out

    def _bandwidth(self, l_nom: np.ndarray, scale: float) -> float:
        ln = scale * l_nom
        with np.errstate(divide="ignore", invalid="ignore"):
            t_mag = np.abs(ln / (1.0 + ln))
        return bandwidth_from_grid(t_mag, self.f_hz)


def design_pid(
    models: Sequence[control.TransferFunction | control.StateSpace]
    | control.TransferFunction
    | control.StateSpace,
    fs_hz: float,
    *,
    structure: str = "pi_notch",
    gm_min_db: float = 6.0,
    pm_min_deg: float = 45.0,
    ms_max_db: float = 6.0,
    notch_hz: float | None = None,
    notch_width: float | None = None,
    notch_depth_db: float | None = None,
    lowpass_hz: float | str | None = None,
    lowpass_order: int = 1,
    pi_zero_min_ratio: float = 0.1,
    min_bandwidth_hz: float = 0.0,
    u_min_v: float = 0.0,
    u_max_v: float = 10.0,
    n_freq: int = 2500,
    f_min_hz: float = 0.5,
) -> FeedbackDesign:
    """Tune a robust PI / PI+notch / PID controller for maximum nominal bandwidth.

    Maximises the −3 dB bandwidth of |T| on the nominal (first) model subject to, on every
    model: gain margin ≥ ``gm_min_db``, phase margin ≥ ``pm_min_deg``, peak sensitivity
    ≤ ``ms_max_db`` and closed-loop stability.

    The controller is parametrised by a shape (PI zero ``f_i = ki/(2π kp)``, notch width and
    depth, derivative zero ``f_d = kp/(2π kd)``) and a scale ``ki``. For a given shape the
    largest admissible scale follows in closed form from the frequency responses (Ms circle,
    no gain crossover outside the allowed phase band, |L| at phase crossings). The shape is
    chosen by a log-grid search followed by a Nelder–Mead refinement (deterministic); the
    optimiser works with small safety margins (0.02 dB on Ms, 0.2° on PM, 0.05 dB on GM). The
    tuned notch is bounded to a pole damping ``notch_width`` ∈ [0.01, 2] and a depth ∈ [0, 60]
    dB; on a robust model set it tends to a wide, deep notch (near inversion of the mode). The
    final design is verified with python-control (:func:`analyse_loop` on each model; margins
    on both the dense and python-control's default FRD grid); the scale is backed off by 1 %
    steps if needed.

    Parameters
    ----------
    models : sequence of control.TransferFunction or control.StateSpace
        Discrete plant models u [V] → y [µm], ``dt = 1/fs_hz``; the first is nominal.
    fs_hz : float
        Sample rate [Hz].
    structure : {'pi_notch', 'pi', 'pid', 'pid_notch'}, optional
        Controller structure (default ``'pi_notch'``).
    gm_min_db : float, optional
        Minimum gain margin [dB] (default 6 dB).
    pm_min_deg : float, optional
        Minimum phase margin [deg], in [0, 90) (default 45°).
    ms_max_db : float, optional
        Maximum peak sensitivity [dB], > 0 (default 6 dB).
    notch_hz : float or None, optional
        Notch frequency [Hz]; default: the peak of |G| of the nominal model.
    notch_width, notch_depth_db : float or None, optional
        Fix the notch pole damping [-] / depth [dB]; ``None`` (default) tunes them.
    lowpass_hz : float or 'auto' or None, optional
        Low-pass corner [Hz] (fixed), ``'auto'`` to tune it (the design without low-pass is
        tried as well and the better one kept), or ``None`` (default) for no low-pass.
    lowpass_order : int, optional
        Order of that low-pass, 1 or 2.
    pi_zero_min_ratio : float, optional
        Require the PI zero ``f_i = ki/(2π kp)`` to be at least this fraction of the nominal
        bandwidth (default 0.1; 0 disables). Without it the −3 dB criterion is fooled by
        proportional-dominated loops whose |T| sits on a plateau just above −3 dB (e.g.
        −2 dB) with a very slow integrator.
    min_bandwidth_hz : float, optional
        Fail if the best nominal bandwidth is below this [Hz] (default 0).
    u_min_v, u_max_v : float, optional
        Saturation limits stored in the gains [V].
    n_freq : int, optional
        Grid size used by the optimiser (default 2500).
    f_min_hz : float, optional
        Lowest optimiser grid frequency [Hz] (default 0.5 Hz).

    Returns
    -------
    FeedbackDesign
        Gains and python-control-verified figures.

    Raises
    ------
    ValueError
        Invalid arguments or models.
    RuntimeError
        If no gains satisfy the constraints on all models.

    """
    models, ts = _pid_models(models, fs_hz)
    fs_hz = float(fs_hz)
    _check_pid_limits(structure, gm_min_db, pm_min_deg, ms_max_db, min_bandwidth_hz)
    omega = frequency_grid(fs_hz, int(n_freq), float(f_min_hz))
    shape = _shape_space(
        models[0],
        omega,
        fs_hz,
        structure,
        notch_hz=notch_hz,
        notch_width=notch_width,
        notch_depth_db=notch_depth_db,
        lowpass_hz=lowpass_hz,
        lowpass_order=lowpass_order,
        pi_zero_min_ratio=pi_zero_min_ratio,
        u_min_v=u_min_v,
        u_max_v=u_max_v,
    )
    g_resp = np.stack(
        [np.append(freqresp(m, omega), eval_at(m, math.pi * fs_hz, ts)) for m in models]
    )
    if not np.all(np.isfinite(g_resp)):
        raise ValueError("model frequency response is not finite on the grid (pole on |z| = 1?)")
    limits = (gm_min_db, pm_min_deg, ms_max_db)
    prob, theta = _best_shape(g_resp, omega, fs_hz, limits, shape, float(pi_zero_min_ratio))
    gains, reports = _verified_gains(prob, theta, models, limits)
    nominal = reports[0]
    if nominal.bandwidth_hz < min_bandwidth_hz:
        raise RuntimeError(
            f"design_pid: constraints infeasible for min_bandwidth_hz={min_bandwidth_hz} Hz: "
            f"the best design meeting GM >= {gm_min_db} dB, PM >= {pm_min_deg} deg and "
            f"Ms <= {ms_max_db} dB on all models reaches only {nominal.bandwidth_hz:.3g} Hz"
        )
    return FeedbackDesign.from_reports(gains, structure, reports)


def _pid_models(models: Any, fs_hz: float) -> tuple[list[Any], float]:
    """Return the models of :func:`design_pid` as a checked list and the sample period [s]."""
    if isinstance(models, (control.TransferFunction, control.StateSpace)):
        models = [models]
    models = list(models)
    if not models:
        raise ValueError("models must contain at least one model")
    fs_hz = float(fs_hz)
    if not (math.isfinite(fs_hz) and fs_hz > 0.0):
        raise ValueError(f"fs_hz must be a finite positive sample rate, got {fs_hz!r}")
    ts = 1.0 / fs_hz
    for m in models:
        check_model(m, ts)
    return models, ts


def _check_pid_limits(
    structure: str,
    gm_min_db: float,
    pm_min_deg: float,
    ms_max_db: float,
    min_bandwidth_hz: float,
) -> None:
    """Check the structure and the margin limits of :func:`design_pid` (ValueError)."""
    if structure not in STRUCTURES:
        raise ValueError(f"structure must be one of {STRUCTURES}, got {structure!r}")
    for name, val in (
        ("gm_min_db", gm_min_db),
        ("pm_min_deg", pm_min_deg),
        ("ms_max_db", ms_max_db),
        ("min_bandwidth_hz", min_bandwidth_hz),
    ):
        if not math.isfinite(float(val)):
            raise ValueError(f"{name} must be finite, got {val!r}")
    if gm_min_db < 0.0:
        raise ValueError(f"gm_min_db must be >= 0 dB, got {gm_min_db!r}")
    if not 0.0 <= pm_min_deg < 90.0:
        raise ValueError(
            f"pm_min_deg must lie in [0, 90) deg (an integrating loop cannot exceed 90°), "
            f"got {pm_min_deg!r}"
        )
    if ms_max_db <= 0.0:
        raise ValueError(
            f"ms_max_db must be > 0 dB (|S| <= 1 everywhere is impossible), got {ms_max_db!r}"
        )


@dataclass(frozen=True)
class _ShapeSpace:
    """The fixed settings, start grids and bounds of the shape search of :func:`design_pid`."""

    base: dict[str, Any]
    grids: dict[str, np.ndarray]
    bounds: dict[str, tuple[float, float]]
    tune_lowpass: bool


def _shape_space(
    nominal: Any,
    omega: np.ndarray,
    fs_hz: float,
    structure: str,
    *,
    notch_hz: float | None,
    notch_width: float | None,
    notch_depth_db: float | None,
    lowpass_hz: float | str | None,
    lowpass_order: int,
    pi_zero_min_ratio: float,
    u_min_v: float,
    u_max_v: float,
) -> _ShapeSpace:
    """Return the shape variables of ``structure``: fixed settings, grids and bounds.

    The notch frequency defaults to the resonance of the ``nominal`` model on ``omega``
    [rad/s]; the fixed settings are checked by building :class:`PIDGains` from them.
    """
    with_notch = structure.endswith("notch")
    with_d = structure.startswith("pid")
    if not (math.isfinite(float(pi_zero_min_ratio)) and pi_zero_min_ratio >= 0.0):
        raise ValueError(f"pi_zero_min_ratio must be finite and >= 0, got {pi_zero_min_ratio!r}")
    tune_lowpass = isinstance(lowpass_hz, str)
    if tune_lowpass and lowpass_hz != "auto":
        raise ValueError(
            f"lowpass_hz must be a frequency in Hz, 'auto' or None, got {lowpass_hz!r}"
        )
    base: dict[str, Any] = {"u_min_v": float(u_min_v), "u_max_v": float(u_max_v)}
    if lowpass_hz is not None:
        base["lowpass_order"] = lowpass_order
        if not tune_lowpass:
            base["lowpass_hz"] = lowpass_hz
    # shape variables and their grids / bounds
    nyq = 0.5 * fs_hz
    top = math.log10(0.45 * nyq)
    n_fi = 13 if with_d else 25
    grids: dict[str, np.ndarray] = {"log_fi": np.linspace(0.0, top, n_fi)}
    bounds: dict[str, tuple[float, float]] = {"log_fi": (-1.0, top)}
    if with_notch:
        if notch_hz is None:
            notch_hz = _find_resonance_hz(nominal, omega)
        base["notch_hz"] = float(notch_hz)
        _notch_shape(base, grids, bounds, notch_width, notch_depth_db)
    if with_d:
        grids["log_fd"] = np.linspace(1.0, top, 8)
        bounds["log_fd"] = (0.5, top)
    # validate the fixed settings early (clear field names)
    PIDGains(kp=0.0, ki=1.0, fs_hz=fs_hz, **base)
    if tune_lowpass:
        grids["log_flp"] = np.linspace(math.log10(50.0), top, 8)
        bounds["log_flp"] = (1.0, top)
    return _ShapeSpace(base, grids, bounds, tune_lowpass)


def _notch_shape(
    base: dict[str, Any],
    grids: dict[str, np.ndarray],
    bounds: dict[str, tuple[float, float]],
    notch_width: float | None,
    notch_depth_db: float | None,
) -> None:
    """Add the notch width and depth to the fixed settings (if given) or the search (if not)."""
    if notch_width is None:
        grids["log_zp"] = np.linspace(-1.5, 0.3, 7)
        bounds["log_zp"] = (-2.0, 0.3)
    else:
        base["notch_width"] = float(notch_width)
    if notch_depth_db is None:
        grids["notch_depth_db"] = np.array([10.0, 20.0, 35.0, 60.0])
        bounds["notch_depth_db"] = (0.0, 60.0)
    else:
        base["notch_depth_db"] = float(notch_depth_db)


def _best_shape(
    g_resp: np.ndarray,
    omega: np.ndarray,
    fs_hz: float,
    limits: tuple[float, float, float],
    shape: _ShapeSpace,
    pi_zero_min_ratio: float,
) -> tuple[_Problem, np.ndarray]:
    """Search the shape of the highest nominal bandwidth under ``limits`` (GM dB, PM deg, Ms dB).

    With a tuned low-pass the design without low-pass is searched as well; the better one
    is returned with its problem. RuntimeError if no shape meets the limits.
    """
    gm_min_db, pm_min_deg, ms_max_db = limits
    margin_lim = MarginLimits(
        ms=10.0 ** ((ms_max_db - 0.02) / 20.0),
        pm_rad=math.radians(pm_min_deg + 0.2),
        gm=10.0 ** (-(gm_min_db + 0.05) / 20.0),
    )
    variable_sets = [list(shape.grids)]
    if shape.tune_lowpass:  # also try the design without low-pass
        variable_sets.append([v for v in shape.grids if v != "log_flp"])
    best: tuple[float, _Problem | None, np.ndarray | None] = (0.0, None, None)
    for variables in variable_sets:
        prob = _Problem(
            g_resp, omega, fs_hz, margin_lim, dict(shape.base), variables, pi_zero_min_ratio
        )
        theta, bw = optimise_shape(prob, shape.grids, shape.bounds)
        if bw > best[0]:
            best = (bw, prob, theta)
    best_bw, prob_opt, best_theta = best
    if prob_opt is None or best_theta is None or best_bw <= 0.0:
        raise RuntimeError(
            "design_pid: no gains satisfy the constraints on all models "
            f"(GM >= {gm_min_db} dB, PM >= {pm_min_deg} deg, Ms <= {ms_max_db} dB)"
        )
    return prob_opt, best_theta


def _verified_gains(
    prob: _Problem,
    theta: np.ndarray,
    models: Sequence[Any],
    limits: tuple[float, float, float],
) -> tuple[PIDGains, tuple[LoopReport, ...]]:
    """Check the gains of shape ``theta`` with python-control, backing off the scale by 1 %.

    Returns the gains and the reports of every model once all meet ``limits`` (GM dB,
    PM deg, Ms dB) and are stable; RuntimeError after 40 steps.
    """
    gm_min_db, pm_min_deg, ms_max_db = limits
    _, scale = prob.evaluate(theta)
    for _ in range(40):
        gains = prob.gains_for(theta, scale)
        reports = tuple(analyse_loop(m, gains) for m in models)
        ok = all(
            r.stable
            and r.gain_margin_db >= gm_min_db
            and r.phase_margin_deg >= pm_min_deg
            and r.sensitivity_peak_db <= ms_max_db
            for r in reports
        )
        if ok:
            return gains, reports
        scale *= 0.99
    raise RuntimeError(
        "design_pid: could not verify a design meeting the constraints on all models "
        f"(GM >= {gm_min_db} dB, PM >= {pm_min_deg} deg, Ms <= {ms_max_db} dB, stable)"
    )


def design_for_stage(stage: PiezoStage, *, robust: bool = True, **kwargs: Any) -> FeedbackDesign:
    """Design the feedback loop of a piezo stage from its linear models.

    Parameters
    ----------
    stage : PiezoStage
        The stage.
    robust : bool, default True
        ``True``: the design over the unit-to-unit variation of the stage
        (:func:`design_over_variation`, default structure :data:`STAGE_STRUCTURE`).
        ``False``: the near-inversion PI + notch of :func:`design_pid` over the stage's own
        ``design_models()`` (hysteresis-slope range and ±10 % resonance shift).
    **kwargs
        Passed to :func:`design_over_variation` (``structure``, margins) or, with
        ``robust=False``, to :func:`design_pid` (``structure``, margins, notch settings, …).

    Returns
    -------
    FeedbackDesign
        Gains and the python-control bandwidth (Hz) and margins (dB, deg).
    """
    key = (stage.params, bool(robust), tuple(sorted(kwargs.items())))

    def build() -> FeedbackDesign:
        if robust:
            return design_over_variation(stage.params, **kwargs)
        return design_pid(list(stage_model_set(stage, robust=False).values()), stage.fs, **kwargs)

    try:
        hash(key)
    except TypeError:  # unhashable options: design without the cache
        return build()
    # the design is deterministic and FeedbackDesign immutable: one design per process
    return memoize("control.design_for_stage", key, build)


def stage_model_set(stage: PiezoStage, *, robust: bool = True) -> dict[str, Any]:
    """Return the linear models (u V → y µm) that :func:`design_for_stage` covers, nominal first.

    Parameters
    ----------
    stage : PiezoStage
        The stage.
    robust : bool, default True
        ``True``: the unit-variation model set of the default design
        (:func:`~piezo_opt.control.robust.variation_model_set` around ``stage.params``);
        ``False``: the stage's own ``design_models()``.

    Returns
    -------
    dict of str to control.StateSpace
        The models by label.
    """
    if robust:
        return variation_model_set(nominal=stage.params)
    return stage.design_models()


#: Default structure of :func:`design_over_variation` (PI + moderate notch + 2nd-order
#: low-pass, see :mod:`piezo_opt.control.structures`).
STAGE_STRUCTURE = "pi_notch_lowpass"

# Start points of the shape search of the default design (one notch shape; the refinement
# moves it): the full grids of design_robust reach the same loop within 1 % in bandwidth
# at three times the cost.
_VARIATION_GRIDS: dict[str, dict[str, list[float]]] = {
    "pi_notch_lowpass": {
        "log_fi": [1.5, 2.0, 2.5, 3.0, 3.5],
        "log_fn": [math.log10(1600.0)],
        "log_zp": [math.log10(0.3)],
        "notch_depth_db": [12.0],
        "log_flp": [2.2, 2.45, 2.7, 2.95, 3.2],
    },
}

#: Size of the log grid (0.5 Hz to Nyquist) of the design and of the check on every model;
#: the grid of :func:`~piezo_opt.control.robust.evaluate_units`.
_VARIATION_N_FREQ = 3000


def _binding_labels(labels: Sequence[str]) -> list[str]:
    """Labels of the models the variation design is tuned on: nominal, max-slope corners.

    The smallest slope has the smallest loop gain: on the corners at the smallest slope
    and on the drawn units the margins are larger than on the max-slope corners; those
    models are checked after the design (see :func:`design_over_variation`).
    """
    return [
        label
        for label in labels
        if label == "nominal" or (label.startswith("corner") and label.endswith("max slope"))
    ]


def design_over_variation(
    params: StageParams | None = None,
    variation: StageVariation | None = None,
    *,
    structure: str = STAGE_STRUCTURE,
    gm_min_db: float = 6.0,
    pm_min_deg: float = 30.0,
    ms_max_db: float = 6.0,
) -> FeedbackDesign:
    """Design a loop of the built-in stage over the unit-to-unit variation model set.

    The models are :func:`~piezo_opt.control.robust.variation_model_set` (each unit's
    discrete model with the zero-order hold, amplifier lag and one sample of delay, at its
    smallest and largest hysteresis slope). The structure is tuned with
    :func:`~piezo_opt.control.structures.design_robust` for maximum nominal bandwidth on
    the nominal model and the corners at the largest slope (the ones whose margins bind),
    then checked on every model of the set with
    :func:`~piezo_opt.control.robust.loop_figures` (stable, margins and |S| peak on the
    same 3000-point grid); the scale is backed off by 1 % steps if a model misses a limit.
    python-control (:func:`analyse_loop`) verifies the nominal model and the models with
    the smallest gain margin, phase margin and bandwidth and the largest |S| peak
    (``reports``, in that order, duplicates dropped); the worst-case figures are over
    those models, i.e. over the set.

    Parameters
    ----------
    params : StageParams, optional
        Nominal stage; default ``StageParams()``.
    variation : StageVariation, optional
        Variation ranges; default ``StageVariation()``.
    structure : str, default :data:`STAGE_STRUCTURE`
        One of :data:`VARIATION_STRUCTURES`.
    gm_min_db, pm_min_deg, ms_max_db : float
        Limits on every model of the set: gain margin [dB], phase margin [deg], peak |S|
        [dB] (defaults 6 dB, 30°, 6 dB).

    Returns
    -------
    FeedbackDesign
        Gains (saturation limits of ``params``) and python-control-verified figures.

    Raises
    ------
    ValueError
        For a structure outside :data:`VARIATION_STRUCTURES`.
    RuntimeError
        If no gains meet the limits on every model of the set.

    """
    if structure not in VARIATION_STRUCTURES:
        raise ValueError(f"structure must be one of {VARIATION_STRUCTURES}, got {structure!r}")
    params = StageParams() if params is None else params
    models = variation_model_set(variation, params)
    fs = params.fs_hz
    tuned = design_robust(
        structure,
        [models[label] for label in _binding_labels(list(models))],
        fs,
        gm_min_db=gm_min_db,
        pm_min_deg=pm_min_deg,
        ms_max_db=ms_max_db,
        n_freq=_VARIATION_N_FREQ,
        grids=_VARIATION_GRIDS.get(structure),
    )
    gains = replace(tuned.gains, u_min_v=params.u_min_v, u_max_v=params.u_max_v)
    omega = analysis_grid(fs, _VARIATION_N_FREQ)

    def meets(gm: float, pm: float, ms: float, stable: bool) -> bool:
        return stable and gm >= gm_min_db and pm >= pm_min_deg and ms <= ms_max_db

    for _ in range(40):
        ctrl = control.ss(controller_tf(gains))
        c_resp = ss_freqresp(ctrl, omega)
        figs = {k: loop_figures(m, ctrl, omega, c_resp=c_resp) for k, m in models.items()}
        ok = all(
            meets(f.gain_margin_db, f.phase_margin_deg, f.sensitivity_peak_db, f.stable)
            for f in figs.values()
        )
        if ok:
            picks = ["nominal"]
            for name, sign in (
                ("gain_margin_db", 1.0),
                ("phase_margin_deg", 1.0),
                ("bandwidth_hz", 1.0),
                ("sensitivity_peak_db", -1.0),
            ):
                label = min(figs, key=lambda k, n=name, s=sign: s * getattr(figs[k], n))
                if label not in picks:
                    picks.append(label)
            reports = tuple(analyse_loop(models[k], gains) for k in picks)
            if all(
                meets(r.gain_margin_db, r.phase_margin_deg, r.sensitivity_peak_db, r.stable)
                for r in reports
            ):
                return FeedbackDesign.from_reports(gains, structure, reports)
        gains = replace(gains, kp=0.99 * gains.kp, ki=0.99 * gains.ki)
    raise RuntimeError(
        f"design_over_variation: no {structure!r} gains meet GM >= {gm_min_db} dB, "
        f"PM >= {pm_min_deg} deg, Ms <= {ms_max_db} dB on every model of the set"
    )
