"""Generalisation: every controller at run 1 on trajectories the offline network never saw.

The offline network of :func:`piezo_opt.studies.reproduce.prepare` is trained on the Table III
sines. This study runs it, once and with no learning on them, on references absent from that
training (:func:`unseen_trajectories`), beside the other controllers:

* ``PID`` — the feedback loop alone;
* ``IFF+FB`` — the identified inverse MPI feedforward with the PID (its model never saw these
  references either);
* ``OfflineRBFNN+FB`` — the offline network as feedforward with the PID;
* ``OfflineMemoryFF+FB`` — the memory feedforward (:mod:`piezo_opt.models.memory`: a linear
  tail over play operators of the reference plus a residual network), when the study has one;
* ``ILC+FB`` — plain periodic ILC (:class:`~piezo_opt.learning.ilc.PeriodicILC`): at run 1 it
  has never run the reference, its feedforward is zero and it *is* the PID (reported as such);
  after ``n_runs`` runs of learning on the reference it shows what learning on it reaches.

The targets (docs/design.md §9): on every unseen trajectory the offline feedforward's e_rms is
at most IFF+FB's and at most half the PID's; each offline row gets its verdicts. Metrics are
over the last period (the last supercycle of a period that is not a whole number of samples);
on a raster scan over the central 80 % of each line of the last period only
(:func:`~piezo_opt.signals.raster_scan.central_line_mask`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from piezo_opt.closed_loop import TrackingResult, simulate
from piezo_opt.learning.ilc import PeriodicILC, filter_for_trajectory
from piezo_opt.paper import TABLE3_FREQS_HZ, table3_periods
from piezo_opt.plant.protocol import Plant, reference_range_um
from piezo_opt.signals import trajectories
from piezo_opt.signals.raster_scan import central_line_mask, raster
from piezo_opt.signals.trajectories import Trajectory

__all__ = [
    "AMPLITUDE_SCALES",
    "CHECK_POLYNOMIAL_PERIOD_S",
    "CHECK_RASTER_LINE_RATE_HZ",
    "CHECK_SINE_FREQS_HZ",
    "CONTROLLERS",
    "LINE_FRACTION",
    "MEMORY_ROW",
    "OFFSET_SHIFTS",
    "RASTER_LINE_RATES_HZ",
    "UNSEEN_SINE_FREQS_HZ",
    "GeneralisationResult",
    "UnseenCase",
    "check_trajectories",
    "evaluate_unseen",
    "format_generalisation",
    "markdown_generalisation",
    "mid_frequency",
    "sine_variants",
    "unseen_trajectories",
]

Progress = Callable[[str], None]

#: Sine frequencies (Hz) absent from the Table III training (1, 10, 50, 100 Hz).
UNSEEN_SINE_FREQS_HZ: tuple[float, ...] = (3.0, 30.0, 70.0)

#: Raster line rates (Hz, trace/retrace pairs per second,
#: :func:`~piezo_opt.signals.raster_scan.raster`).
RASTER_LINE_RATES_HZ: tuple[float, ...] = (10.0, 50.0)

#: Amplitudes of the sine variants, × the Table III amplitude (half the reference range).
AMPLITUDE_SCALES: tuple[float, ...] = (0.5, 1.5)

#: Offsets of the sine variants: the centre of the reference range moved by these × the Table III
#: amplitude.
OFFSET_SHIFTS: tuple[float, ...] = (-0.5, 0.0, 0.5)

#: Sine frequencies (Hz) of :func:`check_trajectories`.
CHECK_SINE_FREQS_HZ: tuple[float, ...] = (5.0, 20.0, 80.0)

#: Period (s) of the polynomial profile of :func:`check_trajectories`.
CHECK_POLYNOMIAL_PERIOD_S = 0.05

#: Raster line rate (Hz) of :func:`check_trajectories`.
CHECK_RASTER_LINE_RATE_HZ = 25.0

#: Scored fraction of each raster line (the turnarounds are left out).
LINE_FRACTION = 0.8

#: Row of the memory feedforward (:mod:`piezo_opt.models.memory`).
MEMORY_ROW = "OfflineMemoryFF+FB"

#: Controllers of the table, in order; ``ILC+FB`` is at run 1, the learned ILC is its own row;
#: :data:`MEMORY_ROW` runs when the study context has a memory feedforward.
CONTROLLERS: tuple[str, ...] = ("PID", "IFF+FB", "OfflineRBFNN+FB", MEMORY_ROW, "ILC+FB")

#: The offline rows judged by the targets: verdict prefix → row.
OFFLINE_ROWS: dict[str, str] = {"offline": "OfflineRBFNN+FB", "memory": MEMORY_ROW}

#: Headers of the verdicts in the tables.
_VERDICT_HEADERS = {
    "offline_le_iff_fb": "Offline ≤ IFF+FB",
    "offline_le_half_pid": "Offline ≤ ½ PID",
    "memory_le_iff_fb": "Memory ≤ IFF+FB",
    "memory_le_half_pid": "Memory ≤ ½ PID",
}

#: Key of the ILC+FB run after learning on the trajectory.
ILC_LEARNED = "ILC+FB learned"


@dataclass(frozen=True, eq=False)
class UnseenCase:
    """One unseen reference and the samples its error is scored on.

    Attributes
    ----------
    key : str
        Name of the case (the key of the metrics).
    trajectory : Trajectory
        The reference (µm) at the plant's rate; its ``period_s`` is a whole number of samples
        where a supercycle exists (:func:`~trajectories.supercycle`).
    window : numpy.ndarray of bool
        Samples the metrics use (the last period; on a raster its lines' central part).
    periods_per_cycle : int
        Periods of the reference in ``trajectory.period_s`` (1, or the supercycle's).
    note : str
        What the case is (amplitude, offset, window) in words.
    """

    key: str
    trajectory: Trajectory
    window: np.ndarray
    periods_per_cycle: int
    note: str


def mid_frequency(freqs_hz: Sequence[float]) -> float:
    """Return the median Table III frequency (Hz), the upper of the two middle ones if even.

    The default 1, 10, 50, 100 Hz give 50 Hz.
    """
    fs = sorted(float(f) for f in freqs_hz)
    if not fs:
        raise ValueError("freqs_hz must hold at least one frequency")
    return fs[len(fs) // 2]


def _periodic_case(
    key: str,
    build: Callable[[int], Trajectory],
    period_s: float,
    fs_hz: float,
    periods: Callable[[float], int],
    note: str,
    *,
    lines: bool = False,
) -> UnseenCase:
    """Build a case from ``build(n_periods)``; a period of fractional samples gets a supercycle."""
    k = trajectories.supercycle_periods(period_s, fs_hz)
    traj = trajectories.supercycle(build(k * periods(1.0 / (k * period_s))))
    window = traj.last_period_mask()
    if lines:
        window = window & central_line_mask(traj, LINE_FRACTION)
    if k > 1:
        n = round(traj.period_s * fs_hz)
        note += f"; supercycle of {k} periods ({n} samples)"
    return UnseenCase(key, traj, window, k, note)


def _full_range(plant: Plant) -> tuple[float, float, str]:
    """Return the reference range (µm) of a plant and its text."""
    lo, hi = reference_range_um(plant)
    return lo, hi, f"{lo:.3g}–{hi:.3g} µm"


def _sine_case(
    plant: Plant,
    freq_hz: float,
    periods: Callable[[float], int],
    *,
    variant: tuple[str, float, float, str] | None = None,
) -> UnseenCase:
    """Return a sine over the reference range, or a variant ``(key, offset, amp, note)``."""
    lo, hi, full = _full_range(plant)
    key, offset, amp, note = variant or (
        f"sine {freq_hz:g} Hz",
        0.5 * (lo + hi),
        0.5 * (hi - lo),
        full,
    )
    return _periodic_case(
        key,
        lambda n: trajectories.sine(
            freq_hz,
            offset_um=offset,
            amplitude_um=amp,
            n_periods=n,
            fs_hz=plant.fs,
            stroke_um=(lo, hi),
        ),
        1.0 / freq_hz,
        plant.fs,
        periods,
        note,
    )


def _polynomial_case(plant: Plant, period_s: float, periods: Callable[[float], int]) -> UnseenCase:
    """Return the 4th-order profile of Fig. 9 of period ``period_s`` (s) over the range."""
    lo, hi, full = _full_range(plant)
    return _periodic_case(
        f"polynomial T = {period_s:g} s",
        lambda n: trajectories.polynomial(
            period_s=period_s,
            low_um=lo,
            high_um=hi,
            n_periods=n,
            fs_hz=plant.fs,
            stroke_um=(lo, hi),
        ),
        period_s,
        plant.fs,
        periods,
        f"4th-order profile of Fig. 9, {full}",
    )


def _raster_case(plant: Plant, rate_hz: float, periods: Callable[[float], int]) -> UnseenCase:
    """Return a raster at ``rate_hz`` lines (Hz) over the range, its central lines scored."""
    lo, hi, full = _full_range(plant)
    return _periodic_case(
        f"raster {rate_hz:g} Hz lines",
        lambda n: raster(
            rate_hz,
            offset_um=0.5 * (lo + hi),
            amplitude_um=0.5 * (hi - lo),
            n_periods=n,
            fs_hz=plant.fs,
            stroke_um=(lo, hi),
        ),
        1.0 / rate_hz,
        plant.fs,
        periods,
        f"{full}, error over the central {LINE_FRACTION:.0%} of each line",
        lines=True,
    )


def sine_variants(
    plant: Plant,
    freq_hz: float,
    *,
    amplitude_scales: Sequence[float] = AMPLITUDE_SCALES,
    offset_shifts: Sequence[float] = OFFSET_SHIFTS,
) -> tuple[list[tuple[str, float, float, str]], dict[str, str]]:
    """Return the sine variants at ``freq_hz`` (Hz) that fit in the plant's reference range.

    Every amplitude ``scale × A0`` and offset ``centre + shift × A0`` of the Table III sine
    (amplitude ``A0`` half the reference range, centred on it) is kept when it stays within
    the reference range, the range the offline network was trained on and which the plant's
    stroke holds. On the default 10–90 µm, × 0.5 fits at the three offsets (10–50, 30–70,
    50–90 µm) and × 1.5 (± 60 µm, 120 µm of travel) at none: the Table III sine already spans
    the whole range.

    Returns
    -------
    kept : list of (str, float, float, str)
        ``(key, offset_um, amplitude_um, note)`` of each variant that fits.
    skipped : dict
        ``{key: reason}`` of the others.
    """
    lo, hi = reference_range_um(plant)
    a0, centre = 0.5 * (hi - lo), 0.5 * (lo + hi)
    kept, skipped = [], {}
    for scale in amplitude_scales:
        for shift in offset_shifts:
            amp, offset = float(scale) * a0, centre + float(shift) * a0
            key = f"sine {freq_hz:g} Hz, amplitude ×{scale:g}" + (
                f", offset {shift * 100:+.0f} %" if shift else ""
            )
            span = f"{offset - amp:.3g}–{offset + amp:.3g} µm"
            if offset - amp < lo - 1e-9 or offset + amp > hi + 1e-9:
                skipped[key] = (
                    f"spans {span}, outside the reference range {lo:.3g}–{hi:.3g} µm the "
                    "network is trained on"
                )
                continue
            note = f"{span} (amplitude {amp:.3g} µm, offset {offset:.3g} µm)"
            kept.append((key, offset, amp, note))
    return kept, skipped


def unseen_trajectories(
    plant: Plant,
    *,
    freqs_hz: Sequence[float] = TABLE3_FREQS_HZ,
    periods: Callable[[float], int] | None = None,
    quick: bool = False,
) -> tuple[list[UnseenCase], dict[str, str]]:
    """Return the references of the generalisation study on a plant, and those left out.

    * sines at :data:`UNSEEN_SINE_FREQS_HZ` over the reference range (as Table III's);
    * the sine variants of :func:`sine_variants` at :func:`mid_frequency` of ``freqs_hz``;
    * the 4th-order polynomial profile of Fig. 9 (period ``2 / max(freqs_hz)``, over the
      reference range);
    * raster scans (:func:`~piezo_opt.signals.raster_scan.raster`, 10 % of each line in
      turnarounds) at :data:`RASTER_LINE_RATES_HZ` lines over the reference range, scored on
      the central :data:`LINE_FRACTION` of each line.

    Quick mode keeps the 70 Hz sine (a supercycle), the variant at the upper offset and the
    50 Hz raster.

    Parameters
    ----------
    plant : Plant
        The plant (its ``fs`` and ``reference_range_um``).
    freqs_hz : sequence of float
        The Table III (training) frequencies (Hz).
    periods : callable, optional
        ``periods(cycle_hz) -> int``: whole cycles each reference runs (the last is scored);
        default at least 2 covering 0.1 s. A cycle is a period, or the supercycle where a
        period is not a whole number of samples (7 periods of 70 Hz at 20 kHz).
    quick : bool
        Three references instead of eleven.

    Returns
    -------
    cases : list of UnseenCase
        The references, in the order above.
    skipped : dict
        ``{key: reason}`` of variants that do not fit the reference range.
    """
    periods = periods or table3_periods
    trained = {float(f) for f in freqs_hz}
    sine_freqs = [f for f in UNSEEN_SINE_FREQS_HZ if f not in trained]
    f_mid = mid_frequency(freqs_hz)
    variants, skipped = sine_variants(plant, f_mid)
    rates = list(RASTER_LINE_RATES_HZ)
    if quick:
        sine_freqs = [f for f in sine_freqs if f == max(sine_freqs)]
        variants = variants[-1:]
        rates = rates[-1:]
    cases = [_sine_case(plant, f, periods) for f in sine_freqs]
    cases += [_sine_case(plant, f_mid, periods, variant=v) for v in variants]
    if not quick:
        cases.append(_polynomial_case(plant, 2.0 / max(freqs_hz), periods))
    cases += [_raster_case(plant, rate, periods) for rate in rates]
    return cases, skipped


def check_trajectories(
    plant: Plant,
    *,
    periods: Callable[[float], int] | None = None,
) -> tuple[list[UnseenCase], dict[str, str]]:
    """Return a second set of unseen references, for a check no design choice has seen.

    The memory feedforward's basis (:mod:`piezo_opt.models.memory`) was chosen while looking at
    :func:`unseen_trajectories`; this set was fixed before anything was measured on it and
    is used to choose nothing:

    * sines at :data:`CHECK_SINE_FREQS_HZ` over the reference range;
    * the 20 Hz sine at amplitude ×0.75 with the offset moved by −25, 0 and +25 % of Table
      III's amplitude; the 10 Hz sine at amplitude ×0.25, centred;
    * the 4th-order polynomial profile of period :data:`CHECK_POLYNOMIAL_PERIOD_S`;
    * a raster scan at :data:`CHECK_RASTER_LINE_RATE_HZ` lines (central 80 % of each line).

    Parameters
    ----------
    plant : Plant
        The plant (its ``fs`` and ``reference_range_um``).
    periods : callable, optional
        As :func:`unseen_trajectories`.

    Returns
    -------
    cases : list of UnseenCase
        The references, in the order above.
    skipped : dict
        ``{key: reason}`` of variants that do not fit the reference range.
    """
    periods = periods or table3_periods
    v20, skipped = sine_variants(
        plant, 20.0, amplitude_scales=(0.75,), offset_shifts=(-0.25, 0.0, 0.25)
    )
    v10, skipped10 = sine_variants(plant, 10.0, amplitude_scales=(0.25,), offset_shifts=(0.0,))
    skipped.update(skipped10)
    cases = [_sine_case(plant, f, periods) for f in CHECK_SINE_FREQS_HZ]
    cases += [_sine_case(plant, 20.0, periods, variant=v) for v in v20]
    cases += [_sine_case(plant, 10.0, periods, variant=v) for v in v10]
    cases.append(_polynomial_case(plant, CHECK_POLYNOMIAL_PERIOD_S, periods))
    cases.append(_raster_case(plant, CHECK_RASTER_LINE_RATE_HZ, periods))
    return cases, skipped


@dataclass(frozen=True)
class GeneralisationResult:
    """Every controller on references absent from the training (:func:`evaluate_unseen`).

    Attributes
    ----------
    trajectories : dict
        Per case key: ``controllers[name] = {e_rms_um, e_max_um, saturated_fraction}`` (µm;
        saturated samples of the whole record, -) for :data:`CONTROLLERS` present and
        ``'ILC+FB learned'`` (None with ``ilc_note`` when the ILC cannot run), ``verdicts``
        (``offline_le_iff_fb``, ``offline_le_half_pid``, and the memory row's), ``note``,
        ``period_samples`` and ``periods_per_cycle``.
    targets : dict
        Each verdict over all cases (met on every one).
    ilc_runs : int
        Runs of the ILC on each case.
    line_fraction : float
        Scored fraction of each raster line (-).
    skipped : dict
        ``{key: reason}`` of references left out.
    """

    trajectories: dict[str, dict[str, Any]]
    targets: dict[str, bool]
    ilc_runs: int
    line_fraction: float
    skipped: dict[str, str]

    def to_dict(self) -> dict[str, Any]:
        """Plain data (the ``generalisation`` entry of ``metrics.json``)."""
        return {
            "trajectories": self.trajectories,
            "targets": self.targets,
            "ilc_runs": self.ilc_runs,
            "line_fraction": self.line_fraction,
            "skipped": self.skipped,
        }


def _plain(metrics: GeneralisationResult | Mapping[str, Any]) -> Mapping[str, Any]:
    return metrics.to_dict() if isinstance(metrics, GeneralisationResult) else metrics


def _cell(result: TrackingResult) -> dict[str, float]:
    return {
        "e_rms_um": result.e_rms_um,
        "e_max_um": result.e_max_um,
        "saturated_fraction": result.n_saturated / result.u.size,
    }


def evaluate_unseen(
    ctx: Any,
    cases: Sequence[UnseenCase],
    *,
    n_runs: int,
    skipped: dict[str, str] | None = None,
    progress: Progress | None = None,
) -> GeneralisationResult:
    """Run every controller at run 1 on each case, and ILC+FB after ``n_runs`` runs on it.

    Parameters
    ----------
    ctx : StudyContext
        From :func:`piezo_opt.studies.reproduce.prepare` (its ``plant``, ``pid()``,
        ``baselines``, ``network``, ``seed`` and identified loop models are used).
    cases : sequence of UnseenCase
        From :func:`unseen_trajectories`.
    n_runs : int
        Runs of the ILC on each case; its table after them is then tracked once more.
    skipped : dict, optional
        ``{key: reason}`` of references left out, copied into the result.
    progress : callable, optional
        Receives one line per case.

    Returns
    -------
    GeneralisationResult
        Per case the errors of every controller (µm) and the targets' verdicts; the
        verdicts over all cases.
    """
    if not (isinstance(n_runs, (int, np.integer)) and n_runs >= 1):
        raise ValueError(f"n_runs must be a positive integer, got {n_runs!r}")
    plant, seed = ctx.plant, ctx.seed
    loop_models = ctx.learning_models or ctx.models
    out: dict[str, Any] = {}
    for case in cases:
        traj, window = case.trajectory, case.window
        if progress is not None:
            progress(f"  {case.key}")

        def track(ff: Any, traj: Trajectory = traj, window: np.ndarray = window) -> TrackingResult:
            return simulate(plant, traj, ff, ctx.pid(), seed=seed, window=window)

        cells = {
            "PID": _cell(track(None)),
            "IFF+FB": _cell(track(ctx.baselines.iff_fb.feedforward(traj))),
            "OfflineRBFNN+FB": _cell(track(ctx.network)),
        }
        if getattr(ctx, "memory_network", None) is not None:
            cells[MEMORY_ROW] = _cell(track(ctx.memory_network))
        cells["ILC+FB"] = dict(cells["PID"])  # run 1: no feedforward yet, the PID alone
        entry: dict[str, Any] = {
            "note": case.note,
            "period_samples": round(traj.period_s * traj.fs_hz),
            "periods_per_cycle": case.periods_per_cycle,
        }
        try:
            filt, _ = filter_for_trajectory(traj, loop_models, ctx.pid())
            ilc = PeriodicILC(n_runs, learning_filter=filt, fresh_noise=False)
            ilc.run(plant, traj, ctx.pid(), seed=seed)
            cells[ILC_LEARNED] = _cell(track(ilc.feedforward_))
        except ValueError as exc:
            cells[ILC_LEARNED] = None
            entry["ilc_note"] = f"n/a: {exc}"
        entry["controllers"] = cells
        entry["verdicts"] = _verdicts(cells)
        out[case.key] = entry
    names = [n for n in _VERDICT_HEADERS if out and all(n in e["verdicts"] for e in out.values())]
    targets = {name: all(e["verdicts"][name] for e in out.values()) for name in names}
    return GeneralisationResult(
        trajectories=out,
        targets=targets,
        ilc_runs=int(n_runs),
        line_fraction=LINE_FRACTION,
        skipped=dict(skipped or {}),
    )


def _verdicts(cells: dict[str, Any]) -> dict[str, bool]:
    """``<prefix>_le_iff_fb`` and ``<prefix>_le_half_pid`` of each offline row present."""
    iff, pid = cells["IFF+FB"]["e_rms_um"], cells["PID"]["e_rms_um"]
    out = {}
    for prefix, row in OFFLINE_ROWS.items():
        if row in cells:
            e = cells[row]["e_rms_um"]
            out[f"{prefix}_le_iff_fb"] = bool(e <= iff)
            out[f"{prefix}_le_half_pid"] = bool(e <= 0.5 * pid)
    return out


def _rms(cell: dict[str, float] | None) -> str:
    return "n/a" if cell is None else f"{cell['e_rms_um']:.4f}"


def _columns(metrics: Mapping[str, Any]) -> list[tuple[str, str]]:
    """``(key, header)`` of the table's controller columns."""
    runs = metrics["ilc_runs"]
    present = [
        c
        for c in CONTROLLERS
        if all(c in e["controllers"] for e in metrics["trajectories"].values())
    ]
    return [(c, c + (" (run 1)" if c == "ILC+FB" else "")) for c in present] + [
        (ILC_LEARNED, f"ILC+FB after {runs} runs")
    ]


def _verdict_names(metrics: Mapping[str, Any]) -> list[str]:
    """Return the verdicts every trajectory of the table has, in header order."""
    entries = list(metrics["trajectories"].values())
    return [n for n in _VERDICT_HEADERS if entries and all(n in e["verdicts"] for e in entries)]


def markdown_generalisation(metrics: GeneralisationResult | Mapping[str, Any]) -> str:
    """Return the generalisation table as Markdown: e_rms (µm), the targets' verdicts.

    ``metrics`` is :func:`evaluate_unseen` output or its plain form (``metrics.json``'s
    ``generalisation`` entry).
    """
    metrics = _plain(metrics)
    cols, verdicts = _columns(metrics), _verdict_names(metrics)
    lines = [
        "| trajectory | "
        + " | ".join([h for _, h in cols] + [_VERDICT_HEADERS[n] for n in verdicts])
        + " |",
        "|---|" + "---:|" * len(cols) + ":-:|" * len(verdicts),
    ]
    for key, e in metrics["trajectories"].items():
        cells = [_rms(e["controllers"][c]) for c, _ in cols]
        marks = ["yes" if e["verdicts"][n] else "**no**" for n in verdicts]
        lines.append(f"| {key} | " + " | ".join(cells + marks) + " |")
    return "\n".join(lines)


def format_generalisation(metrics: GeneralisationResult | Mapping[str, Any]) -> str:
    """Return the generalisation table as plain text, with the targets met / NOT met.

    ``metrics`` is :func:`evaluate_unseen` output or its plain form.
    """
    metrics = _plain(metrics)
    cols, verdicts = _columns(metrics), _verdict_names(metrics)
    width = max(len(k) for k in metrics["trajectories"]) if metrics["trajectories"] else 10
    head = f"{'trajectory':<{width}} " + " ".join(f"{h:>22}" for _, h in cols)
    lines = [head + "".join(f" {_VERDICT_HEADERS[n]:>16}" for n in verdicts)]
    for key, e in metrics["trajectories"].items():
        cells = " ".join(f"{_rms(e['controllers'][c]):>22}" for c, _ in cols)
        marks = "".join(f" {'met' if e['verdicts'][n] else 'NOT met':>16}" for n in verdicts)
        lines.append(f"{key:<{width}} {cells}{marks}")
    lines.append("(e_rms in µm at run 1 except the learned ILC; raster: central lines only)")
    for key, e in metrics["trajectories"].items():
        if "ilc_note" in e:
            lines.append(f"{key}: ILC+FB {e['ilc_note']}")
        sat = {
            c: v["saturated_fraction"]
            for c, v in e["controllers"].items()
            if v and v["saturated_fraction"] > 0 and c != "ILC+FB"
        }
        if sat:
            lines.append(f"{key}: saturated " + ", ".join(f"{c} {f:.1%}" for c, f in sat.items()))
    for key, reason in metrics["skipped"].items():
        lines.append(f"not run: {key}: {reason}")
    t = metrics["targets"]
    for prefix, row in OFFLINE_ROWS.items():
        if f"{prefix}_le_iff_fb" in t:
            lines.append(
                f"targets: {row} ≤ IFF+FB on every trajectory "
                f"{'met' if t[f'{prefix}_le_iff_fb'] else 'NOT met'}; ≤ 0.5 × PID on every "
                f"trajectory {'met' if t[f'{prefix}_le_half_pid'] else 'NOT met'}"
            )
    return "\n".join(lines)
