"""Independent learning sessions, run here one after the other or in spawned processes."""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import control
import numpy as np

from piezo_opt.compiled import run_tasks, worker_count
from piezo_opt.learning.learner import RunToRunLearner

__all__ = ["Session", "run_sessions"]

#: One learning session for :func:`run_sessions`: the learner, the plant, the trajectory,
#: the feedback and the noise seed of :meth:`RunToRunLearner.run`.
Session = tuple[RunToRunLearner, Any, Any, Any, "int | None"]


@dataclass(frozen=True)
class _StateSpaceData:
    """A discrete state-space model as plain arrays (python-control's own does not pickle).

    ``original`` is the model itself, kept in this process and not pickled: a session the
    pool cannot take runs here with the very models the learner was given.
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    dt: Any
    original: Any = field(default=None, compare=False, repr=False)

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "original": None}

    def model(self) -> Any:
        """Return the model: the original here, rebuilt from the arrays in another process."""
        if self.original is not None:
            return self.original
        return control.ss(self.a, self.b, self.c, self.d, self.dt)


def _portable(models: Sequence[Any] | None) -> list[Any] | None:
    """``models`` with each state-space model as :class:`_StateSpaceData`."""
    if models is None:
        return None
    return [
        _StateSpaceData(m.A, m.B, m.C, m.D, m.dt, m) if isinstance(m, control.StateSpace) else m
        for m in models
    ]


def _run_session(
    learner: RunToRunLearner, plant: Any, trajectory: Any, feedback: Any, seed: int | None
) -> dict[str, Any]:
    """Run one session (on a picklable copy of the learner); return its fitted attributes."""
    if learner.loop_models is not None:
        learner.loop_models = [
            m.model() if isinstance(m, _StateSpaceData) else m for m in learner.loop_models
        ]
    learner.run(plant, trajectory, feedback, seed=seed)
    return {k: v for k, v in vars(learner).items() if k.endswith("_") and not k.startswith("_")}


def run_sessions(sessions: Sequence[Session], *, workers: int | None = 1) -> list[RunToRunLearner]:
    """Run independent learning sessions, here one after the other or in spawned processes.

    Each session is ``learner.run(plant, trajectory, feedback, seed=seed)``
    (:meth:`RunToRunLearner.run`). A session starts from its own plant reset and noise
    seed and runs with one BLAS thread, so its results are the same bits wherever and in
    whatever order it runs.

    Parameters
    ----------
    sessions : sequence of (RunToRunLearner, Plant, Trajectory, feedback, int or None)
        The sessions: learner, plant, reference, feedback law and noise seed.
    workers : int or None, default 1
        Processes: 1 runs the sessions here, in order; more run them in the process-wide
        pool of that many spawned processes (:func:`~piezo_opt.compiled.run_tasks`: a
        copy of the learner, the plant, trajectory and feedback are pickled to it, the
        fitted attributes come back; a session that cannot run there, e.g. on a plant whose
        class the spawned process cannot import, or that fails there, is run here with the
        learner's own loop models); None takes the CPUs the other processes leave idle now
        (:func:`~piezo_opt.compiled.idle_cpus`).

    Returns
    -------
    list of RunToRunLearner
        The learners of ``sessions``, in their order, fitted (``curve_``, ``network_``,
        ``last_result_``).

    Raises
    ------
    ValueError
        If ``workers`` is not a positive integer or None, or a session is not a 5-tuple.
    """
    jobs = list(sessions)
    for i, job in enumerate(jobs):
        if not (isinstance(job, tuple) and len(job) == 5 and isinstance(job[0], RunToRunLearner)):
            raise ValueError(
                f"sessions[{i}] must be (RunToRunLearner, plant, trajectory, feedback, seed)"
            )
    workers = worker_count(workers, len(jobs))
    learners = [job[0] for job in jobs]
    if workers == 1:
        for learner, plant, trajectory, feedback, seed in jobs:
            learner.run(plant, trajectory, feedback, seed=seed)
        return learners
    tasks = {}
    for i, (learner, *rest) in enumerate(jobs):
        clone = copy.copy(learner)
        clone.loop_models = _portable(learner.loop_models)
        tasks[i] = (clone, *rest)

    def fitted(i: int, attributes: dict[str, Any]) -> None:
        for name, value in attributes.items():
            setattr(learners[i], name, value)

    run_tasks(_run_session, tasks, workers, done=fitted)
    return learners
