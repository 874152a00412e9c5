"""Online learning: update law, run-to-run learner and convergence check.

The regularised update law of the paper's eqs. 15–21 (:mod:`~piezo_opt.learning.law`), the
run-to-run learner of Algorithm 2 (:mod:`~piezo_opt.learning.learner`, its settings in
:mod:`~piezo_opt.learning.settings`, the law applied to a run's samples in
:mod:`~piezo_opt.learning.law_evaluators`, independent sessions together in
:mod:`~piezo_opt.learning.sessions`, its learning curves in
:mod:`~piezo_opt.learning.curve`), plain periodic ILC and the filtered learning target
(:mod:`~piezo_opt.learning.ilc`), the effective
learning gain of one of its sessions (:mod:`~piezo_opt.learning.gains`), the check of
whether the learning contracts (:mod:`~piezo_opt.learning.convergence`) and its comparison
with measured learning curves (:mod:`~piezo_opt.learning.measured`); the model-based learning
filter of docs/design.md §8 (:mod:`~piezo_opt.learning.filter`); offline training data refined by
that filter's learning (:mod:`~piezo_opt.learning.refined`).
"""

from piezo_opt.learning.convergence import (
    VERDICTS,
    ConvergenceCheck,
    convergence_check,
    harmonic_freqs,
)
from piezo_opt.learning.curve import LearningCurve, RunRecord
from piezo_opt.learning.filter import LearningFilter, design_learning_filter, zero_phase_lowpass
from piezo_opt.learning.gains import (
    MAX_HALVINGS,
    LearningGains,
    effective_learning_gain,
    learning_gains,
)
from piezo_opt.learning.ilc import PeriodicILC, filter_for_trajectory, filtered_target
from piezo_opt.learning.law import (
    DEFAULT_OUTPUT_BOUNDS,
    DEFAULT_WIDTH_BOUNDS,
    STATUS_NONFINITE_INPUT,
    STATUS_NONFINITE_RESULT,
    STATUS_OK,
    auto_rates,
    feedforward_function,
    gradient_function,
    numpy_update,
    run_update_law,
    scaling_vector,
    unguarded_update_law,
    update_law,
)
from piezo_opt.learning.learner import RunToRunLearner
from piezo_opt.learning.measured import (
    ContractionComparison,
    compare_contraction,
    error_harmonics,
    measured_contraction,
    measured_verdict,
    predict_and_measure,
    predicted_error_ratio,
    warm_start,
)
from piezo_opt.learning.refined import (
    REFINE_ITERATIONS,
    RefinedData,
    held_out_tracking,
    refined_training_data,
)
from piezo_opt.learning.sessions import run_sessions
from piezo_opt.learning.settings import INITS, MODES, TARGETS, LearnerSettings
from piezo_opt.training.dataset import learning_samples

__all__ = [
    "DEFAULT_OUTPUT_BOUNDS",
    "DEFAULT_WIDTH_BOUNDS",
    "INITS",
    "MAX_HALVINGS",
    "MODES",
    "REFINE_ITERATIONS",
    "STATUS_NONFINITE_INPUT",
    "STATUS_NONFINITE_RESULT",
    "STATUS_OK",
    "TARGETS",
    "VERDICTS",
    "ContractionComparison",
    "ConvergenceCheck",
    "LearnerSettings",
    "LearningCurve",
    "LearningFilter",
    "LearningGains",
    "PeriodicILC",
    "RefinedData",
    "RunRecord",
    "RunToRunLearner",
    "auto_rates",
    "compare_contraction",
    "convergence_check",
    "design_learning_filter",
    "effective_learning_gain",
    "error_harmonics",
    "feedforward_function",
    "filter_for_trajectory",
    "filtered_target",
    "gradient_function",
    "harmonic_freqs",
    "held_out_tracking",
    "learning_gains",
    "learning_samples",
    "measured_contraction",
    "measured_verdict",
    "numpy_update",
    "predict_and_measure",
    "predicted_error_ratio",
    "refined_training_data",
    "run_sessions",
    "run_update_law",
    "scaling_vector",
    "unguarded_update_law",
    "update_law",
    "warm_start",
    "zero_phase_lowpass",
]
