"""Robustness over unit-to-unit stage variation: Table III on perturbed stages.

A lab builds many stages and each differs (resonance, damping, hysteresis, creep, amplifier
lag, load). This study designs and trains every Table III controller **once on the nominal
stage** (:func:`nominal_bundle`: the designed loop, the identified IFF and IFF+FB
feedforwards, the offline RBF network, and one robust learning filter per online frequency,
``L = γ·(P̂·Ŝ)⁻¹`` and ``Q`` designed over the nominal loop's model set, docs/design.md §8)
and evaluates them unchanged on N stages drawn by :func:`piezo_opt.plant.variation.draw_stage`.

Optionally each unit also learns run to run, as a unit in the field would:
``OnlineRBFNN+FB`` (the network learner with the filtered target, from the nominal network
re-placed on the trajectory at its first learning run) and ``ILC+FB`` (plain periodic ILC of
``u_ff``), both through the bundle's filter. At the highest online frequency the same unit
also runs under the paper's target (``OnlineRBFNN+FB, paper target``, Algorithm 2) and with
the filter's γ replaced by :data:`REJECTED_GAMMA` (``OnlineRBFNN+FB, γ=2``, same ``Q``).
Every learning row carries a predicted verdict from the unit's own linear models at its
slope extremes (:func:`~piezo_opt.control.robust.slope_extreme_models`): for the filtered
rows the filter's check ``max |Q|·|1 − γ·P·S/(P̂·Ŝ)|`` over harmonics and models
(:func:`~piezo_opt.learning.ilc.predicted_contraction`, 'contracts' below 1), for the paper
row the convergence check of :mod:`piezo_opt.learning.convergence`; and a measured verdict
(:func:`learning_verdict`). :func:`confusion_matrix` compares them.

One case is one stage; its rows (one per controller × frequency) carry the drawn stage
parameters. :func:`run_robustness` maps the cases with :func:`piezo_opt.sweep.runner.run_sweep`
(process pool or Dask, journal, resume), then writes the tidy table ``robustness.csv``,
``robustness_summary.json`` (median / 95th percentile / max e_rms per controller and
frequency, the stage parameter that matters most, the learners' success rates, the
confusion matrix of the verdicts) and the figures.

Every function returns an object: :func:`summarise` a :class:`RobustnessSummary`,
:func:`confusion_matrix` a :class:`ConfusionMatrix` (``to_dict()`` gives the plain data the
summary file holds); a unit's rows are the plain rows of the sweep's table.

Modules: :mod:`~piezo_opt.studies.robustness.config` (controller names, verdict cuts,
:class:`RobustnessConfig`), :mod:`~piezo_opt.studies.robustness.bundle` (the nominal
controllers), :mod:`~piezo_opt.studies.robustness.unit` (one drawn stage and its rows),
:mod:`~piezo_opt.studies.robustness.summary` (statistics, confusion matrix),
:mod:`~piezo_opt.studies.robustness.report` (Markdown) and
:mod:`~piezo_opt.studies.robustness.run` (the sweep and its files).
"""

from piezo_opt.studies.robustness.bundle import NominalBundle, nominal_bundle
from piezo_opt.studies.robustness.config import (
    CONFUSION_CONTROLLERS,
    CONTROLLERS,
    ILC_CONTROLLER,
    LEARNING_CONTROLLERS,
    ONLINE_CONTROLLER,
    PAPER_CONTROLLER,
    REJECTED_CONTROLLER,
    REJECTED_GAMMA,
    VERDICT_CUT,
    VERDICT_RISE_TOL,
    RobustnessConfig,
)
from piezo_opt.studies.robustness.report import markdown_summary
from piezo_opt.studies.robustness.run import robustness_sweep, run_robustness
from piezo_opt.studies.robustness.summary import (
    ConfusionMatrix,
    RobustnessSummary,
    confusion_matrix,
    summarise,
)
from piezo_opt.studies.robustness.unit import evaluate_stage, learning_verdict, stage_cases

__all__ = [
    "CONFUSION_CONTROLLERS",
    "CONTROLLERS",
    "ILC_CONTROLLER",
    "LEARNING_CONTROLLERS",
    "ONLINE_CONTROLLER",
    "PAPER_CONTROLLER",
    "REJECTED_CONTROLLER",
    "REJECTED_GAMMA",
    "VERDICT_CUT",
    "VERDICT_RISE_TOL",
    "ConfusionMatrix",
    "NominalBundle",
    "RobustnessConfig",
    "RobustnessSummary",
    "confusion_matrix",
    "evaluate_stage",
    "learning_verdict",
    "markdown_summary",
    "nominal_bundle",
    "robustness_sweep",
    "run_robustness",
    "stage_cases",
    "summarise",
]
