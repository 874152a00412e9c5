"""Cross-validation folds and the runner of fold fits.

:func:`kfold_indices` (random or contiguous folds of the samples), :func:`group_folds`
(leave one group out: a whole trajectory never seen by the fit), :func:`interior_groups`
(the groups inside the others' feature range, the ones that test interpolation) and
:func:`validation_folds` (the folds of a selection, checked); :class:`FoldRunner` fits a
network on the training part of each fold and scores it on the held-out part, in this
process or in the process-wide worker pool (:func:`fit_fold`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np

from piezo_opt.blas import single_threaded_blas
from piezo_opt.compiled import run_tasks, worker_count
from piezo_opt.rbf.core import check_features, rbf_forward, unpack_theta
from piezo_opt.rbf.scaler import FeatureScaler
from piezo_opt.training.problem import FitSettings
from piezo_opt.training.solve import FitError, FitReport, fit_nlp

__all__ = [
    "FoldFit",
    "FoldRunner",
    "fit_fold",
    "group_folds",
    "interior_groups",
    "kfold_indices",
    "validation_folds",
]


def kfold_indices(
    n_samples: int, k_folds: int, *, seed: int = 0, shuffle: bool = True
) -> list[np.ndarray]:
    """Split sample indices into ``k_folds`` disjoint validation folds.

    Parameters
    ----------
    n_samples : int
        Number of samples N.
    k_folds : int
        Number of folds, 2 ≤ k ≤ N.
    seed : int, default 0
        Seed of the permutation (``shuffle=True``); the same seed gives the same folds.
    shuffle : bool, default True
        Random folds; False gives contiguous blocks in sample order.

    Returns
    -------
    list of numpy.ndarray
        Sorted validation indices of each fold; together they cover 0…N−1 once, and their
        sizes differ by at most one.
    """
    if not (isinstance(k_folds, (int, np.integer)) and 2 <= k_folds <= n_samples):
        raise ValueError(f"k_folds must be an integer in [2, N = {n_samples}], got {k_folds!r}")
    order = np.random.default_rng(seed).permutation(n_samples) if shuffle else np.arange(n_samples)
    return [np.sort(part) for part in np.array_split(order, int(k_folds))]


def group_folds(groups: Any, n_samples: int | None = None) -> tuple[list[np.ndarray], list[Any]]:
    """Split sample indices into leave-one-group-out validation folds.

    Parameters
    ----------
    groups : array_like, shape (N,)
        One label per sample (integers or strings), e.g. the index of the trajectory the
        sample was recorded on.
    n_samples : int, optional
        Number of samples N the labels must cover (checked when given).

    Returns
    -------
    folds : list of numpy.ndarray
        Sorted validation indices of each fold: fold ``i`` holds every sample of the ``i``-th
        label in sorted order, so the folds are disjoint and cover 0…N−1 once.
    labels : list
        The label each fold holds out.

    Raises
    ------
    ValueError
        If ``groups`` is not one-dimensional, does not have ``n_samples`` entries, holds a
        NaN, or has fewer than two distinct labels.
    """
    g = np.asarray(groups)
    if g.ndim != 1:
        raise ValueError(f"groups must be one label per sample (1-D), got shape {g.shape}")
    if n_samples is not None and g.size != n_samples:
        raise ValueError(f"groups must have one label per sample ({n_samples}), got {g.size}")
    if g.dtype.kind == "f" and not np.all(np.isfinite(g)):
        raise ValueError("groups must not contain NaN or inf")
    labels, inverse = np.unique(g, return_inverse=True)
    if labels.size < 2:
        raise ValueError(
            f"groups must hold at least two distinct labels to hold one out, got {labels.size}"
        )
    folds = [np.flatnonzero(inverse == i) for i in range(labels.size)]
    return folds, [lab.item() for lab in labels]


def interior_groups(X: np.ndarray, groups: Any) -> list[Any]:
    """Return the groups whose features lie inside the range of the other groups' features.

    A held-out group with a feature outside the per-feature [min, max] of the others (the
    fastest sine of a training set, say) tests extrapolation, which a Gaussian RBF network
    does not do at any size: its validation error measures how the basis decays, not what the
    network carries to a new trajectory between the ones it saw.

    Parameters
    ----------
    X : numpy.ndarray, shape (N, 4)
        Raw features r (µm), v (µm/s), a (µm/s²), jerk (µm/s³).
    groups : array_like, shape (N,)
        One label per sample (see :func:`group_folds`).

    Returns
    -------
    list
        The interior labels, in sorted order (possibly empty); a feature may reach the
        others' extremes to 1e-9 of its range.
    """
    X = check_features(X)
    folds, labels = group_folds(groups, X.shape[0])
    tol = 1e-9 * (X.max(axis=0) - X.min(axis=0))  # round-off of the same value
    out = []
    for fold, label in zip(folds, labels, strict=True):
        rest = np.ones(X.shape[0], dtype=bool)
        rest[fold] = False
        inside = (X[fold].min(axis=0) >= X[rest].min(axis=0) - tol) & (
            X[fold].max(axis=0) <= X[rest].max(axis=0) + tol
        )
        if np.all(inside):
            out.append(label)
    return out


def validation_folds(
    X: np.ndarray,
    candidates: Iterable[int],
    k_folds: int | None,
    groups: Any,
    held_out: Sequence[Any] | None,
    seed: int,
    shuffle: bool,
) -> tuple[list[int], list[np.ndarray], tuple[Any, ...] | None]:
    """Return the checked candidates, the validation folds and their held-out labels."""
    cands = [int(c) for c in candidates]
    if not cands or any(c < 1 for c in cands):
        raise ValueError(f"candidates must be positive node counts, got {cands}")
    if held_out is not None and groups is None:
        raise ValueError("held_out needs groups")
    if groups is None:
        folds = kfold_indices(
            X.shape[0], 5 if k_folds is None else k_folds, seed=seed, shuffle=shuffle
        )
        return cands, folds, None
    folds, labels = group_folds(groups, X.shape[0])
    if held_out is not None:
        unknown = [h for h in held_out if h not in labels]
        if unknown or not held_out:
            raise ValueError(
                f"held_out must name some of the groups {labels}, got {list(held_out)}"
            )
        folds = [f for f, lab in zip(folds, labels, strict=True) if lab in held_out]
        labels = [lab for lab in labels if lab in held_out]
    if k_folds is not None and k_folds != len(folds):
        raise ValueError(f"k_folds = {k_folds} but groups hold {len(folds)} labels (one fold each)")
    return cands, folds, tuple(labels)


#: One fold fit: validation and training SSE per sample (V²), its report (None if it
#: failed), fit time (s).
FoldFit = tuple[float, float, FitReport | None, float]


class FoldRunner:
    """Runs fold fits in this process (one worker) or in the process-wide worker pool.

    ``run`` submits the fits with the most nodes first (the longest ones: the pool's
    processes finish at nearly the same time) and collects the results by key, so they do
    not depend on the order the fits finish in.
    """

    def __init__(self, workers: int | None, n_fits: int) -> None:
        self.workers = worker_count(workers, n_fits)

    def run(
        self,
        X: np.ndarray,
        U: np.ndarray,
        tasks: dict[Any, tuple[np.ndarray, FitSettings]],
        compress: str,
        done: Callable[[Any, FoldFit], None],
    ) -> dict[Any, FoldFit]:
        """Fit every task ``key: (val_idx, settings)``; ``done(key, fit)`` as each finishes."""
        # in the pool the fits with the most nodes first; here in the order given
        order = list(tasks)
        if self.workers > 1:
            order.sort(key=lambda k: -tasks[k][1].n_hidden)
        calls = {k: (X, U, tasks[k][0], tasks[k][1], compress) for k in order}
        return run_tasks(fit_fold, calls, self.workers, done)


def fit_fold(
    X: np.ndarray, U: np.ndarray, val_idx: np.ndarray, settings: FitSettings, compress: str
) -> FoldFit:
    """Fit on the samples outside ``val_idx``, score on it.

    Returns (validation SSE per sample, training SSE per sample (V²), report, fit time (s));
    NaN scores and no report if the fit failed. Runs with one BLAS thread: the same bits in
    this process and in a pool's.
    """
    with single_threaded_blas():
        return _fit_fold_here(X, U, val_idx, settings, compress)


def _fit_fold_here(
    X: np.ndarray, U: np.ndarray, val_idx: np.ndarray, settings: FitSettings, compress: str
) -> FoldFit:
    """:func:`fit_fold` with the BLAS settings as they are."""
    train_idx = np.setdiff1d(np.arange(X.shape[0]), val_idx, assume_unique=True)
    t_fit = time.perf_counter()
    scaler = FeatureScaler.from_data(X[train_idx], compress)
    try:
        theta, report = fit_nlp(settings, scaler.transform(X[train_idx]), U[train_idx])
    except FitError:
        return math.nan, math.nan, None, time.perf_counter() - t_fit
    fit_time = time.perf_counter() - t_fit
    c, b, w = unpack_theta(theta, settings.n_hidden)
    e_val = U[val_idx] - rbf_forward(scaler.transform(X[val_idx]), c, b, w)
    return float(e_val @ e_val) / val_idx.size, report.sse / train_idx.size, report, fit_time
