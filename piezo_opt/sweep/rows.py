"""Helpers over the tidy rows of a sweep (one dict per CSV row, ``status`` and ``case_id``)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

__all__ = ["first_row_per_case", "frequency_keys", "is_finite_number", "ok_rows"]


def is_finite_number(value: Any) -> bool:
    """Whether ``value`` is a finite int or float (not a bool, not None)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def ok_rows(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows of cases that finished (``status == 'ok'``)."""
    return [r for r in rows if r.get("status") == "ok"]


def frequency_keys(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Frequency keys (``'1Hz'``, …) of the offline columns, in column order."""
    keys: list[str] = []
    for row in rows:
        for col in row:
            if col.startswith("e_rms_um_") and col.endswith("Hz"):
                k = col[len("e_rms_um_") :]
                if k not in keys:
                    keys.append(k)
    return keys


def first_row_per_case(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Return the first row of every ok case (the per-(n_hidden, λ) columns)."""
    seen: dict[str, dict[str, Any]] = {}
    for r in ok_rows(rows):
        seen.setdefault(r["case_id"], r)
    return list(seen.values())
