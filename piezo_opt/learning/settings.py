"""The run-to-run learner's hyper-parameters as one frozen, validated object."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from piezo_opt.learning.filter import LearningFilter
from piezo_opt.learning.harmonic_session import HarmonicRule
from piezo_opt.learning.law import (
    DEFAULT_OUTPUT_BOUNDS,
    DEFAULT_WIDTH_BOUNDS,
    check_bounds,
    check_hidden,
)
from piezo_opt.models.memory import MemoryTail
from piezo_opt.models.network import RBFNetwork
from piezo_opt.rbf.scaler import COMPRESSIONS

__all__ = ["FEATURES", "INITS", "MODES", "TARGETS", "LearnerSettings"]

#: How the update law is applied after a run.
MODES = ("per-run", "per-sample")

#: How the learned network starts when no start network is kept.
INITS = ("least-squares", "zero", "refit")

#: What the network learns after a run: the filtered feedforward of docs/design.md §8
#: (``Q·(u_ff + L·e) + mean(u_fb)``) or the paper's total control ``u_ff + u_fb``.
TARGETS = ("filtered", "paper")

#: Features the network learns from: the reference's or the measured output's.
FEATURES = ("reference", "output")


@dataclass(frozen=True)
class LearnerSettings:
    """Hyper-parameters of :class:`~piezo_opt.learning.learner.RunToRunLearner`, validated.

    Built from a learner by ``learner.settings`` (the learner keeps scikit-learn's keyword
    constructor, ``get_params`` and ``set_params``); a learner from one by
    ``RunToRunLearner.from_settings``. Sequences are stored as tuples.

    Parameters
    ----------
    n_hidden : int or tuple of int, default 15
        Hidden nodes J (with a ``network``: ignored, unless ``init='refit'``, which re-fits a
        network of J nodes). Several candidates (target 'filtered' only): at the first
        learning run each is fitted to the run's target by least squares and the smallest J
        whose fit residual over one period, mapped through the loop model ``P̂·Ŝ = γ/L`` of
        the learning filter, costs at most
        :data:`~piezo_opt.learning.learner.HIDDEN_TOLERANCE` × the best candidate's tracking
        error is kept; a candidate larger than the period's sample count N is tried as N
        nodes (:func:`~piezo_opt.learning.learner.hidden_candidates`).
    target : {'filtered', 'paper'}, default 'filtered'
        What the network learns after a run (:data:`TARGETS`). 'filtered' needs a periodic
        reference whose period is a whole number of samples and reference features.
    loop_models : tuple of control.LTI, optional
        Discrete models u (V) → y (µm) of the loop, nominal first, from which the learning
        filter is designed (target 'filtered'). Default: identified on the plant at the start
        of the session (:func:`~piezo_opt.learning.ilc.identified_loop_models`, the plant as
        a black box); the loop design's wider model set also works, with a lower Q.
    learning_filter : LearningFilter, optional
        Use this filter (for one period of the tracked reference) instead of designing one.
    mode : {'per-run', 'per-sample'}, default 'per-run'
        'per-run': the per-run law (sums of eqs. 16–18 over the run) applied ``epochs``
        times after each run; 'per-sample': the per-sample law streamed over the run's
        samples in time order, ``epochs`` passes.
    epochs : int, default 300
        Steps (or passes) per learning run (≥ 1).
    eta : 'auto' or (float, float, float), default 'auto'
        Learning rates (C, b, w), ≥ 0. 'auto': ``step_fraction / L_g`` per group, L_g the
        largest eigenvalue of the group's block of the mean Gauss–Newton matrix JᵀJ/N on
        the run's samples (recomputed each run). Given rates act on the mean gradient in
        'per-run' mode and per sample in 'per-sample' mode.
    step_fraction : float, default 0.5
        α of the 'auto' rates (> 0; < 2 for a stable step on one group).
    lam : float or (float, float, float), default 1e-6
        λ of eq. 15 per group (C, b, w), ≥ 0, on the run's sum ½ Σ e² (per-run mode) or on
        each sample's ½ e² (per-sample mode).
    features : {'reference', 'output'}, default 'reference'
        Features the network learns from: the reference's (the paper) or the measured
        output's (direct inverse learning, docs/design.md §5). The feedforward always uses
        the reference's.
    trigger_um : float, optional
        Start learning only after a run with e_rms above this (µm, ≥ 0): the paper's
        unknown-trajectory case. None learns from run 1 on.
    rtol : float, default 0.01
        Convergence: relative change of e_rms between consecutive learning runs (≥ 0).
    rise_tol : float, default 0.1
        Divergence guard: stop and restore the best network when e_rms exceeds the best run
        by this fraction (≥ 0).
    n_runs : int, default 10
        Runs in the session (run 1 included, ≥ 1).
    samples_per_run : int, default 2000
        Samples of a run used for learning, evenly spread (after ``skip_periods``, ≥ 1).
    skip_periods : int, default 1
        Leading periods of a periodic reference left out of the learning data (≥ 0).
    init : {'least-squares', 'zero', 'refit'}, default 'least-squares'
        Start when no ``network`` is given: k-means++ centres and neighbour-distance widths
        on the first learning run's scaled features with weights by bounded least squares
        (:func:`~piezo_opt.training.init.initial_theta`), or the same with w = 0
        (the paper's zero feedforward). With a ``network``, 'least-squares' and 'zero'
        keep it (the paper: the online law refines the offline network); 'refit' runs
        run 1 with it and then, at the first learning run, places the nodes and the
        scaling anew on the tracked trajectory as 'least-squares' does, fitted to that
        run's target: an offline network spread over many trajectories has few nodes on
        any one of them, and the law alone moves them slowly.
    network : RBFNetwork, optional
        Fitted offline network to start from (its scaling and bounds are kept unless
        ``init='refit'``).
    width_bounds : (float, float), optional
        [b_min, b_max] (scaled-feature units); default the network's, else (0.05, 2).
    output_bounds : (float, float), optional
        Bounds of U_n (V); default the network's, with ``base`` ±(hi − lo) of (0, 10),
        else (0, 10).
    compress : {'linear', 'asinh', 'cbrt'}, default 'linear'
        Feature compression of the learner's own scaling (no ``network`` given), fitted to
        the tracked trajectory's features. Compression exists so that one network can serve
        1–100 Hz at once (slow trajectories have tiny derivative features); here the
        scaling comes from the one trajectory being learned, whose features already fill
        [−1, 1], and compression only distorts them (measured: docs/design.md §8).
    filter_hz : float, default 1000
        Low-pass corner for output features (Hz, > 0).
    base : MemoryTail, optional
        A fixed feedforward the network adds to (target 'filtered', no start ``network``):
        every run plays ``base + U_n`` (saturated to the plant's input range) and the network
        learns the target minus ``base`` (docs/design.md §9). Run 1 plays ``base`` alone.
    rule : HarmonicRule, optional
        Target 'filtered' without ``loop_models`` or ``learning_filter``: the noise-aware
        rule's loop, σ, settings and ramp (docs/design.md §8); default ``HarmonicRule()``
        (the loop identified on the plant). With ``loop_models`` or ``learning_filter`` the
        fixed filter of :func:`~piezo_opt.learning.ilc.filter_for_trajectory` is the target.
    fresh_noise : bool, default True
        Draw each run's sensor noise from :func:`~piezo_opt.seeding.run_seed` of the session's
        seed and the run; False gives every run the session's seed (release 0.2's protocol).
    seed : int, default 0
        Seed of the initialisation (and of the identified loop models).

    Raises
    ------
    ValueError
        Naming the first invalid setting (``TypeError`` for a ``base`` that is not a
        :class:`~piezo_opt.models.memory.MemoryTail`).
    """

    n_hidden: int | tuple[int, ...] = 15
    target: str = "filtered"
    loop_models: tuple[Any, ...] | None = None
    learning_filter: LearningFilter | None = None
    mode: str = "per-run"
    epochs: int = 300
    eta: str | tuple[float, float, float] = "auto"
    step_fraction: float = 0.5
    lam: float | tuple[float, float, float] = 1e-6
    features: str = "reference"
    trigger_um: float | None = None
    rtol: float = 0.01
    rise_tol: float = 0.1
    n_runs: int = 10
    samples_per_run: int = 2000
    skip_periods: int = 1
    init: str = "least-squares"
    network: RBFNetwork | None = None
    width_bounds: tuple[float, float] | None = None
    output_bounds: tuple[float, float] | None = None
    compress: str = "linear"
    filter_hz: float = 1000.0
    base: MemoryTail | None = None
    rule: HarmonicRule | None = None
    fresh_noise: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        _check_structure(self)
        _check_numbers(self)
        put = object.__setattr__
        if isinstance(self.n_hidden, (Sequence, np.ndarray)):
            put(self, "n_hidden", tuple(int(j) for j in self.n_hidden))
        if self.loop_models is not None:
            put(self, "loop_models", tuple(self.loop_models))
        if not isinstance(self.eta, str):
            put(self, "eta", tuple(float(v) for v in self.eta))
        if isinstance(self.lam, (Sequence, np.ndarray)):
            put(self, "lam", tuple(float(v) for v in self.lam))
        for name in ("width_bounds", "output_bounds"):
            value = getattr(self, name)
            if value is not None:
                put(self, name, tuple(float(v) for v in value))

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """Return the settings' names, in the constructor's order."""
        return tuple(f.name for f in fields(cls))

    # -- what the settings resolve to ----------------------------------------------------------
    @property
    def candidates(self) -> tuple[int, ...]:
        """Candidate node counts of the learned network (the start network's unless re-fitted)."""
        return _candidates(self.n_hidden, self.network, self.init)

    @property
    def effective_width_bounds(self) -> tuple[float, float]:
        """[b_min, b_max] in use: given, else the start network's, else (0.05, 2)."""
        if self.width_bounds is not None:
            return tuple(self.width_bounds)
        if self.network is not None:
            return tuple(float(v) for v in self.network.width_bounds)
        return DEFAULT_WIDTH_BOUNDS

    @property
    def effective_output_bounds(self) -> tuple[float, float]:
        """Bounds of U_n in use (V): given, the start network's, ±(hi − lo) with ``base``."""
        return _output_bounds(self.output_bounds, self.network, self.base)

    @property
    def lambdas(self) -> np.ndarray:
        """λ per group (C, b, w) as a length-3 array."""
        return np.broadcast_to(np.asarray(self.lam, dtype=float), (3,))

    def summary(self) -> dict[str, Any]:
        """Return the settings as plain data (JSON), as a learning curve records them.

        Not a round trip (``get_params`` of the learner is): the start network appears as
        its node count and ``init='network'`` (``'refit'`` when it is re-fitted), the bounds
        as those in use, ``base`` as :meth:`MemoryTail.to_dict`; the loop models and a given
        learning filter are left out.
        """
        cands = self.candidates
        return {
            "n_hidden": cands[0] if len(cands) == 1 else list(cands),
            "target": self.target,
            "mode": self.mode,
            "epochs": int(self.epochs),
            "eta": self.eta if isinstance(self.eta, str) else [float(v) for v in self.eta],
            "step_fraction": float(self.step_fraction),
            "lam": self.lambdas.tolist(),
            "features": self.features,
            "trigger_um": self.trigger_um,
            "rtol": float(self.rtol),
            "rise_tol": float(self.rise_tol),
            "n_runs": int(self.n_runs),
            "samples_per_run": int(self.samples_per_run),
            "skip_periods": int(self.skip_periods),
            "init": self.init if self.network is None or self.init == "refit" else "network",
            "width_bounds": list(self.effective_width_bounds),
            "output_bounds": list(self.effective_output_bounds),
            "compress": self.compress,
            "filter_hz": float(self.filter_hz),
            "base": None if self.base is None else self.base.to_dict(),
            "seed": int(self.seed),
        }


def _candidates(n_hidden: Any, network: RBFNetwork | None, init: str) -> tuple[int, ...]:
    if network is not None and init != "refit":
        return (int(network.n_hidden),)
    if isinstance(n_hidden, (Sequence, np.ndarray)):
        return tuple(n_hidden)
    return (n_hidden,)


def _output_bounds(
    given: Sequence[float] | None, network: RBFNetwork | None, base: MemoryTail | None
) -> tuple[float, float]:
    if given is not None:
        return tuple(float(v) for v in given)
    if network is not None:
        return tuple(float(v) for v in network.output_bounds)
    if base is not None:
        lo, hi = DEFAULT_OUTPUT_BOUNDS
        return (lo - hi, hi - lo)
    return DEFAULT_OUTPUT_BOUNDS


def _check_structure(s: LearnerSettings) -> None:
    """Check the node counts, bounds and the choices that must fit together."""
    cands = s.candidates
    if not cands:
        raise ValueError("n_hidden must hold at least one candidate node count")
    for j in cands:
        check_hidden(j)
    if len(cands) > 1 and s.target != "filtered":
        raise ValueError(
            "several n_hidden candidates are chosen through the learning filter's loop "
            f"model: they need target='filtered', got target={s.target!r}"
        )
    check_bounds(s.effective_width_bounds, s.effective_output_bounds)
    if s.target not in TARGETS:
        raise ValueError(f"target must be one of {TARGETS}, got {s.target!r}")
    if s.target == "filtered" and s.features != "reference":
        raise ValueError(
            "target='filtered' learns the feedforward of the reference: it needs "
            f"features='reference', got {s.features!r} (or use target='paper')"
        )
    if s.mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {s.mode!r}")
    if s.init not in INITS:
        raise ValueError(f"init must be one of {INITS}, got {s.init!r}")
    if s.init == "refit" and s.network is None:
        raise ValueError("init='refit' re-fits a start network: pass network=")
    if s.base is not None:
        if not isinstance(s.base, MemoryTail):
            raise TypeError(f"base must be a MemoryTail, got {type(s.base).__name__}")
        if s.target != "filtered" or s.network is not None:
            raise ValueError(
                "base (a fixed feedforward under the network) needs target='filtered' "
                "and no start network"
            )
    if s.features not in FEATURES:
        raise ValueError(f"features must be 'reference' or 'output', got {s.features!r}")
    if s.rule is not None:
        if not isinstance(s.rule, HarmonicRule):
            raise TypeError(f"rule must be a HarmonicRule, got {type(s.rule).__name__}")
        if s.loop_models is not None or s.learning_filter is not None:
            raise ValueError(
                "rule (the noise-aware target) and loop_models / learning_filter (the fixed "
                "filter) are two targets: give one"
            )
    if not isinstance(s.fresh_noise, (bool, np.bool_)):
        raise ValueError(f"fresh_noise must be True or False, got {s.fresh_noise!r}")
    if s.compress not in COMPRESSIONS:
        raise ValueError(f"compress must be one of {COMPRESSIONS}, got {s.compress!r}")


def _is_int(value: Any, low: int) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= low


def _check_numbers(s: LearnerSettings) -> None:
    """Check the counts, rates and tolerances."""
    for name in ("epochs", "n_runs", "samples_per_run"):
        value = getattr(s, name)
        if not (isinstance(value, (int, np.integer)) and value >= 1):
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if not _is_int(s.skip_periods, 0):
        raise ValueError(f"skip_periods must be an integer >= 0, got {s.skip_periods!r}")
    if not _is_int(s.seed, 0):
        raise ValueError(f"seed must be an integer >= 0, got {s.seed!r}")
    if isinstance(s.eta, str):
        if s.eta != "auto":
            raise ValueError(f"eta must be 'auto' or three rates, got {s.eta!r}")
    else:
        eta = np.asarray(s.eta, dtype=float)
        if eta.shape != (3,) or np.any(eta < 0) or not np.all(np.isfinite(eta)):
            raise ValueError(f"eta must be three finite rates >= 0, got {s.eta!r}")
    lam = np.broadcast_to(np.asarray(s.lam, dtype=float), (3,))
    if np.any(lam < 0) or not np.all(np.isfinite(lam)):
        raise ValueError(f"lam must be >= 0 and finite, got {s.lam!r}")
    if not (math.isfinite(s.step_fraction) and s.step_fraction > 0):
        raise ValueError(f"step_fraction must be > 0, got {s.step_fraction!r}")
    if s.trigger_um is not None and not s.trigger_um >= 0:
        raise ValueError(f"trigger_um must be >= 0 µm or None, got {s.trigger_um!r}")
    for name in ("rtol", "rise_tol"):
        if not getattr(s, name) >= 0:
            raise ValueError(f"{name} must be >= 0, got {getattr(s, name)!r}")
    if not (math.isfinite(s.filter_hz) and s.filter_hz > 0):
        raise ValueError(f"filter_hz must be a finite frequency > 0 Hz, got {s.filter_hz!r}")
