"""Identification of a black-box plant's loop models, with experiments sized from the plant.

For a plant whose equations are unknown (a user's simulator, a real stage),
:func:`identify_loop` measures the small-signal responses the loop design needs
(:func:`~piezo_opt.control.frf.measure_response`, sized by a first step), fits them
(:func:`~piezo_opt.control.loop_model.fit_loop_model`) and spans the model set of the robust
design: the measured gain spread (small-signal gains at three operating points and the
branch slopes of a slow full-range loop) and the fitted modes' uncertainty
(docs/design.md §3).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import control
import numpy as np

from piezo_opt.control.frf import (
    MeasuredResponse,
    PlantClock,
    StepEstimate,
    measure_response,
    multisine_lines,
    step_estimate,
)
from piezo_opt.control.loop_model import LoopModelFit, fit_loop_model
from piezo_opt.plant.protocol import Plant, input_range_v

__all__ = ["LoopIdentification", "identify_loop"]


def _branch_slopes(
    plant: Plant, u_range: tuple[float, float], freq_hz: float, seed: int | None, clock: PlantClock
) -> tuple[float, float, float]:
    """(2nd, 99th percentile, mean) slope dy/du (µm/V) along a slow full-range loop."""
    lo, hi = u_range
    n = round(plant.fs / freq_hz)
    t = np.arange(2 * n) / plant.fs
    u = lo + (hi - lo) * 0.5 * (1.0 - np.cos(2 * np.pi * freq_hz * t))
    y = clock.run(plant, u, seed)[-n:]
    u = u[-n:]
    step = max(1, n // 200)
    du, dy = u[step:] - u[:-step], y[step:] - y[:-step]
    ok = np.abs(du) > 0.004 * (hi - lo)
    slopes = dy[ok] / du[ok]
    return (
        float(np.percentile(slopes, 2)),
        float(np.percentile(slopes, 99)),
        float((y.max() - y.min()) / (hi - lo)),
    )


@dataclass(frozen=True)
class LoopIdentification:
    """Everything :func:`identify_loop` measured and fitted on a black-box plant.

    Attributes
    ----------
    step : StepEstimate
        The first look (gain, settling time, noise, ringing).
    responses : tuple of MeasuredResponse
        Small-signal responses, the middle operating point first.
    fits : tuple of LoopModelFit
        One fit per response (same order), the first is nominal.
    slope_range_um_per_v : tuple of float
        Smallest and largest slope the loop may see (µm/V): small-signal gains and branch
        slopes of a slow full-range loop.
    mean_slope_um_per_v : float
        Stroke over input range (µm/V).
    mode_shift : float
        Relative mode-frequency uncertainty the model set covers (±).
    plant_time_s : float
        Wall time spent running the plant (s).
    compute_time_s : float
        Wall time of everything else (s).
    n_samples : int
        Plant samples used.
    """

    step: StepEstimate
    responses: tuple[MeasuredResponse, ...]
    fits: tuple[LoopModelFit, ...]
    slope_range_um_per_v: tuple[float, float]
    mean_slope_um_per_v: float
    mode_shift: float
    plant_time_s: float
    compute_time_s: float
    n_samples: int

    @property
    def nominal(self) -> LoopModelFit:
        """The fit at the middle operating point."""
        return self.fits[0]

    def models(self) -> dict[str, control.StateSpace]:
        """Return the model set of the robust design, nominal first (labels say what they cover)."""
        nom = self.nominal
        k_lo, k_hi = self.slope_range_um_per_v
        out = {f"nominal {nom.order} at {self.responses[0].u0_v:.3g} V": nom.model()}
        for r, f in zip(self.responses[1:], self.fits[1:], strict=True):
            out[f"{f.order} at {r.u0_v:.3g} V"] = f.model()
        out[f"min slope ({k_lo:.3g} µm/V)"] = nom.model(k_lo)
        out[f"max slope ({k_hi:.3g} µm/V)"] = nom.model(k_hi)
        if nom.modes:
            for sign in (-1.0, 1.0):
                s = 1.0 + sign * self.mode_shift
                out[f"modes ×{s:.3f}"] = nom.model(mode_scale=s)
                out[f"modes ×{s:.3f}, max slope"] = nom.model(k_hi, mode_scale=s)
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {
            "fits": [f.to_dict() for f in self.fits],
            "operating_points_v": [r.u0_v for r in self.responses],
            "amplitude_v": self.responses[0].amplitude_v,
            "line_spacing_hz": float(self.responses[0].f_hz[0]),
            "settling_s": self.step.settling_s,
            "noise_um": self.step.noise_um,
            "slope_range_um_per_v": list(self.slope_range_um_per_v),
            "mean_slope_um_per_v": self.mean_slope_um_per_v,
            "mode_shift": self.mode_shift,
            "plant_time_s": self.plant_time_s,
            "compute_time_s": self.compute_time_s,
            "n_samples": self.n_samples,
        }


def identify_loop(
    plant: Plant,
    *,
    seed: int | None = 0,
    n_avg: int = 3,
    max_period_samples: int = 2**15,
    min_mode_shift: float = 0.1,
) -> LoopIdentification:
    """Identify the loop models of a black-box plant, adapting the experiments to it.

    1. A small step (5 % of the input range) at mid-range sets the settling time (the record
       doubles until the response has settled), the gain, the noise and any ringing.
    2. The multisine period is four settling times (at least 0.05 s and 256 samples, at most
       ``max_period_samples``), so the line spacing resolves the slowest dynamics; the lines
       are log-spaced up to 0.45·fs plus dense lines around a ringing; the amplitude is 3 %
       of the input range, raised (up to 10 %) until the response is 100× the noise.
    3. At 25, 50 and 75 % of the input range the plant is ramped to the operating point,
       held two settling times, driven one period to let transients decay and ``n_avg``
       periods more; the record is detrended (drift) before the DFT and the period-to-period
       spread gives each line's uncertainty.
    4. Each response is fitted by :func:`fit_loop_model` (the order is chosen at the middle
       point and kept at the others); a slow full-range loop gives the branch slopes.
    5. The model set (:meth:`LoopIdentification.models`) spans the smallest and largest
       slope (small-signal gains and branch slopes) and the mode shift below.

    Parameters
    ----------
    plant : Plant
        Any Plant (input range from ``u_range_v``, default 0–10 V).
    seed : int, optional
        Seed of the noise and the multisine phases.
    n_avg : int, default 3
        Analysed periods per response (>= 2).
    max_period_samples : int, default 32768
        Longest multisine period and step hold (samples).

    min_mode_shift : float, default 0.1
        Smallest relative mode shift the model set covers (±): a mode moves with load,
        temperature and operating point by more than a clean measurement's uncertainty; the
        shift is three standard deviations of the fitted mode frequency or the spread over
        the operating points when larger (at most 0.3).

    Returns
    -------
    LoopIdentification
        Measurements, fits and the model set (:meth:`LoopIdentification.models`).

    Raises
    ------
    RuntimeError
        If the slope along the slow loop changes sign (no fixed-sign linear model).
    """
    t_start = time.perf_counter()
    clock = PlantClock()
    lo, hi = input_range_v(plant)
    span = hi - lo
    fs = plant.fs
    mid = lo + 0.5 * span
    step = step_estimate(plant, lo, mid, 0.05 * span, seed=seed, clock=clock,
                         max_hold_samples=max_period_samples)  # fmt: skip
    n_per = int(np.clip(round(4.0 * step.settling_s * fs), max(256, round(0.05 * fs)),
                        max_period_samples))  # fmt: skip
    k = multisine_lines(n_per, fs, step.ring_hz)
    amp = 0.03 * span
    gain = max(abs(step.gain_um_per_v), 1e-12)
    if gain * amp < 100.0 * step.noise_um:
        amp = min(0.1 * span, 100.0 * step.noise_um / gain)
    settle_n = max(round(2.0 * step.settling_s * fs), n_per // 4)
    responses = [
        measure_response(
            plant,
            u0,
            amp,
            n_per,
            k,
            u_start_v=lo,
            settle_samples=settle_n,
            n_avg=n_avg,
            seed=seed,
            clock=clock,
        )
        for u0 in (mid, lo + 0.25 * span, lo + 0.75 * span)
    ]
    nominal = fit_loop_model(responses[0].f_hz, responses[0].response, fs,
                             sigma=responses[0].sigma)  # fmt: skip
    fits = [nominal]
    for r in responses[1:]:
        fits.append(fit_loop_model(r.f_hz, r.response, fs, sigma=r.sigma, orders=[nominal.order]))
    f_qs = min(1.0, 0.05 / step.settling_s, 0.02 * fs)
    s_lo, s_hi, mean_slope = _branch_slopes(plant, (lo, hi), f_qs, seed, clock)
    if s_lo <= 0.0:
        raise RuntimeError(
            f"no linear model explains this plant: its slope dy/du along a slow full-range "
            f"loop ranges from {s_lo:.3g} to {s_hi:.3g} µm/V (it changes sign); a loop "
            "designed for a fixed gain would not be robust"
        )
    gains = [f.gain_um_per_v for f in fits]
    k_range = (min(min(gains), s_lo), max(max(gains), s_hi))
    shift = 0.0
    if nominal.modes:
        f0 = nominal.modes[0][0]
        spread = max(abs(f.modes[0][0] / f0 - 1.0) for f in fits)
        shift = float(np.clip(max(3.0 * max(nominal.mode_rel_std), spread), min_mode_shift, 0.3))
    total = time.perf_counter() - t_start
    return LoopIdentification(
        step=step,
        responses=tuple(responses),
        fits=tuple(fits),
        slope_range_um_per_v=k_range,
        mean_slope_um_per_v=mean_slope,
        mode_shift=shift,
        plant_time_s=clock.plant_s,
        compute_time_s=total - clock.plant_s,
        n_samples=clock.samples,
    )
