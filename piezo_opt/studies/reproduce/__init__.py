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

Modules, one concern each:

* :mod:`~.settings`: :class:`ReproduceSettings` and :data:`QUICK` (the sizes of the studies);
* :mod:`~.context`: :func:`prepare`, the public builder of the :class:`StudyContext` (loop,
  baselines, offline feedforwards) every study runs on; :mod:`~.offline` trains the
  feedforwards (refined data, capacity and memory cross-validation);
* :mod:`~.references`: the Table III sines and Fig. 9 profiles on a plant, settled periods;
* :mod:`~.table3`: Table III (:func:`table3`, :class:`Table3Metrics`), its learning rows;
* :mod:`~.learning`: the learning filter, run-to-run learning and plain ILC on the context;
* :mod:`~.online`: Figs. 8 and 9 (:class:`OnlineStudies`);
* :mod:`~.unseen`: the generalisation study on the context (:class:`GeneralisationResult`;
  its references and scoring are :mod:`piezo_opt.studies.generalisation`);
* :mod:`~.warnings`: stroke, slew and saturation warnings;
* :mod:`~.report`, :mod:`~.figures`, :mod:`~.saving`: ``report.md``, the PNGs, the models;
* :mod:`~.run` and :mod:`~.result`: :func:`run_reproduce` and its :class:`ReproduceResult`.
"""

from piezo_opt.studies.generalisation import MEMORY_ROW, GeneralisationResult
from piezo_opt.studies.reproduce.context import (
    StudyContext,
    prepare,
    settled_periods,
    table3_reference,
)
from piezo_opt.studies.reproduce.learning import (
    filter_summary,
    learning_filter,
    online_learning,
    online_session,
    plain_ilc,
)
from piezo_opt.studies.reproduce.noise import FreshNoiseTable, fresh_noise_table
from piezo_opt.studies.reproduce.offline import OfflineTraining, train_offline
from piezo_opt.studies.reproduce.online import OnlineStudies, online_studies
from piezo_opt.studies.reproduce.references import (
    loop_settled_periods,
    reference_polynomial,
    reference_sine,
)
from piezo_opt.studies.reproduce.report import write_report
from piezo_opt.studies.reproduce.result import ReproduceResult
from piezo_opt.studies.reproduce.run import run_reproduce
from piezo_opt.studies.reproduce.saving import MODEL_FILES, save_models
from piezo_opt.studies.reproduce.settings import QUICK, ReproduceSettings
from piezo_opt.studies.reproduce.table3 import (
    PAPER_NETWORK_ROW,
    Table3Metrics,
    ilc_then_track,
    markdown_table3,
    metrics_of,
    online_then_track,
    table3,
    table3_metrics,
)
from piezo_opt.studies.reproduce.unseen import generalisation_study
from piezo_opt.studies.reproduce.warnings import (
    saturation_warnings,
    slew_warnings,
    stroke_warnings,
)

__all__ = [
    "MEMORY_ROW",
    "MODEL_FILES",
    "PAPER_NETWORK_ROW",
    "QUICK",
    "FreshNoiseTable",
    "GeneralisationResult",
    "OfflineTraining",
    "OnlineStudies",
    "ReproduceResult",
    "ReproduceSettings",
    "StudyContext",
    "Table3Metrics",
    "filter_summary",
    "fresh_noise_table",
    "generalisation_study",
    "ilc_then_track",
    "learning_filter",
    "loop_settled_periods",
    "markdown_table3",
    "metrics_of",
    "online_learning",
    "online_session",
    "online_studies",
    "online_then_track",
    "plain_ilc",
    "prepare",
    "reference_polynomial",
    "reference_sine",
    "run_reproduce",
    "saturation_warnings",
    "save_models",
    "settled_periods",
    "slew_warnings",
    "stroke_warnings",
    "table3",
    "table3_metrics",
    "table3_reference",
    "train_offline",
    "write_report",
]
