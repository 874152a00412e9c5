"""The offline feedforwards of a study: refined data, capacity by cross-validation, the fits.

:func:`train_offline` refines the training data on the Table III sines, chooses the network's
capacity on held-out frequencies, fits the chosen network and the paper's size, and fits the
memory feedforward with its residual size chosen by held-out closed-loop error.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from piezo_opt.closed_loop import simulate
from piezo_opt.control.design import FeedbackDesign
from piezo_opt.learning.refined import held_out_tracking, refined_training_data
from piezo_opt.models.memory import MemoryRBFNetwork
from piezo_opt.models.network import RBFNetwork
from piezo_opt.models.selection import select_memory_capacity
from piezo_opt.paper import table3_periods
from piezo_opt.plant.protocol import Plant
from piezo_opt.signals import trajectories
from piezo_opt.studies.reproduce.references import loop_settled_periods, reference_sine
from piezo_opt.studies.reproduce.settings import Progress, ReproduceSettings, say
from piezo_opt.training.dataset import Dataset
from piezo_opt.training.folds import interior_groups
from piezo_opt.training.selection import select_capacity

__all__ = [
    "OfflineTraining",
    "train_offline",
]


@dataclass(frozen=True)
class OfflineTraining:
    """The offline feedforwards of a study and the report of their training.

    Attributes
    ----------
    report : dict
        The training report of ``metrics.json`` (``training``: samples, chosen size and
        scaling, fit report, refined data, capacity curve, paper network, memory network,
        ``wall_time_total_s`` in s).
    network : RBFNetwork
        The chosen network.
    paper_network : RBFNetwork
        The paper's size; the same object as ``network`` if the choice is that.
    memory_network : MemoryRBFNetwork or None
        The memory feedforward; None with one training frequency.
    dataset : Dataset
        The refined training data (features, targets V, one group per frequency).
    """

    report: dict[str, Any]
    network: RBFNetwork
    paper_network: RBFNetwork
    memory_network: MemoryRBFNetwork | None
    dataset: Dataset


@dataclass(frozen=True)
class _Fold:
    """What every cross-validation of the offline training shares (plant, loop, data)."""

    plant: Plant
    design: FeedbackDesign
    trajs: list[trajectories.Trajectory]
    names: list[str]
    settings: ReproduceSettings
    seed: int
    progress: Progress | None
    workers: int | None


def train_offline(
    plant: Plant,
    design: FeedbackDesign,
    learning_models: list[Any],
    loop: dict[str, Any],
    freqs_hz: Sequence[float],
    settings: ReproduceSettings,
    seed: int,
    progress: Progress | None = None,
    workers: int | None = None,
) -> OfflineTraining:
    """Refine the training data, choose the capacity, fit the chosen and the paper's network.

    The training trajectories are the Table III sines (as Table III runs them); the
    cross-validation holds out one frequency at a time on an even spread of
    ``settings.cv_samples_per_freq`` samples of each — the frequencies whose features lie
    inside the others' range (:func:`~piezo_opt.training.folds.interior_groups`; all if
    none does) — and the held-out networks of the chosen candidate and of the paper's size
    are run once on the frequency they did not see (with the PID).

    Parameters
    ----------
    plant : Plant
        The plant under study.
    design : FeedbackDesign
        Its feedback loop.
    learning_models : list of control.LTI
        The loop identified on the plant (for the learning filter of the refinement).
    loop : dict
        The loop report of a black-box plant (its settling time sets the periods).
    freqs_hz : sequence of float
        Training frequencies (Hz).
    settings : ReproduceSettings
        Sizes of the training.
    seed : int
        Seed of the noise and the fits.
    progress : callable, optional
        Receives one line per step.
    workers : int, optional
        Processes of the cross-validations (the same bits with any count).

    Returns
    -------
    OfflineTraining
        The models, their data and the training report.
    """
    t0 = time.perf_counter()
    trajs = [
        reference_sine(plant, f, n_periods=loop_settled_periods(loop, f, table3_periods(f)))
        for f in freqs_hz
    ]
    names = [f"{f:g}" for f in freqs_hz]
    fold = _Fold(plant, design, trajs, names, settings, seed, progress, workers)
    say(
        progress,
        f"refining the training data: {settings.refine_iterations} filtered-learning runs at "
        f"{', '.join(names)} Hz",
    )
    refined = refined_training_data(
        plant,
        trajs,
        design.controller(),
        learning_models,
        n_iterations=settings.refine_iterations,
        features=settings.features,
        samples_per_trajectory=settings.samples_per_freq,
        seed=seed,
        progress=progress,
    )
    data = refined.dataset
    if len(trajs) < 2:
        j, comp = settings.paper_hidden, "asinh"
        capacity: dict[str, Any] = {
            "held_out_rule": "none",
            "reason": "one training frequency: nothing to hold out, the paper's size",
        }
        say(progress, f"  one training frequency: no cross-validation, {j} nodes")
    else:
        j, comp, capacity = _choose_capacity(fold, data)
    net, paper = _fit_networks(data, j, comp, settings, seed, progress)
    memory, memory_report = _memory_network(fold, refined, data)
    report = {
        "n_samples": data.n_samples,
        "features": data.features,
        "n_hidden": j,
        "compress": comp,
        **net.fit_report_.to_dict(),
        "refined_data": refined.to_dict(),
        "capacity": capacity,
        "paper_network": {"n_hidden": paper.n_hidden, **paper.fit_report_.to_dict()},
        "memory_network": memory_report,
        "wall_time_total_s": time.perf_counter() - t0,
    }
    return OfflineTraining(report, net, paper, memory, data)


def _fit_networks(
    data: Dataset,
    j: int,
    comp: str,
    settings: ReproduceSettings,
    seed: int,
    progress: Progress | None,
) -> tuple[RBFNetwork, RBFNetwork]:
    """Fit the chosen network and the paper's size (the same object if that is the choice)."""
    say(progress, f"training the RBF network offline (IPOPT, {data.n_samples} samples, J = {j})")

    def report_iter(k: int, obj: float) -> None:
        if k % 25 == 0:
            say(progress, f"  iteration {k}: objective {obj:.4g} V²")

    net = RBFNetwork(j, compress=comp, seed=seed, max_iter=settings.max_iter)
    net.fit(data.X, data.U, progress=report_iter)
    say(progress, "  " + net.fit_report_.summary())
    paper = net
    if (j, comp) != (settings.paper_hidden, "asinh"):
        say(progress, f"training the paper's 4-{settings.paper_hidden}-1 network on the same data")
        paper = RBFNetwork(settings.paper_hidden, seed=seed, max_iter=settings.max_iter)
        paper.fit(data.X, data.U)
        say(progress, "  " + paper.fit_report_.summary())
    return net, paper


@dataclass(frozen=True)
class _HeldOutTracking:
    """Closed-loop e_rms (µm) of a fold's memory model on held-out trajectory ``g``, PID loop.

    A module-level class, not a closure, so that the memory feedforward's cross-validation
    can send it to spawned worker processes.
    """

    plant: Plant
    trajectories: tuple[trajectories.Trajectory, ...]
    design: FeedbackDesign
    seed: int

    def __call__(self, model: MemoryRBFNetwork, g: int) -> float:
        """Track trajectory ``g`` once with ``model`` as feedforward; return e_rms (µm)."""
        ctrl = self.design.controller()
        return simulate(self.plant, self.trajectories[g], model, ctrl, seed=self.seed).e_rms_um


def _memory_network(
    fold: _Fold, refined: Any, data: Dataset
) -> tuple[MemoryRBFNetwork | None, dict[str, Any]]:
    """Fit the memory feedforward to the refined tables, its residual size cross-validated.

    The folds hold out the same frequencies as the network's capacity selection (the
    interior ones); each fold's model (tail and residual network fitted without that
    frequency) tracks it once with the PID, and the residual size of the lowest geometric
    mean e_rms wins. The folds run on ``workers`` processes (the same bits with any count).
    """
    t0 = time.perf_counter()
    trajs, names, settings, progress = fold.trajs, fold.names, fold.settings, fold.progress
    if len(trajs) < 2:
        say(progress, "  one training frequency: no memory feedforward (nothing to hold out)")
        return None, {"reason": "one training frequency: nothing to hold out"}
    interior = interior_groups(data.X, np.asarray(names)[data.groups])
    held = [names.index(h) for h in interior] if interior else list(range(len(trajs)))
    say(
        progress,
        "fitting the memory feedforward (linear tail over play operators + residual network): "
        f"residual sizes {', '.join(map(str, settings.memory_candidates))}, holding out "
        f"{', '.join(names[i] for i in held)} Hz in closed loop",
    )
    sel = select_memory_capacity(
        trajs,
        refined.feedforward_v,
        held_out=held,
        candidates=settings.memory_candidates,
        track=_HeldOutTracking(fold.plant, tuple(trajs), fold.design, fold.seed),
        workers=fold.workers,
        samples_per_trajectory=settings.cv_samples_per_freq,
        max_iter=settings.cv_max_iter,
        seed=fold.seed,
    )
    j = sel.best_n_hidden
    scores = ", ".join(
        f"J={c}: {v:.3g} µm" for c, v in zip(sel.candidates, sel.scores(), strict=True)
    )
    say(progress, f"  held-out e_rms (geometric mean) {scores}; chosen J = {j}")
    model = MemoryRBFNetwork(
        j,
        samples_per_trajectory=settings.samples_per_freq,
        max_iter=settings.max_iter,
        seed=fold.seed,
    ).fit(trajs, refined.feedforward_v)
    summary = "tail only" if model.fit_report_ is None else model.fit_report_.summary()
    say(progress, f"  memory feedforward: {len(model.tail_.coef)} tail coefficients, {summary}")
    report = {
        "n_hidden": j,
        "thresholds_um": list(model.tail_.thresholds_um),
        "n_tail_coefficients": len(model.tail_.coef),
        "selection": {**sel.to_dict(), "held_out_names": [names[i] for i in held]},
        "fit_report": None if model.fit_report_ is None else model.fit_report_.to_dict(),
        "wall_time_s": time.perf_counter() - t0,
    }
    return model, report


def _choose_capacity(fold: _Fold, data: Dataset) -> tuple[int, str, dict[str, Any]]:
    """Cross-validate the capacity on held-out frequencies; return J, scaling and report."""
    settings, names = fold.settings, fold.names
    cv = data.per_group(settings.cv_samples_per_freq)
    labels = np.asarray(names)[cv.groups]
    # a held-out frequency outside the others' feature range tests extrapolation: no vote
    interior = interior_groups(data.X, np.asarray(names)[data.groups])
    held = interior if interior else list(names)
    say(
        fold.progress,
        f"choosing the capacity: {len(settings.capacity_candidates)} node counts × "
        f"{len(settings.capacity_compressions)} scalings, holding out {', '.join(held)} Hz "
        f"one at a time ({cv.n_samples} samples)",
    )
    cap = select_capacity(
        cv.X,
        cv.U,
        groups=labels,
        held_out=held,
        candidates=settings.capacity_candidates,
        compressions=settings.capacity_compressions,
        seed=fold.seed,
        max_iter=settings.cv_max_iter,
        workers=fold.workers,
    )
    j, comp = cap.best_n_hidden, cap.best_compress
    held_out_v2 = cap.best.val_sse_per_sample_mean
    say(fold.progress, f"  chosen {j} nodes, {comp} scaling (held-out {held_out_v2:.3g} V²)")
    fold_order = [str(h) for h in cap.selections[0].held_out_groups]
    confirm = {
        label: _held_out_e_rms(fold, cv, fold_order, size, scaling)
        for label, size, scaling in (
            ("chosen", j, comp),
            ("paper", settings.paper_hidden, "asinh"),
        )
    }
    capacity = {
        **cap.to_dict(),
        "held_out_rule": "interior" if interior else "all",
        "cv_samples_per_freq": settings.cv_samples_per_freq,
        "cv_max_iter": settings.cv_max_iter,
        "held_out_e_rms_um": confirm,
    }
    return j, comp, capacity


def _held_out_e_rms(
    fold: _Fold, cv: Dataset, fold_order: list[str], size: int, scaling: str
) -> dict[str, float]:
    """``{held-out frequency: e_rms µm}`` of the fold networks of one size, run 1 with the PID."""
    e_rms = held_out_tracking(
        fold.plant,
        cv,
        fold.trajs,
        fold.design.controller(),
        held_out=[fold.names.index(h) for h in fold_order],
        seed=fold.seed,
        n_hidden=size,
        compress=scaling,
        max_iter=fold.settings.cv_max_iter,
    )
    return dict(zip(fold_order, e_rms, strict=True))
