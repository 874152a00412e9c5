"""The feedback loop of a black-box plant: identify, choose a structure, check on the plant.

:func:`design_black_box` runs the whole chain for any Plant (docs/design.md §3):

1. :func:`~piezo_opt.control.identification.identify_loop` measures the plant with
   experiments sized from a first step and fits the loop model order the data ask for;
2. every candidate structure (``i``, ``pi``, ``pi_lowpass``, and ``pi_notch`` when the model
   has a mode) is designed by :func:`~piezo_opt.control.structures.design_robust` under the
   margin limits over the identified model set (gain spread and mode uncertainty); the
   highest nominal bandwidth wins, a simpler structure within 5 % of it is preferred;
3. the design is refused (``RuntimeError`` saying why) when the model does not explain the
   measurements where the loop acts — ``max (|ΔP| + 2σ)/|P̂| · |T̂| ≥ 1`` over the measured
   lines of any operating point, the small-gain test of the multiplicative model error —,
   when its bandwidth is below the lowest reference frequency, or when the bandwidth measured
   in closed loop on the plant (a small multisine reference, −3 dB crossing of |T|) differs
   from the designed one by more than 20 %.

:func:`design_for_plant` dispatches: the built-in stage keeps
:func:`~piezo_opt.control.design.design_for_stage`, every other plant goes through
:func:`design_black_box`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import control
import numpy as np

from piezo_opt.control.design import (
    FeedbackDesign,
    _controller_freqresp_zi,
    design_for_stage,
    stage_model_set,
)
from piezo_opt.control.identification import LoopIdentification, identify_loop
from piezo_opt.control.loop import analyse_loop
from piezo_opt.control.pid import DiscretePID, PIDGains, controller_tf
from piezo_opt.control.robust import analysis_grid, loop_figures, ss_freqresp
from piezo_opt.control.structures import RobustDesign, design_robust
from piezo_opt.plant.protocol import Plant, as_plant, input_range_v
from piezo_opt.signals.excitation import multisine_samples, random_phases

__all__ = ["BlackBoxDesign", "design_black_box", "design_for_plant"]

_SQRT_HALF = 1.0 / math.sqrt(2.0)


@dataclass(frozen=True)
class BlackBoxDesign:
    """The loop of a black-box plant and how it was chosen and checked.

    Attributes
    ----------
    design : FeedbackDesign
        Gains and python-control figures on the identified models (nominal first).
    structure : str
        The chosen robust structure (``i``, ``pi``, ``pi_lowpass``, ``pi_notch``).
    reason : str
        Why it was chosen (the candidates' bandwidths or why they failed).
    candidates : dict of str to float or str
        Design-grid bandwidth (Hz) of each candidate, or the reason it failed.
    identification : LoopIdentification
        Measurements and fits.
    models : dict of str to control.StateSpace
        The model set the design covers.
    model_check : float
        ``max (|ΔP| + 2σ)/|P̂| · |T̂|`` over the measured lines (< 1).
    measured_bandwidth_hz : float
        −3 dB bandwidth of |T| measured in closed loop on the plant (Hz).
    design_time_s : float
        Computation time of identification and structure choice, the plant's own run time
        excluded (s).
    plant_time_s : float
        Wall time of the plant during the identification (s).
    check_time_s : float
        Wall time of the closed-loop measurement (s).
    """

    design: FeedbackDesign
    structure: str
    reason: str
    candidates: dict[str, float | str]
    identification: LoopIdentification
    models: dict[str, control.StateSpace]
    model_check: float
    measured_bandwidth_hz: float
    design_time_s: float
    plant_time_s: float
    check_time_s: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (no models)."""
        return {
            "structure": self.structure,
            "reason": self.reason,
            "candidates": dict(self.candidates),
            "bandwidth_hz": self.design.bandwidth_hz,
            "measured_bandwidth_hz": self.measured_bandwidth_hz,
            "model_check": self.model_check,
            "design_time_s": self.design_time_s,
            "plant_time_s": self.plant_time_s,
            "check_time_s": self.check_time_s,
            "identification": self.identification.to_dict(),
        }


def _band_guess_hz(model: control.StateSpace, fs: float) -> float:
    """Return a third of the frequency where the model's phase passes −90° (Hz)."""
    f = np.geomspace(0.01, 0.45 * fs, 600)
    ph = np.unwrap(np.angle(ss_freqresp(model, 2 * np.pi * f)))
    below = np.nonzero(ph < -0.5 * np.pi)[0]
    return float(f[below[0]] if below.size else 0.45 * fs) / 3.0


def _meets(figures: Sequence[Any], limits: tuple[float, ...]) -> bool:
    gm_min, pm_min, ms_max = limits
    return all(
        f.stable
        and f.gain_margin_db >= gm_min
        and f.phase_margin_deg >= pm_min
        and f.sensitivity_peak_db <= ms_max
        for f in figures
    )


def _feedback_design(
    robust: RobustDesign, models: Sequence[control.StateSpace], limits: tuple[float, ...]
) -> FeedbackDesign:
    """Verify a robust design on every model, backing the gain off in 1 % steps if needed.

    The back-off uses the numpy loop figures on a dense grid
    (:func:`~piezo_opt.control.robust.loop_figures`); the final gains are checked again with
    python-control (:func:`~piezo_opt.control.loop.analyse_loop`), whose reports the design
    carries.
    """
    gm_min, pm_min, ms_max = limits
    fs = robust.gains.fs_hz
    omega = analysis_grid(fs, 3000, 0.05)
    g_resp = [ss_freqresp(m, omega) for m in models]
    gains = robust.gains
    n_checked = 0
    for _ in range(80):
        ctrl = control.ss(controller_tf(gains))
        figs = [loop_figures(m, ctrl, omega, g_resp=g) for m, g in zip(models, g_resp, strict=True)]
        if _meets(figs, limits) and n_checked < 4:
            n_checked += 1
            reports = tuple(analyse_loop(m, gains, n_freq=1500) for m in models)
            if _meets(reports, limits):
                break
        gains = replace(gains, kp=0.99 * gains.kp, ki=0.99 * gains.ki)
    else:
        raise RuntimeError(
            f"could not verify the {robust.structure} design on the identified models "
            f"(GM >= {gm_min} dB, PM >= {pm_min} deg, Ms <= {ms_max} dB)"
        )
    return FeedbackDesign.from_reports(gains, robust.structure, reports)


def _model_check(idf: LoopIdentification, gains: PIDGains) -> tuple[float, float]:
    """Largest ``(|ΔP| + 2σ)/|P̂|·|T̂|`` over all measured lines, and its frequency (Hz)."""
    worst, f_worst = 0.0, math.nan
    for r, fit in zip(idf.responses, idf.fits, strict=True):
        h_fit = fit.response(r.f_hz)
        zi = np.exp(-2j * np.pi * r.f_hz / idf.nominal.fs_hz)
        loop = zi * h_fit * _controller_freqresp_zi(gains, zi)
        t_mag = np.abs(loop / (1.0 + loop))
        ratio = (np.abs(r.response - h_fit) + 2.0 * r.sigma) / np.abs(h_fit) * t_mag
        k = int(np.argmax(ratio))
        if ratio[k] > worst:
            worst, f_worst = float(ratio[k]), float(r.f_hz[k])
    return worst, f_worst


def _closed_loop_bandwidth(
    plant: Plant, gains: PIDGains, idf: LoopIdentification, bw_hz: float, seed: int | None
) -> float:
    """Measure |T| with a small multisine reference in closed loop; return its −3 dB (Hz)."""
    fs = plant.fs
    lo, hi = input_range_v(plant)
    u0 = 0.5 * (lo + hi)
    n_per = max(64, round(10.0 * fs / bw_hz))
    k = np.unique(np.round(np.geomspace(1, min(40, int(0.45 * n_per)), 30)).astype(int))
    t = np.arange(n_per) / fs
    phases = random_phases(k.size, seed)
    unit = multisine_samples(t, k * fs / n_per, np.ones(k.size), phases)
    # line amplitudes |P̂|: the control (≈ r/P in the band) keeps the identification's size
    p_mag = np.abs(idf.nominal.response(k * fs / n_per))
    ms = multisine_samples(t, k * fs / n_per, p_mag, phases)
    ms *= idf.responses[0].amplitude_v / np.abs(unit).max()
    settle = max(round(2.0 * idf.step.settling_s * fs), n_per // 4)
    ctrl = DiscretePID(gains)
    plant.reset(seed)
    y = 0.0
    for i in range(settle):  # open loop to the operating point
        y = plant.step(lo + (u0 - lo) * 0.5 * (1.0 - math.cos(math.pi * min(1.0, 2 * i / settle))))
    y_op = y
    n_avg = 3
    out = np.empty((1 + n_avg) * n_per)
    for i in range(out.size):
        r = y_op + ms[i % n_per]
        u = min(max(u0 + ctrl.step(r - y, u0), lo), hi)
        y = plant.step(u)
        out[i] = y
    yp = out[n_per:].reshape(n_avg, n_per)
    yp = yp - yp.mean(axis=1, keepdims=True)
    t_mag = np.abs(np.fft.rfft(yp, axis=1)[:, k].mean(axis=0) / np.fft.rfft(ms)[k])
    f = k * fs / n_per
    below = np.nonzero(t_mag < _SQRT_HALF)[0]
    if below.size == 0:
        return float(f[-1])
    j = int(below[0])
    if j == 0:
        return float(f[0])
    ya, yb = 20.0 * np.log10(t_mag[j - 1 : j + 1])
    tt = (ya + 3.0103) / (ya - yb) if ya != yb else 0.0
    return float(10.0 ** (math.log10(f[j - 1]) + tt * math.log10(f[j] / f[j - 1])))


def design_black_box(
    plant: Plant,
    *,
    seed: int | None = 0,
    reference_freqs_hz: Sequence[float] | None = None,
    gm_min_db: float = 6.0,
    pm_min_deg: float = 45.0,
    ms_max_db: float = 6.0,
    structures: Sequence[str] | None = None,
    bandwidth_tolerance: float = 0.2,
    min_mode_shift: float = 0.1,
) -> BlackBoxDesign:
    """Identify a black-box plant, choose and design its loop, and check it on the plant.

    Parameters
    ----------
    plant : Plant
        Any Plant.
    seed : int, optional
        Seed of the experiments.
    reference_freqs_hz : sequence of float, optional
        Reference frequencies the loop must serve (Hz); default the plant's
        ``reference_freqs_hz`` if it has one. A bandwidth below the lowest is an error.
    gm_min_db, pm_min_deg, ms_max_db : float
        Margins on every model (dB, deg, dB).
    structures : sequence of str, optional
        Candidates (default ``i``, ``pi``, ``pi_lowpass``, plus ``pi_notch`` with a mode).
    bandwidth_tolerance : float, default 0.2
        Largest relative difference of the measured and designed bandwidth.
    min_mode_shift : float, default 0.1
        Smallest relative mode shift covered (see
        :func:`~piezo_opt.control.identification.identify_loop`).

    Returns
    -------
    BlackBoxDesign
        Design, choice, checks and timings.

    Raises
    ------
    RuntimeError
        If no structure meets the margins, the model does not explain the data where the
        loop acts, the bandwidth is below the lowest reference frequency or disagrees with
        the closed-loop measurement.
    """
    t0 = time.perf_counter()
    idf = identify_loop(plant, seed=seed, min_mode_shift=min_mode_shift)
    fs = plant.fs
    lo, hi = input_range_v(plant)
    models = idf.models()
    model_list = list(models.values())
    nom = idf.nominal
    mode_hz = nom.modes[0][0] if nom.modes else None
    band = _band_guess_hz(model_list[0], fs)
    if structures is None:
        structures = ["i", "pi", "pi_lowpass"] + (["pi_notch"] if nom.modes else [])
    refs = reference_freqs_hz
    if refs is None:
        refs = getattr(plant, "reference_freqs_hz", None)
    f_min = 0.5 if not refs else min(0.5, 0.2 * min(refs))
    f_min = min(f_min, 0.5 * float(idf.responses[0].f_hz[0]))
    candidates: dict[str, float | str] = {}
    designs: dict[str, RobustDesign] = {}
    for st in structures:
        try:
            d = design_robust(st, model_list, fs, gm_min_db=gm_min_db, pm_min_deg=pm_min_deg,
                              ms_max_db=ms_max_db, mode_hz=mode_hz, band_hz=band,
                              f_min_hz=f_min)  # fmt: skip
        except (RuntimeError, ValueError) as exc:
            candidates[st] = f"failed: {exc}"
            continue
        candidates[st] = d.bandwidth_hz
        designs[st] = d
    limits = (gm_min_db, pm_min_deg, ms_max_db)
    if not designs:
        raise RuntimeError(
            f"no loop structure meets GM >= {gm_min_db} dB, PM >= {pm_min_deg} deg, "
            f"Ms <= {ms_max_db} dB on the identified models ({nom.describe()}): {candidates}"
        )
    best_bw = max(d.bandwidth_hz for d in designs.values())
    chosen = next(
        s for s in structures if s in designs and designs[s].bandwidth_hz >= 0.95 * best_bw
    )
    robust = designs[chosen]
    robust = replace(robust, gains=replace(robust.gains, u_min_v=lo, u_max_v=hi))
    design = _feedback_design(robust, model_list, limits)
    t_design = time.perf_counter() - t0
    others = ", ".join(
        f"{s} {v:.3g} Hz" if isinstance(v, float) else f"{s} failed" for s, v in candidates.items()
    )
    reason = (
        f"{chosen}: the highest nominal bandwidth ({design.bandwidth_hz:.3g} Hz) meeting "
        f"GM >= {gm_min_db} dB, PM >= {pm_min_deg} deg, Ms <= {ms_max_db} dB on all "
        f"{len(models)} identified models (a simpler structure within 5 % is preferred; "
        f"candidates: {others})"
    )
    check, f_check = _model_check(idf, design.gains)
    if check >= 1.0:
        raise RuntimeError(
            f"the identified model ({nom.describe()}) does not explain the plant where the "
            f"loop acts: (|ΔP| + 2σ)/|P̂|·|T̂| = {check:.3g} >= 1 at {f_check:.4g} Hz"
        )
    if refs and design.bandwidth_hz < min(refs):
        raise RuntimeError(
            f"the best loop ({chosen}, {design.bandwidth_hz:.3g} Hz) is slower than the lowest "
            f"reference frequency {min(refs):g} Hz"
        )
    t1 = time.perf_counter()
    measured = _closed_loop_bandwidth(plant, design.gains, idf, design.bandwidth_hz, seed)
    t_check = time.perf_counter() - t1
    if abs(measured / design.bandwidth_hz - 1.0) > bandwidth_tolerance:
        raise RuntimeError(
            f"the {chosen} loop's bandwidth measured on the plant ({measured:.3g} Hz) differs "
            f"from the designed {design.bandwidth_hz:.3g} Hz by more than "
            f"{100 * bandwidth_tolerance:.0f} %"
        )
    return BlackBoxDesign(
        design=design,
        structure=chosen,
        reason=reason,
        candidates=candidates,
        identification=idf,
        models=models,
        model_check=check,
        measured_bandwidth_hz=measured,
        design_time_s=t_design - idf.plant_time_s,
        plant_time_s=idf.plant_time_s,
        check_time_s=t_check,
    )


def design_for_plant(
    plant: Plant,
    *,
    seed: int | None = 0,
    reference_freqs_hz: Sequence[float] | None = None,
) -> tuple[FeedbackDesign, dict]:
    """Design the robust feedback loop of any plant.

    The built-in ``PiezoStage`` uses its own linear models
    (:func:`~piezo_opt.control.design.design_for_stage`, over the models of
    :func:`~piezo_opt.control.design.stage_model_set`); any other plant goes through
    :func:`design_black_box`.

    Returns
    -------
    design : FeedbackDesign
        Gains, bandwidth (Hz) and margins.
    models : dict of str to control.StateSpace
        The models the design covers.
    """
    if hasattr(plant, "design_models") and hasattr(plant, "params"):
        return design_for_stage(plant), stage_model_set(plant)
    bb = design_black_box(as_plant(plant), seed=seed, reference_freqs_hz=reference_freqs_hz)
    return bb.design, bb.models
