"""piezo_opt: model-free RBF feedforward design for piezoelectric stages.

The names a user starts from, in the order of the data flow (stage → reference → loop →
network → learning → baselines → studies). Units: µm, V, s, Hz.

>>> import piezo_opt as po
>>> stage = po.PiezoStage(seed=0)
>>> design = po.design_for_stage(stage)
>>> result = po.simulate(stage, po.sine(10.0), feedback=design.controller())

Everything else lives in the subpackages: :mod:`piezo_opt.plant`, :mod:`piezo_opt.signals`,
:mod:`piezo_opt.control`, :mod:`piezo_opt.rbf`, :mod:`piezo_opt.training`,
:mod:`piezo_opt.learning`, :mod:`piezo_opt.baselines`, :mod:`piezo_opt.codegen`,
:mod:`piezo_opt.sweep`, :mod:`piezo_opt.studies`, :mod:`piezo_opt.plotting`; the data flow is
described in ``docs/design.md``.

``import piezo_opt`` loads nothing else: each name below, and each subpackage or module
(``piezo_opt.plant``, ``piezo_opt.metrics``, …), is imported from its module on first
access (PEP 562 module ``__getattr__``), so a script that needs the stage alone does not
pay for the training, the plots and the studies.
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import TYPE_CHECKING, Any

__version__ = "0.3.0"

#: Public name → the module that defines it.
_EXPORTS = {
    "Dataset": "piezo_opt.training.dataset",
    "DiscretePID": "piezo_opt.control.pid",
    "FunctionPlant": "piezo_opt.plant.protocol",
    "PIDGains": "piezo_opt.control.pid",
    "PiezoStage": "piezo_opt.plant.stage",
    "Plant": "piezo_opt.plant.protocol",
    "RBFNetwork": "piezo_opt.models.network",
    "RunToRunLearner": "piezo_opt.learning.learner",
    "StageParams": "piezo_opt.plant.params",
    "StageVariation": "piezo_opt.plant.variation",
    "TrackingResult": "piezo_opt.closed_loop",
    "Trajectory": "piezo_opt.signals.trajectories",
    "analyse_loop": "piezo_opt.control.loop",
    "convergence_check": "piezo_opt.learning.convergence",
    "design_for_plant": "piezo_opt.control.loop_design",
    "design_for_stage": "piezo_opt.control.design",
    "identify_baselines": "piezo_opt.baselines.identification",
    "polynomial": "piezo_opt.signals.trajectories",
    "run_reproduce": "piezo_opt.studies.reproduce",
    "simulate": "piezo_opt.closed_loop",
    "sine": "piezo_opt.signals.trajectories",
}

__all__ = [
    "Dataset",
    "DiscretePID",
    "FunctionPlant",
    "PIDGains",
    "PiezoStage",
    "Plant",
    "RBFNetwork",
    "RunToRunLearner",
    "StageParams",
    "StageVariation",
    "TrackingResult",
    "Trajectory",
    "__version__",
    "analyse_loop",
    "convergence_check",
    "design_for_plant",
    "design_for_stage",
    "identify_baselines",
    "polynomial",
    "run_reproduce",
    "simulate",
    "sine",
]

if TYPE_CHECKING:  # the same names, for type checkers and editors
    from piezo_opt.baselines.identification import identify_baselines
    from piezo_opt.closed_loop import TrackingResult, simulate
    from piezo_opt.control.design import design_for_stage
    from piezo_opt.control.loop import analyse_loop
    from piezo_opt.control.loop_design import design_for_plant
    from piezo_opt.control.pid import DiscretePID, PIDGains
    from piezo_opt.learning.convergence import convergence_check
    from piezo_opt.learning.learner import RunToRunLearner
    from piezo_opt.models.network import RBFNetwork
    from piezo_opt.plant.params import StageParams
    from piezo_opt.plant.protocol import FunctionPlant, Plant
    from piezo_opt.plant.stage import PiezoStage
    from piezo_opt.plant.variation import StageVariation
    from piezo_opt.signals.trajectories import Trajectory, polynomial, sine
    from piezo_opt.studies.reproduce import run_reproduce
    from piezo_opt.training.dataset import Dataset


def __getattr__(name: str) -> Any:
    """Import a public name, or a subpackage / module of piezo_opt, on first access."""
    module = _EXPORTS.get(name)
    if module is not None:
        value = getattr(importlib.import_module(module), name)
    elif not name.startswith("_") and importlib.util.find_spec(f"{__name__}.{name}") is not None:
        value = importlib.import_module(f"{__name__}.{name}")
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    """Return the module's attributes and every public name, loaded or not."""
    return sorted(set(globals()) | set(__all__))
