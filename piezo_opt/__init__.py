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
"""

__version__ = "0.2.0"

from piezo_opt.baselines import identify_baselines
from piezo_opt.closed_loop import TrackingResult, simulate
from piezo_opt.control import (
    DiscretePID,
    PIDGains,
    analyse_loop,
    design_for_plant,
    design_for_stage,
)
from piezo_opt.learning import RunToRunLearner, convergence_check
from piezo_opt.plant import FunctionPlant, PiezoStage, Plant, StageParams, StageVariation
from piezo_opt.rbf.network import RBFNetwork
from piezo_opt.signals.trajectories import Trajectory, polynomial, sine
from piezo_opt.studies.reproduce import run_reproduce
from piezo_opt.training.dataset import Dataset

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
