"""Hidden-node selection by k-fold cross-validated SSE (paper eq. 2 and §II-B).

The paper bounds the number of hidden nodes by eq. 2 (7–17 in its text; eq. 2 itself gives
3–17 for 4 inputs and 1 output, docs/design.md §5) and picks the count with the smallest SSE,
using cross-validation against overfitting. :func:`select_hidden_nodes` fits one
network (IPOPT, :func:`~piezo_opt.training.solve.fit_nlp`, with its own feature scaling) per
candidate and fold on the training part of each fold and scores it on the held-out part.

The SSE is reported *per sample* (the mean squared error, V²) so training and validation
folds of different sizes compare. Folds are a seeded random partition of the samples
(``shuffle=True``). Neighbouring samples of a run at 20 kHz are nearly equal, so a random
fold mostly tests interpolation between them; ``shuffle=False`` uses contiguous blocks
instead, a harder test of generalisation (a block may hold a whole part of a period).
"""

from __future__ import annotations

import csv
import io
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from piezo_opt.io import atomic_write
from piezo_opt.rbf.core import check_features, check_targets, rbf_forward, unpack_theta
from piezo_opt.rbf.scaler import FeatureScaler
from piezo_opt.training.problem import FitSettings
from piezo_opt.training.solve import FitError, FitReport, fit_nlp

__all__ = [
    "CandidateScore",
    "NodeSelection",
    "kfold_indices",
    "select_hidden_nodes",
]


#: Node counts of the paper's range (eq. 2, text: 7–17).
PAPER_CANDIDATES = tuple(range(7, 18))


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


@dataclass(frozen=True)
class CandidateScore:
    """Cross-validation score of one node count.

    Attributes
    ----------
    n_hidden : int
        Hidden nodes J.
    val_sse_per_sample_mean, val_sse_per_sample_std : float
        Mean and standard deviation over the folds of the validation SSE per sample
        (the validation MSE, V²); NaN if every fold failed.
    train_sse_per_sample_mean : float
        Mean over the folds of the training SSE per sample (V²).
    fit_time_s : float
        Mean wall time of one fold's fit (s).
    n_failed : int
        Folds whose fit raised :class:`~piezo_opt.training.solve.FitError` (left out of
        the means).
    fold_val_sse_per_sample : tuple of float
        Validation SSE per sample of each fold (V²; NaN for a failed fold).
    """

    n_hidden: int
    val_sse_per_sample_mean: float
    val_sse_per_sample_std: float
    train_sse_per_sample_mean: float
    fit_time_s: float
    n_failed: int
    fold_val_sse_per_sample: tuple[float, ...]


@dataclass(frozen=True)
class NodeSelection:
    """Result of :func:`select_hidden_nodes`.

    Attributes
    ----------
    scores : tuple of CandidateScore
        One entry per candidate, in the order given.
    best_n_hidden : int
        Candidate with the lowest mean validation SSE (ties: fewer nodes).
    best_n_hidden_1se : int
        Fewest nodes whose mean validation SSE is within one standard error
        (std / √k) of the best (the "one-standard-error rule", a smaller network).
    k_folds : int
        Folds.
    seed : int
        Fold seed.
    shuffle : bool
        Random (True) or contiguous (False) folds.
    n_samples : int
        Samples in the data set.
    wall_time_s : float
        Wall time of the whole selection (s).
    """

    scores: tuple[CandidateScore, ...]
    best_n_hidden: int
    best_n_hidden_1se: int
    k_folds: int
    seed: int
    shuffle: bool
    n_samples: int
    wall_time_s: float

    #: Columns of :meth:`table` and :meth:`to_csv`.
    COLUMNS = (
        "n_hidden",
        "val_sse_per_sample_mean_v2",
        "val_sse_per_sample_std_v2",
        "train_sse_per_sample_mean_v2",
        "fit_time_s",
        "n_failed",
    )

    def score(self, n_hidden: int) -> CandidateScore:
        """Return the score of one candidate."""
        for s in self.scores:
            if s.n_hidden == n_hidden:
                return s
        raise KeyError(f"{n_hidden} nodes were not a candidate")

    def table(self) -> list[dict[str, float]]:
        """One row per candidate, keyed by :attr:`COLUMNS` (units V² and s in the names)."""
        return [
            dict(
                zip(
                    self.COLUMNS,
                    (
                        s.n_hidden,
                        s.val_sse_per_sample_mean,
                        s.val_sse_per_sample_std,
                        s.train_sse_per_sample_mean,
                        s.fit_time_s,
                        s.n_failed,
                    ),
                    strict=True,
                )
            )
            for s in self.scores
        ]

    def to_csv(self, path: Any) -> Any:
        """Write :meth:`table` as CSV (atomic); return the path."""
        text = io.StringIO()
        writer = csv.writer(text, lineterminator="\n")
        writer.writerow(self.COLUMNS)
        for row in self.table():
            writer.writerow([f"{v:.10g}" if isinstance(v, float) else v for v in row.values()])
        return atomic_write(path, lambda fh: fh.write(text.getvalue().encode()))

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON; NaN scores become None)."""

        def clean(v: Any) -> Any:
            if isinstance(v, float) and not math.isfinite(v):
                return None
            if isinstance(v, (list, tuple)):
                return [clean(x) for x in v]
            return v

        return {
            "scores": [{k: clean(v) for k, v in asdict(s).items()} for s in self.scores],
            "best_n_hidden": self.best_n_hidden,
            "best_n_hidden_1se": self.best_n_hidden_1se,
            "k_folds": self.k_folds,
            "seed": self.seed,
            "shuffle": self.shuffle,
            "n_samples": self.n_samples,
            "wall_time_s": self.wall_time_s,
        }


def select_hidden_nodes(
    X: np.ndarray,
    U: np.ndarray,
    *,
    candidates: Iterable[int] = PAPER_CANDIDATES,
    k_folds: int = 5,
    seed: int = 0,
    shuffle: bool = True,
    compress: str = "asinh",
    progress: Callable[[int, int, FitReport | None], None] | None = None,
    **fit_settings: Any,
) -> NodeSelection:
    """Choose the number of hidden nodes by k-fold cross-validated SSE.

    For every candidate J and fold, a network with ``FitSettings(J, **fit_settings)`` is
    fitted (IPOPT) to the other folds, with its own feature scaling, and scored on the
    held-out fold.

    Parameters
    ----------
    X : numpy.ndarray, shape (N, 4)
        Features r (µm), v (µm/s), a (µm/s²), jerk (µm/s³).
    U : numpy.ndarray, shape (N,)
        Target control (V).
    candidates : iterable of int, default 7…17
        Node counts to try (the paper's range).
    k_folds : int, default 5
        Folds.
    seed : int, default 0
        Seed of the folds, and of the networks' initialisation unless ``fit_settings``
        sets ``seed``.
    shuffle : bool, default True
        Random folds (True) or contiguous blocks (False), see the module notes.
    compress : {'asinh', 'cbrt', 'linear'}, default 'asinh'
        Feature compression of each fold's scaling (:class:`FeatureScaler`).
    progress : callable, optional
        ``progress(n_hidden, fold, report)`` after each fit (``report`` None if it failed).
    **fit_settings
        Other :class:`~piezo_opt.training.problem.FitSettings` fields (``max_iter``,
        ``hessian``, ``lambdas``, …).

    Returns
    -------
    NodeSelection
        Scores per candidate and the chosen node count.

    Raises
    ------
    ValueError
        If there are no candidates, a candidate is < 1, or every fit failed.
    """
    t0 = time.perf_counter()
    X = check_features(X)
    U = check_targets(U, X.shape[0])
    cands: Sequence[int] = [int(c) for c in candidates]
    if not cands or any(c < 1 for c in cands):
        raise ValueError(f"candidates must be positive node counts, got {cands}")
    if "n_hidden" in fit_settings:
        raise ValueError("n_hidden is set by the candidates, not by fit_settings")
    fit_settings.setdefault("seed", seed)
    folds = kfold_indices(X.shape[0], k_folds, seed=seed, shuffle=shuffle)
    scores = []
    for j in cands:
        settings = FitSettings(j, **fit_settings)
        fits = []
        for f, val_idx in enumerate(folds):
            fits.append(_fit_fold(X, U, val_idx, settings, compress))
            if progress is not None:
                progress(j, f, fits[-1][2])
        scores.append(_candidate_score(j, fits))
    return _selection(scores, folds, seed, shuffle, X.shape[0], t0)


def _fit_fold(
    X: np.ndarray, U: np.ndarray, val_idx: np.ndarray, settings: FitSettings, compress: str
) -> tuple[float, float, FitReport | None, float]:
    """Fit on the samples outside ``val_idx``, score on it.

    Returns (validation SSE per sample, training SSE per sample (V²), report, fit time (s));
    NaN scores and no report if the fit failed.
    """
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


def _candidate_score(
    n_hidden: int, fits: list[tuple[float, float, FitReport | None, float]]
) -> CandidateScore:
    """Means over the folds that did not fail."""
    val = [fit[0] for fit in fits]
    ok = np.isfinite(val)
    v = np.asarray(val)[ok]
    return CandidateScore(
        n_hidden=n_hidden,
        val_sse_per_sample_mean=float(v.mean()) if v.size else math.nan,
        val_sse_per_sample_std=float(v.std(ddof=1)) if v.size > 1 else math.nan,
        train_sse_per_sample_mean=float(np.asarray([fit[1] for fit in fits])[ok].mean())
        if v.size
        else math.nan,
        fit_time_s=float(np.mean([fit[3] for fit in fits])),
        n_failed=int(np.sum(~ok)),
        fold_val_sse_per_sample=tuple(float(x) for x in val),
    )


def _selection(
    scores: list[CandidateScore],
    folds: list[np.ndarray],
    seed: int,
    shuffle: bool,
    n_samples: int,
    t0: float,
) -> NodeSelection:
    """Pick the best candidate and the one-standard-error choice (``t0``: start, s)."""
    valid = [s for s in scores if math.isfinite(s.val_sse_per_sample_mean)]
    if not valid:
        raise ValueError("every cross-validation fit failed; see the FitError of one fit")
    best = min(valid, key=lambda s: (s.val_sse_per_sample_mean, s.n_hidden))
    se = best.val_sse_per_sample_std / math.sqrt(len(folds))
    limit = best.val_sse_per_sample_mean + (se if math.isfinite(se) else 0.0)
    best_1se = min(s.n_hidden for s in valid if s.val_sse_per_sample_mean <= limit)
    return NodeSelection(
        scores=tuple(scores),
        best_n_hidden=best.n_hidden,
        best_n_hidden_1se=best_1se,
        k_folds=len(folds),
        seed=int(seed),
        shuffle=bool(shuffle),
        n_samples=int(n_samples),
        wall_time_s=time.perf_counter() - t0,
    )
