"""The studies' references on a plant: Table III sines and Fig. 9 profiles, settled periods."""

from __future__ import annotations

import math
from typing import Any

from piezo_opt.plant.protocol import Plant, reference_range_um
from piezo_opt.signals import trajectories

__all__ = [
    "loop_settled_periods",
    "reference_polynomial",
    "reference_sine",
]


def reference_sine(plant: Plant, freq_hz: float, **kwargs: Any) -> trajectories.Trajectory:
    """Return the Table III sine at ``freq_hz`` (Hz) on a plant, spanning its reference range.

    ``trajectories.sine`` between the plant's ``reference_range_um`` (default 10–90 µm:
    the paper's 50 − 40·cos(2πft)) at the plant's sample rate; ``kwargs`` go to it
    (``n_periods``, ``duration_s``).
    """
    lo, hi = reference_range_um(plant)
    span = hi - lo
    return trajectories.sine(
        freq_hz,
        offset_um=0.5 * (lo + hi),
        amplitude_um=0.5 * span,
        fs_hz=plant.fs,
        stroke_um=(min(0.0, lo - span), max(100.0, hi + span)),
        **kwargs,
    )


def reference_polynomial(plant: Plant, period_s: float, n_periods: int) -> trajectories.Trajectory:
    """Return the polynomial profile (Fig. 9) of period ``period_s`` (s) on a plant's range."""
    lo, hi = reference_range_um(plant)
    span = hi - lo
    return trajectories.polynomial(
        period_s=period_s,
        low_um=lo,
        high_um=hi,
        n_periods=n_periods,
        fs_hz=plant.fs,
        stroke_um=(min(0.0, lo - span), max(100.0, hi + span)),
    )


def loop_settled_periods(loop: dict[str, Any], freq_hz: float, at_least: int) -> int:
    """Return the whole periods a reference needs, from a loop report alone.

    :func:`~piezo_opt.studies.reproduce.context.settled_periods` on the loop report
    (``StudyContext.loop``).

    Parameters
    ----------
    loop : dict
        How a black-box plant's loop was identified (its ``identification.settling_s``, s);
        empty for a plant with its own model.
    freq_hz : float
        Frequency of the reference (Hz).
    at_least : int
        Fewest periods.

    Returns
    -------
    int
        Whole periods.
    """
    settling_s = float(loop.get("identification", {}).get("settling_s") or 0.0)
    if settling_s <= 0.0:
        return int(at_least)
    return max(int(at_least), math.ceil((2.0 * settling_s + 1.0 / freq_hz) * freq_hz - 1e-9))
