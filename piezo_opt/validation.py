"""Validation of user input shared across the package: every check names the bad argument."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["check_fields", "check_number", "finite_array", "finite_positive", "positive_int"]


def positive_int(name: str, value: Any) -> int:
    """Return ``value`` as an int >= 1; ``ValueError`` naming ``name`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def finite_positive(name: str, value: Any) -> float:
    """Return ``value`` as a finite float > 0; ``ValueError`` naming ``name`` otherwise."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return v


def finite_array(name: str, value: Any, *, ndim: int | None = None) -> np.ndarray:
    """Return ``value`` as a non-empty finite float (or complex) array of ``ndim`` dimensions.

    A non-numeric, empty, wrongly shaped or non-finite input raises ``ValueError`` naming
    ``name`` (and the flat index of the first non-finite entry).
    """
    try:
        arr = np.asarray(value)
        arr = arr.astype(complex if np.iscomplexobj(arr) else float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numeric, got {type(value).__name__}") from None
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"{name} must be {ndim}-D, got shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name} is empty")
    bad = np.flatnonzero(~np.isfinite(arr.ravel()))
    if bad.size:
        raise ValueError(f"{name} has a non-finite value at flat index {bad[0]}")
    return arr


def check_fields(owner: str, data: Any, names: Sequence[str]) -> None:
    """Check that ``data`` is a dict with exactly the keys ``names``; name what is wrong.

    ``owner`` names the object being loaded (e.g. ``"PIDGains"``) in the ``ValueError``.
    """
    if not isinstance(data, dict):
        raise ValueError(f"{owner} must be a JSON object (dict), got {type(data).__name__}")
    missing = [n for n in names if n not in data]
    if missing:
        raise ValueError(f"{owner} is missing field(s) {', '.join(missing)}")
    unknown = sorted(k for k in data if k not in names)
    if unknown:
        raise ValueError(f"{owner} has unknown field(s) {', '.join(map(str, unknown))}")


def check_number(owner: str, name: str, value: Any, *, optional: bool = False) -> Any:
    """Return a JSON number field as float (``None`` kept if ``optional``); refuse NaN/inf.

    A bool, a non-number or a non-finite value raises ``ValueError`` naming ``owner.name``.
    """
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{owner}.{name} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{owner}.{name} must be finite, got {value!r}")
    return float(value)
