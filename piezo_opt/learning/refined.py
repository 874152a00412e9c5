"""Offline training data refined by filtered learning, and its held-out tracking check.

The raw closed-loop data of the paper (``u_ff + u_fb`` of feedback-only runs) pairs each
reference with the control that produced an output ``y ≠ r``: a network fitted to it
learns the first run's mistakes. :func:`refined_training_data` runs a few iterations of
:class:`~piezo_opt.learning.ilc.PeriodicILC` (the learning filter of docs/design.md §8) on
each training trajectory first and pairs the trajectory's features with the converged
feedforward table, the control that makes the plant follow it (docs/design.md §8).
:func:`held_out_tracking` then checks what a network of a given size carries to a trajectory
it was not trained on: fitted without one trajectory's samples, run once on it with feedback.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from piezo_opt.closed_loop import simulate
from piezo_opt.learning.filter import LearningFilter
from piezo_opt.learning.ilc import PeriodicILC, filter_for_trajectory
from piezo_opt.learning.periodic import period_samples
from piezo_opt.models.network import RBFNetwork
from piezo_opt.training.dataset import FEATURE_SOURCES, Dataset, period_phases
from piezo_opt.validation import positive_int

__all__ = [
    "REFINE_ITERATIONS",
    "TABLE_SOURCES",
    "RefinedData",
    "held_out_tracking",
    "refined_training_data",
]

#: Learning iterations per training trajectory. On the built-in stage (seed 0, Table III
#: sines, γ = 0.5) each iteration halves the error: after 10 the tables track to
#: 0.002–0.007 µm rms at 1–100 Hz, well under what a 15–60-node network fitted to them
#: reaches (0.005–0.6 µm); after 5 they are still at 0.008–0.17 µm, which the network copies.
REFINE_ITERATIONS = 10

#: Where a refined table comes from: the learned feedforward, or the feedback-only run's
#: total control when learning kept no table better than feedback only.
TABLE_SOURCES = ("learned", "feedback")


@dataclass(frozen=True, eq=False)
class RefinedData:
    """Training data refined by filtered learning (:func:`refined_training_data`).

    Attributes
    ----------
    dataset : Dataset
        Features and the converged feedforward (V); ``groups`` is the trajectory index.
    names : tuple of str
        Name of each training trajectory (group ``i`` is ``names[i]``).
    e_rms_um : tuple of tuple of float
        Per trajectory, the e_rms (µm) of the run with the table after ``k`` learning
        updates, ``k = 0 … n_iterations`` (``k = 0``: feedback only).
    feedforward_v : tuple of numpy.ndarray
        Per trajectory, the converged feedforward over one period (V).
    filters : tuple of LearningFilter
        The learning filter used on each trajectory.
    n_iterations : int
        Learning iterations per trajectory.
    wall_time_s : float
        Wall time of the learning runs (s).
    sources : tuple of str
        Per trajectory, where its table comes from (:data:`TABLE_SOURCES`): ``'learned'``,
        the learned feedforward table; ``'feedback'``, the total control of the
        feedback-only run, when no learned table tracked better than feedback only.
    """

    dataset: Dataset
    names: tuple[str, ...]
    e_rms_um: tuple[tuple[float, ...], ...]
    feedforward_v: tuple[np.ndarray, ...] = field(repr=False)
    filters: tuple[LearningFilter, ...] = field(repr=False)
    n_iterations: int = REFINE_ITERATIONS
    wall_time_s: float = 0.0
    sources: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """Plain-data summary (JSON): error per iteration and filter per trajectory."""
        return {
            "n_iterations": self.n_iterations,
            "features": self.dataset.features,
            "n_samples": self.dataset.n_samples,
            "trajectories": list(self.names),
            "e_rms_um_per_iteration": {
                name: list(curve) for name, curve in zip(self.names, self.e_rms_um, strict=True)
            },
            "learning_filter": {
                name: {"gamma": float(f.gamma), "q_cutoff_hz": float(f.q_cutoff_hz)}
                for name, f in zip(self.names, self.filters, strict=True)
            },
            "table_source": dict(zip(self.names, self.sources, strict=True)),
            "wall_time_s": self.wall_time_s,
        }


def _equal_share(data: Dataset, n: int, n_period: int, group: int) -> Dataset:
    """About ``n`` samples of one trajectory, every phase of its period weighted the same.

    The last period of ``data`` picked by :func:`~piezo_opt.training.dataset.period_phases`.
    """
    m = data.n_samples
    n_last = min(n_period, m)
    idx = m - n_last + period_phases(n_last, n)
    return Dataset(data.X[idx], data.U[idx], data.features, 1, np.full(idx.size, group))


def refined_training_data(
    plant: Any,
    trajectories: Sequence[Any],
    feedback: Any,
    loop_models: Sequence[Any] | None = None,
    *,
    learning_filters: Sequence[LearningFilter] | None = None,
    n_iterations: int = REFINE_ITERATIONS,
    features: str = "reference",
    samples_per_trajectory: int = 5000,
    filter_hz: float = 1000.0,
    seed: int | None = 0,
    progress: Callable[[str], None] | None = None,
) -> RefinedData:
    """Learn the feedforward of each training trajectory, then pair it with its features.

    On each periodic trajectory :class:`~piezo_opt.learning.ilc.PeriodicILC` runs
    ``n_iterations`` runs from feedback only; the feedforward table after the last update
    is run once more, and the steady-state periods of that run (all but the first) give the
    samples: the features of the reference (or of the measured output) against the table's
    feedforward (V). Where no learned table tracked better than feedback only (run 1 is the
    best run: on a reference the input range cannot follow, the learning guard stops at
    run 2 and keeps the 0 V table), the samples are the final run's applied total control
    ``u`` instead, the paper's closed-loop data for that trajectory: a 0 V table would teach
    the fits that it needs no voltage (``RefinedData.sources``). Every trajectory
    contributes about ``samples_per_trajectory`` samples,
    each phase of its period weighted the same (every k-th sample of a long period, a short
    one repeated whole), so that trajectories weigh about the same in a fit; each is its own
    group of ``Dataset.groups``.

    Parameters
    ----------
    plant : Plant
        Any Plant.
    trajectories : sequence of Trajectory
        Periodic training references (whole samples per period, at least two periods).
    feedback : Feedback
        The feedback law of the runs (reset before each), e.g. ``design.controller()``.
    loop_models : sequence of control.LTI, optional
        Models u (V) → y (µm) of the loop the learning filters are designed over
        (:func:`~piezo_opt.learning.ilc.filter_for_trajectory`); needed unless
        ``learning_filters`` is given.
    learning_filters : sequence of LearningFilter, optional
        One filter per trajectory, used instead of designing them.
    n_iterations : int, default :data:`REFINE_ITERATIONS`
        Learning runs per trajectory.
    features : {'reference', 'output'}, default 'reference'
        Features of the reference's analytic derivatives, or of the measured output of the
        final run (low-passed at ``filter_hz``, Hz).
    samples_per_trajectory : int, default 5000
        Samples per trajectory.
    filter_hz : float, default 1000
        Low-pass corner of output features (Hz).
    seed : int, optional
        Noise seed of every run.
    progress : callable, optional
        Receives one line per trajectory.

    Returns
    -------
    RefinedData
        The data set and the error per iteration.

    Raises
    ------
    ValueError
        For no trajectories, a non-periodic one or one shorter than two periods, neither
        models nor filters (or one filter count per trajectory missing), a bad feature
        source or count.
    """
    t0 = time.perf_counter()
    trajs = list(trajectories)
    if not trajs:
        raise ValueError("trajectories must hold at least one periodic reference")
    n_it = positive_int("n_iterations", n_iterations)
    n_samples = positive_int("samples_per_trajectory", samples_per_trajectory)
    if features not in FEATURE_SOURCES:
        raise ValueError(f"features must be one of {FEATURE_SOURCES}, got {features!r}")
    if learning_filters is None:
        if loop_models is None:
            raise ValueError("give loop_models (to design the learning filters) or filters")
        filters = [filter_for_trajectory(t, loop_models, feedback)[0] for t in trajs]
    else:
        filters = list(learning_filters)
        if len(filters) != len(trajs):
            raise ValueError(
                f"learning_filters must hold one filter per trajectory ({len(trajs)}), "
                f"got {len(filters)}"
            )
    parts, curves, tables, names, sources = [], [], [], [], []
    for i, (traj, filt) in enumerate(zip(trajs, filters, strict=True)):
        n = period_samples(traj)
        if traj.n_samples < 2 * n:
            raise ValueError(
                f"trajectory {traj.name!r} holds {traj.n_samples / n:.3g} periods; at least two "
                "are needed (the first is the transient)"
            )
        ilc = PeriodicILC(n_it, learning_filter=filt, fresh_noise=False)
        curve = ilc.run(plant, traj, feedback, seed=seed)
        final = simulate(plant, traj, ilc.feedforward_, feedback, seed=seed)
        curves.append((*(float(e) for e in curve.e_rms_um), float(final.e_rms_um)))
        # run 1 (feedback only) was the best: the guard keeps its 0 V table, and the control
        # under which the plant followed best is the feedback's, the applied total control
        source = "feedback" if curve.best_run == 1 else "learned"
        u_table = final.u if source == "feedback" else final.u_ff
        sources.append(source)
        tables.append(np.asarray(u_table[-n:], dtype=float).copy())
        names.append(str(traj.name))
        data = Dataset.from_result(final, u_v=u_table, features=features, filter_hz=filter_hz)
        parts.append(_equal_share(data, n_samples, n, i))
        if progress is not None:
            note = "" if source == "learned" else " (no table beat feedback only: its control)"
            progress(
                f"  {traj.name}: e_rms {curves[-1][0]:.4g} → {curves[-1][-1]:.4g} µm after "
                f"{n_it} learning runs{note}"
            )
    return RefinedData(
        dataset=Dataset.concatenate(parts),
        names=tuple(names),
        e_rms_um=tuple(curves),
        feedforward_v=tuple(tables),
        filters=tuple(filters),
        n_iterations=n_it,
        wall_time_s=time.perf_counter() - t0,
        sources=tuple(sources),
    )


def held_out_tracking(
    plant: Any,
    data: Dataset,
    trajectories: Sequence[Any],
    feedback: Any,
    *,
    held_out: Sequence[int] | None = None,
    seed: int | None = 0,
    **network_params: Any,
) -> list[float]:
    """Return the run-1 e_rms (µm) of networks on the trajectories they were not fitted to.

    For each trajectory ``i`` (group ``i`` of ``data.groups``), an
    :class:`~piezo_opt.models.network.RBFNetwork` with ``network_params`` is fitted to the
    samples of the other groups and run once on trajectory ``i`` with ``feedback``: the
    closed-loop confirmation of a leave-one-trajectory-out cross-validation.

    Parameters
    ----------
    plant : Plant
        Any Plant.
    data : Dataset
        Training data with ``groups`` ``0 … len(trajectories) − 1``.
    trajectories : sequence of Trajectory
        The trajectory of each group.
    feedback : Feedback
        The feedback law of the runs.
    held_out : sequence of int, optional
        The groups to hold out, in this order (default every one).
    seed : int, optional
        Noise seed of the runs.
    **network_params
        Hyper-parameters of :class:`~piezo_opt.models.network.RBFNetwork` (``n_hidden``,
        ``compress``, ``max_iter``, …).

    Returns
    -------
    list of float
        e_rms (µm) on each held-out trajectory (true position where the plant knows it).

    Raises
    ------
    ValueError
        If ``data`` has no groups, they do not number the trajectories, or ``held_out``
        names another group.
    """
    trajs = list(trajectories)
    groups = data.groups
    if groups is None or set(np.unique(groups).tolist()) != set(range(len(trajs))):
        raise ValueError(
            f"data.groups must number the {len(trajs)} trajectories 0…{len(trajs) - 1}"
        )
    order = range(len(trajs)) if held_out is None else [int(i) for i in held_out]
    if any(not 0 <= i < len(trajs) for i in order):
        raise ValueError(f"held_out must name groups 0…{len(trajs) - 1}, got {list(order)}")
    out = []
    for i in order:
        traj = trajs[i]
        keep = groups != i
        net = RBFNetwork(**network_params).fit(data.X[keep], data.U[keep])
        out.append(float(simulate(plant, traj, net, feedback, seed=seed).e_rms_um))
    return out
