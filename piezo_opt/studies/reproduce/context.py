"""The study context: the plant, its loop, baselines and offline feedforwards (:func:`prepare`).

:func:`prepare` is the public builder of a :class:`StudyContext`: ``run_reproduce``,
``studies.robustness`` and the benchmarks start from it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from piezo_opt.baselines.identification import Baselines, identify_baselines
from piezo_opt.compiled import worker_count
from piezo_opt.control.design import FeedbackDesign
from piezo_opt.control.identification import LoopIdentification, identify_loop
from piezo_opt.control.loop_design import design_black_box, design_for_plant
from piezo_opt.learning.ilc import LEARNING_MODE_SHIFT
from piezo_opt.models.memory import MemoryRBFNetwork
from piezo_opt.models.network import RBFNetwork
from piezo_opt.paper import TABLE3_FREQS_HZ, table3_periods
from piezo_opt.plant.protocol import (
    ModelledPlant,
    Plant,
    as_plant,
    input_range_v,
    reference_range_um,
)
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.signals import trajectories
from piezo_opt.studies.reproduce.offline import train_offline
from piezo_opt.studies.reproduce.references import loop_settled_periods, reference_sine
from piezo_opt.studies.reproduce.settings import Progress, ReproduceSettings, say
from piezo_opt.studies.reproduce.warnings import slew_warnings, stroke_warnings
from piezo_opt.training.dataset import Dataset

__all__ = [
    "StudyContext",
    "prepare",
    "settled_periods",
    "table3_reference",
]


@dataclass
class StudyContext:
    """Everything the studies share: the plant, its loop, baselines and trained network.

    Attributes
    ----------
    plant : Plant
        The plant under study.
    design : FeedbackDesign
        The robust feedback design (bandwidth Hz, margins).
    baselines : Baselines
        Identified IFF and IFF+FB controllers.
    network : RBFNetwork
        The offline-trained network, of the node count and feature scaling chosen by
        cross-validation.
    training : dict
        Training report (refined data, cross-validation curve, solver, SSE, wall time).
    seed : int
        Seed of every random choice.
    quick : bool
        Reduced settings for smoke runs.
    loop : dict
        How a black-box plant's loop was identified and chosen (empty for the built-in stage).
    models : list of control.LTI
        The linear models u (V) → y (µm) the loop was designed for, nominal first.
    learning_models : list of control.LTI
        The loop identified on this plant (:func:`~piezo_opt.learning.ilc.identified_loop_models`),
        nominal first: the learning filter is designed over them.
    warnings : list of str
        Problems the studies may show (a reference outside the plant's stroke).
    paper_network : RBFNetwork or None
        The paper's size (``settings.paper_hidden`` nodes) fitted to the same data; the
        chosen ``network`` itself when the selection chose that size and scaling.
    memory_network : MemoryRBFNetwork or None
        The memory feedforward (a linear tail over play operators of the reference plus a
        residual network of the size chosen by held-out closed-loop error) fitted to the
        same refined feedforward (:mod:`piezo_opt.models.memory`).
    workers : int or None
        Processes for the independent fits and learning sessions (None: the CPUs the other
        processes leave idle, :func:`~piezo_opt.compiled.idle_cpus`); the results do not
        depend on it.
    dataset : Dataset or None
        The refined offline training data the networks were fitted to (features, targets V,
        one group per training frequency).
    learning_loop : LoopIdentification or None
        The identification behind ``learning_models`` (its nominal fit, slopes, measured
        noise): what the noise-aware learning rule refits (docs/design.md §8).
    """

    plant: Plant
    design: FeedbackDesign
    baselines: Baselines
    network: RBFNetwork
    training: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    quick: bool = False
    loop: dict[str, Any] = field(default_factory=dict)
    models: list[Any] = field(default_factory=list)
    learning_models: list[Any] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    paper_network: RBFNetwork | None = None
    memory_network: MemoryRBFNetwork | None = None
    workers: int | None = None
    dataset: Dataset | None = None
    learning_loop: LoopIdentification | None = None

    def pid(self) -> Any:
        """Return a fresh instance of the designed feedback controller."""
        return self.design.controller()

    @property
    def settings(self) -> ReproduceSettings:
        """Sizes of the studies (:data:`QUICK` in quick mode)."""
        return ReproduceSettings.of(self.quick)


@dataclass(frozen=True)
class _Loop:
    """The feedback loop of a plant: design, its models, the black-box report, warnings."""

    design: FeedbackDesign
    models: dict[str, Any]
    report: dict[str, Any]
    warnings: list[str]


def prepare(
    plant: Plant | None = None,
    *,
    freqs_hz: Sequence[float] = TABLE3_FREQS_HZ,
    seed: int = 0,
    quick: bool = False,
    workers: int | None = None,
    progress: Progress | None = None,
) -> StudyContext:
    """Design the loop, identify the baselines and train the offline network on a plant.

    The public builder of the :class:`StudyContext` every study of the package runs on.

    Parameters
    ----------
    plant : Plant, optional
        Default the built-in ``PiezoStage``; anything else goes through
        :func:`~piezo_opt.plant.protocol.as_plant` once, here.
    freqs_hz : sequence of float
        Training and Table III frequencies (Hz).
    seed : int
        Seed of the noise, the identification and the training.
    quick : bool
        Fewer samples and iterations.
    workers : int, optional
        Processes for the cross-validation's fits and the studies' learning sessions
        (default: the idle CPUs); the results do not depend on it.
    progress : callable, optional
        Receives one line per step.

    Returns
    -------
    StudyContext
        The plant, loop, baselines and offline feedforwards.
    """
    if workers is not None:
        worker_count(workers, 1)  # validates
    plant = PiezoStage(seed=seed) if plant is None else as_plant(plant)
    settings = ReproduceSettings.of(quick)
    loop = _design_loop(plant, freqs_hz, seed, progress)
    _say_loop(progress, loop)
    say(progress, "identifying the model-based baselines (MPI, Hammerstein)")
    baselines = identify_baselines(
        plant,
        seed=seed,
        feedback=loop.design.controller(),
        static_duration_s=settings.static_duration_s,
    )
    say(progress, "identifying the loop for the learning filter")
    learning_loop = identify_loop(plant, seed=seed, min_mode_shift=LEARNING_MODE_SHIFT)
    learning_models = list(learning_loop.models().values())
    offline = train_offline(
        plant,
        loop.design,
        learning_models,
        loop.report,
        freqs_hz,
        settings,
        seed,
        progress,
        workers,
    )
    return StudyContext(
        plant,
        loop.design,
        baselines,
        offline.network,
        offline.report,
        seed,
        quick,
        loop.report,
        list(loop.models.values()),
        learning_models,
        loop.warnings,
        offline.paper_network,
        offline.memory_network,
        workers,
        offline.dataset,
        learning_loop,
    )


def _design_loop(
    plant: Plant, freqs_hz: Sequence[float], seed: int, progress: Progress | None
) -> _Loop:
    """Design the feedback loop from the plant's model, or from models identified on it.

    With the loop come the warnings of what its numbers may show instead of the controllers:
    the references against the measured stroke (black box) and the slew each Table III sine
    needs against the input range.
    """
    say(progress, "designing the feedback loop")
    u_range = input_range_v(plant)
    ref_um = reference_range_um(plant)
    report: dict[str, Any] = {}
    warnings: list[str] = []
    if isinstance(plant, ModelledPlant):
        design, models = design_for_plant(plant, seed=seed)
        slope = plant.stroke_um() / (u_range[1] - u_range[0])
    else:
        bb = design_black_box(plant, seed=seed, reference_freqs_hz=freqs_hz)
        design, report = bb.design, bb.to_dict()
        say(progress, f"  identified {bb.identification.nominal.describe()}")
        say(progress, f"  {bb.reason}; measured in closed loop {bb.measured_bandwidth_hz:.3g} Hz")
        models, slope = bb.models, bb.identification.mean_slope_um_per_v
        warnings += stroke_warnings(slope * (u_range[1] - u_range[0]), ref_um)
        warnings += list(bb.warnings)  # the margin relaxation, if any
    nominal_model = next(iter(models.values()))
    warnings += slew_warnings(nominal_model, plant.fs, freqs_hz, u_range, slope, ref_um)
    return _Loop(design, models, report, warnings)


def _say_loop(progress: Progress | None, loop: _Loop) -> None:
    """Report the designed loop's bandwidth and margins, and its warnings."""
    d = loop.design
    say(
        progress,
        f"  bandwidth {d.bandwidth_hz:.1f} Hz, GM {d.gain_margin_db:.1f} dB, "
        f"PM {d.phase_margin_deg:.1f} deg",
    )
    for text in loop.warnings:
        say(progress, f"  warning: {text}")


def settled_periods(ctx: StudyContext, freq_hz: float, at_least: int) -> int:
    """Return the whole periods a reference at ``freq_hz`` (Hz) needs on the study's plant.

    At least ``at_least`` periods; on a black-box plant also two settling times of its
    identified step response plus one period, so that the last period — the one the metrics
    and the learning use — is in periodic steady state (a lightly damped low mode rings for
    seconds). The built-in stage settles in milliseconds: ``at_least`` is what it gets.
    """
    return loop_settled_periods(ctx.loop, freq_hz, at_least)


def table3_reference(ctx: StudyContext, freq_hz: float) -> trajectories.Trajectory:
    """Return the Table III sine at ``freq_hz`` (Hz), settled on the study's plant.

    :func:`~piezo_opt.paper.table3_periods` periods, or more (:func:`settled_periods`).
    """
    return reference_sine(
        ctx.plant, freq_hz, n_periods=settled_periods(ctx, freq_hz, table3_periods(freq_hz))
    )
