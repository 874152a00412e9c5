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
With ``groups`` (one label per sample, e.g. the trajectory it was recorded on) each fold
holds out one whole group (:func:`~piezo_opt.training.folds.group_folds`): the network is
scored on a trajectory it never saw, the test of what it carries to new references.
:func:`select_capacity` runs that selection for several feature scalings and picks the node
count and the scaling together. The folds and the runner of the fold fits are
:mod:`piezo_opt.training.folds`.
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
from piezo_opt.rbf.core import check_features, check_targets
from piezo_opt.training.folds import FoldFit, FoldRunner, validation_folds
from piezo_opt.training.problem import FitSettings
from piezo_opt.training.solve import FitReport

__all__ = [
    "CandidateScore",
    "CapacitySelection",
    "NodeSelection",
    "select_capacity",
    "select_hidden_nodes",
]


#: Node counts of the paper's range (eq. 2, text: 7–17).
PAPER_CANDIDATES = tuple(range(7, 18))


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
    held_out_groups : tuple or None
        With grouped folds, the label each fold held out (fold order); None for a sample
        partition.
    compress : str
        Feature compression of every fit (:class:`FeatureScaler`).
    """

    scores: tuple[CandidateScore, ...]
    best_n_hidden: int
    best_n_hidden_1se: int
    k_folds: int
    seed: int
    shuffle: bool
    n_samples: int
    wall_time_s: float
    held_out_groups: tuple[Any, ...] | None = None
    compress: str = "asinh"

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
            "held_out_groups": None if self.held_out_groups is None else list(self.held_out_groups),
            "compress": self.compress,
        }


def select_hidden_nodes(
    X: np.ndarray,
    U: np.ndarray,
    *,
    candidates: Iterable[int] = PAPER_CANDIDATES,
    k_folds: int | None = None,
    groups: Any = None,
    held_out: Sequence[Any] | None = None,
    seed: int = 0,
    shuffle: bool = True,
    compress: str = "asinh",
    progress: Callable[[int, int, FitReport | None], None] | None = None,
    workers: int | None = 1,
    **fit_settings: Any,
) -> NodeSelection:
    """Choose the number of hidden nodes by k-fold cross-validated SSE.

    For every candidate J and fold, a network with ``FitSettings(J, **fit_settings)`` is
    fitted (IPOPT) to the other folds, with its own feature scaling, and scored on the
    held-out fold. With ``groups`` the folds are leave-one-group-out (:func:`group_folds`).

    Parameters
    ----------
    X : numpy.ndarray, shape (N, 4)
        Features r (µm), v (µm/s), a (µm/s²), jerk (µm/s³).
    U : numpy.ndarray, shape (N,)
        Target control (V).
    candidates : iterable of int, default 7…17
        Node counts to try (the paper's range).
    k_folds : int, optional
        Folds of a sample partition (default 5); with ``groups``, None or the number of
        distinct labels.
    groups : array_like, shape (N,), optional
        One label per sample (e.g. its trajectory): each fold holds out one label.
    held_out : sequence, optional
        With ``groups``, the labels to hold out (one fold each; default every label), e.g.
        :func:`interior_groups`; the networks of every fold train on all other labels.
    seed : int, default 0
        Seed of the folds, and of the networks' initialisation unless ``fit_settings``
        sets ``seed``.
    shuffle : bool, default True
        Random folds (True) or contiguous blocks (False), see the module notes.
    compress : {'asinh', 'cbrt', 'linear'}, default 'asinh'
        Feature compression of each fold's scaling (:class:`FeatureScaler`).
    progress : callable, optional
        ``progress(n_hidden, fold, report)`` after each fit (``report`` None if it failed),
        in the order the fits finish.
    workers : int or None, default 1
        Processes that run the fits: 1 runs them here, one after the other; more run them
        in the process-wide pool of that many spawned processes
        (:func:`~piezo_opt.compiled.worker_pool`; each fit is independent and runs with one
        BLAS thread, so the scores are the same bits whatever the number and the order);
        None takes the CPUs the other processes leave idle now
        (:func:`~piezo_opt.compiled.idle_cpus`).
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
        If there are no candidates, a candidate is < 1, the groups are bad (see
        :func:`group_folds`) or do not match ``k_folds``, or every fit failed.
    """
    t0 = time.perf_counter()
    X = check_features(X)
    U = check_targets(U, X.shape[0])
    cands, folds, fold_labels = validation_folds(
        X, candidates, k_folds, groups, held_out, seed, shuffle
    )
    fit_settings = _fit_settings(fit_settings, seed)
    runner = FoldRunner(workers, len(cands) * len(folds))
    scores = _scores(runner, X, U, cands, folds, fit_settings, compress, progress)
    return _selection(scores, folds, seed, shuffle, X.shape[0], t0, fold_labels, compress)


def _fit_settings(fit_settings: dict[str, Any], seed: int) -> dict[str, Any]:
    """Return the FitSettings fields of every fit (``seed`` by default the folds' seed)."""
    if "n_hidden" in fit_settings:
        raise ValueError("n_hidden is set by the candidates, not by fit_settings")
    return {"seed": seed, **fit_settings}


def _scores(
    runner: FoldRunner,
    X: np.ndarray,
    U: np.ndarray,
    cands: Sequence[int],
    folds: Sequence[np.ndarray],
    fit_settings: dict[str, Any],
    compress: str,
    progress: Callable[[int, int, FitReport | None], None] | None,
) -> list[CandidateScore]:
    """Fit every candidate on every fold (through ``runner``); one score per candidate."""
    tasks = {
        (j, f): (val_idx, FitSettings(j, **fit_settings))
        for j in cands
        for f, val_idx in enumerate(folds)
    }

    def done(key: tuple[int, int], fit: FoldFit) -> None:
        if progress is not None:
            progress(key[0], key[1], fit[2])

    fits = runner.run(X, U, tasks, compress, done)
    return [_candidate_score(j, [fits[j, f] for f in range(len(folds))]) for j in cands]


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
    held_out: tuple[Any, ...] | None = None,
    compress: str = "asinh",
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
        held_out_groups=held_out,
        compress=compress,
    )


#: Node counts of the capacity selection: the paper's range extended to what a 100 Hz
#: feedforward needs (docs/design.md §8).
CAPACITY_CANDIDATES = (7, 10, 15, 20, 30, 45, 60)

#: Feature scalings of the capacity selection (:class:`FeatureScaler` compressions).
CAPACITY_COMPRESSIONS = ("asinh", "linear")


@dataclass(frozen=True)
class CapacitySelection:
    """Result of :func:`select_capacity`: node count and feature scaling chosen together.

    Attributes
    ----------
    selections : tuple of NodeSelection
        One node selection per feature scaling, in the order given (each with the same
        folds).
    best_n_hidden : int
        Node count of the lowest mean validation SSE per sample over every candidate and
        scaling (ties: fewer nodes, then the scaling given first).
    best_compress : str
        Feature scaling of that candidate.
    wall_time_s : float
        Wall time of the whole selection (s).
    """

    selections: tuple[NodeSelection, ...]
    best_n_hidden: int
    best_compress: str
    wall_time_s: float

    def selection(self, compress: str) -> NodeSelection:
        """Return the node selection of one feature scaling."""
        for sel in self.selections:
            if sel.compress == compress:
                return sel
        raise KeyError(f"{compress!r} was not a candidate scaling")

    @property
    def best(self) -> CandidateScore:
        """Score of the chosen candidate."""
        return self.selection(self.best_compress).score(self.best_n_hidden)

    def curve(self) -> list[dict[str, Any]]:
        """Return the validation curve: one row per scaling and node count (V², JSON).

        Each row holds ``compress``, ``n_hidden``, the mean and standard deviation of the
        validation SSE per sample (V²), ``fold_val_sse_per_sample_v2`` keyed by the held-out
        label (or the fold index for a sample partition) and ``n_failed``.
        """
        rows = []
        for sel in self.selections:
            labels = sel.held_out_groups or tuple(range(sel.k_folds))
            for s in sel.scores:
                rows.append(
                    {
                        "compress": sel.compress,
                        "n_hidden": s.n_hidden,
                        "val_sse_per_sample_mean_v2": _finite_or_none(s.val_sse_per_sample_mean),
                        "val_sse_per_sample_std_v2": _finite_or_none(s.val_sse_per_sample_std),
                        "fold_val_sse_per_sample_v2": {
                            str(lab): _finite_or_none(v)
                            for lab, v in zip(labels, s.fold_val_sse_per_sample, strict=True)
                        },
                        "fit_time_s": s.fit_time_s,
                        "n_failed": s.n_failed,
                    }
                )
        return rows

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON; NaN scores become None)."""
        first = self.selections[0]
        return {
            "best_n_hidden": self.best_n_hidden,
            "best_compress": self.best_compress,
            "held_out_groups": None
            if first.held_out_groups is None
            else list(first.held_out_groups),
            "n_samples": first.n_samples,
            "curve": self.curve(),
            "wall_time_s": self.wall_time_s,
        }


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def select_capacity(
    X: np.ndarray,
    U: np.ndarray,
    *,
    groups: Any = None,
    held_out: Sequence[Any] | None = None,
    candidates: Iterable[int] = CAPACITY_CANDIDATES,
    compressions: Iterable[str] = CAPACITY_COMPRESSIONS,
    k_folds: int | None = None,
    seed: int = 0,
    progress: Callable[[str, int, int, FitReport | None], None] | None = None,
    workers: int | None = 1,
    **fit_settings: Any,
) -> CapacitySelection:
    """Choose the node count and the feature scaling by cross-validated SSE.

    Runs :func:`select_hidden_nodes` once per feature scaling with the same folds
    (leave-one-group-out with ``groups``, the test of what a network carries to a trajectory
    it never saw) and keeps the candidate with the lowest mean validation SSE per sample.

    Parameters
    ----------
    X : numpy.ndarray, shape (N, 4)
        Features r (µm), v (µm/s), a (µm/s²), jerk (µm/s³).
    U : numpy.ndarray, shape (N,)
        Target control (V).
    groups : array_like, shape (N,), optional
        One label per sample (e.g. its trajectory); default a sample partition.
    held_out : sequence, optional
        The labels held out, one fold each (default all; see :func:`select_hidden_nodes`).
    candidates : iterable of int, default :data:`CAPACITY_CANDIDATES`
        Node counts to try.
    compressions : iterable of str, default :data:`CAPACITY_COMPRESSIONS`
        Feature compressions to try (:class:`FeatureScaler`).
    k_folds : int, optional
        As :func:`select_hidden_nodes`.
    seed : int, default 0
        Seed of the folds and the initialisations.
    progress : callable, optional
        ``progress(compress, n_hidden, fold, report)`` after each fit.
    workers : int or None, default 1
        As :func:`select_hidden_nodes`; one pool serves every scaling.
    **fit_settings
        Other :class:`~piezo_opt.training.problem.FitSettings` fields (``max_iter``, …).

    Returns
    -------
    CapacitySelection
        The curve and the chosen candidate.

    Raises
    ------
    ValueError
        If there are no scalings, or as :func:`select_hidden_nodes`.
    """
    t0 = time.perf_counter()
    comps = list(compressions)
    if not comps:
        raise ValueError("compressions must name at least one feature scaling")
    X = check_features(X)
    U = check_targets(U, X.shape[0])
    cands, folds, fold_labels = validation_folds(
        X, candidates, k_folds, groups, held_out, seed, True
    )
    settings = _fit_settings(fit_settings, seed)
    selections = []
    runner = FoldRunner(workers, len(comps) * len(cands) * len(folds))
    for comp in comps:
        t_comp = time.perf_counter()
        report = None if progress is None else _tagged(progress, comp)
        scores = _scores(runner, X, U, cands, folds, settings, comp, report)
        selections.append(
            _selection(scores, folds, seed, True, X.shape[0], t_comp, fold_labels, comp)
        )
    valid = [
        (s.val_sse_per_sample_mean, s.n_hidden, i, sel.compress)
        for i, sel in enumerate(selections)
        for s in sel.scores
        if math.isfinite(s.val_sse_per_sample_mean)
    ]
    _, best_j, _, best_c = min(valid)
    return CapacitySelection(
        selections=tuple(selections),
        best_n_hidden=int(best_j),
        best_compress=str(best_c),
        wall_time_s=time.perf_counter() - t0,
    )


def _tagged(
    progress: Callable[[str, int, int, FitReport | None], None], compress: str
) -> Callable[[int, int, FitReport | None], None]:
    def report(j: int, fold: int, rep: FitReport | None) -> None:
        progress(compress, j, fold, rep)

    return report
