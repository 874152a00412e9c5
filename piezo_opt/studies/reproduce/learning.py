"""Learning on a study's plant: the learning filter, run-to-run learning and plain ILC."""

from __future__ import annotations

from typing import Any

from piezo_opt.learning.filter import LearningFilter
from piezo_opt.learning.ilc import PeriodicILC, filter_for_trajectory
from piezo_opt.learning.learner import RunToRunLearner
from piezo_opt.plant.protocol import Plant
from piezo_opt.signals import trajectories
from piezo_opt.studies.reproduce.context import StudyContext

__all__ = [
    "Filters",
    "filter_summary",
    "learning_filter",
    "online_learning",
    "online_session",
    "plain_ilc",
]

#: Learning filters by Table III frequency (``f"{f:g}"``): the filter and its design report.
Filters = dict[str, tuple[LearningFilter, dict[str, Any]]]


def learning_filter(
    ctx: StudyContext, trajectory: trajectories.Trajectory
) -> tuple[LearningFilter, dict[str, Any]]:
    """Design the learning filter for one period of ``trajectory`` over the identified loop.

    Returns the filter and its report (chosen γ, Q cut-off (Hz), predicted contraction per
    harmonic), see :func:`~piezo_opt.learning.ilc.filter_for_trajectory`.
    """
    return filter_for_trajectory(trajectory, ctx.learning_models or ctx.models, ctx.pid())


def filter_summary(filt: LearningFilter, report: dict[str, Any]) -> dict[str, Any]:
    """Return the chosen γ, Q cut-off (Hz), worst predicted contraction and candidates tried.

    Parameters
    ----------
    filt : LearningFilter
        The designed filter.
    report : dict
        Its design report (``max_contraction``, ``tried``), from :func:`learning_filter`.

    Returns
    -------
    dict
        ``{gamma, q_cutoff_hz, max_contraction, n_candidates_tried}`` as ``metrics.json``
        writes it.
    """
    return {
        "gamma": float(filt.gamma),
        "q_cutoff_hz": float(filt.q_cutoff_hz),
        "max_contraction": float(report["max_contraction"]),
        "n_candidates_tried": len(report["tried"]),
    }


def online_learning(
    ctx: StudyContext,
    trajectory: trajectories.Trajectory,
    *,
    n_runs: int,
    trigger_um: float | None = None,
    from_offline: bool = True,
    target: str = "filtered",
    learning_filter: LearningFilter | None = None,
    memory: bool | None = None,
) -> tuple[Any, Any]:
    """Run-to-run learning on one trajectory.

    Starts from the offline feedforward (``from_offline``) or, as in the paper's Algorithm 2,
    from feedback only with a network initialised on the first run's data. With the
    ``'filtered'`` target (docs/design.md §8) the network learns ``Q·(u_ff + L·e)`` plus the
    DC of ``u_fb``, the learning filter designed over the loop identified on the plant. The
    offline start is then the memory feedforward's tail when the study has one
    (``memory``, default: if it does): run 1 plays the tail, and the network learns what it
    leaves, ``settings.online_hidden`` nodes placed on the trajectory at the first learning
    run (docs/design.md §9); else the offline network, whose nodes are re-placed the same way
    (``init='refit'``). ``'paper'`` learns the total control as Algorithm 2 writes it and
    refines the offline network as it is.

    Returns
    -------
    curve : LearningCurve
        e_max, e_rms (µm) per run.
    learner : RunToRunLearner
        The learner (``feedforward_``, ``network_``, ``last_result_``).
    """
    learner, plant, trajectory, feedback, seed = online_session(
        ctx,
        trajectory,
        n_runs=n_runs,
        trigger_um=trigger_um,
        from_offline=from_offline,
        target=target,
        learning_filter=learning_filter,
        memory=memory,
    )
    curve = learner.run(plant, trajectory, feedback, seed=seed)
    return curve, learner


def online_session(
    ctx: StudyContext,
    trajectory: trajectories.Trajectory,
    *,
    n_runs: int,
    trigger_um: float | None = None,
    from_offline: bool = True,
    target: str = "filtered",
    learning_filter: LearningFilter | None = None,
    memory: bool | None = None,
) -> tuple[RunToRunLearner, Plant, trajectories.Trajectory, Any, int]:
    """Return the session of :func:`online_learning`, not yet run.

    The parameters are those of :func:`online_learning`; the session is what
    :func:`~piezo_opt.learning.sessions.run_sessions` runs (several at once on the idle CPUs).

    Returns
    -------
    tuple
        ``(learner, plant, reference, PID, seed)``.
    """
    if memory is None:
        memory = ctx.memory_network is not None
    if memory and ctx.memory_network is None:
        raise ValueError("memory=True needs a study context with a memory feedforward")
    base = ctx.memory_network.tail_ if memory and from_offline and target == "filtered" else None
    refit = from_offline and target == "filtered" and base is None
    learner = RunToRunLearner(
        fresh_noise=False,  # release 0.2's protocol: one noise realisation
        # the paper's learner keeps the offline network's size
        n_hidden=ctx.settings.online_hidden if target == "filtered" else ctx.network.n_hidden,
        target=target,
        loop_models=ctx.learning_models or ctx.models or None,
        learning_filter=learning_filter,
        network=ctx.network if from_offline and base is None else None,
        base=base,
        init="refit" if refit else "least-squares",
        n_runs=n_runs,
        trigger_um=trigger_um,
        seed=ctx.seed,
        epochs=ctx.settings.online_epochs,
    )
    return learner, ctx.plant, trajectory, ctx.pid(), ctx.seed


def plain_ilc(
    ctx: StudyContext, trajectory: trajectories.Trajectory, *, n_runs: int
) -> tuple[Any, PeriodicILC]:
    """Plain periodic ILC + feedback (``ILC+FB``) on one trajectory, from feedback only.

    Returns
    -------
    curve : LearningCurve
        e_max, e_rms (µm) per run.
    ilc : PeriodicILC
        The learner (``feedforward_``, ``filter_``, ``filter_report_``).
    """
    ilc = PeriodicILC(
        n_runs, loop_models=ctx.learning_models or ctx.models or None, fresh_noise=False
    )
    curve = ilc.run(ctx.plant, trajectory, ctx.pid(), seed=ctx.seed)
    return curve, ilc
