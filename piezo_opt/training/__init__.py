"""Offline training of the RBF network.

Datasets, initialisation, the NLP and its IPOPT solve, the paper's gradient descent, and
node count and feature scaling chosen by cross-validation (on held-out trajectories).
"""

from piezo_opt.training.dataset import (
    FEATURE_SOURCES,
    Dataset,
    dataset_from_runs,
    output_features,
    training_runs,
)
from piezo_opt.training.folds import group_folds, interior_groups, kfold_indices
from piezo_opt.training.gradient_descent import (
    DEFAULT_LEARNING_RATES,
    STEP_RULES,
    DescentHistory,
    DescentResult,
    LossGradient,
    fit_gradient_descent,
    gradient_descent,
)
from piezo_opt.training.init import initial_theta, kmeans_plus_plus
from piezo_opt.training.problem import FitProblem, FitSettings, residual_jacobian_function
from piezo_opt.training.selection import (
    CandidateScore,
    CapacitySelection,
    NodeSelection,
    select_capacity,
    select_hidden_nodes,
)
from piezo_opt.training.solve import FitError, FitReport, fit_nlp

__all__ = [
    "DEFAULT_LEARNING_RATES",
    "FEATURE_SOURCES",
    "STEP_RULES",
    "CandidateScore",
    "CapacitySelection",
    "Dataset",
    "DescentHistory",
    "DescentResult",
    "FitError",
    "FitProblem",
    "FitReport",
    "FitSettings",
    "LossGradient",
    "NodeSelection",
    "dataset_from_runs",
    "fit_gradient_descent",
    "fit_nlp",
    "gradient_descent",
    "group_folds",
    "initial_theta",
    "interior_groups",
    "kfold_indices",
    "kmeans_plus_plus",
    "output_features",
    "residual_jacobian_function",
    "select_capacity",
    "select_hidden_nodes",
    "training_runs",
]
