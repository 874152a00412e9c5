"""Hyper-parameter sweep of the RBF feedforward: hidden nodes × λ × η.

The network has three hyper-parameters the paper leaves to the designer:

* ``n_hidden`` — hidden nodes J, bounded by eq. 2 (7–17 in the paper's text);
* ``lam`` — the regularisation λ of eq. 15 (dimensionless, on the sum ½ Σ e² in V²), used
  both by the offline fit (:class:`~piezo_opt.models.network.RBFNetwork` ``regularization``,
  one value for the three groups C, b, w) and by the online law
  (:class:`~piezo_opt.learning.learner.RunToRunLearner` ``lam``);
* ``step_fraction`` — the online learning rate η, expressed as the learner's step fraction
  α for ``eta="auto"``: η_g = α / L_g, L_g the largest eigenvalue of group g's block of the
  mean Gauss–Newton matrix on the run's data (dimensionless; α < 2 keeps a step on one
  group stable).

Everything every case needs is computed **once** on the nominal built-in stage
(:func:`build_bundle`, seeded, so the same seed gives the same bundle bit for bit and a
``resume`` continues the same sweep): the training set (X, U) from PID-only closed-loop
runs at the Table III frequencies, and the PI + notch gains. One case is one
(n_hidden, λ) pair, so the cross-validation fits are not repeated per η
(:func:`hyper_case`):

1. k-fold cross-validated SSE per sample of the IPOPT fit
   (:func:`~piezo_opt.training.selection.select_hidden_nodes` with this one candidate);
2. a fit on the whole training set and its closed-loop e_max / e_rms (µm) as
   OfflineRBFNN+FB on the Table III sine at every frequency;
3. for every η: run-to-run online learning (Algorithm 2, divergence guard on) from that
   network at the highest frequency: first, final and best e_rms (µm) and the stop reason.

A case returns one row per η (columns in :mod:`piezo_opt.studies.hyper.case`).
:func:`run_hyper` maps the cases with :func:`piezo_opt.sweep.runner.run_sweep` (process pool
or Dask, journal, resume) and writes ``hyper.csv``, ``hyper_summary.json``
(:func:`summarise`) and the figures ``hyper_cv_sse.png`` and ``hyper_closed_loop.png``.

Modules: :mod:`~piezo_opt.studies.hyper.grid` (the grid and the sizes of a sweep),
:mod:`~piezo_opt.studies.hyper.case` (the shared bundle and the evaluation of one case),
:mod:`~piezo_opt.studies.hyper.summary` (best settings, trends and the text table) and
:mod:`~piezo_opt.studies.hyper.run` (:func:`run_hyper`: the sweep and its files).
"""

from piezo_opt.studies.hyper.case import (
    HyperBundle,
    build_bundle,
    cross_validate,
    hyper_case,
    hyper_cases,
)
from piezo_opt.studies.hyper.grid import (
    MAX_STEP_FRACTION,
    QUICK_GRID,
    QUICK_SETTINGS,
    HyperGrid,
    HyperSettings,
    lam_tag,
)
from piezo_opt.studies.hyper.run import run_hyper
from piezo_opt.studies.hyper.summary import HyperSummary, format_summary, summarise

__all__ = [
    "MAX_STEP_FRACTION",
    "QUICK_GRID",
    "QUICK_SETTINGS",
    "HyperBundle",
    "HyperGrid",
    "HyperSettings",
    "HyperSummary",
    "build_bundle",
    "cross_validate",
    "format_summary",
    "hyper_case",
    "hyper_cases",
    "lam_tag",
    "run_hyper",
    "summarise",
]
