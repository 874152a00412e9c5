"""Argument checks and sample counts shared by the signal constructors (µm, s, Hz).

Every check names the bad argument in its ``ValueError``. The sample counts round
``duration · fs`` to the nearest integer and refuse fewer than 2 samples.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from piezo_opt.validation import positive_int

__all__ = [
    "MIN_DEFAULT_DURATION_S",
    "STROKE_ATOL_UM",
    "check_frequency",
    "check_fs",
    "check_in_stroke",
    "check_nonnegative",
    "check_stroke",
    "default_n_periods",
    "finite_float",
    "periodic_length",
    "samples_from_duration",
    "time_axis",
]


#: Absolute slack (µm) granted to the analytic stroke checks for float rounding.
STROKE_ATOL_UM = 1e-9


#: Minimum default length of a periodic trajectory (s).
MIN_DEFAULT_DURATION_S = 0.1


def finite_float(name: str, value: object) -> float:
    """Convert ``value`` to a finite Python float or raise ``ValueError``."""
    if isinstance(value, bool):
        raise ValueError(f"{name} must be a real number, got bool {value!r}")
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a real number, got {value!r}") from exc
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {x!r}")
    return x


def check_fs(fs_hz: float) -> float:
    """Return the sampling frequency ``fs_hz`` (Hz) as a float; it must be finite and > 0."""
    fs = finite_float("fs_hz", fs_hz)
    if fs <= 0.0:
        raise ValueError(f"fs_hz must be positive, got {fs!r}")
    return fs


def check_frequency(name: str, freq_hz: float, fs_hz: float) -> float:
    """Check ``0 < freq_hz < fs_hz / 2`` (Hz)."""
    f = finite_float(name, freq_hz)
    if f <= 0.0:
        raise ValueError(f"{name} must be positive, got {f!r} Hz")
    if f >= 0.5 * fs_hz:
        raise ValueError(
            f"{name}={f!r} Hz must be below the Nyquist frequency fs_hz/2 = "
            f"{0.5 * fs_hz!r} Hz (fs_hz={fs_hz!r} Hz)"
        )
    return f


def check_stroke(stroke_um: Sequence[float]) -> tuple[float, float]:
    """Return the stroke ``(low, high)`` (µm) as floats; finite, with ``low < high``."""
    try:
        lo_raw, hi_raw = stroke_um
    except (TypeError, ValueError) as exc:
        raise ValueError(f"stroke_um must be a pair (low, high) in µm, got {stroke_um!r}") from exc
    lo = finite_float("stroke_um[0]", lo_raw)
    hi = finite_float("stroke_um[1]", hi_raw)
    if not lo < hi:
        raise ValueError(f"stroke_um must satisfy low < high, got ({lo!r}, {hi!r}) µm")
    return lo, hi


def check_in_stroke(what: str, r_min: float, r_max: float, stroke: tuple[float, float]) -> None:
    """Check that ``[r_min, r_max]`` (µm) of ``what`` lies in ``stroke`` (1e-9 µm slack)."""
    lo, hi = stroke
    if r_min < lo - STROKE_ATOL_UM or r_max > hi + STROKE_ATOL_UM:
        raise ValueError(
            f"{what} spans [{r_min:.6g}, {r_max:.6g}] µm, out of stroke [{lo:.6g}, {hi:.6g}] µm"
        )


def check_nonnegative(name: str, value: float) -> float:
    """Return ``value`` as a finite float >= 0 (``ValueError`` naming ``name`` otherwise)."""
    x = finite_float(name, value)
    if x < 0.0:
        raise ValueError(f"{name} must be non-negative, got {x!r}")
    return x


def samples_from_duration(duration_s: float, fs_hz: float) -> int:
    """Return the samples in ``duration_s`` (s) at ``fs_hz`` (Hz), rounded; at least 2."""
    d = finite_float("duration_s", duration_s)
    if d <= 0.0:
        raise ValueError(f"duration_s must be positive, got {d!r} s")
    n = math.floor(d * fs_hz + 0.5)
    if n < 2:
        raise ValueError(
            f"duration_s={d!r} s gives {n} samples at fs_hz={fs_hz!r} Hz; "
            "at least 2 samples are needed"
        )
    return n


def default_n_periods(period_s: float) -> int:
    """Whole periods covering ``max(2 * period_s, 0.1 s)``."""
    return max(2, math.ceil(MIN_DEFAULT_DURATION_S / period_s - 1e-9))


def periodic_length(
    period_s: float, n_periods: int | None, duration_s: float | None, fs_hz: float
) -> int:
    """Return the number of samples of a periodic trajectory (see the constructors)."""
    if n_periods is not None and duration_s is not None:
        raise ValueError(
            f"give either n_periods or duration_s, not both "
            f"(n_periods={n_periods!r}, duration_s={duration_s!r})"
        )
    if duration_s is not None:
        return samples_from_duration(duration_s, fs_hz)
    if n_periods is None:
        n_periods = default_n_periods(period_s)
    else:
        positive_int("n_periods", n_periods)
    n = math.floor(int(n_periods) * period_s * fs_hz + 0.5)
    if n < 2:
        raise ValueError(
            f"n_periods={n_periods!r} of period {period_s!r} s gives {n} samples at "
            f"fs_hz={fs_hz!r} Hz; at least 2 samples are needed"
        )
    return n


def time_axis(n_samples: int, fs_hz: float) -> NDArray[np.float64]:
    """Sample times ``k / fs_hz`` (s) for ``k = 0 … n_samples − 1``."""
    return np.arange(n_samples, dtype=np.float64) / fs_hz
