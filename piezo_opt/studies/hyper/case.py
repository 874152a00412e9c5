"""One case of the hyper-parameter sweep: the shared bundle and the evaluation of a case.

:func:`build_bundle` computes once what every case needs (training set and loop on the
nominal stage); :func:`hyper_case` evaluates one (n_hidden, λ) pair: cross-validation
(:func:`cross_validate`), the full fit and its closed loop, online learning per η.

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

import hashlib
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from piezo_opt.closed_loop import simulate
from piezo_opt.control.design import design_for_stage
from piezo_opt.control.pid import DiscretePID, PIDGains
from piezo_opt.learning.learner import RunToRunLearner
from piezo_opt.models.network import RBFNetwork
from piezo_opt.plant.params import StageParams
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.signals import trajectories
from piezo_opt.studies.hyper.grid import HyperGrid, HyperSettings, lam_tag
from piezo_opt.sweep.journal import Case
from piezo_opt.training.dataset import dataset_from_runs, training_runs
from piezo_opt.training.selection import select_hidden_nodes

__all__ = ["HyperBundle", "build_bundle", "cross_validate", "hyper_case", "hyper_cases"]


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
        The loop designed for the nominal stage.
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
        Case(f"J{j:0{width}d}-lam{lam_tag(lam)}", {"n_hidden": j, "lam": lam})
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

    sine = trajectories.sine(max(s.freqs_hz), n_periods=s.online_periods, fs_hz=stage.fs)
    rows = []
    for alpha in bundle.step_fractions:
        learner = RunToRunLearner(
            fresh_noise=False,  # release 0.2's protocol: one noise realisation
            target="paper",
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
