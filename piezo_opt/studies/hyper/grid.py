"""Grid and sizes of the hyper-parameter sweep: :class:`HyperGrid`, :class:`HyperSettings`.

The grid spans hidden nodes J × regularisation λ × online step fraction α (see
:mod:`piezo_opt.studies.hyper`); the settings hold everything else (frequencies, samples,
folds, IPOPT iterations, online runs). :data:`QUICK_GRID` and :data:`QUICK_SETTINGS` are the
smoke-run sizes.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from piezo_opt.paper import TABLE3_FREQS_HZ

__all__ = [
    "MAX_STEP_FRACTION",
    "QUICK_GRID",
    "QUICK_SETTINGS",
    "HyperGrid",
    "HyperSettings",
    "lam_tag",
]


#: Upper bound (exclusive) of the online step fraction α: steps α / L_g on a quadratic
#: whose largest curvature is L_g stop contracting along its stiffest direction at α = 2.
MAX_STEP_FRACTION = 2.0


def _int_values(name: str, values: Any) -> tuple[int, ...]:
    try:
        items = tuple(values)
    except TypeError:
        raise TypeError(f"HyperGrid.{name} must be a sequence, got {values!r}") from None
    if not items:
        raise ValueError(f"HyperGrid.{name} is empty; give at least one value")
    out = []
    for v in items:
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Integral) or v < 1:
            raise ValueError(f"HyperGrid.{name} values must be integers >= 1, got {v!r}")
        out.append(int(v))
    return tuple(out)


def _float_values(name: str, values: Any, lo: float, hi: float, lo_open: bool) -> tuple[float, ...]:
    try:
        items = tuple(values)
    except TypeError:
        raise TypeError(f"HyperGrid.{name} must be a sequence, got {values!r}") from None
    if not items:
        raise ValueError(f"HyperGrid.{name} is empty; give at least one value")
    out = []
    for v in items:
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Real):
            raise ValueError(f"HyperGrid.{name} values must be numbers, got {v!r}")
        x = float(v)
        ok = math.isfinite(x) and (x > lo if lo_open else x >= lo) and x < hi
        if not ok:
            left = "(" if lo_open else "["
            raise ValueError(
                f"HyperGrid.{name} values must lie in {left}{lo:g}, {hi:g}), got {v!r}"
            )
        out.append(x)
    return tuple(out)


def _no_duplicates(name: str, values: tuple[Any, ...], key: Callable[[Any], Any]) -> None:
    keys = [key(v) for v in values]
    if len(set(keys)) != len(keys):
        raise ValueError(f"HyperGrid.{name} has repeated values: {values!r}")


def lam_tag(lam: float) -> str:
    """Tag of a regularisation λ in case ids and summary keys (``f"{λ:.6g}"``).

    Two values of the grid with the same tag are the same λ (the grid refuses them).
    """
    return f"{lam:.6g}"


@dataclass(frozen=True)
class HyperGrid:
    """The grid of a hyper-parameter sweep.

    Parameters
    ----------
    n_hidden : sequence of int, default 7, 8, …, 17
        Hidden nodes J, each ≥ 1 (the paper's range, eq. 2: 7–17).
    lam : sequence of float, default (0, 1e-3, 1e-1)
        Regularisation λ of eq. 15 (dimensionless; on ½ Σ e² in V², offline and online),
        each finite and ≥ 0. The default spans none, mild and strong regularisation of the
        default training set (docs/design.md §8 has the measured training MSE per λ; the
        network's own default 1e-6 is, in effect, none).
    step_fraction : sequence of float, default (0.25, 0.5, 1.0)
        Online step fraction α (dimensionless, η_g = α / L_g, see
        :mod:`piezo_opt.studies.hyper`), each in (0, :data:`MAX_STEP_FRACTION`); the
        learner's default is 0.5.

    Raises
    ------
    ValueError
        For an empty axis, a value out of range, a non-integer node count or repeated
        values.
    TypeError
        If an axis is not a sequence.
    """

    n_hidden: tuple[int, ...] = tuple(range(7, 18))
    lam: tuple[float, ...] = (0.0, 1e-3, 1e-1)
    step_fraction: tuple[float, ...] = (0.25, 0.5, 1.0)

    def __post_init__(self) -> None:
        n_hidden = _int_values("n_hidden", self.n_hidden)
        lam = _float_values("lam", self.lam, 0.0, math.inf, lo_open=False)
        step = _float_values("step_fraction", self.step_fraction, 0.0, MAX_STEP_FRACTION, True)
        _no_duplicates("n_hidden", n_hidden, int)
        _no_duplicates("lam", lam, lam_tag)
        _no_duplicates("step_fraction", step, float)
        object.__setattr__(self, "n_hidden", n_hidden)
        object.__setattr__(self, "lam", lam)
        object.__setattr__(self, "step_fraction", step)

    @property
    def n_cases(self) -> int:
        """Cases of the sweep: one per (n_hidden, λ) pair."""
        return len(self.n_hidden) * len(self.lam)

    @property
    def n_rows(self) -> int:
        """Rows of the table: one per (n_hidden, λ, η)."""
        return self.n_cases * len(self.step_fraction)

    def to_dict(self) -> dict[str, list]:
        """Plain-data form (JSON)."""
        return {k: list(v) for k, v in asdict(self).items()}


#: Grid of ``quick`` mode (tests, CI).
QUICK_GRID = HyperGrid(n_hidden=(7, 9), lam=(0.0, 1e-1), step_fraction=(0.5, 1.0))


@dataclass(frozen=True)
class HyperSettings:
    """Sizes of a hyper-parameter sweep (what is not on the grid).

    Parameters
    ----------
    freqs_hz : tuple of float, default (1, 10, 50, 100)
        Table III sine frequencies (Hz): training data, offline closed-loop metrics; the
        online learning runs at the highest.
    samples_per_freq : int, default 2000
        Steady-state training samples per frequency (the nominal study uses 5000).
    k_folds : int, default 3
        Cross-validation folds (≥ 2).
    shuffle : bool, default True
        Random folds (True) or contiguous blocks (False), see
        :mod:`piezo_opt.training.selection`.
    max_iter : int, default 150
        IPOPT iterations of every fit (the nominal study's 150).
    online_runs : int, default 5
        Runs of each online learning (run 1 included, ≥ 2).
    online_periods : int, default 5
        Sine periods per online run (≥ 2: the first is left out of the learning data).
    online_epochs : int, default 300
        Per-run steps of the online law after each run.

    Raises
    ------
    ValueError
        For a value out of range.
    """

    freqs_hz: tuple[float, ...] = TABLE3_FREQS_HZ
    samples_per_freq: int = 2000
    k_folds: int = 3
    shuffle: bool = True
    max_iter: int = 150
    online_runs: int = 5
    online_periods: int = 5
    online_epochs: int = 300

    def __post_init__(self) -> None:
        freqs = tuple(self.freqs_hz)
        if not freqs:
            raise ValueError("HyperSettings.freqs_hz is empty")
        for f in freqs:
            if isinstance(f, bool) or not isinstance(f, numbers.Real) or not 0 < f < math.inf:
                raise ValueError(f"HyperSettings.freqs_hz values must be finite and > 0, got {f!r}")
        if len({f"{float(f):g}" for f in freqs}) != len(freqs):
            raise ValueError(f"HyperSettings.freqs_hz has repeated values: {freqs!r}")
        object.__setattr__(self, "freqs_hz", tuple(float(f) for f in freqs))
        minimum = {
            "samples_per_freq": 1,
            "k_folds": 2,
            "max_iter": 1,
            "online_runs": 2,
            "online_periods": 2,
            "online_epochs": 1,
        }
        for name, lo in minimum.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < lo:
                raise ValueError(f"HyperSettings.{name} must be an integer >= {lo}, got {value!r}")
            object.__setattr__(self, name, int(value))
        if not isinstance(self.shuffle, bool):
            raise ValueError(f"HyperSettings.shuffle must be True or False, got {self.shuffle!r}")
        n = self.samples_per_freq * len(self.freqs_hz)
        if self.k_folds > n:
            raise ValueError(f"HyperSettings.k_folds = {self.k_folds} exceeds the {n} samples")

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON)."""
        out = asdict(self)
        out["freqs_hz"] = list(self.freqs_hz)
        return out


#: Sizes of ``quick`` mode: a smoke run of every step.
QUICK_SETTINGS = HyperSettings(
    samples_per_freq=150,
    k_folds=2,
    max_iter=15,
    online_runs=3,
    online_periods=2,
    online_epochs=30,
)
