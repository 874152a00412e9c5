"""Feedforward tables of periodic references: fit the memory feedforward, play it on new ones.

A feedforward table is one period of a periodic reference and its feedforward, as
``piezo-opt learn --table`` writes it (``t_s, r_um, u_ff_v, u_target_v``; a table a learning
loop on a real stage has converged to). :func:`fit_memory_tables` fits the memory feedforward
(:class:`~piezo_opt.models.memory.MemoryRBFNetwork`, docs/design.md §9) to a set of such tables;
:func:`memory_feedforward_table` evaluates it on one period of another reference and returns
the table a controller plays. Both build the reference's features by spectral differentiation
of the period (:func:`~piezo_opt.learning.recorded.periodic_features`) and run the play
operators over :data:`TABLE_PERIODS` periods, so that the last one — the table — is in
periodic steady state.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from piezo_opt.io import csv_number, write_table_csv
from piezo_opt.learning.recorded import FEEDFORWARD_COLUMNS, periodic_features
from piezo_opt.models.memory import MemoryRBFNetwork
from piezo_opt.sampling import JITTER_RTOL, SampleClock
from piezo_opt.signals.trajectories import Trajectory
from piezo_opt.validation import finite_array, positive_int

__all__ = [
    "MEMORY_TABLE_COLUMNS",
    "TABLE_PERIODS",
    "fit_memory_tables",
    "memory_feedforward_table",
    "read_reference_csv",
    "table_trajectory",
    "write_memory_table_csv",
]

#: Periods a table's reference is repeated over (the play operators settle in the first).
TABLE_PERIODS = 3

#: Columns (name, unit) of a table written by :func:`write_memory_table_csv`.
MEMORY_TABLE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("t_s", "s"),
    ("r_um", "µm"),
    ("u_ff_v", "V"),
)

#: Columns of a table a memory feedforward can be fitted to.
TARGET_COLUMNS = ("u_target_v", "u_ff_v")


def table_trajectory(
    t_s: Any,
    r_um: Any,
    *,
    n_periods: int = TABLE_PERIODS,
    band_hz: float | None = None,
    name: str = "table",
) -> Trajectory:
    """Return the periodic trajectory of one period of a reference, repeated.

    Parameters
    ----------
    t_s : array_like, shape (N,)
        Times of the period's samples (s), uniformly spaced (N ≥ 4).
    r_um : array_like, shape (N,)
        The reference over one period (µm); sample N would be sample 0 again.
    n_periods : int, default :data:`TABLE_PERIODS`
        Periods of the returned trajectory.
    band_hz : float, optional
        Differentiate only the harmonics up to this frequency (Hz).
    name : str
        Name of the trajectory (e.g. the file).

    Returns
    -------
    Trajectory
        ``n_periods · N`` samples with ``period_s = N / fs`` and spectral derivatives.

    Raises
    ------
    ValueError
        For fewer than 4 samples, non-finite values, mismatched lengths or uneven sampling.
    """
    t = finite_array(f"{name}: t_s", t_s, ndim=1)
    r = finite_array(f"{name}: r_um", r_um, ndim=1)
    if t.size != r.size or t.size < 4:
        raise ValueError(
            f"{name}: t_s and r_um must hold the same number (≥ 4) of samples, got "
            f"{t.size} and {r.size}"
        )
    clock = SampleClock.from_times(t)
    if not clock.jitter_max <= JITTER_RTOL:
        raise ValueError(
            f"{name}: row {clock.worst_index + 1}: the sample spacing differs by "
            f"{100 * clock.jitter_max:.3g} % from the median; the table must be uniformly sampled"
        )
    k = positive_int("n_periods", n_periods)
    fs, n = clock.fs_hz, r.size
    feats = periodic_features(r, fs, band_hz)[np.arange(k * n) % n]
    return Trajectory(
        t=np.arange(k * n) / fs,
        r=feats[:, 0],
        v=feats[:, 1],
        a=feats[:, 2],
        jerk=feats[:, 3],
        fs_hz=fs,
        name=name,
        period_s=n / fs,
    )


def fit_memory_tables(
    tables: Sequence[Any],
    *,
    column: str = "u_target_v",
    names: Sequence[str] | None = None,
    **params: Any,
) -> MemoryRBFNetwork:
    """Fit the memory feedforward to feedforward tables of periodic references.

    Parameters
    ----------
    tables : sequence of numpy.ndarray, shape (N_i, 4)
        Tables as :func:`~piezo_opt.learning.recorded.read_feedforward_csv` returns them
        (``t_s, r_um, u_ff_v, u_target_v``), one period each, at least one.
    column : {'u_target_v', 'u_ff_v'}, default 'u_target_v'
        The feedforward fitted: the learned target (the filtered-learning iterate, not
        limited by a network's capacity) or the played feedforward.
    names : sequence of str, optional
        Names of the tables, for messages.
    **params
        :class:`~piezo_opt.models.memory.MemoryRBFNetwork` hyper-parameters (``n_hidden``
        default 0: the tail alone; ``samples_per_trajectory``, ``max_iter``, …).

    Returns
    -------
    MemoryRBFNetwork
        The fitted model (its tail's span and thresholds from the tables' references).

    Raises
    ------
    ValueError
        For no tables, a bad column or table shape, or as :meth:`MemoryRBFNetwork.fit`.
    """
    tabs = list(tables)
    if not tabs:
        raise ValueError("give at least one feedforward table")
    if column not in TARGET_COLUMNS:
        raise ValueError(f"column must be one of {TARGET_COLUMNS}, got {column!r}")
    labels = list(names) if names is not None else [f"table {i + 1}" for i in range(len(tabs))]
    col = [c for c, _ in FEEDFORWARD_COLUMNS].index(column)
    trajs, targets = [], []
    for label, table in zip(labels, tabs, strict=True):
        a = np.asarray(table, dtype=float)
        if a.ndim != 2 or a.shape[1] != len(FEEDFORWARD_COLUMNS):
            raise ValueError(
                f"{label}: a feedforward table has {len(FEEDFORWARD_COLUMNS)} columns "
                f"(t_s, r_um, u_ff_v, u_target_v), got shape {a.shape}"
            )
        trajs.append(table_trajectory(a[:, 0], a[:, 1], name=label))
        targets.append(finite_array(f"{label}: {column}", a[:, col], ndim=1))
    return MemoryRBFNetwork(**params).fit(trajs, targets)


def memory_feedforward_table(
    model: MemoryRBFNetwork, t_s: Any, r_um: Any, *, name: str = "reference"
) -> np.ndarray:
    """Return the memory feedforward over one period of a periodic reference.

    Parameters
    ----------
    model : MemoryRBFNetwork
        A fitted memory feedforward.
    t_s, r_um : array_like, shape (N,)
        One period of the reference: times (s, uniformly spaced) and position (µm).
    name : str
        Name of the reference, for messages.

    Returns
    -------
    numpy.ndarray, shape (N, 3)
        ``t_s`` (as given), ``r_um``, ``u_ff_v`` (V, saturated to the model's output
        bounds): the last of :data:`TABLE_PERIODS` periods, row ``j`` played at the samples
        ``k ≡ j (mod N)``.
    """
    if not isinstance(model, MemoryRBFNetwork):
        raise TypeError(f"model must be a MemoryRBFNetwork, got {type(model).__name__}")
    traj = table_trajectory(t_s, r_um, name=name)
    n = np.asarray(r_um).size
    u = model.feedforward(traj)[-n:]
    return np.column_stack((np.asarray(t_s, dtype=float), np.asarray(r_um, dtype=float), u))


def read_reference_csv(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read one period of a reference from a CSV whose first columns are ``t_s,r_um``.

    Other columns (e.g. a feedforward table's) are ignored.

    Returns
    -------
    t_s, r_um : numpy.ndarray
        Times (s) and positions (µm).

    Raises
    ------
    ValueError
        For a missing column or a value that is not a finite number (naming row and column).
    """
    path = Path(path)
    lines = path.read_text().splitlines()
    header = [h.strip() for h in lines[0].split(",")] if lines else []
    if header[:2] != ["t_s", "r_um"]:
        raise ValueError(f"{path}: the first columns must be t_s,r_um, got {header[:2]}")
    t, r = [], []
    for i, line in enumerate(lines[1:], start=1):
        cells = line.split(",")
        if len(cells) < 2:
            raise ValueError(f"{path}: row {i} has {len(cells)} values, expected at least 2")
        t.append(csv_number(path, i, "t_s", cells[0]))
        r.append(csv_number(path, i, "r_um", cells[1]))
    if len(t) < 4:
        raise ValueError(f"{path}: needs at least 4 rows (one period), found {len(t)}")
    return np.array(t), np.array(r)


def write_memory_table_csv(path: str | os.PathLike, table: np.ndarray) -> Path:
    """Write a :func:`memory_feedforward_table` as CSV (``t_s,r_um,u_ff_v``), atomically."""
    columns = [c for c, _ in MEMORY_TABLE_COLUMNS]
    return write_table_csv(path, columns, table, what="memory feedforward table")
