"""Candidate loop structures designed under margin constraints over a model set.

Each structure is a few shape parameters plus a scale (the integral gain ``ki``); for a
shape, the largest scale meeting the Ms, PM and GM limits on every model follows in closed
form from the frequency responses (:mod:`~piezo_opt.control.shaping`, shared with
:func:`~piezo_opt.control.design.design_pid`), and
the shape maximising the nominal −3 dB bandwidth is found by a grid search and a
Nelder–Mead refinement. Structures (:data:`ROBUST_STRUCTURES`):

``i``                 integrator ``ki·Ts·z/(z − 1)``
``pi``                PI (zero ``f_i = ki/(2π kp)``)
``pi_lowpass``        PI + 2nd-order Butterworth low-pass before the mode
``pi_notch``          PI + a moderate notch (pole damping ≤ 0.5, depth ≤ 40 dB, tuned centre)
``pi_notch_lowpass``  PI + moderate notch + 2nd-order low-pass
``pi_ppf``            PI + positive position feedback ``−g ω_f²/(s² + 2ζ_f ω_f s + ω_f²)``
                      in parallel (a damping loop, :class:`~piezo_opt.control.damping.DampedPID`)
``pi_irc``            PI + integral resonant control in its implementable form, the
                      first-order feedback ``∓g ω_a/(s + ω_a)`` on ``y`` in parallel

Every filter is discretised with Tustin (prewarped at its own frequency); the plant models
carry the zero-order hold, amplifier lag and the sample of delay.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import control
import numpy as np

from piezo_opt.control.damping import DampedPID
from piezo_opt.control.discretise import tustin1, tustin2
from piezo_opt.control.frequency import bandwidth_from_grid, controller_freqresp_zi
from piezo_opt.control.pid import DiscretePID, PIDGains, controller_tf
from piezo_opt.control.robust import analysis_grid, ss_freqresp
from piezo_opt.control.shaping import MarginLimits, gain_limit, optimise_shape

__all__ = ["ROBUST_STRUCTURES", "RobustDesign", "design_robust"]

#: Structures understood by :func:`design_robust`.
ROBUST_STRUCTURES: tuple[str, ...] = (
    "i",
    "pi",
    "pi_lowpass",
    "pi_notch",
    "pi_notch_lowpass",
    "pi_ppf",
    "pi_irc",
)


@dataclass(frozen=True, eq=False)
class RobustDesign:
    """A structure designed over a model set.

    Attributes
    ----------
    structure : str
        One of :data:`ROBUST_STRUCTURES`.
    gains : PIDGains
        The PI(D) / filter part.
    damping_section : tuple of float or None
        Parallel damping section ``(b0, b1, b2, a1, a2)`` [V/µm] or None.
    shape : dict of str to float
        The designed shape parameters (Hz, dimensionless, dB, V/µm).
    bandwidth_hz : float
        Nominal −3 dB bandwidth on the design grid [Hz].
    design_time_s : float
        Wall time of the design [s].

    """

    structure: str
    gains: PIDGains
    damping_section: tuple[float, ...] | None
    shape: dict[str, float] = field(default_factory=dict)
    bandwidth_hz: float = math.nan
    design_time_s: float = math.nan

    def controller(self, *, anti_windup: bool = True) -> DiscretePID | DampedPID:
        """Return the runnable Feedback block (DiscretePID, or DampedPID for a damping loop)."""
        if self.damping_section is None:
            return DiscretePID(self.gains, anti_windup=anti_windup)
        return DampedPID(self.gains, self.damping_section, anti_windup=anti_windup)

    def transfer_function(self) -> control.TransferFunction:
        """Linear controller ``C(z)`` from error [µm] to feedback [V]."""
        if self.damping_section is None:
            return controller_tf(self.gains)
        return DampedPID(self.gains, self.damping_section).transfer_function()

    def to_dict(self) -> dict[str, Any]:
        """Return a JSON-ready dictionary."""
        return {
            "structure": self.structure,
            "gains": self.gains.to_dict(),
            "damping_section": None if self.damping_section is None else list(self.damping_section),
            "shape": dict(self.shape),
            "bandwidth_hz": self.bandwidth_hz,
            "design_time_s": self.design_time_s,
        }


def _damping_section(structure: str, kw: dict[str, float], ki: float, fs_hz: float):
    ts = 1.0 / fs_hz
    if structure == "pi_ppf":
        g = 10.0 ** kw["log_gr"] * ki
        w = 2.0 * math.pi * 10.0 ** kw["log_ff"]
        b0, b1, b2, a1, a2 = tustin2((0.0, 0.0, 1.0), (1.0, 2.0 * 10.0 ** kw["log_zf"], 1.0),
                                      w, ts)  # fmt: skip
        return (-g * b0, -g * b1, -g * b2, a1, a2)
    if structure == "pi_irc":
        g = kw["sign"] * 10.0 ** kw["log_gr"] * ki
        w = 2.0 * math.pi * 10.0 ** kw["log_fa"]
        b0, b1, a1 = tustin1((0.0, 1.0), (1.0, 1.0), w, ts)
        return (g * b0, g * b1, 0.0, a1, 0.0)
    return None


class _ShapeProblem:
    """Vectorised evaluation of a structure's shapes on all models (see design._Problem)."""

    def __init__(
        self,
        structure: str,
        g_resp: np.ndarray,
        omega: np.ndarray,
        fs_hz: float,
        limits: MarginLimits,
        variables: list[str],
        fixed: dict[str, float],
        pi_zero_min_ratio: float = 0.1,
    ) -> None:
        self.structure = structure
        self.g_resp = g_resp
        self.f_hz = omega / (2.0 * np.pi)
        self.fs_hz = fs_hz
        self.zi = np.exp(-1j * np.append(omega, np.pi * fs_hz) / fs_hz)
        self.limits = limits
        self.variables = variables
        self.fixed = fixed
        self.ratio = pi_zero_min_ratio
        self._cache: dict[tuple[float, ...], tuple[float, float]] = {}

    def parts(self, theta: Sequence[float], ki: float) -> tuple[PIDGains, tuple | None, dict]:
        kw = dict(self.fixed)
        kw.update(zip(self.variables, (float(t) for t in theta), strict=True))
        g: dict[str, Any] = {"ki": ki, "kp": 0.0, "fs_hz": self.fs_hz}
        shape: dict[str, float] = {}
        if "log_fi" in kw:
            f_i = 10.0 ** kw["log_fi"]
            g["kp"] = ki / (2.0 * math.pi * f_i)
            shape["pi_zero_hz"] = f_i
        if "log_fn" in kw:
            g.update(notch_hz=10.0 ** kw["log_fn"], notch_width=10.0 ** kw["log_zp"],
                     notch_depth_db=kw["notch_depth_db"])  # fmt: skip
            shape.update(notch_hz=g["notch_hz"], notch_width=g["notch_width"],
                         notch_depth_db=g["notch_depth_db"])  # fmt: skip
        if "log_flp" in kw:
            g.update(lowpass_hz=10.0 ** kw["log_flp"], lowpass_order=2)
            shape["lowpass_hz"] = g["lowpass_hz"]
        sec = _damping_section(self.structure, kw, ki, self.fs_hz)
        if sec is not None:
            shape["damping_gain_v_per_um"] = 10.0 ** kw["log_gr"] * ki * kw.get("sign", 1.0)
            for name in ("log_ff", "log_zf", "log_fa"):
                if name in kw:
                    shape[name[4:] + ("_hz" if name != "log_zf" else "")] = 10.0 ** kw[name]
        return PIDGains(**g), sec, shape

    def _c_resp(self, theta: Sequence[float]) -> np.ndarray:
        gains, sec, _ = self.parts(theta, 1.0)
        c = controller_freqresp_zi(gains, self.zi)
        if sec is not None:
            b0, b1, b2, a1, a2 = sec
            zi = self.zi
            c = c + (b0 + zi * (b1 + zi * b2)) / (1.0 + zi * (a1 + zi * a2))
        return c

    def _bw(self, l_nom: np.ndarray, scale: float) -> float:
        ln = scale * l_nom
        with np.errstate(divide="ignore", invalid="ignore"):
            return bandwidth_from_grid(np.abs(ln / (1.0 + ln)), self.f_hz)

    def evaluate(self, theta: Sequence[float]) -> tuple[float, float]:
        """Return (nominal bandwidth [Hz], largest admissible ki) for a shape."""
        key = tuple(round(float(t), 12) for t in theta)
        if key in self._cache:
            return self._cache[key]
        l0 = self.g_resp * self._c_resp(theta)[None, :]
        scale = gain_limit(l0, self.limits)
        out = (0.0, 0.0)
        if math.isfinite(scale) and scale > 0.0:
            l_nom = l0[0, :-1]
            bw = self._bw(l_nom, scale)
            if "log_fi" in self.variables and self.ratio > 0.0:
                f_i = 10.0 ** theta[self.variables.index("log_fi")]
                if bw * self.ratio > f_i:
                    lo, hi = 0.0, scale
                    for _ in range(30):
                        mid = 0.5 * (lo + hi)
                        lo, hi = (lo, mid) if self._bw(l_nom, mid) * self.ratio > f_i else (mid, hi)
                    scale = lo
                    bw = self._bw(l_nom, scale) if scale > 0.0 else 0.0
            out = (bw, scale)
        self._cache[key] = out
        return out


def _search_space(
    structure: str, fs_hz: float, mode_hz: float | None = None, band_hz: float | None = None
) -> tuple[dict, dict]:
    nyq = 0.5 * fs_hz
    top = math.log10(0.45 * nyq)
    grids: dict[str, np.ndarray] = {}
    bounds: dict[str, tuple[float, float]] = {}
    if band_hz is not None or mode_hz is not None:
        return _scaled_search_space(structure, fs_hz, mode_hz, band_hz)
    if structure != "i":
        grids["log_fi"] = np.linspace(1.0, 3.5, 6)
        bounds["log_fi"] = (-1.0, 3.5)
    if "notch" in structure:
        grids["log_fn"] = np.log10([1600.0, 2000.0])
        bounds["log_fn"] = (math.log10(1200.0), math.log10(3000.0))
        grids["log_zp"] = np.log10([0.15, 0.5])
        bounds["log_zp"] = (-2.0, math.log10(0.5))
        grids["notch_depth_db"] = np.array([10.0, 30.0])
        bounds["notch_depth_db"] = (0.0, 40.0)
    if "lowpass" in structure:
        grids["log_flp"] = np.linspace(2.2, 3.2, 6)
        bounds["log_flp"] = (1.5, top)
    if structure == "pi_ppf":
        grids["log_ff"] = np.log10([1500.0, 2100.0, 3000.0, 4500.0])
        bounds["log_ff"] = (3.0, top)
        grids["log_zf"] = np.log10([0.1, 0.5])
        bounds["log_zf"] = (-1.5, 0.3)
        grids["log_gr"] = np.linspace(-6.0, -3.0, 5)
        bounds["log_gr"] = (-8.0, -2.0)
    if structure == "pi_irc":
        grids["log_fa"] = np.linspace(1.5, 3.8, 5)
        bounds["log_fa"] = (1.0, top)
        grids["log_gr"] = np.linspace(-6.0, -3.0, 5)
        bounds["log_gr"] = (-8.0, -2.0)
    return grids, bounds


def _scaled_search_space(
    structure: str, fs_hz: float, mode_hz: float | None, band_hz: float | None
) -> tuple[dict, dict]:
    """Search space placed around a plant's mode and expected loop band (Hz)."""
    top = math.log10(0.45 * 0.5 * fs_hz)
    band = math.log10(band_hz if band_hz is not None else 0.3 * mode_hz)  # type: ignore[operator]
    grids: dict[str, np.ndarray] = {}
    bounds: dict[str, tuple[float, float]] = {}
    if structure != "i":
        grids["log_fi"] = np.linspace(band - 2.0, min(band + 0.5, top), 7)
        bounds["log_fi"] = (band - 3.0, top)
    if "notch" in structure:
        if mode_hz is None:
            raise ValueError(f"structure {structure!r} needs the mode frequency mode_hz")
        fn = math.log10(mode_hz)
        grids["log_fn"] = np.array([fn - 0.03, fn, fn + 0.03])
        bounds["log_fn"] = (fn - 0.15, min(fn + 0.15, top))
        grids["log_zp"] = np.log10([0.05, 0.2, 0.5])
        bounds["log_zp"] = (-2.5, math.log10(0.7))
        grids["notch_depth_db"] = np.array([15.0, 30.0])
        bounds["notch_depth_db"] = (0.0, 45.0)
    if "lowpass" in structure:
        grids["log_flp"] = np.linspace(band, top, 6)
        bounds["log_flp"] = (band - 1.0, top)
    return grids, bounds


def design_robust(
    structure: str,
    models: Sequence[control.StateSpace | control.TransferFunction],
    fs_hz: float,
    *,
    gm_min_db: float = 6.0,
    pm_min_deg: float = 30.0,
    ms_max_db: float = 6.0,
    n_freq: int = 1500,
    grids: Mapping[str, Sequence[float]] | None = None,
    mode_hz: float | None = None,
    band_hz: float | None = None,
    f_min_hz: float = 0.5,
) -> RobustDesign:
    """Design one candidate structure for maximum nominal bandwidth over a model set.

    Parameters
    ----------
    structure : str
        One of :data:`ROBUST_STRUCTURES`.
    models : sequence of control.StateSpace or control.TransferFunction
        Discrete models u [V] → y [µm] (``dt = 1/fs_hz``), nominal first, e.g.
        :func:`~piezo_opt.control.robust.variation_model_set`.
    fs_hz : float
        Sample rate [Hz].
    gm_min_db, pm_min_deg, ms_max_db : float
        Limits on every model: gain margin [dB], phase margin [deg], peak |S| [dB].
    n_freq : int, default 1500
        Design grid size (log, ``f_min_hz`` to Nyquist).
    grids : mapping of str to sequence of float, optional
        Replace some of the structure's search grids (the starting points of the
        Nelder–Mead refinement), e.g. ``{"notch_depth_db": [12.0]}``; keys as in the shape
        vector (``log_fi``, ``log_fn``, ``log_zp``, ``log_flp``: log10 of Hz or of the notch
        pole damping; ``notch_depth_db`` in dB).
    mode_hz, band_hz : float, optional
        Place the search around this mode frequency (the notch) and this expected loop
        bandwidth (the PI zero and low-pass grids) [Hz], for plants other than the built-in
        stage; default the built-in stage's search space.
    f_min_hz : float, default 0.5
        Lowest design grid frequency [Hz].

    Returns
    -------
    RobustDesign
        Designed controller, its shape and its nominal bandwidth (Hz).

    Raises
    ------
    ValueError
        For an unknown structure.
    RuntimeError
        If no shape meets the limits.

    """
    if structure not in ROBUST_STRUCTURES:
        raise ValueError(f"structure must be one of {ROBUST_STRUCTURES}, got {structure!r}")
    t0 = time.perf_counter()
    omega = analysis_grid(fs_hz, n_freq, f_min_hz)
    g_resp = np.stack(
        [
            np.append(ss_freqresp(m, omega), ss_freqresp(m, np.array([math.pi * fs_hz])))
            for m in models
        ]
    )
    limits = MarginLimits(
        ms=10.0 ** ((ms_max_db - 0.02) / 20.0),
        pm_rad=math.radians(pm_min_deg + 0.2),
        gm=10.0 ** (-(gm_min_db + 0.05) / 20.0),
    )
    override = dict(grids or {})
    grids, bounds = _search_space(structure, fs_hz, mode_hz, band_hz)
    for name, values in override.items():
        if name not in bounds:
            raise ValueError(f"{structure!r} has no shape variable {name!r}")
        grids[name] = np.asarray(values, dtype=float)
    signs = (1.0, -1.0) if structure == "pi_irc" else (1.0,)
    best: tuple[float, Any, Any] = (0.0, None, None)
    for sign in signs:
        fixed = {"sign": sign} if structure == "pi_irc" else {}
        prob = _ShapeProblem(structure, g_resp, omega, fs_hz, limits, list(grids), fixed)
        if grids:
            theta, bw = optimise_shape(prob, grids, bounds)
        else:
            theta, bw = np.zeros(0), prob.evaluate(())[0]
        if bw > best[0]:
            best = (bw, prob, theta)
    bw, prob, theta = best
    if prob is None:
        raise RuntimeError(f"design_robust: no {structure!r} controller meets the limits")
    _, scale = prob.evaluate(theta)
    gains, sec, shape = prob.parts(theta, scale)
    shape["ki"] = scale
    shape["kp"] = gains.kp
    return RobustDesign(
        structure=structure,
        gains=gains,
        damping_section=sec,
        shape=shape,
        bandwidth_hz=float(bw),
        design_time_s=time.perf_counter() - t0,
    )
