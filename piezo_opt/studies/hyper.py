"""Hyper-parameter sweep of the RBF feedforward: hidden nodes × λ × η.

The network has three hyper-parameters the paper leaves to the designer:

* ``n_hidden`` — hidden nodes J, bounded by eq. 2 (7–17 in the paper's text);
* ``lam`` — the regularisation λ of eq. 15 (dimensionless, on the sum ½ Σ e² in V²), used
  both by the offline fit (:class:`~piezo_opt.rbf.network.RBFNetwork` ``regularization``, one value
  for the three groups C, b, w) and by the online law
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

A case returns one row per η. :func:`run_hyper` maps the cases with
:func:`piezo_opt.sweep.runner.run_sweep` (process pool or Dask, journal, resume) and writes
``hyper.csv``, ``hyper_summary.json`` (:func:`summarise`) and the figures
``hyper_cv_sse.png`` and ``hyper_closed_loop.png``.

Row columns (besides ``case_id``, ``status``, ``error`` and the params ``n_hidden``,
``lam``):

``step_fraction``
    α of the online rates.
``cv_sse_per_sample_v2``, ``cv_sse_per_sample_std_v2``
    Mean and standard deviation over the folds of the held-out SSE per sample (the
    validation MSE, V²).
``cv_train_sse_per_sample_v2``
    Mean over the folds of the training SSE per sample of the same fold fits (V²).
``cv_n_failed``, ``cv_fit_time_s``
    Folds whose fit failed; mean wall time of one fold's fit (s).
``train_sse_per_sample_v2``, ``train_rms_v``
    SSE per sample (V²) and RMS error (V) of the full fit on its training set.
``fit_status``, ``fit_converged``, ``fit_iterations``, ``fit_time_s``
    IPOPT status of the full fit, whether it met its tolerance, iterations, wall time (s).
``e_max_um_{f}Hz``, ``e_rms_um_{f}Hz``
    OfflineRBFNN+FB tracking error on the Table III sine at f Hz (µm, last period).
``e_rms_geomean_um``
    Geometric mean of ``e_rms_um_{f}Hz`` over the frequencies (µm): one scale-free
    closed-loop figure (the 1 Hz and 100 Hz errors differ by orders of magnitude).
``online_e_rms_first_um``, ``online_e_max_first_um``
    Run 1 of the online learning (the offline network, µm).
``online_e_rms_final_um``, ``online_e_max_final_um``
    The last run (µm); after a 'diverging' stop it runs the restored best network.
``online_e_rms_best_um``, ``online_best_run``
    The lowest e_rms of the online learning (µm) and its run.
``online_stop_reason``, ``online_stopped_at_run``
    The learner's stop ('converged', 'diverging', 'n_runs'); the run it stopped after
    (0: did not stop).
``online_time_s``, ``case_time_s``
    Wall time of the online learning and of the whole case (s).

Wall times include the one-off C compilation of a network size's functions the first
time a size is met with an empty cache (``~/.cache/piezo_opt``), and depend on the load
of the machine; every other column is deterministic per case.
"""

from __future__ import annotations

import functools
import hashlib
import math
import numbers
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from piezo_opt.closed_loop import simulate
from piezo_opt.control.pid import DiscretePID, PIDGains
from piezo_opt.io import json_ready
from piezo_opt.paper import TABLE3_FREQS_HZ
from piezo_opt.plant.stage import PiezoStage, StageParams
from piezo_opt.plotting.hyper import plot_closed_loop, plot_cv_sse
from piezo_opt.rbf.network import RBFNetwork
from piezo_opt.signals import trajectories
from piezo_opt.sweep.journal import Case, code_fingerprint
from piezo_opt.sweep.results import SweepResult
from piezo_opt.sweep.rows import first_row_per_case, frequency_keys, is_finite_number, ok_rows
from piezo_opt.sweep.runner import run_sweep

__all__ = [
    "MAX_STEP_FRACTION",
    "QUICK_GRID",
    "QUICK_SETTINGS",
    "HyperBundle",
    "HyperGrid",
    "HyperSettings",
    "build_bundle",
    "cross_validate",
    "format_summary",
    "hyper_case",
    "hyper_cases",
    "run_hyper",
    "summarise",
]


#: Upper bound (exclusive) of the online step fraction α: steps α / L_g on a quadratic
#: whose largest curvature is L_g stop contracting along its stiffest direction at α = 2.
MAX_STEP_FRACTION = 2.0


#: Version of the study's rows and summary; part of the sweep configuration.
STUDY_VERSION = 1


_SUMMARY_KIND = "hyper_summary"


# -- grid and settings -----------------------------------------------------------------------
def _int_values(name: str, values: Any) -> tuple[int, ...]:
    try:
        items = tuple(values)
    except TypeError:
        raise TypeError(f"HyperGrid.{name} must be a sequence, got {values!r}") from None
    if not items:
        raise ValueError(f"HyperGrid.{name} is empty; give at least one value")
    out = []
    for v in items:
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Integral) or v < 1:
            raise ValueError(f"HyperGrid.{name} values must be integers >= 1, got {v!r}")
        out.append(int(v))
    return tuple(out)


def _float_values(name: str, values: Any, lo: float, hi: float, lo_open: bool) -> tuple[float, ...]:
    try:
        items = tuple(values)
    except TypeError:
        raise TypeError(f"HyperGrid.{name} must be a sequence, got {values!r}") from None
    if not items:
        raise ValueError(f"HyperGrid.{name} is empty; give at least one value")
    out = []
    for v in items:
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Real):
            raise ValueError(f"HyperGrid.{name} values must be numbers, got {v!r}")
        x = float(v)
        ok = math.isfinite(x) and (x > lo if lo_open else x >= lo) and x < hi
        if not ok:
            left = "(" if lo_open else "["
            raise ValueError(
                f"HyperGrid.{name} values must lie in {left}{lo:g}, {hi:g}), got {v!r}"
            )
        out.append(x)
    return tuple(out)


def _no_duplicates(name: str, values: tuple[Any, ...], key: Callable[[Any], Any]) -> None:
    keys = [key(v) for v in values]
    if len(set(keys)) != len(keys):
        raise ValueError(f"HyperGrid.{name} has repeated values: {values!r}")


def _lam_tag(lam: float) -> str:
    return f"{lam:.6g}"


@dataclass(frozen=True)
class HyperGrid:
    """The grid of a hyper-parameter sweep.

    Parameters
    ----------
    n_hidden : sequence of int, default 7, 8, …, 17
        Hidden nodes J, each ≥ 1 (the paper's range, eq. 2: 7–17).
    lam : sequence of float, default (0, 1e-3, 1e-1)
        Regularisation λ of eq. 15 (dimensionless; on ½ Σ e² in V², offline and online),
        each finite and ≥ 0. Measured on the default training set (J = 15, 150 IPOPT
        iterations): λ ≤ 1e-4 leaves the fit unchanged (training MSE 4.08e-4 → 4.13e-4
        V²), 1e-2 raises it by 12 %, 1 five-fold, so the default spans none, mild and
        strong (the network's own default 1e-6 is, in effect, none).
    step_fraction : sequence of float, default (0.25, 0.5, 1.0)
        Online step fraction α (dimensionless, η_g = α / L_g, see the module notes), each
        in (0, :data:`MAX_STEP_FRACTION`); the learner's default is 0.5.

    Raises
    ------
    ValueError
        For an empty axis, a value out of range, a non-integer node count or repeated
        values.
    TypeError
        If an axis is not a sequence.
    """

    n_hidden: tuple[int, ...] = tuple(range(7, 18))
    lam: tuple[float, ...] = (0.0, 1e-3, 1e-1)
    step_fraction: tuple[float, ...] = (0.25, 0.5, 1.0)

    def __post_init__(self) -> None:
        n_hidden = _int_values("n_hidden", self.n_hidden)
        lam = _float_values("lam", self.lam, 0.0, math.inf, lo_open=False)
        step = _float_values("step_fraction", self.step_fraction, 0.0, MAX_STEP_FRACTION, True)
        _no_duplicates("n_hidden", n_hidden, int)
        _no_duplicates("lam", lam, _lam_tag)
        _no_duplicates("step_fraction", step, float)
        object.__setattr__(self, "n_hidden", n_hidden)
        object.__setattr__(self, "lam", lam)
        object.__setattr__(self, "step_fraction", step)

    @property
    def n_cases(self) -> int:
        """Cases of the sweep: one per (n_hidden, λ) pair."""
        return len(self.n_hidden) * len(self.lam)

    @property
    def n_rows(self) -> int:
        """Rows of the table: one per (n_hidden, λ, η)."""
        return self.n_cases * len(self.step_fraction)

    def to_dict(self) -> dict[str, list]:
        """Plain-data form (JSON)."""
        return {k: list(v) for k, v in asdict(self).items()}


#: Grid of ``quick`` mode (tests, CI).
QUICK_GRID = HyperGrid(n_hidden=(7, 9), lam=(0.0, 1e-1), step_fraction=(0.5, 1.0))


@dataclass(frozen=True)
class HyperSettings:
    """Sizes of a hyper-parameter sweep (what is not on the grid).

    Parameters
    ----------
    freqs_hz : tuple of float, default (1, 10, 50, 100)
        Table III sine frequencies (Hz): training data, offline closed-loop metrics; the
        online learning runs at the highest.
    samples_per_freq : int, default 2000
        Steady-state training samples per frequency (the nominal study uses 5000).
    k_folds : int, default 3
        Cross-validation folds (≥ 2).
    shuffle : bool, default True
        Random folds (True) or contiguous blocks (False), see
        :mod:`piezo_opt.training.selection`.
    max_iter : int, default 150
        IPOPT iterations of every fit (the nominal study's 150).
    online_runs : int, default 5
        Runs of each online learning (run 1 included, ≥ 2).
    online_periods : int, default 5
        Sine periods per online run (≥ 2: the first is left out of the learning data).
    online_epochs : int, default 300
        Per-run steps of the online law after each run.

    Raises
    ------
    ValueError
        For a value out of range.
    """

    freqs_hz: tuple[float, ...] = TABLE3_FREQS_HZ
    samples_per_freq: int = 2000
    k_folds: int = 3
    shuffle: bool = True
    max_iter: int = 150
    online_runs: int = 5
    online_periods: int = 5
    online_epochs: int = 300

    def __post_init__(self) -> None:
        freqs = tuple(self.freqs_hz)
        if not freqs:
            raise ValueError("HyperSettings.freqs_hz is empty")
        for f in freqs:
            if isinstance(f, bool) or not isinstance(f, numbers.Real) or not 0 < f < math.inf:
                raise ValueError(f"HyperSettings.freqs_hz values must be finite and > 0, got {f!r}")
        if len({f"{float(f):g}" for f in freqs}) != len(freqs):
            raise ValueError(f"HyperSettings.freqs_hz has repeated values: {freqs!r}")
        object.__setattr__(self, "freqs_hz", tuple(float(f) for f in freqs))
        minimum = {
            "samples_per_freq": 1,
            "k_folds": 2,
            "max_iter": 1,
            "online_runs": 2,
            "online_periods": 2,
            "online_epochs": 1,
        }
        for name, lo in minimum.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < lo:
                raise ValueError(f"HyperSettings.{name} must be an integer >= {lo}, got {value!r}")
            object.__setattr__(self, name, int(value))
        if not isinstance(self.shuffle, bool):
            raise ValueError(f"HyperSettings.shuffle must be True or False, got {self.shuffle!r}")
        n = self.samples_per_freq * len(self.freqs_hz)
        if self.k_folds > n:
            raise ValueError(f"HyperSettings.k_folds = {self.k_folds} exceeds the {n} samples")

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON)."""
        out = asdict(self)
        out["freqs_hz"] = list(self.freqs_hz)
        return out


#: Sizes of ``quick`` mode: a smoke run of every step.
QUICK_SETTINGS = HyperSettings(
    samples_per_freq=150,
    k_folds=2,
    max_iter=15,
    online_runs=3,
    online_periods=2,
    online_epochs=30,
)


# -- the bundle ------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class HyperBundle:
    """What every case needs, computed once on the nominal stage: plain, picklable data.

    Attributes
    ----------
    X : numpy.ndarray, shape (N, 4)
        Training features r (µm), v (µm/s), a (µm/s²), jerk (µm/s³).
    U : numpy.ndarray, shape (N,)
        Training targets: total control u_ff + u_fb of the PID-only runs (V).
    gains : PIDGains
        The PI + notch loop designed for the nominal stage.
    stage_params : StageParams
        The nominal stage.
    step_fractions : tuple of float
        The η axis of the grid (each case runs them all).
    settings : HyperSettings
        Sizes (frequencies, folds, iterations, online runs).
    seed : int
        Seed of the noise, the folds and the initialisations.
    """

    X: np.ndarray
    U: np.ndarray
    gains: PIDGains
    stage_params: StageParams
    step_fractions: tuple[float, ...]
    settings: HyperSettings
    seed: int

    def fingerprint(self) -> str:
        """SHA-256 of the data and the loop: a resumed sweep must see the same bundle."""
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self.X, dtype=float).tobytes())
        h.update(np.ascontiguousarray(self.U, dtype=float).tobytes())
        h.update(repr(self.gains).encode())
        h.update(repr(self.stage_params).encode())
        return h.hexdigest()


def build_bundle(
    *,
    seed: int = 0,
    settings: HyperSettings | None = None,
    step_fractions: Sequence[float] = HyperGrid.step_fraction,
    say: Callable[[str], None] | None = None,
) -> HyperBundle:
    """Design the loop and record the training set on the nominal built-in stage.

    Parameters
    ----------
    seed : int, default 0
        Seed of the stage noise (and, through the bundle, of the folds and fits).
    settings : HyperSettings, optional
        Default ``HyperSettings()``.
    step_fractions : sequence of float
        The η axis the cases run.
    say : callable, optional
        Receives one line per step.

    Returns
    -------
    HyperBundle
        The same seed and settings give the same bundle, bit for bit.
    """
    from piezo_opt.control.design import design_for_stage
    from piezo_opt.training.dataset import dataset_from_runs, training_runs

    settings = HyperSettings() if settings is None else settings
    stage = PiezoStage(seed=seed)
    if say is not None:
        say("designing the feedback loop on the nominal stage")
    design = design_for_stage(stage)
    if say is not None:
        freqs = ", ".join(f"{f:g}" for f in settings.freqs_hz)
        say(f"PID-only training runs at {freqs} Hz ({settings.samples_per_freq} samples each)")
    runs = training_runs(
        stage,
        design.controller(),
        freqs_hz=settings.freqs_hz,
        samples_per_freq=settings.samples_per_freq,
        seed=seed,
    )
    data = dataset_from_runs(runs, samples_per_run=settings.samples_per_freq)
    return HyperBundle(
        X=data.X,
        U=data.U,
        gains=design.gains,
        stage_params=stage.params,
        step_fractions=tuple(float(a) for a in step_fractions),
        settings=settings,
        seed=int(seed),
    )


# -- one case --------------------------------------------------------------------------------
def hyper_cases(grid: HyperGrid) -> list[Case]:
    """One case per (n_hidden, λ): ids ``J07-lam0``, ``J07-lam0.001``, …, params as numbers."""
    width = max(2, len(str(max(grid.n_hidden))))
    return [
        Case(f"J{j:0{width}d}-lam{_lam_tag(lam)}", {"n_hidden": j, "lam": lam})
        for j in grid.n_hidden
        for lam in grid.lam
    ]


def cross_validate(
    X: np.ndarray,
    U: np.ndarray,
    n_hidden: int,
    lam: float,
    settings: HyperSettings,
    seed: int = 0,
) -> dict[str, float | int]:
    """K-fold cross-validated SSE per sample of the IPOPT fit for one (n_hidden, λ).

    Parameters
    ----------
    X : numpy.ndarray, shape (N, 4)
        Features (µm, µm/s, µm/s², µm/s³).
    U : numpy.ndarray, shape (N,)
        Targets (V).
    n_hidden : int
        Hidden nodes J.
    lam : float
        Regularisation λ (≥ 0).
    settings : HyperSettings
        ``k_folds``, ``shuffle``, ``max_iter``.
    seed : int, default 0
        Seed of the folds and the initialisations.

    Returns
    -------
    dict
        ``cv_sse_per_sample_v2``, ``cv_sse_per_sample_std_v2``,
        ``cv_train_sse_per_sample_v2`` (V²), ``cv_n_failed``, ``cv_fit_time_s`` (s).

    Raises
    ------
    ValueError
        If every fold's fit failed.
    """
    from piezo_opt.training.selection import select_hidden_nodes

    sel = select_hidden_nodes(
        X,
        U,
        candidates=(int(n_hidden),),
        k_folds=settings.k_folds,
        seed=seed,
        shuffle=settings.shuffle,
        lambdas=float(lam),
        max_iter=settings.max_iter,
    )
    s = sel.scores[0]
    return {
        "cv_sse_per_sample_v2": s.val_sse_per_sample_mean,
        "cv_sse_per_sample_std_v2": s.val_sse_per_sample_std,
        "cv_train_sse_per_sample_v2": s.train_sse_per_sample_mean,
        "cv_n_failed": s.n_failed,
        "cv_fit_time_s": s.fit_time_s,
    }


def _fkey(freq_hz: float) -> str:
    return f"{float(freq_hz):g}Hz"


def hyper_case(bundle: HyperBundle, case: Case) -> list[dict[str, Any]]:
    """Evaluate one (n_hidden, λ): CV, full fit, closed loop, online learning per η.

    Top-level and deterministic per case (seeded from the bundle), as
    :func:`piezo_opt.sweep.runner.run_sweep` needs; use it as ``functools.partial(hyper_case,
    bundle)``.

    Parameters
    ----------
    bundle : HyperBundle
        From :func:`build_bundle`.
    case : Case
        Params ``n_hidden`` (int ≥ 1) and ``lam`` (float ≥ 0).

    Returns
    -------
    list of dict
        One row per step fraction of the bundle; columns as in the module notes.

    Raises
    ------
    piezo_opt.training.solve.FitError
        If the full fit fails (the sweep records the case as failed).
    ValueError
        If every cross-validation fit fails, or for bad params.
    """
    t0 = time.perf_counter()
    j, lam = case.params["n_hidden"], case.params["lam"]
    if isinstance(j, bool) or not isinstance(j, int) or j < 1:
        raise ValueError(f"n_hidden must be an integer >= 1, got {j!r}")
    lam = float(lam)
    if not (math.isfinite(lam) and lam >= 0):
        raise ValueError(f"lam must be finite and >= 0, got {lam!r}")
    s, seed = bundle.settings, bundle.seed

    common: dict[str, Any] = cross_validate(bundle.X, bundle.U, j, lam, s, seed)
    net = RBFNetwork(j, regularization=lam, max_iter=s.max_iter, seed=seed)
    net.fit(bundle.X, bundle.U)
    rep = net.fit_report_
    common.update(
        train_sse_per_sample_v2=rep.sse / rep.n_samples,
        train_rms_v=rep.rms_v,
        fit_status=rep.status,
        fit_converged=rep.converged,
        fit_iterations=rep.iterations,
        fit_time_s=rep.wall_time_s,
    )

    stage = PiezoStage(bundle.stage_params, seed=seed)
    pid = DiscretePID(bundle.gains)
    rms = []
    for f in s.freqs_hz:
        res = simulate(stage, trajectories.sine(f, fs_hz=stage.fs), net, pid, seed=seed)
        common[f"e_max_um_{_fkey(f)}"] = res.e_max_um
        common[f"e_rms_um_{_fkey(f)}"] = res.e_rms_um
        rms.append(res.e_rms_um)
    common["e_rms_geomean_um"] = float(np.exp(np.mean(np.log(rms))))

    from piezo_opt.learning.learner import RunToRunLearner

    sine = trajectories.sine(max(s.freqs_hz), n_periods=s.online_periods, fs_hz=stage.fs)
    rows = []
    for alpha in bundle.step_fractions:
        learner = RunToRunLearner(
            network=net,
            n_runs=s.online_runs,
            epochs=s.online_epochs,
            step_fraction=alpha,
            lam=lam,
            seed=seed,
        )
        curve = learner.run(stage, sine, pid, seed=seed)
        first, last = curve.runs[0], curve.runs[-1]
        best = curve.runs[curve.best_run - 1]
        rows.append(
            {
                "step_fraction": alpha,
                **common,
                "online_e_rms_first_um": first.e_rms_um,
                "online_e_max_first_um": first.e_max_um,
                "online_e_rms_final_um": last.e_rms_um,
                "online_e_max_final_um": last.e_max_um,
                "online_e_rms_best_um": best.e_rms_um,
                "online_best_run": curve.best_run,
                "online_stop_reason": curve.stop_reason,
                "online_stopped_at_run": curve.stopped_at_run or 0,
                "online_time_s": curve.wall_time_s,
            }
        )
    elapsed = time.perf_counter() - t0
    for row in rows:
        row["case_time_s"] = elapsed
    return rows


# -- summary ---------------------------------------------------------------------------------
def _argmin(rows: list[dict[str, Any]], key: str, keys: Sequence[str]) -> dict[str, Any] | None:
    cand = [r for r in rows if is_finite_number(r.get(key))]
    if not cand:
        return None
    best = min(cand, key=lambda r: (r[key], *(r.get(k, 0) for k in keys)))
    return best


_CASE_COLUMNS = (
    "cv_sse_per_sample_v2",
    "cv_sse_per_sample_std_v2",
    "train_sse_per_sample_v2",
    "e_rms_geomean_um",
)


def summarise(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Best settings and trends of a hyper-parameter table; failed rows are left out.

    Parameters
    ----------
    rows : sequence of dict
        Rows of :func:`run_hyper` (``SweepResult.rows`` or :func:`read_sweep_csv` output).

    Returns
    -------
    dict
        JSON-ready (NaN as None):

        * ``n_cases``, ``n_ok``, ``n_failed``, ``failures`` (case id → error);
        * ``best_by_cv_sse``: the (n_hidden, λ) of the lowest cross-validated SSE per sample
          (ties: fewer nodes, smaller λ), with its CV and closed-loop figures, and the η with
          the lowest final online e_rms at that pair;
        * ``best_by_offline_e_rms``: the (n_hidden, λ) of the lowest geometric-mean offline
          e_rms over the frequencies (µm);
        * ``best_by_online_e_rms``: the (n_hidden, λ, η) of the lowest final online e_rms at
          the highest frequency (µm);
        * ``cv_sse_by_n_hidden``: per λ (key ``f"{λ:.6g}"``) the list of
          ``[n_hidden, cv_sse_per_sample_v2, cv_sse_per_sample_std_v2]``, by n_hidden;
        * ``online_stop_reasons``: count per stop reason.

        A best entry is None when no case finished.
    """
    rows = list(rows)
    cases = {r["case_id"] for r in rows}
    failed = {r["case_id"]: r.get("error", "") for r in rows if r.get("status") == "failed"}
    ok = ok_rows(rows)
    per_case = first_row_per_case(rows)
    freqs = frequency_keys(ok)
    case_cols = [*_CASE_COLUMNS, *(f"e_rms_um_{k}" for k in freqs)]

    def case_entry(r: dict[str, Any] | None) -> dict[str, Any] | None:
        if r is None:
            return None
        return {"n_hidden": r["n_hidden"], "lam": r["lam"], **{c: r.get(c) for c in case_cols}}

    best_cv = case_entry(_argmin(per_case, "cv_sse_per_sample_v2", ("n_hidden", "lam")))
    if best_cv is not None:
        same = [r for r in ok if (r["n_hidden"], r["lam"]) == (best_cv["n_hidden"], best_cv["lam"])]
        eta = _argmin(same, "online_e_rms_final_um", ("step_fraction",))
        best_cv["step_fraction"] = None if eta is None else eta["step_fraction"]
        best_cv["online_e_rms_final_um"] = None if eta is None else eta["online_e_rms_final_um"]
    best_off = case_entry(_argmin(per_case, "e_rms_geomean_um", ("n_hidden", "lam")))
    on = _argmin(ok, "online_e_rms_final_um", ("n_hidden", "lam", "step_fraction"))
    best_on = None
    if on is not None:
        best_on = {
            **case_entry(on),
            "step_fraction": on["step_fraction"],
            **{
                k: on.get(k)
                for k in (
                    "online_e_rms_first_um",
                    "online_e_rms_final_um",
                    "online_e_rms_best_um",
                    "online_best_run",
                    "online_stop_reason",
                )
            },
        }
    trend: dict[str, list[list[Any]]] = {}
    for r in sorted(per_case, key=lambda r: (r["lam"], r["n_hidden"])):
        trend.setdefault(_lam_tag(r["lam"]), []).append(
            [r["n_hidden"], r.get("cv_sse_per_sample_v2"), r.get("cv_sse_per_sample_std_v2")]
        )
    reasons: dict[str, int] = {}
    for r in ok:
        reason = str(r.get("online_stop_reason", ""))
        reasons[reason] = reasons.get(reason, 0) + 1
    return json_ready(
        {
            "n_cases": len(cases),
            "n_ok": len(cases) - len(failed),
            "n_failed": len(failed),
            "failures": failed,
            "best_by_cv_sse": best_cv,
            "best_by_offline_e_rms": best_off,
            "best_by_online_e_rms": best_on,
            "cv_sse_by_n_hidden": trend,
            "online_stop_reasons": reasons,
        }
    )


def _fmt(value: Any, spec: str) -> str:
    return format(value, spec) if is_finite_number(value) else "–"


def format_summary(rows: Sequence[dict[str, Any]], summary: dict[str, Any] | None = None) -> str:
    """Format the table as text, one line per (n_hidden, λ), then the best settings.

    Parameters
    ----------
    rows : sequence of dict
        Rows of :func:`run_hyper`.
    summary : dict, optional
        :func:`summarise` of the rows (computed if not given).

    Returns
    -------
    str
        CV SSE per sample ± std and training SSE per sample (V²), offline e_rms per
        frequency (µm), final online e_rms per η (µm); failed cases with their error.
    """
    summary = summarise(rows) if summary is None else summary
    ok = ok_rows(rows)
    freqs = frequency_keys(ok)
    etas = sorted({r["step_fraction"] for r in ok if "step_fraction" in r})
    head = (
        f"{'J':>3} {'lambda':>8} {'CV SSE/N (V²)':>14} {'± std':>9} {'train (V²)':>10} "
        + " ".join(f"{'e_rms ' + k:>12}" for k in freqs)
        + " "
        + " ".join(f"{'online a=' + format(a, 'g'):>13}" for a in etas)
    )
    lines = [head + "   (e_rms in µm: offline per frequency, final online per step fraction)"]
    failed = {r["case_id"]: r for r in rows if r.get("status") == "failed"}
    order = sorted(
        {(r["n_hidden"], r["lam"], r["case_id"]) for r in rows if "n_hidden" in r},
        key=lambda t: (t[0], t[1]),
    )
    for j, lam, cid in order:
        if cid in failed:
            lines.append(f"{j:>3} {lam:>8.2g} failed: {failed[cid].get('error', '')}")
            continue
        crows = [r for r in ok if r["case_id"] == cid]
        if not crows:
            continue
        r = crows[0]
        online = {c["step_fraction"]: c.get("online_e_rms_final_um") for c in crows}
        lines.append(
            f"{j:>3} {lam:>8.2g} {_fmt(r.get('cv_sse_per_sample_v2'), '14.4g')} "
            f"{_fmt(r.get('cv_sse_per_sample_std_v2'), '9.2g')} "
            f"{_fmt(r.get('train_sse_per_sample_v2'), '10.4g')} "
            + " ".join(_fmt(r.get(f"e_rms_um_{k}"), "12.4g") for k in freqs)
            + " "
            + " ".join(_fmt(online.get(a), "13.4g") for a in etas)
        )

    def best(label: str, entry: dict[str, Any] | None, metric: str, unit: str) -> str:
        if entry is None:
            return f"{label}: none (no case finished)"
        eta = entry.get("step_fraction")
        eta_text = "" if eta is None else f", step fraction {eta:g}"
        return (
            f"{label}: J = {entry['n_hidden']}, lambda = {entry['lam']:g}{eta_text} "
            f"({metric} {_fmt(entry.get(metric), '.4g')} {unit})"
        )

    lines += [
        best("best by CV SSE", summary["best_by_cv_sse"], "cv_sse_per_sample_v2", "V²"),
        best(
            "best by offline e_rms (geometric mean over frequencies)",
            summary["best_by_offline_e_rms"],
            "e_rms_geomean_um",
            "µm",
        ),
        best(
            "best by final online e_rms",
            summary["best_by_online_e_rms"],
            "online_e_rms_final_um",
            "µm",
        ),
    ]
    return "\n".join(lines)


# -- the study -------------------------------------------------------------------------------
def _check_flag(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise TypeError(f"{name} must be True or False, got {value!r}")
    return value


def run_hyper(
    out_dir: str | Path,
    *,
    grid: HyperGrid | None = None,
    settings: HyperSettings | None = None,
    seed: int = 0,
    quick: bool = False,
    workers: int | None = None,
    scheduler: Any = None,
    resume: bool = False,
    progress: Callable[[int, int, str, str], None] | None = None,
    say: Callable[[str], None] | None = None,
) -> SweepResult:
    """Run the hyper-parameter sweep and write its table, summary and figures.

    Parameters
    ----------
    out_dir : str or pathlib.Path
        Output folder: ``hyper_journal.jsonl`` (append-only, for ``resume``),
        ``hyper.csv``, ``hyper_summary.json``, ``hyper_cv_sse.png``,
        ``hyper_closed_loop.png``.
    grid : HyperGrid, optional
        Default ``HyperGrid()`` (11 × 3 cases × 3 step fractions), or :data:`QUICK_GRID`
        with ``quick``.
    settings : HyperSettings, optional
        Default ``HyperSettings()`` (2000 samples per frequency, 3 folds, 150 IPOPT
        iterations, 5 online runs), or :data:`QUICK_SETTINGS` with ``quick``.
    seed : int, default 0
        Seed of the noise, folds and initialisations: the same seed gives the same table
        (wall times aside).
    quick : bool, default False
        The quick grid and sizes (smoke runs, tests).
    workers : int, optional
        Local worker processes (default all cores).
    scheduler : str or dask.distributed.Client, optional
        Dask scheduler address (``tcp://host:port``) instead of local processes.
    resume : bool, default False
        Continue the sweep of an existing journal (same grid, settings, seed and bundle).
    progress : callable, optional
        Per-case progress ``progress(done, total, case_id, status)``, e.g.
        :class:`piezo_opt.sweep.ProgressBar`.
    say : callable, optional
        Receives one line per step of building the bundle.

    Returns
    -------
    SweepResult
        All rows (one per (n_hidden, λ, η); one failed row per failed case), counts and
        wall time (s).

    Raises
    ------
    TypeError
        For a ``grid`` or ``settings`` of the wrong type or a non-bool flag.
    ValueError
        For a non-integer seed, or both ``workers`` and ``scheduler``; on resume, if the
        journal was written by another configuration.
    FileExistsError
        If the journal exists and ``resume`` is False.
    """
    quick = _check_flag("quick", quick)
    resume = _check_flag("resume", resume)
    if workers is not None and scheduler is not None:
        raise ValueError("give either workers (local processes) or scheduler (dask), not both")
    seed, grid, settings = _checked_study(seed, quick, grid, settings)
    out = Path(out_dir)
    bundle = build_bundle(seed=seed, settings=settings, step_fractions=grid.step_fraction, say=say)
    config = _sweep_config(seed, quick, grid, settings, bundle)
    if say is not None:
        say(
            f"{grid.n_cases} cases (n_hidden × λ) × {len(grid.step_fraction)} step fractions "
            f"on {bundle.U.size} training samples"
        )
    result = run_sweep(
        functools.partial(hyper_case, bundle),
        hyper_cases(grid),
        out / "hyper_journal.jsonl",
        workers=workers,
        scheduler=scheduler,
        resume=resume,
        config=config,
        progress=progress,
    )
    _write_outputs(out, result, config, bundle)
    return result


def _checked_study(
    seed: int, quick: bool, grid: HyperGrid | None, settings: HyperSettings | None
) -> tuple[int, HyperGrid, HyperSettings]:
    """Check the seed; default the grid and sizes (quick or full) and check their types."""
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    if grid is None:
        grid = QUICK_GRID if quick else HyperGrid()
    if settings is None:
        settings = QUICK_SETTINGS if quick else HyperSettings()
    if not isinstance(grid, HyperGrid):
        raise TypeError(f"grid must be a HyperGrid, got {type(grid).__name__}")
    if not isinstance(settings, HyperSettings):
        raise TypeError(f"settings must be a HyperSettings, got {type(settings).__name__}")
    return int(seed), grid, settings


def _sweep_config(
    seed: int, quick: bool, grid: HyperGrid, settings: HyperSettings, bundle: HyperBundle
) -> dict[str, Any]:
    """Return the configuration of the sweep (its journal is checked against it on resume)."""
    return {
        "study": "hyper",
        "version": STUDY_VERSION,
        "seed": seed,
        "quick": quick,
        "grid": grid.to_dict(),
        "settings": settings.to_dict(),
        "n_samples": int(bundle.U.size),
        "bundle_sha256": bundle.fingerprint(),
        "code": code_fingerprint(),
    }


def _write_outputs(out: Path, result: SweepResult, config: dict, bundle: HyperBundle) -> None:
    """Write ``hyper.csv``, ``hyper_summary.json`` and the figures."""
    from piezo_opt.io import save_figure, write_json

    result.write_csv(out / "hyper.csv")
    summary = summarise(result.rows)
    summary.update(
        wall_time_s=result.wall_time_s,
        n_resumed=result.n_skipped,
        config=json_ready(config),
        feedback_gains=bundle.gains.to_dict(),
    )
    write_json(out / "hyper_summary.json", summary, kind=_SUMMARY_KIND)
    save_figure(plot_cv_sse(result.rows), out / "hyper_cv_sse.png")
    save_figure(plot_closed_loop(result.rows), out / "hyper_closed_loop.png")
