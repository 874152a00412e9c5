"""The feedback loop of a black-box plant: identify, choose a structure, check on the plant.

:func:`design_black_box` runs the whole chain for any Plant (docs/design.md §3):

1. :func:`~piezo_opt.control.identification.identify_loop` measures the plant with
   experiments sized from a first step and fits the loop model order the data ask for;
2. every candidate structure (``i``, ``pi``, ``pi_lowpass``, and ``pi_notch`` when the model
   has a mode) is designed by :func:`~piezo_opt.control.structures.design_robust` under the
   margin limits over the identified model set (gain spread and mode uncertainty); the
   highest nominal bandwidth wins, a simpler structure within 5 % of it is preferred;
3. when no structure meets the margins with a bandwidth above the lowest reference
   frequency, the margins are relaxed in the fixed steps of :data:`RELAXATION_STEPS` down
   to a floor, the first step that works is used and reported (``reason``, ``warnings``);
4. the design is refused (``RuntimeError`` saying why) when no step works, when the model
   does not explain the measurements where the loop acts — ``max (|ΔP| + 2σ)/|P̂| · |T̂| ≥ 1``
   over the measured lines of any operating point, the small-gain test of the
   multiplicative model error —, or when the bandwidth measured in closed loop on the plant
   (a small multisine reference, −3 dB crossing of |T|) differs from the designed one by
   more than 20 %.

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

from piezo_opt.control.design import FeedbackDesign, design_for_stage, stage_model_set
from piezo_opt.control.frequency import SQRT_HALF, controller_freqresp_zi
from piezo_opt.control.identification import LoopIdentification, identify_loop
from piezo_opt.control.loop import analyse_loop
from piezo_opt.control.pid import DiscretePID, PIDGains, controller_tf
from piezo_opt.control.robust import analysis_grid, loop_figures, ss_freqresp
from piezo_opt.control.structures import RobustDesign, design_robust
from piezo_opt.plant.protocol import Plant, as_plant, input_range_v
from piezo_opt.signals.excitation import multisine_samples, random_phases

__all__ = [
    "RELAXATION_STEPS",
    "BlackBoxDesign",
    "design_black_box",
    "design_for_plant",
    "relaxation_ladder",
]

#: Margin limits ``(GM dB, PM deg, Ms dB)`` :func:`design_black_box` relaxes to, in turn,
#: when no structure meets the requested ones with a bandwidth above the lowest reference
#: frequency. The last step is the floor: GM 4 dB (a gain error of ×1.6 tolerated), PM 25°
#: and |S| ≤ 10 dB (noise and disturbances amplified at most ×3.2); below it a loop is
#: too close to instability on the identified model set to be a result.
RELAXATION_STEPS: tuple[tuple[float, float, float], ...] = (
    (6.0, 35.0, 7.0),
    (5.0, 30.0, 8.0),
    (4.0, 25.0, 10.0),
)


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
    margin_limits : tuple of float
        ``(GM dB, PM deg, Ms dB)`` the design meets on every model.
    relaxation_step : int
        Step of :func:`relaxation_ladder` used (0: the requested margins).
    warnings : tuple of str
        What a user should know: why the margins were relaxed.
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
    margin_limits: tuple[float, float, float] = (6.0, 45.0, 6.0)
    relaxation_step: int = 0
    warnings: tuple[str, ...] = ()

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
            "margin_limits": {
                "gain_margin_db": self.margin_limits[0],
                "phase_margin_deg": self.margin_limits[1],
                "sensitivity_peak_db": self.margin_limits[2],
            },
            "relaxation_step": self.relaxation_step,
            "warnings": list(self.warnings),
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
        loop = zi * h_fit * controller_freqresp_zi(gains, zi)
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
    below = np.nonzero(t_mag < SQRT_HALF)[0]
    if below.size == 0:
        return float(f[-1])
    j = int(below[0])
    if j == 0:
        return float(f[0])
    ya, yb = 20.0 * np.log10(t_mag[j - 1 : j + 1])
    tt = (ya + 3.0103) / (ya - yb) if ya != yb else 0.0
    return float(10.0 ** (math.log10(f[j - 1]) + tt * math.log10(f[j] / f[j - 1])))


def relaxation_ladder(
    gm_min_db: float, pm_min_deg: float, ms_max_db: float
) -> list[tuple[float, float, float]]:
    """Margin limits tried in turn: the requested ones, then :data:`RELAXATION_STEPS`.

    Each step is taken no stricter than the request (``min`` of the GM and PM, ``max`` of the
    Ms limit); repeated steps are dropped.

    Returns
    -------
    list of (float, float, float)
        ``(GM dB, PM deg, Ms dB)`` per step, the requested limits first.
    """
    out = [(float(gm_min_db), float(pm_min_deg), float(ms_max_db))]
    for gm, pm, ms in RELAXATION_STEPS:
        step = (min(gm, gm_min_db), min(pm, pm_min_deg), max(ms, ms_max_db))
        if step not in out:
            out.append(step)
    return out


def _limits_text(limits: tuple[float, float, float]) -> str:
    gm, pm, ms = limits
    return f"GM >= {gm:g} dB, PM >= {pm:g} deg, Ms <= {ms:g} dB"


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
    relax: bool = True,
) -> BlackBoxDesign:
    """Identify a black-box plant, choose and design its loop, and check it on the plant.

    The structures are designed under the requested margins; when none meets them with a
    bandwidth at least the lowest reference frequency, the margins are relaxed along
    :func:`relaxation_ladder` (:data:`RELAXATION_STEPS`, down to its last step, the floor)
    and the first step where some structure succeeds is used; ``reason`` and ``warnings``
    say which step and why.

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
        Requested margins on every model (dB, deg, dB).
    structures : sequence of str, optional
        Candidates (default ``i``, ``pi``, ``pi_lowpass``, plus ``pi_notch`` with a mode).
    bandwidth_tolerance : float, default 0.2
        Largest relative difference of the measured and designed bandwidth.
    min_mode_shift : float, default 0.1
        Smallest relative mode shift covered (see
        :func:`~piezo_opt.control.identification.identify_loop`).
    relax : bool, default True
        Relax the margins in the steps above; False: the requested margins or an error.

    Returns
    -------
    BlackBoxDesign
        Design, choice, margin step used, checks and timings.

    Raises
    ------
    RuntimeError
        If no structure meets the margins of any step (the message names the best loop and
        margins reached), the model does not explain the data where the loop acts, or the
        bandwidth disagrees with the closed-loop measurement.
    """
    t0 = time.perf_counter()
    idf = identify_loop(plant, seed=seed, min_mode_shift=min_mode_shift)
    fs = plant.fs
    u_range = input_range_v(plant)
    models = idf.models()
    model_list = list(models.values())
    nom = idf.nominal
    mode_hz = nom.modes[0][0] if nom.modes else None
    band = _band_guess_hz(model_list[0], fs)
    if structures is None:
        structures = ["i", "pi", "pi_lowpass"] + (["pi_notch"] if nom.modes else [])
    f_ref, f_min = _reference_band(plant, idf, reference_freqs_hz)
    ladder = relaxation_ladder(gm_min_db, pm_min_deg, ms_max_db)
    if not relax:
        ladder = ladder[:1]
    search = _StructureSearch(model_list, fs, list(structures), u_range, mode_hz, band, f_min)
    choice = _climb_ladder(search, ladder, f_ref, nom.describe())
    t_design = time.perf_counter() - t0
    reason, warnings = _choice_text(choice, len(ladder) - 1, len(models))
    check, measured, t_check = _check_on_plant(plant, idf, choice, seed, bandwidth_tolerance)
    return BlackBoxDesign(
        design=choice.design,
        structure=choice.structure,
        reason=reason,
        candidates=choice.candidates,
        identification=idf,
        models=models,
        model_check=check,
        measured_bandwidth_hz=measured,
        design_time_s=t_design - idf.plant_time_s,
        plant_time_s=idf.plant_time_s,
        check_time_s=t_check,
        margin_limits=choice.limits,
        relaxation_step=choice.step,
        warnings=warnings,
    )


def _reference_band(
    plant: Plant, idf: LoopIdentification, reference_freqs_hz: Sequence[float] | None
) -> tuple[float, float]:
    """Return the lowest reference frequency (0 without references) and the grid start (Hz)."""
    refs = reference_freqs_hz
    if refs is None:
        refs = getattr(plant, "reference_freqs_hz", None)
    f_ref = min(refs) if refs else 0.0
    f_min = 0.5 if not refs else min(0.5, 0.2 * f_ref)
    f_min = min(f_min, 0.5 * float(idf.responses[0].f_hz[0]))
    return f_ref, f_min


@dataclass(frozen=True)
class _StructureSearch:
    """What every step of the margin ladder designs the candidate structures over."""

    models: list[control.StateSpace]
    fs: float
    structures: list[str]
    u_range: tuple[float, float]
    mode_hz: float | None
    band_hz: float
    f_min_hz: float

    def candidates(
        self, limits: tuple[float, float, float]
    ) -> tuple[dict[str, float | str], dict[str, RobustDesign]]:
        """Design every structure under ``limits``: bandwidths (or failures) and designs."""
        candidates: dict[str, float | str] = {}
        designs: dict[str, RobustDesign] = {}
        for st in self.structures:
            try:
                d = design_robust(st, self.models, self.fs, gm_min_db=limits[0],
                                  pm_min_deg=limits[1], ms_max_db=limits[2],
                                  mode_hz=self.mode_hz, band_hz=self.band_hz,
                                  f_min_hz=self.f_min_hz)  # fmt: skip
            except (RuntimeError, ValueError) as exc:
                candidates[st] = f"failed: {exc}"
                continue
            candidates[st] = d.bandwidth_hz
            designs[st] = d
        return candidates, designs


@dataclass(frozen=True)
class _Choice:
    """The step of the margin ladder used and the structure chosen there."""

    limits: tuple[float, float, float]
    step: int
    structure: str
    design: FeedbackDesign
    candidates: dict[str, float | str]
    history: tuple[str, ...]  # why each step before this one failed


def _climb_ladder(
    search: _StructureSearch,
    ladder: list[tuple[float, float, float]],
    f_ref: float,
    model_text: str,
) -> _Choice:
    """Try the margin steps in turn; return the first whose loop reaches ``f_ref`` (Hz).

    At each step the highest nominal bandwidth wins (a simpler structure within 5 % of it
    is preferred) and is verified on every model. RuntimeError (naming the best loop) when
    no step works.
    """
    lo, hi = search.u_range
    history: list[str] = []
    best: tuple[float, str, tuple[float, float, float], FeedbackDesign] | None = None
    for limits in ladder:
        candidates, designs = search.candidates(limits)
        if not designs:
            history.append(f"{_limits_text(limits)}: no structure meets them")
            continue
        best_bw = max(d.bandwidth_hz for d in designs.values())
        chosen = next(
            s
            for s in search.structures
            if s in designs and designs[s].bandwidth_hz >= 0.95 * best_bw
        )
        robust = designs[chosen]
        robust = replace(robust, gains=replace(robust.gains, u_min_v=lo, u_max_v=hi))
        try:
            design = _feedback_design(robust, search.models, limits)
        except RuntimeError as exc:
            history.append(f"{_limits_text(limits)}: {exc}")
            continue
        if best is None or design.bandwidth_hz > best[0]:
            best = (design.bandwidth_hz, chosen, limits, design)
        if design.bandwidth_hz < f_ref:
            history.append(
                f"{_limits_text(limits)}: the best loop ({chosen}, "
                f"{design.bandwidth_hz:.3g} Hz) is slower than the lowest reference "
                f"frequency {f_ref:g} Hz"
            )
            continue
        step = ladder.index(limits)
        return _Choice(limits, step, chosen, design, candidates, tuple(history))
    raise _ladder_failure(best, history, ladder, f_ref, model_text)


def _ladder_failure(
    best: tuple[float, str, tuple[float, float, float], FeedbackDesign] | None,
    history: list[str],
    ladder: list[tuple[float, float, float]],
    f_ref: float,
    model_text: str,
) -> RuntimeError:
    """Return the error saying why no step of the ladder gave a loop (and the best one)."""
    tried = "; ".join(history)
    if best is None:
        return RuntimeError(
            f"no loop structure meets the margins on the identified models "
            f"({model_text}) at any step down to the floor "
            f"{_limits_text(ladder[-1])}: {tried}"
        )
    bw, st_best, lim_best, d_best = best
    return RuntimeError(
        f"no loop meets the margins with a bandwidth above the lowest reference frequency "
        f"at any step down to the floor {_limits_text(ladder[-1])} on the identified models "
        f"({model_text}): the best loop ({st_best}, {bw:.3g} Hz under "
        f"{_limits_text(lim_best)}, reaching GM {d_best.worst_gain_margin_db:.3g} dB, "
        f"PM {d_best.worst_phase_margin_deg:.3g} deg, "
        f"Ms {d_best.worst_sensitivity_peak_db:.3g} dB) is slower than the lowest "
        f"reference frequency {f_ref:g} Hz"
    )


def _choice_text(choice: _Choice, n_steps: int, n_models: int) -> tuple[str, tuple[str, ...]]:
    """Return the ``reason`` of the choice and the ``warnings`` (a relaxed margin step)."""
    others = ", ".join(
        f"{s} {v:.3g} Hz" if isinstance(v, float) else f"{s} failed"
        for s, v in choice.candidates.items()
    )
    reason = (
        f"{choice.structure}: the highest nominal bandwidth ({choice.design.bandwidth_hz:.3g} "
        f"Hz) meeting {_limits_text(choice.limits)} on all {n_models} identified models (a "
        f"simpler structure within 5 % is preferred; candidates: {others})"
    )
    warnings: tuple[str, ...] = ()
    if choice.step > 0:
        note = (
            f"the loop margins were relaxed to step {choice.step} of {n_steps} "
            f"({_limits_text(choice.limits)}) because the requested ones could not be met: "
            + "; ".join(choice.history)
        )
        reason = f"{reason}; {note}"
        warnings = (note,)
    return reason, warnings


def _check_on_plant(
    plant: Plant,
    idf: LoopIdentification,
    choice: _Choice,
    seed: int | None,
    bandwidth_tolerance: float,
) -> tuple[float, float, float]:
    """Check the chosen loop on the plant's data and in closed loop on the plant.

    Returns the model check, the measured bandwidth (Hz) and the measurement's wall time
    (s); RuntimeError if the model does not explain the data where the loop acts or the
    measured bandwidth is off by more than ``bandwidth_tolerance``.
    """
    design = choice.design
    check, f_check = _model_check(idf, design.gains)
    if check >= 1.0:
        raise RuntimeError(
            f"the identified model ({idf.nominal.describe()}) does not explain the plant where "
            f"the loop acts: (|ΔP| + 2σ)/|P̂|·|T̂| = {check:.3g} >= 1 at {f_check:.4g} Hz"
        )
    t1 = time.perf_counter()
    measured = _closed_loop_bandwidth(plant, design.gains, idf, design.bandwidth_hz, seed)
    t_check = time.perf_counter() - t1
    if abs(measured / design.bandwidth_hz - 1.0) > bandwidth_tolerance:
        raise RuntimeError(
            f"the {choice.structure} loop's bandwidth measured on the plant ({measured:.3g} Hz) "
            f"differs from the designed {design.bandwidth_hz:.3g} Hz by more than "
            f"{100 * bandwidth_tolerance:.0f} %"
        )
    return check, measured, t_check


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
