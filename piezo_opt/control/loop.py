"""Loop analysis of a discrete feedback loop, from python-control.

Bandwidth (Hz), gain margin (dB), phase margin (deg) and sensitivity peaks of the loop
formed by a plant model (V in, µm out) and a :class:`~piezo_opt.control.pid.PIDGains`.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, fields
from typing import Any

import control
import numpy as np
import scipy.optimize

from piezo_opt.control.frequency import SQRT_HALF, check_model, eval_at, freqresp, frequency_grid
from piezo_opt.control.pid import PIDGains, controller_tf
from piezo_opt.io import json_ready
from piezo_opt.validation import check_fields, check_number

__all__ = [
    "LoopReport",
    "analyse_loop",
]


# --------------------------------------------------------------------------------------------
# analysis
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LoopReport:
    """Closed-loop figures of merit of one model with one controller (python-control).

    Attributes
    ----------
    bandwidth_hz : float
        First frequency where |T| drops below −3 dB [Hz] (Nyquist frequency if never).
    gain_margin_db : float
        Gain margin [dB] (``inf`` if the phase never crosses −180°), from
        ``control.stability_margins`` of an FRD of L on the dense analysis grid.
    phase_margin_deg : float
        Phase margin [deg] (``inf`` if |L| never crosses 0 dB), dense grid as above.
    gain_margin_default_grid_db : float
        Gain margin [dB] from ``control.stability_margins(L, method='frd')`` (python-control's
        default 1000-point grid; can miss the top of a lightly damped peak by ~0.1 dB).
    phase_margin_default_grid_deg : float
        Phase margin [deg] from ``control.stability_margins(L, method='frd')``.
    sensitivity_peak_db : float
        Peak of |S| = 1/|1 + L| [dB].
    sensitivity_peak_hz : float
        Frequency of the |S| peak [Hz].
    crossover_hz : float
        Gain crossover frequency [Hz] (NaN if none).
    phase_crossover_hz : float
        Phase crossover frequency of the gain margin [Hz] (NaN if none).
    stable : bool
        All closed-loop poles strictly inside the unit circle.
    spectral_radius : float
        Largest closed-loop pole modulus [-].

    """

    bandwidth_hz: float
    gain_margin_db: float
    phase_margin_deg: float
    gain_margin_default_grid_db: float
    phase_margin_default_grid_deg: float
    sensitivity_peak_db: float
    sensitivity_peak_hz: float
    crossover_hz: float
    phase_crossover_hz: float
    stable: bool
    spectral_radius: float

    def to_dict(self) -> dict[str, float | bool | None]:
        """Return a JSON-ready dictionary (non-finite numbers become ``None``)."""
        return {f.name: json_ready(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LoopReport:
        """Rebuild a report from :meth:`to_dict` output.

        A figure written as ``None`` (it was not finite: no crossover, an infinite margin)
        loads as NaN; ``stable`` must be a boolean.

        Raises
        ------
        ValueError
            Naming the missing, unknown or invalid field.

        """
        names = [f.name for f in fields(cls)]
        check_fields("LoopReport", data, names)
        values: dict[str, Any] = {}
        for name in names:
            value = data[name]
            if name == "stable":
                if not isinstance(value, bool):
                    raise ValueError(f"LoopReport.stable must be true or false, got {value!r}")
                values[name] = value
            else:
                number = check_number("LoopReport", name, value, optional=True)
                values[name] = math.nan if number is None else number
        return cls(**values)


def _to_db(gain: float) -> float:
    gain = float(gain)
    if math.isnan(gain):
        return math.nan
    return 20.0 * math.log10(gain) if gain > 0.0 else -math.inf


def analyse_loop(
    model: control.TransferFunction | control.StateSpace,
    gains: PIDGains,
    *,
    n_freq: int = 4000,
    f_min_hz: float = 0.1,
) -> LoopReport:
    """Analyse the loop ``L = C·G`` of a controller on one model with python-control.

    Margins come from ``control.stability_margins`` applied to an FRD of ``L`` on a dense log
    grid up to just below Nyquist (and, for reference, from
    ``control.stability_margins(L, method='frd')`` on python-control's default grid; the
    ``'poly'``/``'best'`` methods are avoided: with a deep notch they report spurious gain
    crossovers). |S| and |T| are evaluated with ``control.frequency_response`` of
    ``control.feedback`` systems on the dense grid; the |S| peak and the −3 dB crossing of |T|
    are then refined (bounded scalar search, ``brentq``).

    Parameters
    ----------
    model : control.TransferFunction or control.StateSpace
        Discrete plant model from u [V] to y [µm] with ``dt = 1/gains.fs_hz``.
    gains : PIDGains
        Controller settings.
    n_freq : int, optional
        Number of grid frequencies (default 4000).
    f_min_hz : float, optional
        Lowest grid frequency [Hz] (default 0.1 Hz).

    Returns
    -------
    LoopReport
        Bandwidth, margins, sensitivity peak, stability.

    """
    ts = gains.ts_s
    check_model(model, ts)
    C = controller_tf(gains)
    L = control.series(C, model)
    T = control.feedback(L, 1)
    S = control.feedback(1, L)
    omega = frequency_grid(gains.fs_hz, n_freq, f_min_hz)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gm_def, pm_def, *_ = control.stability_margins(L, method="frd")
        gm, pm, _sm, wpc, wgc, _wms = control.stability_margins(
            control.frd(freqresp(L, omega), omega)
        )
    s_mag = np.abs(freqresp(S, omega))
    t_mag = np.abs(freqresp(T, omega))

    # refined |S| peak
    k = int(np.argmax(s_mag))
    lo, hi = omega[max(k - 1, 0)], omega[min(k + 1, omega.size - 1)]
    res = scipy.optimize.minimize_scalar(
        lambda w: -abs(eval_at(S, w, ts)),
        bounds=(lo, hi),
        method="bounded",
        options={"xatol": 1e-6 * omega[k]},
    )
    ms, w_ms = (float(-res.fun), float(res.x)) if -res.fun > s_mag[k] else (s_mag[k], omega[k])

    # -3 dB bandwidth of |T|
    below = np.nonzero(t_mag < SQRT_HALF)[0]
    if below.size == 0:
        bw = 0.5 * gains.fs_hz
    elif below[0] == 0:
        bw = omega[0] / (2.0 * np.pi)
    else:
        j = int(below[0])
        w_bw = scipy.optimize.brentq(
            lambda w: abs(eval_at(T, w, ts)) - SQRT_HALF, omega[j - 1], omega[j], xtol=1e-9
        )
        bw = w_bw / (2.0 * np.pi)

    poles = np.asarray(T.poles())
    rho = float(np.max(np.abs(poles))) if poles.size else 0.0
    return LoopReport(
        bandwidth_hz=float(bw),
        gain_margin_db=_to_db(gm),
        phase_margin_deg=float(pm),
        gain_margin_default_grid_db=_to_db(gm_def),
        phase_margin_default_grid_deg=float(pm_def),
        sensitivity_peak_db=float(20.0 * math.log10(ms)),
        sensitivity_peak_hz=float(w_ms / (2.0 * np.pi)),
        crossover_hz=float(wgc / (2.0 * np.pi)),
        phase_crossover_hz=float(wpc / (2.0 * np.pi)),
        stable=bool(rho < 1.0),
        spectral_radius=rho,
    )
