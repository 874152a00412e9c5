"""What a study's numbers may show instead of the controllers: stroke, slew and saturation."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from piezo_opt.paper import REFERENCE_RANGE_UM

__all__ = [
    "SATURATION_WARNING_FRACTION",
    "saturation_warnings",
    "slew_warnings",
    "stroke_warnings",
]

#: Fraction of saturated samples of a Table III run above which the study warns.
SATURATION_WARNING_FRACTION = 0.05


def saturation_warnings(saturated_fraction: dict[str, dict[str, float]]) -> list[str]:
    """Warn where every controller saturates at a frequency: the reference, not the control.

    Parameters
    ----------
    saturated_fraction : dict
        ``[controller][f"{f:g}"]`` fraction of saturated samples (-).

    Returns
    -------
    list of str
        One line per frequency at which every controller with feedback saturates on more
        than :data:`SATURATION_WARNING_FRACTION` of its samples.
    """
    out = []
    with_fb = {c: v for c, v in saturated_fraction.items() if c != "IFF"}
    if not with_fb:
        return out
    for f in next(iter(with_fb.values())):
        worst = {c: v[f] for c, v in with_fb.items()}
        if min(worst.values()) > SATURATION_WARNING_FRACTION:
            out.append(
                f"at {f} Hz every controller saturates on at least {min(worst.values()):.0%} "
                "of the samples: the reference reaches the edge of what the input range gives "
                "(declare a reference_range_um the plant can follow)"
            )
    return out


def stroke_warnings(
    stroke_um: float, reference_um: tuple[float, float] = REFERENCE_RANGE_UM
) -> list[str]:
    """Warn when the references (Table III sine, polynomial) do not fit the plant's stroke.

    Parameters
    ----------
    stroke_um : float
        The plant's measured stroke (µm) over its input range.
    reference_um : tuple of float
        ``(low, high)`` span of the references (µm).

    Returns
    -------
    list of str
        One line if the references reach beyond 95 % of the stroke or span under a quarter
        of it, else none.
    """
    r_lo, r_hi = reference_um
    if r_hi > 0.95 * stroke_um:
        return [
            f"the references span {r_lo:.3g}–{r_hi:.3g} µm but the plant's measured stroke is "
            f"{stroke_um:.3g} µm: the control saturates and the errors show the stroke, not "
            "the controllers (see saturated_fraction)"
        ]
    if r_hi - r_lo < 0.25 * stroke_um:
        return [
            f"the references span {r_lo:.3g}–{r_hi:.3g} µm, under a quarter of the plant's "
            f"measured stroke {stroke_um:.3g} µm: the studies see a small part of its hysteresis"
        ]
    return []


def slew_warnings(
    model: Any,
    fs_hz: float,
    freqs_hz: Sequence[float],
    u_range_v: tuple[float, float],
    slope_um_per_v: float,
    reference_um: tuple[float, float] = REFERENCE_RANGE_UM,
) -> list[str]:
    """Warn when a Table III sine needs more input amplitude than the range allows.

    The sine of amplitude A (µm) at f needs about ``A / (k·|P̂(f)/P̂(0)|)`` V of input
    amplitude: ``k`` the plant's large-signal slope (µm/V, its stroke over the input range),
    ``P̂`` the nominal loop model (u V → y µm) for the frequency shape. Around mid-range at
    most ``(hi − lo)/2`` is there.

    Parameters
    ----------
    model : control.TransferFunction
        Nominal discrete loop model u (V) → y (µm), sampled at ``fs_hz``.
    fs_hz : float
        Sample rate (Hz).
    freqs_hz : sequence of float
        Table III frequencies (Hz).
    u_range_v : tuple of float
        Input range (V).
    slope_um_per_v : float
        Large-signal slope (µm/V).
    reference_um : tuple of float
        ``(low, high)`` span of the references (µm).

    Returns
    -------
    list of str
        One line per frequency whose sine needs more than the input range.
    """
    out = []
    half_range = 0.5 * (u_range_v[1] - u_range_v[0])
    dc = float(np.abs(model(1.0)))
    for f in freqs_hz:
        amp_um = 0.5 * (reference_um[1] - reference_um[0])
        shape = float(np.abs(model(np.exp(2j * np.pi * float(f) / fs_hz)))) / dc
        gain = slope_um_per_v * shape
        need_v = amp_um / gain if gain > 0 else math.inf
        if need_v > half_range:
            out.append(
                f"the {f:g} Hz reference (±{amp_um:.3g} µm) needs about ±{need_v:.3g} V of input "
                f"({slope_um_per_v:.3g} µm/V large-signal slope, loop model at {f:g} Hz "
                f"{shape:.3g} of its DC gain), more than the ±{half_range:.3g} V the input "
                "range allows: the control saturates at that frequency whatever the controller"
            )
    return out
