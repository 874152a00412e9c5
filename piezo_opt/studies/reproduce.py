"""The paper's design studies on any plant: Table III and Figs. 3–9.

Every controller is a feedforward plus the designed feedback loop, run through
:func:`piezo_opt.closed_loop.simulate`:

* ``PID`` — the robust feedback loop alone (PI + notch + low-pass over the unit variation);
* ``IFF`` — inverse Hammerstein feedforward, open loop (identified from data);
* ``IFF+FB`` — inverse MPI feedforward with the PID (identified from data);
* ``OfflineRBFNN+FB`` — the RBF network trained once (IPOPT) on the feedforward that a few
  filtered-learning runs converge to at each Table III frequency
  (:func:`~piezo_opt.learning.refined.refined_training_data`), its node count and feature
  scaling chosen by cross-validation on held-out trajectories
  (:func:`~piezo_opt.training.selection.select_capacity`), with the PID;
* ``OfflineRBFNN(4-15-1)+FB`` — the paper's 15-node size fitted to the same data, with the PID;
* ``OfflineMemoryFF+FB`` — the memory feedforward (:mod:`piezo_opt.models.memory`: a linear tail
  over play operators of the reference plus a residual network, its size chosen by the
  held-out closed-loop error) fitted to the same data, with the PID;
* ``OnlineRBFNN+FB`` — a network learned run to run (filtered target, 10 runs; 4 in quick
  mode) on each trajectory on top of the memory feedforward's tail (else from the offline
  network), then run once more, with the PID.

The generalisation study (:mod:`~piezo_opt.studies.generalisation`) runs PID, IFF+FB,
OfflineRBFNN+FB, OfflineMemoryFF+FB and ILC+FB at run 1 on references absent from the
training, and ILC+FB after learning on them.

On a user plant the baselines are identified on it, the PID is designed from linear models
identified on it and the network is trained on its data: nothing uses the built-in stage's
parameters.
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from piezo_opt.baselines.identification import Baselines, identify_baselines
from piezo_opt.closed_loop import TrackingResult, simulate
from piezo_opt.compiled import worker_count
from piezo_opt.control.design import FeedbackDesign
from piezo_opt.control.loop_design import design_black_box, design_for_plant
from piezo_opt.io import atomic_write, save_figure, write_json
from piezo_opt.learning.filter import LearningFilter
from piezo_opt.learning.ilc import PeriodicILC, filter_for_trajectory, identified_loop_models
from piezo_opt.learning.learner import RunToRunLearner, run_sessions
from piezo_opt.learning.refined import (
    REFINE_ITERATIONS,
    held_out_tracking,
    refined_training_data,
)
from piezo_opt.models.memory import MemoryRBFNetwork
from piezo_opt.models.network import RBFNetwork
from piezo_opt.models.selection import MEMORY_CANDIDATES, select_memory_capacity
from piezo_opt.paper import PAPER_TABLE3, REFERENCE_RANGE_UM, TABLE3_FREQS_HZ, table3_periods
from piezo_opt.plant.protocol import (
    ModelledPlant,
    Plant,
    as_plant,
    input_range_v,
    reference_range_um,
)
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.plotting.learning import plot_learning_curve
from piezo_opt.plotting.tracking import plot_errors, plot_tracking, plot_tracking_grid
from piezo_opt.signals import trajectories
from piezo_opt.studies.generalisation import (
    MEMORY_ROW,
    check_trajectories,
    evaluate_unseen,
    markdown_generalisation,
    unseen_trajectories,
)
from piezo_opt.training.dataset import Dataset
from piezo_opt.training.selection import (
    CAPACITY_CANDIDATES,
    interior_groups,
    select_capacity,
)

__all__ = [
    "QUICK",
    "ReproduceSettings",
    "StudyContext",
    "generalisation_study",
    "load_plant",
    "metrics_of",
    "prepare",
    "table3",
]


Progress = Callable[[str], None]


def load_plant(spec: str) -> Plant:
    """Load a Plant from ``'module:attr'`` or ``'path/to/file.py:attr'``.

    ``attr`` may be a Plant instance, or a class or zero-argument factory returning one. A
    module name is imported with :func:`importlib.import_module` (it must be importable: on
    ``PYTHONPATH`` or installed); a path ending in ``.py`` is loaded from that file.
    ``sys.path`` is left as it is.

    Raises
    ------
    ValueError
        If the spec is malformed, the module or file cannot be loaded, it has no ``attr``,
        or ``attr`` does not give a Plant.
    """
    target, sep, attr = spec.rpartition(":")
    if not sep or not target or not attr:
        raise ValueError(
            f"--plant must look like 'module:attr' or 'path/to/file.py:attr', got {spec!r}"
        )
    module = _module_from_file(target) if target.endswith(".py") else _module_named(target)
    try:
        obj = getattr(module, attr)
    except AttributeError:
        raise ValueError(f"plant module {target!r} has no attribute {attr!r}") from None
    if inspect.isclass(obj) or (callable(obj) and not hasattr(obj, "step")):
        obj = obj()
    try:
        return as_plant(obj)
    except TypeError as exc:
        raise ValueError(f"{spec}: {attr!r} is not a Plant: {exc}") from None


def _module_named(name: str) -> ModuleType:
    """Import an importable module by name, or raise ValueError saying why it failed."""
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        raise ValueError(
            f"cannot import plant module {name!r} ({exc}); put it on PYTHONPATH or give "
            "the file as 'path/to/file.py:attr'"
        ) from None


def _module_from_file(path: str) -> ModuleType:
    """Load a Python file as a module (``sys.path`` untouched)."""
    file = Path(path).expanduser()
    if not file.is_file():
        raise ValueError(f"cannot import plant module: no file {str(file)!r}")
    spec = importlib.util.spec_from_file_location(f"piezo_opt_user_plant_{file.stem}", file)
    if spec is None or spec.loader is None:
        raise ValueError(f"cannot import plant module from {str(file)!r}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # as for an import: dataclasses and pickle look it up
    try:
        spec.loader.exec_module(module)
    except Exception as exc:
        del sys.modules[spec.name]
        raise ValueError(
            f"cannot import plant module {str(file)!r}: {type(exc).__name__}: {exc}"
        ) from exc
    return module


@dataclass(frozen=True)
class ReproduceSettings:
    """Sizes of the studies: the full run, or :data:`QUICK` for smoke runs and tests.

    Attributes
    ----------
    static_duration_s : float
        Duration (s) of the static identification run of the baselines.
    samples_per_freq : int
        Training samples per Table III frequency.
    max_iter : int
        IPOPT iteration limit of each solve of the offline training.
    refine_iterations : int
        Filtered-learning runs per training frequency before the offline training
        (:data:`~piezo_opt.learning.refined.REFINE_ITERATIONS`).
    features : {'reference', 'output'}
        Feature source of the offline training data (docs/design.md §8).
    capacity_candidates : tuple of int
        Node counts of the cross-validation.
    capacity_compressions : tuple of str
        Feature scalings of the cross-validation (:class:`~piezo_opt.rbf.scaler.FeatureScaler`).
    cv_samples_per_freq : int
        Samples per held-out frequency of the cross-validation (an even spread of the
        training samples).
    cv_max_iter : int
        IPOPT iterations of each cross-validation fit.
    paper_hidden : int
        Nodes of the paper's network, trained beside the chosen one as its own row.
    online_runs : int
        Runs of each online learning study.
    online_epochs : int
        Learning epochs per online run.
    online_periods : int
        Periods of the trajectories of Figs. 8 and 9.
    memory_candidates : tuple of int
        Residual node counts of the memory feedforward's cross-validation (0: its tail
        alone; :func:`~piezo_opt.models.selection.select_memory_capacity`).
    online_hidden : tuple of int
        Candidate node counts of the network online learning re-fits on a trajectory
        (filtered target; the learner keeps the one whose least-squares fit costs the least
        tracking error, see :class:`~piezo_opt.learning.learner.RunToRunLearner`): at 100 Hz
        one period must carry the 21st harmonic, where the built-in stage's 2.1 kHz mode
        sits (10 runs from PID only: 30 nodes stop at 0.26 µm rms, 60 reach 0.07 µm).
    """

    static_duration_s: float = 4.0
    samples_per_freq: int = 2000
    max_iter: int = 150
    refine_iterations: int = REFINE_ITERATIONS
    features: str = "reference"
    capacity_candidates: tuple[int, ...] = CAPACITY_CANDIDATES
    capacity_compressions: tuple[str, ...] = ("asinh",)
    cv_samples_per_freq: int = 250
    cv_max_iter: int = 60
    paper_hidden: int = 15
    memory_candidates: tuple[int, ...] = MEMORY_CANDIDATES
    online_runs: int = 10
    online_epochs: int = 300
    online_periods: int = 5
    online_hidden: tuple[int, ...] = (15, 30, 60, 90)

    @staticmethod
    def of(quick: bool) -> ReproduceSettings:
        """Return the settings of quick mode (:data:`QUICK`) or of the full run."""
        return QUICK if quick else ReproduceSettings()


#: Settings of quick mode.
QUICK = ReproduceSettings(
    static_duration_s=2.0,
    samples_per_freq=1000,
    max_iter=40,
    capacity_candidates=(7, 15),
    cv_samples_per_freq=100,
    cv_max_iter=20,
    memory_candidates=(0, 7),
    online_runs=4,
    online_epochs=100,
    online_periods=3,
    online_hidden=(15, 60),
)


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

    def pid(self) -> Any:
        """Return a fresh instance of the designed feedback controller."""
        return self.design.controller()

    @property
    def settings(self) -> ReproduceSettings:
        """Sizes of the studies (:data:`QUICK` in quick mode)."""
        return ReproduceSettings.of(self.quick)


def _say(progress: Progress | None, text: str) -> None:
    if progress is not None:
        progress(text)


def reference_sine(plant: Plant, freq_hz: float, **kwargs: Any) -> trajectories.Trajectory:
    """Return the Table III sine at ``freq_hz`` (Hz) on a plant, spanning its reference range.

    ``trajectories.sine`` between the plant's ``reference_range_um`` (default 10–90 µm:
    the paper's 50 − 40·cos(2πft)) at the plant's sample rate; ``kwargs`` go to it
    (``n_periods``, ``duration_s``).
    """
    lo, hi = reference_range_um(plant)
    span = hi - lo
    return trajectories.sine(
        freq_hz,
        offset_um=0.5 * (lo + hi),
        amplitude_um=0.5 * span,
        fs_hz=plant.fs,
        stroke_um=(min(0.0, lo - span), max(100.0, hi + span)),
        **kwargs,
    )


def settled_periods(ctx: StudyContext, freq_hz: float, at_least: int) -> int:
    """Return the whole periods a reference at ``freq_hz`` (Hz) needs on the study's plant.

    At least ``at_least`` periods; on a black-box plant also two settling times of its
    identified step response plus one period, so that the last period — the one the metrics
    and the learning use — is in periodic steady state (a lightly damped low mode rings for
    seconds). The built-in stage settles in milliseconds: ``at_least`` is what it gets.
    """
    return _settled_periods(ctx.loop, freq_hz, at_least)


def _settled_periods(loop: dict[str, Any], freq_hz: float, at_least: int) -> int:
    """:func:`settled_periods` from the loop report of :func:`prepare`."""
    settling_s = float(loop.get("identification", {}).get("settling_s") or 0.0)
    if settling_s <= 0.0:
        return int(at_least)
    return max(int(at_least), math.ceil((2.0 * settling_s + 1.0 / freq_hz) * freq_hz - 1e-9))


def reference_polynomial(plant: Plant, period_s: float, n_periods: int) -> trajectories.Trajectory:
    """Return the polynomial profile (Fig. 9) of period ``period_s`` (s) on a plant's range."""
    lo, hi = reference_range_um(plant)
    span = hi - lo
    return trajectories.polynomial(
        period_s=period_s,
        low_um=lo,
        high_um=hi,
        n_periods=n_periods,
        fs_hz=plant.fs,
        stroke_um=(min(0.0, lo - span), max(100.0, hi + span)),
    )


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

    Parameters
    ----------
    plant : Plant, optional
        Default the built-in ``PiezoStage``.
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
    """
    if workers is not None:
        worker_count(workers, 1)  # validates
    plant = PiezoStage(seed=seed) if plant is None else as_plant(plant)
    settings = ReproduceSettings.of(quick)
    _say(progress, "designing the feedback loop")
    loop: dict[str, Any] = {}
    warnings: list[str] = []
    if isinstance(plant, ModelledPlant):
        design, models = design_for_plant(plant, seed=seed)
    else:
        bb = design_black_box(plant, seed=seed, reference_freqs_hz=freqs_hz)
        design, loop = bb.design, bb.to_dict()
        _say(progress, f"  identified {bb.identification.nominal.describe()}")
        _say(progress, f"  {bb.reason}; measured in closed loop {bb.measured_bandwidth_hz:.3g} Hz")
        lo, hi = input_range_v(plant)
        warnings += _stroke_warnings(
            bb.identification.mean_slope_um_per_v * (hi - lo), reference_range_um(plant)
        )
        warnings += list(bb.warnings)  # the margin relaxation, if any
        models, slope = bb.models, bb.identification.mean_slope_um_per_v
    if isinstance(plant, ModelledPlant):
        lo, hi = input_range_v(plant)
        slope = plant.stroke_um() / (hi - lo)
    nominal_model = next(iter(models.values()))
    warnings += _slew_warnings(
        nominal_model, plant.fs, freqs_hz, input_range_v(plant), slope, reference_range_um(plant)
    )
    _say(
        progress,
        f"  bandwidth {design.bandwidth_hz:.1f} Hz, GM {design.gain_margin_db:.1f} dB, "
        f"PM {design.phase_margin_deg:.1f} deg",
    )
    for text in warnings:
        _say(progress, f"  warning: {text}")
    _say(progress, "identifying the model-based baselines (MPI, Hammerstein)")
    baselines = identify_baselines(
        plant,
        seed=seed,
        feedback=design.controller(),
        static_duration_s=settings.static_duration_s,
    )
    _say(progress, "identifying the loop for the learning filter")
    learning_models = identified_loop_models(plant, seed=seed)
    training, net, paper_net, memory_net, data = _offline_network(
        plant, design, learning_models, loop, freqs_hz, settings, seed, progress, workers
    )
    return StudyContext(
        plant,
        design,
        baselines,
        net,
        training,
        seed,
        quick,
        loop,
        list(models.values()),
        learning_models,
        warnings,
        paper_net,
        memory_net,
        workers,
        data,
    )


def _offline_network(
    plant: Plant,
    design: FeedbackDesign,
    learning_models: list[Any],
    loop: dict[str, Any],
    freqs_hz: Sequence[float],
    settings: ReproduceSettings,
    seed: int,
    progress: Progress | None,
    workers: int | None = None,
) -> tuple[dict[str, Any], RBFNetwork, RBFNetwork, MemoryRBFNetwork | None, Dataset]:
    """Refine the training data, choose the capacity, fit the chosen and the paper's network.

    The training trajectories are the Table III sines (as Table III runs them); the
    cross-validation holds out one frequency at a time on an even spread of
    ``settings.cv_samples_per_freq`` samples of each — the frequencies whose features lie
    inside the others' range (:func:`~piezo_opt.training.selection.interior_groups`; all if
    none does) — and the held-out networks of the chosen candidate and of the paper's size
    are run once on the frequency they did not see (with the PID).

    Returns
    -------
    training : dict
        The training report of ``metrics.json``.
    network, paper_network : RBFNetwork
        The chosen network and the paper's size (the same object if the choice is that).
    memory_network : MemoryRBFNetwork or None
        The memory feedforward (:func:`_memory_network`); None with one training frequency.
    dataset : Dataset
        The refined training data.
    """
    t0 = time.perf_counter()
    trajs = [
        reference_sine(plant, f, n_periods=_settled_periods(loop, f, table3_periods(f)))
        for f in freqs_hz
    ]
    names = [f"{f:g}" for f in freqs_hz]
    _say(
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
        _say(progress, f"  one training frequency: no cross-validation, {j} nodes")
    else:
        j, comp, capacity = _choose_capacity(
            plant, design, data, trajs, names, settings, seed, progress, workers
        )
    _say(progress, f"training the RBF network offline (IPOPT, {data.n_samples} samples, J = {j})")

    def report_iter(k: int, obj: float) -> None:
        if k % 25 == 0:
            _say(progress, f"  iteration {k}: objective {obj:.4g} V²")

    net = RBFNetwork(j, compress=comp, seed=seed, max_iter=settings.max_iter)
    net.fit(data.X, data.U, progress=report_iter)
    _say(progress, "  " + net.fit_report_.summary())
    paper = net
    if (j, comp) != (settings.paper_hidden, "asinh"):
        _say(progress, f"training the paper's 4-{settings.paper_hidden}-1 network on the same data")
        paper = RBFNetwork(settings.paper_hidden, seed=seed, max_iter=settings.max_iter)
        paper.fit(data.X, data.U)
        _say(progress, "  " + paper.fit_report_.summary())
    memory, memory_report = _memory_network(
        plant, design, refined, trajs, names, data, settings, seed, progress, workers
    )
    training = {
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
    return training, net, paper, memory, data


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
    plant: Plant,
    design: FeedbackDesign,
    refined: Any,
    trajs: list[trajectories.Trajectory],
    names: list[str],
    data: Dataset,
    settings: ReproduceSettings,
    seed: int,
    progress: Progress | None,
    workers: int | None = None,
) -> tuple[MemoryRBFNetwork | None, dict[str, Any]]:
    """Fit the memory feedforward to the refined tables, its residual size cross-validated.

    The folds hold out the same frequencies as the network's capacity selection (the
    interior ones); each fold's model (tail and residual network fitted without that
    frequency) tracks it once with the PID, and the residual size of the lowest geometric
    mean e_rms wins. The folds run on ``workers`` processes (the same bits with any count).
    """
    t0 = time.perf_counter()
    if len(trajs) < 2:
        _say(progress, "  one training frequency: no memory feedforward (nothing to hold out)")
        return None, {"reason": "one training frequency: nothing to hold out"}
    interior = interior_groups(data.X, np.asarray(names)[data.groups])
    held = [names.index(h) for h in interior] if interior else list(range(len(trajs)))
    _say(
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
        track=_HeldOutTracking(plant, tuple(trajs), design, seed),
        workers=workers,
        samples_per_trajectory=settings.cv_samples_per_freq,
        max_iter=settings.cv_max_iter,
        seed=seed,
    )
    j = sel.best_n_hidden
    scores = ", ".join(
        f"J={c}: {v:.3g} µm" for c, v in zip(sel.candidates, sel.scores(), strict=True)
    )
    _say(progress, f"  held-out e_rms (geometric mean) {scores}; chosen J = {j}")
    model = MemoryRBFNetwork(
        j, samples_per_trajectory=settings.samples_per_freq, max_iter=settings.max_iter, seed=seed
    ).fit(trajs, refined.feedforward_v)
    summary = "tail only" if model.fit_report_ is None else model.fit_report_.summary()
    _say(progress, f"  memory feedforward: {len(model.tail_.coef)} tail coefficients, {summary}")
    report = {
        "n_hidden": j,
        "thresholds_um": list(model.tail_.thresholds_um),
        "n_tail_coefficients": len(model.tail_.coef),
        "selection": {**sel.to_dict(), "held_out_names": [names[i] for i in held]},
        "fit_report": None if model.fit_report_ is None else model.fit_report_.to_dict(),
        "wall_time_s": time.perf_counter() - t0,
    }
    return model, report


def _choose_capacity(
    plant: Plant,
    design: FeedbackDesign,
    data: Dataset,
    trajs: list[trajectories.Trajectory],
    names: list[str],
    settings: ReproduceSettings,
    seed: int,
    progress: Progress | None,
    workers: int | None = None,
) -> tuple[int, str, dict[str, Any]]:
    """Cross-validate the capacity on held-out frequencies; return J, scaling and report."""
    cv = data.per_group(settings.cv_samples_per_freq)
    labels = np.asarray(names)[cv.groups]
    # a held-out frequency outside the others' feature range tests extrapolation: no vote
    interior = interior_groups(data.X, np.asarray(names)[data.groups])
    held = interior if interior else list(names)
    _say(
        progress,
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
        seed=seed,
        max_iter=settings.cv_max_iter,
        workers=workers,
    )
    j, comp = cap.best_n_hidden, cap.best_compress
    held_out_v2 = cap.best.val_sse_per_sample_mean
    _say(progress, f"  chosen {j} nodes, {comp} scaling (held-out {held_out_v2:.3g} V²)")
    fold_order = [str(h) for h in cap.selections[0].held_out_groups]
    confirm = {
        label: dict(
            zip(
                fold_order,
                held_out_tracking(
                    plant,
                    cv,
                    trajs,
                    design.controller(),
                    held_out=[names.index(h) for h in fold_order],
                    seed=seed,
                    n_hidden=size,
                    compress=scaling,
                    max_iter=settings.cv_max_iter,
                ),
                strict=True,
            )
        )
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


#: Table III row of the paper's network size beside the chosen one.
PAPER_NETWORK_ROW = "OfflineRBFNN(4-15-1)+FB"


#: Fraction of saturated samples of a Table III run above which the study warns.
SATURATION_WARNING_FRACTION = 0.05


def saturation_warnings(saturated_fraction: dict[str, dict[str, float]]) -> list[str]:
    """Warn where every controller saturates at a frequency: the reference, not the control.

    Parameters
    ----------
    saturated_fraction : dict
        ``[controller][f"{f:g}"]`` fraction of saturated samples (-).

    Returns
    -------
    list of str
        One line per frequency at which every controller with feedback saturates on more
        than :data:`SATURATION_WARNING_FRACTION` of its samples.
    """
    out = []
    with_fb = {c: v for c, v in saturated_fraction.items() if c != "IFF"}
    if not with_fb:
        return out
    for f in next(iter(with_fb.values())):
        worst = {c: v[f] for c, v in with_fb.items()}
        if min(worst.values()) > SATURATION_WARNING_FRACTION:
            out.append(
                f"at {f} Hz every controller saturates on at least {min(worst.values()):.0%} "
                "of the samples: the reference reaches the edge of what the input range gives "
                "(declare a reference_range_um the plant can follow)"
            )
    return out


def _stroke_warnings(
    stroke_um: float, reference_um: tuple[float, float] = REFERENCE_RANGE_UM
) -> list[str]:
    """Warn when the references (Table III sine, polynomial) do not fit the plant's stroke."""
    r_lo, r_hi = reference_um
    if r_hi > 0.95 * stroke_um:
        return [
            f"the references span {r_lo:.3g}–{r_hi:.3g} µm but the plant's measured stroke is "
            f"{stroke_um:.3g} µm: the control saturates and the errors show the stroke, not "
            "the controllers (see saturated_fraction)"
        ]
    if r_hi - r_lo < 0.25 * stroke_um:
        return [
            f"the references span {r_lo:.3g}–{r_hi:.3g} µm, under a quarter of the plant's "
            f"measured stroke {stroke_um:.3g} µm: the studies see a small part of its hysteresis"
        ]
    return []


def _slew_warnings(
    model: Any,
    fs_hz: float,
    freqs_hz: Sequence[float],
    u_range_v: tuple[float, float],
    slope_um_per_v: float,
    reference_um: tuple[float, float] = REFERENCE_RANGE_UM,
) -> list[str]:
    """Warn when a Table III sine needs more input amplitude than the range allows.

    The sine of amplitude A (µm) at f needs about ``A / (k·|P̂(f)/P̂(0)|)`` V of input
    amplitude: ``k`` the plant's large-signal slope (µm/V, its stroke over the input range),
    ``P̂`` the nominal loop model (u V → y µm) for the frequency shape. Around mid-range at
    most ``(hi − lo)/2`` is there.
    """
    out = []
    half_range = 0.5 * (u_range_v[1] - u_range_v[0])
    dc = float(np.abs(model(1.0)))
    for f in freqs_hz:
        amp_um = 0.5 * (reference_um[1] - reference_um[0])
        shape = float(np.abs(model(np.exp(2j * np.pi * float(f) / fs_hz)))) / dc
        gain = slope_um_per_v * shape
        need_v = amp_um / gain if gain > 0 else math.inf
        if need_v > half_range:
            out.append(
                f"the {f:g} Hz reference (±{amp_um:.3g} µm) needs about ±{need_v:.3g} V of input "
                f"({slope_um_per_v:.3g} µm/V large-signal slope, loop model at {f:g} Hz "
                f"{shape:.3g} of its DC gain), more than the ±{half_range:.3g} V the input "
                "range allows: the control saturates at that frequency whatever the controller"
            )
    return out


def metrics_of(result: TrackingResult) -> dict[str, float]:
    """``{e_max_um, e_rms_um}`` of a run (true position where the plant knows it)."""
    return {"e_max_um": result.e_max_um, "e_rms_um": result.e_rms_um}


def table3(
    ctx: StudyContext,
    freqs_hz: Sequence[float] = TABLE3_FREQS_HZ,
    *,
    extra: dict[str, Callable[[trajectories.Trajectory], TrackingResult]] | None = None,
) -> dict[str, dict[str, TrackingResult]]:
    """Track the Table III sines with every controller.

    Parameters
    ----------
    ctx : StudyContext
        From :func:`prepare`.
    freqs_hz : sequence of float
        Sine frequencies (Hz).
    extra : dict, optional
        More controllers: name → ``run(trajectory) -> TrackingResult``.

    Returns
    -------
    dict
        ``results[controller][f"{freq:g}"]`` = TrackingResult.
    """
    plant = ctx.plant
    runners: dict[str, Callable[[trajectories.Trajectory], TrackingResult]] = {
        "PID": lambda tr: simulate(plant, tr, None, ctx.pid(), seed=ctx.seed),
        "IFF": lambda tr: simulate(
            plant, tr, ctx.baselines.iff.feedforward(tr), None, seed=ctx.seed
        ),
        "IFF+FB": lambda tr: simulate(
            plant, tr, ctx.baselines.iff_fb.feedforward(tr), ctx.pid(), seed=ctx.seed
        ),
        "OfflineRBFNN+FB": lambda tr: simulate(plant, tr, ctx.network, ctx.pid(), seed=ctx.seed),
        **(
            {
                PAPER_NETWORK_ROW: lambda tr: simulate(
                    plant, tr, ctx.paper_network, ctx.pid(), seed=ctx.seed
                )
            }
            if ctx.paper_network is not None
            else {}
        ),
        **(
            {
                MEMORY_ROW: lambda tr: simulate(
                    plant, tr, ctx.memory_network, ctx.pid(), seed=ctx.seed
                )
            }
            if ctx.memory_network is not None
            else {}
        ),
        **(extra or {}),
    }
    out: dict[str, dict[str, TrackingResult]] = {name: {} for name in runners}
    for f in freqs_hz:
        traj = table3_reference(ctx, f)
        for name, run in runners.items():
            out[name][f"{f:g}"] = run(traj)
    return out


def generalisation_study(
    ctx: StudyContext,
    freqs_hz: Sequence[float] = TABLE3_FREQS_HZ,
    *,
    n_runs: int | None = None,
    check: bool = False,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Track references the offline network never saw, at run 1, with every controller.

    The references of :func:`~piezo_opt.studies.generalisation.unseen_trajectories` (fewer in
    quick mode), each run for :func:`settled_periods` cycles (at least 2 covering 0.1 s), are
    scored by :func:`~piezo_opt.studies.generalisation.evaluate_unseen`: PID, IFF+FB,
    OfflineRBFNN+FB and ILC+FB at run 1, ILC+FB after ``n_runs`` runs (default
    ``settings.online_runs``) on each, and the targets' verdicts.

    Parameters
    ----------
    ctx : StudyContext
        From :func:`prepare`.
    freqs_hz : sequence of float
        The training (Table III) frequencies (Hz): the sine variants run at their median.
    n_runs : int, optional
        ILC runs per reference.
    check : bool, default False
        Run the second set, :func:`~piezo_opt.studies.generalisation.check_trajectories`,
        instead (``freqs_hz`` and quick mode do not change it).
    progress : callable, optional
        Receives one line per reference.

    Returns
    -------
    dict
        The metrics (``trajectories``, ``targets``, ``ilc_runs``, ``skipped``).
    """

    def periods(f: float) -> int:
        return settled_periods(ctx, f, table3_periods(f))

    if check:
        cases, skipped = check_trajectories(ctx.plant, periods=periods)
    else:
        cases, skipped = unseen_trajectories(
            ctx.plant, freqs_hz=freqs_hz, periods=periods, quick=ctx.quick
        )
    runs = ctx.settings.online_runs if n_runs is None else n_runs
    _say(progress, f"generalisation: {len(cases)} unseen references (ILC+FB: {runs} runs)")
    return evaluate_unseen(ctx, cases, n_runs=runs, skipped=skipped, progress=progress).to_dict()


def table3_metrics(results: dict[str, dict[str, TrackingResult]]) -> dict[str, Any]:
    """``table3[controller][freq] = {e_max_um, e_rms_um}`` from :func:`table3` results."""
    return {c: {f: metrics_of(r) for f, r in runs.items()} for c, runs in results.items()}


def markdown_table3(metrics: dict[str, Any]) -> str:
    """Table III as Markdown: ours beside the paper's (µm)."""
    freqs = list(next(iter(metrics.values())))
    lines = [
        "| f (Hz) | controller | e_max (µm) | e_rms (µm) | paper e_max | paper e_rms |",
        "|---:|---|---:|---:|---:|---:|",
    ]
    for f in freqs:
        for c, per in metrics.items():
            m = per[f]
            paper = PAPER_TABLE3.get(c, {}).get(f)
            p = f"{paper[0]:.4f} | {paper[1]:.4f}" if paper else "– | –"
            lines.append(f"| {f} | {c} | {m['e_max_um']:.4f} | {m['e_rms_um']:.4f} | {p} |")
    return "\n".join(lines)


def finite_metrics(data: Any) -> bool:
    """Return True if every number in a nested metrics structure is finite."""
    if isinstance(data, dict):
        return all(finite_metrics(v) for v in data.values())
    if isinstance(data, (list, tuple)):
        return all(finite_metrics(v) for v in data)
    if isinstance(data, (int, float, np.floating)):
        return bool(np.isfinite(data))
    return True


def default_out_dir() -> Path:
    """Default output folder of ``piezo-opt reproduce`` (``results/reproduce``)."""
    return Path("results") / "reproduce"


def _figures(out: Path, results: dict[str, dict[str, TrackingResult]]) -> list[str]:

    names = ["fig3_tracking.png"]
    save_figure(plot_tracking_grid(results), out / names[0])
    freqs = list(next(iter(results.values())))
    for i, f in enumerate(freqs):
        name = f"fig{4 + i}_error_{f}hz.png"
        per = {c: runs[f] for c, runs in results.items()}
        save_figure(plot_errors(per, title=f"Tracking error at {f} Hz"), out / name)
        names.append(name)
    return names


def write_report(
    out: Path,
    ctx: StudyContext,
    metrics: dict[str, Any],
    figures: list[str],
    plant_name: str,
) -> Path:
    """Write ``report.md``: tables, figures, the paper's Table III, loop and training."""
    d = ctx.design
    mode = " (quick mode: reduced settings)" if ctx.quick else ""
    lines = [
        "# piezo_opt reproduce report",
        "",
        f"Plant: {plant_name}. Seed {ctx.seed}{mode}.",
        "",
        "## Feedback loop (python-control)",
        "",
        f"Structure {d.structure}: bandwidth {d.bandwidth_hz:.1f} Hz, gain margin "
        f"{d.gain_margin_db:.2f} dB, phase margin {d.phase_margin_deg:.1f} deg, peak "
        f"sensitivity {d.sensitivity_peak_db:.2f} dB; worst case over the design models: "
        f"GM {d.worst_gain_margin_db:.2f} dB, PM {d.worst_phase_margin_deg:.1f} deg, "
        f"Ms {d.worst_sensitivity_peak_db:.2f} dB.",
        "",
    ]
    if ctx.loop:
        lines += [
            f"Chosen {ctx.loop['reason']}. Bandwidth measured in closed loop on the plant: "
            f"{ctx.loop['measured_bandwidth_hz']:.3g} Hz.",
            "",
        ]
    if ctx.warnings:
        lines += ["## Warnings", ""] + [f"- {w}" for w in ctx.warnings] + [""]
    lines += [
        "## Offline training",
        "",
        f"{ctx.training.get('n_samples')} samples ({ctx.training.get('features')} features), "
        f"{ctx.network.fit_report_.summary()}.",
        "",
        *_capacity_lines(ctx.training),
        *_memory_lines(ctx.training),
        "## Table III (metrics over the last period; true position where the plant knows it)",
        "",
        "The paper's numbers come from its own stage model, which differs from this one; they "
        "are listed for reference, not as a target.",
        "",
        markdown_table3(metrics["table3"]),
        "",
    ]
    lines += _learning_filter_lines(metrics)
    lines += _learning_curve_lines(
        metrics,
        "Online learning at the highest frequency (Fig. 8), e_rms (µm)",
        {
            "online_100hz": "filtered, from the offline feedforward",
            "online_100hz_from_pid_only": "filtered, from PID only",
            "online_100hz_paper": "paper target, from offline",
            "online_100hz_paper_from_pid_only": "paper target, from PID only",
            "ilc_100hz": "ILC+FB",
        },
    )
    lines += _learning_curve_lines(
        metrics, "Unknown trajectory (Fig. 9), e_rms (µm)", {"unknown_trajectory": "filtered"}
    )
    lines += _generalisation_lines(metrics)
    lines += ["## Figures", ""] + [f"![{f}]({f})" for f in figures] + [""]
    text = "\n".join(lines)
    return atomic_write(out / "report.md", lambda fh: fh.write(text.encode()))


def _generalisation_lines(metrics: dict[str, Any]) -> list[str]:
    """Markdown section of the generalisation study (e_rms, µm, and the targets' verdicts)."""
    gen = metrics.get("generalisation")
    if not gen:
        return []
    lines = [
        "## Generalisation: references absent from the training, at run 1, e_rms (µm)",
        "",
        "Over the last period (the last supercycle where a period is not a whole number of "
        f"samples); raster scans over the central {gen['line_fraction']:.0%} of each line. "
        "ILC+FB at run 1 is the PID by definition; after learning on the reference it shows "
        f"what learning reaches. Targets: OfflineRBFNN+FB (and {MEMORY_ROW}, the memory "
        "feedforward) ≤ IFF+FB and ≤ ½ PID.",
        "",
        markdown_generalisation(gen),
        "",
    ]
    for key, e in gen["trajectories"].items():
        sat = [
            f"{c} {v['saturated_fraction']:.1%}"
            for c, v in e["controllers"].items()
            if v and v["saturated_fraction"] > 0 and c != "ILC+FB"
        ]
        extra = (f"; ILC+FB {e['ilc_note']}" if "ilc_note" in e else "") + (
            f"; saturated: {', '.join(sat)}" if sat else ""
        )
        lines.append(f"- {key}: {e['note']}{extra}")
    lines += [f"- not run: {key}: {reason}" for key, reason in gen["skipped"].items()]
    return [*lines, ""]


def _feedback_tables_note(refined: dict[str, Any]) -> str:
    """Sentence naming the trajectories whose table is the feedback-only run's control."""
    fed = [name for name, src in refined.get("table_source", {}).items() if src == "feedback"]
    if not fed:
        return ""
    return (
        " On " + ", ".join(fed) + " no learned table tracked better than feedback only: the "
        "data there are the feedback-only run's total control."
    )


def _capacity_lines(training: dict[str, Any]) -> list[str]:
    """Markdown of the refined data and the cross-validation curve of the offline network."""
    cap = training.get("capacity")
    if not cap or "curve" not in cap:
        return []
    refined = training["refined_data"]
    last = {f: c[-1] for f, c in refined["e_rms_um_per_iteration"].items()}
    held = list(cap["held_out_groups"])
    lines = [
        f"Training data: the feedforward after {refined['n_iterations']} filtered-learning runs "
        "at each frequency (e_rms of its run "
        + ", ".join(f"{e:.3g} µm ({name})" for name, e in last.items())
        + f"). Chosen by leave-one-frequency-out cross-validation ({cap['n_samples']} samples, "
        f"{cap['cv_max_iter']} IPOPT iterations per fit; held out: "
        + ", ".join(f"{f} Hz" for f in held)
        + (
            ", the frequencies whose features lie inside the others' range"
            if cap.get("held_out_rule") == "interior"
            else ""
        )
        + f"): {training['n_hidden']} nodes, {training['compress']} scaling."
        + _feedback_tables_note(refined),
        "",
        "| J | scaling | mean held-out V² | " + " | ".join(f"held out {f} Hz" for f in held) + " |",
        "|---:|---|---:|" + "---:|" * len(held),
    ]
    for row in cap["curve"]:
        folds = row["fold_val_sse_per_sample_v2"]
        cells = " | ".join(_num(folds[str(f)]) for f in held)
        lines.append(
            f"| {row['n_hidden']} | {row['compress']} | "
            f"{_num(row['val_sse_per_sample_mean_v2'])} | {cells} |"
        )
    confirm = cap["held_out_e_rms_um"]
    lines += [
        "",
        "Run 1 with the PID on the held-out frequency, e_rms (µm): chosen "
        + ", ".join(f"{e:.3g} at {f} Hz" for f, e in confirm["chosen"].items())
        + "; 4-15-1 "
        + ", ".join(f"{e:.3g} at {f} Hz" for f, e in confirm["paper"].items())
        + ".",
        "",
    ]
    return lines


def _memory_lines(training: dict[str, Any]) -> list[str]:
    """Markdown of the memory feedforward: its tail and the selection of its residual."""
    mem = training.get("memory_network")
    if not mem or "selection" not in mem:
        return []
    sel = mem["selection"]
    names = sel["held_out_names"]
    lines = [
        f"Memory feedforward ({MEMORY_ROW}, docs/design.md §9): a linear tail of "
        f"{mem['n_tail_coefficients']} coefficients over r, v, a, jerk, ρ², ρ³ and play "
        "operators of the reference (thresholds "
        + ", ".join(f"{h:.3g}" for h in mem["thresholds_um"])
        + " µm) plus a residual network of J nodes, J chosen by the closed-loop error of "
        "each held-out frequency at run 1 with the PID (tail and residual fitted without it; "
        f"geometric mean over the folds): J = {mem['n_hidden']}"
        + (" (the tail alone)." if mem["n_hidden"] == 0 else "."),
        "",
        "| residual J | geometric mean e_rms µm | "
        + " | ".join(f"held out {f} Hz µm" for f in names)
        + " | mean held-out V² |",
        "|---:|---:|" + "---:|" * len(names) + "---:|",
    ]
    rows = sel["held_out_e_rms_um"] or [[None] * len(names)] * len(sel["candidates"])
    for j, score, folds, v2 in zip(
        sel["candidates"], sel["scores"], rows, sel["val_sse_per_sample_mean_v2"], strict=True
    ):
        cells = " | ".join(_num(e) for e in folds)
        lines.append(f"| {j} | {_num(score)} | {cells} | {_num(v2)} |")
    return [*lines, ""]


def _num(v: float | None) -> str:
    return "–" if v is None else f"{v:.3g}"


def _learning_filter_lines(metrics: dict[str, Any]) -> list[str]:
    """Markdown table of the learning filter chosen per Table III frequency."""
    filters = metrics.get("learning_filter") or {}
    if not filters:
        return []
    lines = [
        "## Learning filter (ILC+FB and OnlineRBFNN+FB; designed over the loop identified on "
        "this plant)",
        "",
        "| f (Hz) | γ | Q cut-off (Hz) | max predicted contraction |",
        "|---:|---:|---:|---:|",
    ]
    for f, m in filters.items():
        lines.append(
            f"| {f} | {m['gamma']:g} | {m['q_cutoff_hz']:.0f} | {m['max_contraction']:.3f} |"
        )
    return [*lines, ""]


def _learning_curve_lines(metrics: dict[str, Any], title: str, keys: dict[str, str]) -> list[str]:
    """Markdown table of learning curves, one column per curve (e_rms, µm)."""
    present = {k: label for k, label in keys.items() if metrics.get(k)}
    if not present:
        return []
    lines = [f"## {title}", "", "| run | " + " | ".join(present.values()) + " |"]
    lines.append("|---:|" + "---:|" * len(present))
    runs = list(metrics[next(iter(present))])
    for run in runs:
        cells = [
            f"{metrics[k][run]['e_rms_um']:.4f}" if run in metrics[k] else "–" for k in present
        ]
        lines.append(f"| {run} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def run_reproduce(
    out_dir: str | Path,
    *,
    plant: Plant | None = None,
    plant_name: str = "built-in PiezoStage",
    freqs_hz: Sequence[float] | None = None,
    seed: int = 0,
    quick: bool = False,
    workers: int | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Run every study and write ``report.md``, ``metrics.json`` and PNG figures.

    Parameters
    ----------
    out_dir : str or pathlib.Path
        Output folder.
    plant : Plant, optional
        Default the built-in stage.
    plant_name : str
        How the report names the plant.
    freqs_hz : sequence of float, optional
        Table III frequencies (Hz); the online study uses the highest. Default the plant's
        ``reference_freqs_hz`` if it declares the frequencies it is valid for, else
        :data:`~piezo_opt.paper.TABLE3_FREQS_HZ`.
    seed : int
        Seed of every random choice (same seed, same metrics).
    quick : bool
        Reduced settings (fewer samples, iterations and runs).
    workers : int, optional
        Processes for the independent fits and learning sessions (default: the CPUs the
        other processes leave idle); ``metrics.json`` does not depend on it.
    progress : callable, optional
        Receives one line per step.

    Returns
    -------
    dict
        The metrics written to ``metrics.json``.
    """
    out = Path(out_dir)
    if freqs_hz is None:
        freqs_hz = tuple(getattr(plant, "reference_freqs_hz", None) or TABLE3_FREQS_HZ)
    ctx = prepare(
        plant, freqs_hz=freqs_hz, seed=seed, quick=quick, workers=workers, progress=progress
    )
    _say(progress, "Table III: every controller at every frequency")
    filters = {f"{f:g}": learning_filter(ctx, reference_sine(ctx.plant, f)) for f in freqs_hz}
    extra = {
        "ILC+FB": _ilc_then_track(ctx, filters),
        "OnlineRBFNN+FB": _online_then_track(ctx, filters, freqs_hz),
    }
    results = table3(ctx, freqs_hz, extra=extra)
    metrics: dict[str, Any] = {"table3": table3_metrics(results)}
    metrics["learning_filter"] = {
        f: _filter_summary(filt, rep) for f, (filt, rep) in filters.items()
    }
    metrics["saturated_fraction"] = {
        c: {f: r.n_saturated / r.u.size for f, r in runs.items()} for c, runs in results.items()
    }
    ctx.warnings.extend(saturation_warnings(metrics["saturated_fraction"]))
    # learning starts on the unknown trajectory when its error is twice what online learning
    # reached on the known sine of the highest frequency
    learned = results["OnlineRBFNN+FB"][f"{max(freqs_hz):g}"].e_rms_um
    online = _online_studies(
        ctx, max(freqs_hz), progress, trigger_um=2.0 * learned, filters=filters
    )
    metrics.update(online.metrics)
    metrics["generalisation"] = generalisation_study(ctx, freqs_hz, progress=progress)
    _say(progress, f"writing {out}")
    figures = _figures(out, results) + _online_figures(out, online)
    metrics["feedback"] = ctx.design.to_dict()
    if ctx.loop:
        metrics["loop_design"] = ctx.loop
    metrics["warnings"] = list(ctx.warnings)
    metrics["training"] = ctx.training
    metrics["seed"] = seed
    metrics["quick"] = quick
    metrics["freqs_hz"] = [float(f) for f in freqs_hz]
    metrics["models"] = save_models(out, ctx)
    write_json(out / "metrics.json", metrics, kind="reproduce_metrics")
    write_report(out, ctx, metrics, figures, plant_name)
    return metrics


_Filters = dict[str, tuple[LearningFilter, dict[str, Any]]]


#: Files :func:`save_models` writes: the offline network, the paper's size, the memory model.
MODEL_FILES = {
    "OfflineRBFNN+FB": "offline_network.json",
    PAPER_NETWORK_ROW: "paper_network.json",
    MEMORY_ROW: "memory_feedforward.json",
}


def save_models(out_dir: str | Path, ctx: StudyContext) -> dict[str, str]:
    """Save the study's offline models as JSON in ``out_dir`` (atomic writes).

    ``piezo-opt codegen --model`` and ``piezo-opt memory play --model`` read them; the paper's
    size is written only when it is another model than the chosen network.

    Returns
    -------
    dict
        ``{row: file name}`` of the files written.
    """
    out = Path(out_dir)
    models = {
        "OfflineRBFNN+FB": ctx.network,
        PAPER_NETWORK_ROW: ctx.paper_network if ctx.paper_network is not ctx.network else None,
        MEMORY_ROW: ctx.memory_network,
    }
    written = {}
    for row, model in models.items():
        if model is not None:
            model.save(out / MODEL_FILES[row])
            written[row] = MODEL_FILES[row]
    return written


def learning_filter(
    ctx: StudyContext, trajectory: trajectories.Trajectory
) -> tuple[LearningFilter, dict[str, Any]]:
    """Design the learning filter for one period of ``trajectory`` over the identified loop.

    Returns the filter and its report (chosen γ, Q cut-off (Hz), predicted contraction per
    harmonic), see :func:`~piezo_opt.learning.ilc.filter_for_trajectory`.
    """
    return filter_for_trajectory(trajectory, ctx.learning_models or ctx.models, ctx.pid())


def _filter_summary(filt: LearningFilter, report: dict[str, Any]) -> dict[str, Any]:
    """Chosen γ, Q cut-off (Hz), worst predicted contraction and candidates tried."""
    return {
        "gamma": float(filt.gamma),
        "q_cutoff_hz": float(filt.q_cutoff_hz),
        "max_contraction": float(report["max_contraction"]),
        "n_candidates_tried": len(report["tried"]),
    }


def _for_period(filters: _Filters, traj: trajectories.Trajectory) -> LearningFilter:
    return filters[f"{1.0 / traj.period_s:g}"][0]


def _ilc_then_track(
    ctx: StudyContext, filters: _Filters
) -> Callable[[trajectories.Trajectory], TrackingResult]:
    """Table III runner of ILC+FB: plain periodic ILC run to run, then track with its table."""

    def run(traj: trajectories.Trajectory) -> TrackingResult:
        ilc = PeriodicILC(ctx.settings.online_runs, learning_filter=_for_period(filters, traj))
        ilc.run(ctx.plant, traj, ctx.pid(), seed=ctx.seed)
        return simulate(ctx.plant, traj, ilc.feedforward_, ctx.pid(), seed=ctx.seed)

    return run


def _online_then_track(
    ctx: StudyContext, filters: _Filters, freqs_hz: Sequence[float]
) -> Callable[[trajectories.Trajectory], TrackingResult]:
    """Table III runner of OnlineRBFNN+FB: learn run to run, then track with the best network.

    The first call learns on the Table III sine of every frequency of ``freqs_hz`` (Hz; the
    keys of ``filters`` are their ``:g`` text, which rounds them) at once
    (:func:`~piezo_opt.learning.learner.run_sessions`: on the idle CPUs, the same bits as one
    session after the other).
    """
    learned: dict[str, RunToRunLearner] = {}

    def run(traj: trajectories.Trajectory) -> TrackingResult:
        if not learned:
            keys = [f"{f:g}" for f in freqs_hz]
            jobs = [
                _online_session(
                    ctx,
                    table3_reference(ctx, float(f)),
                    n_runs=ctx.settings.online_runs,
                    learning_filter=filters[key][0],
                )
                for f, key in zip(freqs_hz, keys, strict=True)
            ]
            learned.update(zip(keys, run_sessions(jobs, workers=ctx.workers), strict=True))
        learner = learned[f"{1.0 / traj.period_s:g}"]
        if not np.array_equal(learner.last_result_.trajectory.r, traj.r):
            _, learner = online_learning(
                ctx,
                traj,
                n_runs=ctx.settings.online_runs,
                learning_filter=_for_period(filters, traj),
            )
        return simulate(ctx.plant, traj, learner.feedforward_, ctx.pid(), seed=ctx.seed)

    return run


def table3_reference(ctx: StudyContext, freq_hz: float) -> trajectories.Trajectory:
    """Return the Table III sine at ``freq_hz`` (Hz), settled on the study's plant.

    :func:`~piezo_opt.paper.table3_periods` periods, or more (:func:`settled_periods`).
    """
    return reference_sine(
        ctx.plant, freq_hz, n_periods=settled_periods(ctx, freq_hz, table3_periods(freq_hz))
    )


def _curve_metrics(curve: Any) -> dict[str, dict[str, float]]:
    """``{run: {e_max_um, e_rms_um}}`` of a learning curve."""
    return {str(r.run): {"e_max_um": r.e_max_um, "e_rms_um": r.e_rms_um} for r in curve.runs}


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
    learner, plant, trajectory, feedback, seed = _online_session(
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


def _online_session(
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
    """Return the session of :func:`online_learning` (learner, plant, reference, PID, seed)."""
    if memory is None:
        memory = ctx.memory_network is not None
    if memory and ctx.memory_network is None:
        raise ValueError("memory=True needs a study context with a memory feedforward")
    base = ctx.memory_network.tail_ if memory and from_offline and target == "filtered" else None
    refit = from_offline and target == "filtered" and base is None
    learner = RunToRunLearner(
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
    ilc = PeriodicILC(n_runs, loop_models=ctx.learning_models or ctx.models or None)
    curve = ilc.run(ctx.plant, trajectory, ctx.pid(), seed=ctx.seed)
    return curve, ilc


@dataclass(frozen=True)
class _OnlineStudies:
    """Results of Figs. 8 and 9: their metrics and what their figures draw."""

    freq_hz: float
    metrics: dict[str, Any]
    offline_sine: TrackingResult
    offline_poly: TrackingResult
    final_poly: TrackingResult
    memory_sine: TrackingResult | None = None
    memory_poly: TrackingResult | None = None


def _online_studies(
    ctx: StudyContext,
    freq_hz: float,
    progress: Progress | None,
    *,
    trigger_um: float,
    filters: _Filters,
) -> _OnlineStudies:
    """Fig. 8 (online learning at ``freq_hz``) and Fig. 9 (the unknown trajectory).

    Learning on the unknown trajectory starts after a run with e_rms above ``trigger_um`` (µm).
    The sine's learning filter is Table III's at ``freq_hz`` (from ``filters``: it depends on
    the period only).
    """
    plant = ctx.plant
    n_runs = ctx.settings.online_runs
    n_periods = ctx.settings.online_periods
    _say(
        progress,
        f"online learning at {freq_hz:g} Hz ({n_runs} runs, filtered and paper targets) and on "
        f"the unknown trajectory (4th-order polynomial profile, {n_runs} runs)",
    )
    sine = reference_sine(plant, freq_hz, n_periods=settled_periods(ctx, freq_hz, n_periods))
    filt, report = filters[f"{freq_hz:g}"]
    offline_sine = simulate(plant, sine, ctx.network, ctx.pid(), seed=ctx.seed)
    # twice the sine period keeps the profile's velocity and jerk near the trained range
    poly_period_s = 2.0 / freq_hz
    poly = reference_polynomial(
        plant, poly_period_s, settled_periods(ctx, 1.0 / poly_period_s, n_periods)
    )
    offline_poly = simulate(plant, poly, ctx.network, ctx.pid(), seed=ctx.seed)
    memory_sine = memory_poly = None
    if ctx.memory_network is not None:
        memory_sine = simulate(plant, sine, ctx.memory_network, ctx.pid(), seed=ctx.seed)
        memory_poly = simulate(plant, poly, ctx.memory_network, ctx.pid(), seed=ctx.seed)
    trigger = float(trigger_um)
    # the five sessions are independent: they run together (the longest, the profile's, first)
    keys, jobs = ["polynomial"], [_online_session(ctx, poly, n_runs=n_runs, trigger_um=trigger)]
    for key, from_offline, target in (
        ("online_100hz", True, "filtered"),
        ("online_100hz_from_pid_only", False, "filtered"),
        ("online_100hz_paper", True, "paper"),
        ("online_100hz_paper_from_pid_only", False, "paper"),
    ):
        keys.append(key)
        jobs.append(
            _online_session(
                ctx,
                sine,
                n_runs=n_runs,
                from_offline=from_offline,
                target=target,
                learning_filter=filt,
            )
        )
    learners = dict(zip(keys, run_sessions(jobs, workers=ctx.workers), strict=True))
    learner_poly = learners.pop("polynomial")
    curve_poly = learner_poly.curve_
    curves = {key: lrn.curve_ for key, lrn in learners.items()}
    ilc = PeriodicILC(n_runs, learning_filter=filt)
    curves["ilc_100hz"] = ilc.run(plant, sine, ctx.pid(), seed=ctx.seed)

    metrics: dict[str, Any] = {key: _curve_metrics(c) for key, c in curves.items()}
    metrics["unknown_trajectory"] = _curve_metrics(curve_poly)
    metrics["online_settings"] = {
        "freq_hz": float(freq_hz),
        "n_runs": n_runs,
        "learning_filter": _filter_summary(filt, report),
        "offline_only_sine": metrics_of(offline_sine),
        "offline_only_polynomial": metrics_of(offline_poly),
        "online_start": "memory tail" if memory_poly is not None else "offline network",
        **(
            {
                "memory_only_sine": metrics_of(memory_sine),
                "memory_only_polynomial": metrics_of(memory_poly),
            }
            if memory_poly is not None
            else {}
        ),
        "unknown_trajectory_trigger_um": trigger,
        "unknown_trajectory_triggered_at_run": curve_poly.triggered_at_run,
        "unknown_trajectory_learning_filter": learner_poly.curve_.settings.get(
            "filter_q_cutoff_hz"
        ),
        "stop_reasons": {
            **{key: c.stop_reason for key, c in curves.items()},
            "polynomial": curve_poly.stop_reason,
        },
    }
    return _OnlineStudies(
        freq_hz,
        metrics,
        offline_sine,
        offline_poly,
        learner_poly.last_result_,
        memory_sine,
        memory_poly,
    )


def _offline_levels(network: TrackingResult, memory: TrackingResult | None) -> dict[str, float]:
    """Return the reference levels (e_rms, µm) of the offline feedforwards in a figure."""
    levels = {"OfflineRBFNN+FB": network.e_rms_um}
    if memory is not None:
        levels[MEMORY_ROW] = memory.e_rms_um
    return levels


def _online_figures(out: Path, online: _OnlineStudies) -> list[str]:
    """Write Figs. 8 and 9; return their file names."""
    metrics = online.metrics
    names = [
        "fig8_online_learning.png",
        "fig9_unknown_trajectory.png",
        "fig9_unknown_trajectory_tracking.png",
    ]
    paper = ("OnlineRBFNN+FB, paper target", "Online from PID only, paper target")
    save_figure(
        plot_learning_curve(
            {
                "OnlineRBFNN+FB": metrics["online_100hz"].values(),
                "Online from PID only": metrics["online_100hz_from_pid_only"].values(),
                paper[0]: metrics["online_100hz_paper"].values(),
                paper[1]: metrics["online_100hz_paper_from_pid_only"].values(),
                "ILC+FB": metrics["ilc_100hz"].values(),
            },
            title=f"Online learning at {online.freq_hz:g} Hz (solid: filtered target)",
            reference_levels=_offline_levels(online.offline_sine, online.memory_sine),
            dashed=paper,
        ),
        out / names[0],
    )
    save_figure(
        plot_learning_curve(
            {"OnlineRBFNN+FB": metrics["unknown_trajectory"].values()},
            title="Unknown trajectory (4th-order polynomial profile)",
            reference_levels=_offline_levels(online.offline_poly, online.memory_poly),
        ),
        out / names[1],
    )
    runs = [("OfflineRBFNN+FB", online.offline_poly)]
    if online.memory_poly is not None:
        runs.append((MEMORY_ROW, online.memory_poly))
    save_figure(
        plot_tracking(
            [*runs, ("OnlineRBFNN+FB", online.final_poly)],
            title="Unknown trajectory: offline feedforward vs. after online learning",
        ),
        out / names[2],
    )
    return names
