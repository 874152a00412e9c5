"""Memory features: an RBF network with a linear tail over play operators of the reference.

The paper's network sees the features (r, v, a, jerk) of one sample. They do not say which
hysteresis loop the stage is on: a half-amplitude sine needs another voltage at the same
features, and a network trained on the Table III sines cannot carry its feedforward to
such a reference (docs/design.md §9). :class:`MemoryRBFNetwork` adds what the inverse
model-based feedforward has, memory, without a model of the plant:

* a **linear memory tail** ``u_tail = c₀ + c_r r + c_v v + c_a a + c_j jerk + Σ_k c_k p_k``,
  linear in the features and in play operators ``p_k`` of the reference with thresholds
  ``h_k`` (µm), ``p_k ← max(r − h_k, min(r + h_k, p_k))``, started at the first reference
  sample; its coefficients are the least-squares fit to the training feedforward
  (:class:`MemoryTail`);
* the paper's Gaussian network on (r, v, a, jerk), fitted by the bounded NLP to what the
  tail leaves (:class:`~piezo_opt.models.network.RBFNetwork`).

The thresholds are fractions (:data:`MEMORY_FRACTIONS`) of the training references' span:
a basis, like the Gaussians, with no plant parameter in it.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from piezo_opt.io import load_json, write_json
from piezo_opt.models.network import NotFittedError, RBFNetwork
from piezo_opt.paper import U_RANGE_V
from piezo_opt.plant.hysteresis import play_update
from piezo_opt.rbf.core import check_features
from piezo_opt.training.dataset import period_phases
from piezo_opt.validation import finite_array, positive_int

__all__ = [
    "MEMORY_FRACTIONS",
    "MemoryRBFNetwork",
    "MemoryTail",
    "memory_thresholds",
    "play_features",
    "residual_samples",
    "tail_step_function",
]


#: Play thresholds of the memory tail as fractions of the training references' span
#: (10–90 µm: 1, 2, 4, 8, 12, 16, 24, 32 µm).
MEMORY_FRACTIONS = (0.0125, 0.025, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4)

#: Names of the tail's regressors before the play terms (ρ: the reference scaled to [−1, 1]
#: over the training span).
_LINEAR_TERMS = ("1", "r_um", "v_um_per_s", "a_um_per_s2", "jerk_um_per_s3", "rho2", "rho3")

#: Relative ridge of the tail's least squares (on columns scaled to unit peak).
_TAIL_RIDGE = 1e-10

_MODEL_KIND = "memory_rbf_network"


def play_features(r_um: Any, thresholds_um: Any, z0_um: Any = None) -> np.ndarray:
    """Run play operators over a reference.

    Parameters
    ----------
    r_um : array_like, shape (N,)
        Reference position (µm), in time order.
    thresholds_um : array_like, shape (m,)
        Thresholds h_k ≥ 0 (µm); h = 0 returns the reference itself.
    z0_um : array_like, shape (m,), optional
        Operator states before the first sample (µm); default the first reference sample
        (every operator relaxed there).

    Returns
    -------
    numpy.ndarray, shape (N, m)
        ``p_k[n] = max(r[n] − h_k, min(r[n] + h_k, p_k[n−1]))`` (µm).

    Raises
    ------
    ValueError
        For a non-finite or empty reference, negative thresholds or a wrong state shape.
    """
    r = finite_array("reference r", r_um, ndim=1)
    h = finite_array("play thresholds", thresholds_um, ndim=1)
    if r.size == 0:
        raise ValueError("reference r has no samples")
    if np.any(h < 0):
        raise ValueError(f"play thresholds must be >= 0 µm, got {h.tolist()}")
    if z0_um is None:
        z = np.full(h.size, r[0])
    else:
        z = finite_array("play states z0", z0_um, ndim=1).copy()
        if z.shape != h.shape:
            raise ValueError(f"z0 must hold one state per threshold ({h.size}), got {z.size}")
    out = np.empty((r.size, h.size))
    lo, hi = r[:, None] - h[None, :], r[:, None] + h[None, :]
    for n in range(r.size):
        z = np.maximum(lo[n], np.minimum(hi[n], z))
        out[n] = z
    return out


def _regressors(
    X: np.ndarray, plays: np.ndarray, center_um: float, half_um: float, v_scale: float
) -> np.ndarray:
    """Regressors of the tail from features X (N×4) and play outputs (N×m), see MemoryTail."""
    r, v = X[:, 0], X[:, 1]
    rho = (r - center_um) / half_um
    gap = plays - r[:, None]
    return np.column_stack(
        (
            np.ones(r.size),
            X,
            rho**2,
            rho**3,
            plays,
            rho[:, None] * gap,
            (np.abs(v) / v_scale)[:, None] * gap,
        )
    )


def last_rows(trajectory: Any, table: Any, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Return the indices of the last ``len(table)`` samples of a trajectory, and the table."""
    u = finite_array(what, table, ndim=1)
    n = trajectory.n_samples
    if u.size == 0 or u.size > n:
        raise ValueError(
            f"{what} holds {u.size} samples; it must cover the last samples of its "
            f"trajectory ({n} samples)"
        )
    return np.arange(n - u.size, n), u


@dataclass(frozen=True)
class MemoryTail:
    """Linear feedforward over the features and play operators of the reference (V).

    ``u_tail = Σ_i coef_i · φ_i`` with the regressors

    * 1, r, v, a, jerk (µm, µm/s, µm/s², µm/s³): the linear dynamics;
    * ρ², ρ³ with ρ = (r − r_c)/r_h the reference scaled to [−1, 1] over the training span:
      the static asymmetry (the inverse of the dead-zone part of an MPI loop);
    * the play operators p_k of threshold h_k (µm, :func:`play_features`, run over the
      reference from its first sample): the hysteresis memory (an inverse PI operator);
    * ρ·(p_k − r) (µm): a loop whose width depends on where in the stroke it lies;
    * (|v|/v_s)·(p_k − r) (µm): a loop that widens with the rate, v_s the training's peak
      speed.

    Every regressor is a fixed function of the reference: the tail is linear in its
    coefficients and holds no model of the plant.

    Attributes
    ----------
    thresholds_um : tuple of float
        Play thresholds h_k (µm).
    center_um, half_range_um : float
        r_c and r_h (µm), the centre and half span of the training references.
    speed_um_per_s : float
        v_s (µm/s), > 0.
    coef : tuple of float
        Coefficients, V per unit of each regressor (7 + 3m values, in the order of
        :attr:`regressor_names`).
    """

    thresholds_um: tuple[float, ...]
    center_um: float
    half_range_um: float
    speed_um_per_s: float
    coef: tuple[float, ...]

    def __post_init__(self) -> None:
        h = finite_array("play thresholds", self.thresholds_um, ndim=1)
        c = finite_array("tail coefficients", self.coef, ndim=1)
        if np.any(h < 0):
            raise ValueError(f"play thresholds must be >= 0 µm, got {h.tolist()}")
        n_coef = len(_LINEAR_TERMS) + 3 * h.size
        if c.size != n_coef:
            raise ValueError(
                f"a tail with {h.size} play operators has {n_coef} coefficients, got {c.size}"
            )
        scales = finite_array(
            "tail scaling", [self.center_um, self.half_range_um, self.speed_um_per_s], ndim=1
        )
        if scales[1] <= 0 or scales[2] <= 0:
            raise ValueError(
                "the tail's half range (µm) and speed (µm/s) must be > 0, got "
                f"{scales[1]:g} and {scales[2]:g}"
            )
        object.__setattr__(self, "thresholds_um", tuple(float(v) for v in h))
        object.__setattr__(self, "coef", tuple(float(v) for v in c))
        for name, value in zip(
            ("center_um", "half_range_um", "speed_um_per_s"), scales, strict=True
        ):
            object.__setattr__(self, name, float(value))

    @property
    def regressor_names(self) -> tuple[str, ...]:
        """Names of the regressors, in the order of ``coef``."""
        hs = [f"{h:g}um" for h in self.thresholds_um]
        return (
            _LINEAR_TERMS
            + tuple(f"p_{h}" for h in hs)
            + tuple(f"rho*(p_{h}-r)" for h in hs)
            + tuple(f"|v|/vs*(p_{h}-r)" for h in hs)
        )

    @property
    def scaling(self) -> tuple[float, float, float]:
        """Tail scaling ``(center_um, half_range_um, speed_um_per_s)`` (µm, µm, µm/s).

        The ``scaling`` input of :func:`tail_step_function`.
        """
        return (self.center_um, self.half_range_um, self.speed_um_per_s)

    def regressors(self, trajectory: Any) -> np.ndarray:
        """Regressors of every sample of a trajectory, shape (N, len(coef))."""
        return self._feature_regressors(np.asarray(trajectory.features(), dtype=float))

    def _feature_regressors(self, X: np.ndarray) -> np.ndarray:
        """Regressors of features X (N×4) in sample order, the plays relaxed at row 0."""
        plays = play_features(X[:, 0], self.thresholds_um)
        return _regressors(X, plays, self.center_um, self.half_range_um, self.speed_um_per_s)

    @classmethod
    def fit(
        cls,
        trajectories: Sequence[Any],
        tables: Sequence[Any],
        thresholds_um: Sequence[float],
    ) -> MemoryTail:
        """Least-squares tail through the feedforward tables of training references.

        Every trajectory weighs the same whatever its length (its rows are weighted by
        ``1/√n``); the columns are scaled to unit peak and a tiny ridge (1e-10 of the mean
        squared column norm) keeps the solve defined when a regressor is constant on the
        data. ρ's centre and half span and v_s come from the trajectories.

        Parameters
        ----------
        trajectories : sequence of Trajectory
            The training references (µm; the play operators run over each from its start).
        tables : sequence of array_like
            Per trajectory the target feedforward of its last ``len(table)`` samples (V),
            e.g. ``RefinedData.feedforward_v`` (one converged period each).
        thresholds_um : sequence of float
            Play thresholds h_k ≥ 0 (µm).

        Returns
        -------
        MemoryTail
            The fitted tail.

        Raises
        ------
        ValueError
            For no trajectories, a table count or length that does not match, non-finite
            values, negative thresholds, or references that do not move.
        """
        trajs, tabs = list(trajectories), list(tables)
        if not trajs:
            raise ValueError("the memory tail needs at least one training trajectory")
        if len(tabs) != len(trajs):
            raise ValueError(f"give one table per trajectory ({len(trajs)}), got {len(tabs)}")
        h = finite_array("play thresholds", thresholds_um, ndim=1)
        lo = min(float(np.min(t.r)) for t in trajs)
        hi = max(float(np.max(t.r)) for t in trajs)
        v_s = max(float(np.max(np.abs(t.v))) for t in trajs)
        if not (hi > lo and v_s > 0):
            raise ValueError("the training references do not move: no tail can be fitted")
        shape = cls(tuple(h), 0.5 * (lo + hi), 0.5 * (hi - lo), v_s, (0.0,) * (7 + 3 * h.size))
        rows, targets = [], []
        for i, (traj, table) in enumerate(zip(trajs, tabs, strict=True)):
            idx, u = last_rows(traj, table, f"table {i}")
            w = 1.0 / np.sqrt(u.size)
            rows.append(shape.regressors(traj)[idx] * w)
            targets.append(u * w)
        A, b = np.vstack(rows), np.concatenate(targets)
        scale = np.max(np.abs(A), axis=0)
        scale = np.where(scale > 0, scale, 1.0)
        As = A / scale
        lam = _TAIL_RIDGE * float(np.sum(As * As)) / As.shape[1]
        coef = np.linalg.solve(As.T @ As + lam * np.eye(As.shape[1]), As.T @ b) / scale
        return replace(shape, coef=tuple(coef))

    def predict(self, trajectory: Any) -> np.ndarray:
        """Tail output on every sample of a trajectory (V), not saturated."""
        return self.regressors(trajectory) @ np.asarray(self.coef)

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON)."""
        return {
            "thresholds_um": list(self.thresholds_um),
            "center_um": self.center_um,
            "half_range_um": self.half_range_um,
            "speed_um_per_s": self.speed_um_per_s,
            "regressors": list(self.regressor_names),
            "coef": list(self.coef),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MemoryTail:
        """Rebuild from :meth:`to_dict` output."""
        return cls(
            tuple(data["thresholds_um"]),
            float(data["center_um"]),
            float(data["half_range_um"]),
            float(data["speed_um_per_s"]),
            tuple(data["coef"]),
        )


def tail_step_function(n_play: int, *, name: str = "memory_tail_step") -> ca.Function:
    """One sample of the tail as a symbolic function, its parameters as inputs.

    The per-sample form of :meth:`MemoryTail.predict`: the play operators advance by one
    sample (:func:`~piezo_opt.plant.hysteresis.play_update`), the regressors of
    :class:`MemoryTail` are formed from the features and the new operator outputs, and
    their sum weighted by ``coef`` is the output. Run over a reference with
    ``z`` started at its first sample (every entry ``r[0]``) and ``z_next`` fed back, it
    gives :meth:`MemoryTail.predict` of that reference, sample by sample.

    Parameters
    ----------
    n_play : int
        Play operators m (≥ 1).
    name : str, default 'memory_tail_step'
        Function name.

    Returns
    -------
    casadi.Function
        ``memory_tail_step(X[4], z[m], coef[7+3m], scaling[3], thresholds[m]) ->
        (u_tail, z_next[m])``: raw features X = [r (µm), v (µm/s), a (µm/s²),
        jerk (µm/s³)], operator states z (µm) before the sample, ``coef`` in the order of
        :attr:`MemoryTail.regressor_names`, ``scaling`` = :attr:`MemoryTail.scaling`,
        thresholds h_k (µm); ``u_tail`` the tail output (V, not saturated), ``z_next``
        the operator outputs of this sample (µm), the states of the next.

    Raises
    ------
    ValueError
        If ``n_play`` is not a positive integer.
    """
    m = positive_int("n_play", n_play)
    X = ca.SX.sym("X", 4)
    z = ca.SX.sym("z", m)
    coef = ca.SX.sym("coef", len(_LINEAR_TERMS) + 3 * m)
    scaling = ca.SX.sym("scaling", 3)
    h = ca.SX.sym("thresholds", m)
    r, v = X[0], X[1]
    p = play_update(z, r, h)
    rho = (r - scaling[0]) / scaling[1]
    rho2 = rho * rho
    gap = p - r
    phi = ca.vertcat(1.0, X, rho2, rho2 * rho, p, rho * gap, (ca.fabs(v) / scaling[2]) * gap)
    return ca.Function(
        name,
        [X, z, coef, scaling, h],
        [ca.dot(coef, phi), p],
        ["X", "z", "coef", "scaling", "thresholds"],
        ["u_tail", "z_next"],
    )


def memory_thresholds(
    trajectories: Sequence[Any], fractions: Sequence[float] = MEMORY_FRACTIONS
) -> tuple[float, ...]:
    """Play thresholds (µm): ``fractions`` of the span of the training references."""
    lo = min(float(np.min(t.r)) for t in trajectories)
    hi = max(float(np.max(t.r)) for t in trajectories)
    f = finite_array("memory fractions", fractions, ndim=1)
    if f.size == 0 or np.any(f < 0):
        raise ValueError(f"memory fractions must be >= 0 and not empty, got {f.tolist()}")
    return tuple(float(v) * (hi - lo) for v in f)


def residual_samples(
    tail: MemoryTail,
    trajectories: Sequence[Any],
    tables: Sequence[Any],
    samples_per_trajectory: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Features and what the tail leaves of the targets, on an even spread of each period.

    Parameters
    ----------
    tail : MemoryTail
        The tail whose residual is returned.
    trajectories, tables : sequence
        As :meth:`MemoryTail.fit`.
    samples_per_trajectory : int
        Samples per trajectory (every phase of the table weighted the same:
        :func:`~piezo_opt.training.dataset.period_phases` of the table's samples).

    Returns
    -------
    X : numpy.ndarray, shape (N, 4)
        Features r (µm), v (µm/s), a (µm/s²), jerk (µm/s³).
    R : numpy.ndarray, shape (N,)
        Target minus tail (V).
    groups : numpy.ndarray of int, shape (N,)
        The trajectory of each sample.
    """
    k = positive_int("samples_per_trajectory", samples_per_trajectory)
    Xs, Rs, gs = [], [], []
    for i, (traj, table) in enumerate(zip(trajectories, tables, strict=True)):
        idx, u = last_rows(traj, table, f"table {i}")
        keep = period_phases(u.size, k)
        resid = u - tail.predict(traj)[idx]
        Xs.append(np.asarray(traj.features(), dtype=float)[idx[keep]])
        Rs.append(resid[keep])
        gs.append(np.full(keep.size, i))
    return np.vstack(Xs), np.concatenate(Rs), np.concatenate(gs)


class MemoryRBFNetwork:
    """Feedforward of a linear memory tail plus the paper's Gaussian network (V).

    ``u_ff = clip(u_tail(trajectory) + U_n(r, v, a, jerk), output_bounds)``: the tail
    (:class:`MemoryTail`) carries the hysteresis memory and the linear dynamics, the
    network (:class:`~piezo_opt.models.network.RBFNetwork`, fitted by the bounded NLP) what
    they leave. ``fit`` sets ``tail_``, ``network_`` and ``fit_report_``.

    Parameters
    ----------
    n_hidden : int, default 0
        Hidden nodes of the residual network; 0 is the tail alone (no residual network).
    compress : {'asinh', 'cbrt', 'linear'}, default 'asinh'
        Feature compression of the residual network.
    memory_fractions : sequence of float, default :data:`MEMORY_FRACTIONS`
        Play thresholds as fractions of the training references' span.
    output_bounds : tuple of float, default (0, 10)
        Bounds of the feedforward (V); the residual network's output is bounded by
        ±(hi − lo) on the training samples.
    samples_per_trajectory : int, default 2000
        Residual samples per training trajectory.
    max_iter : int, default 150
        IPOPT iterations of the residual fit.
    seed : int, default 0
        Seed of the residual network's initialisation.
    """

    def __init__(
        self,
        n_hidden: int = 0,
        *,
        compress: str = "asinh",
        memory_fractions: Sequence[float] = MEMORY_FRACTIONS,
        output_bounds: tuple[float, float] = U_RANGE_V,
        samples_per_trajectory: int = 2000,
        max_iter: int = 150,
        seed: int = 0,
    ) -> None:
        self.n_hidden = n_hidden
        self.compress = compress
        self.memory_fractions = tuple(memory_fractions)
        self.output_bounds = tuple(output_bounds)
        self.samples_per_trajectory = samples_per_trajectory
        self.max_iter = max_iter
        self.seed = seed

    def get_params(self) -> dict[str, Any]:
        """Hyper-parameters as plain data; ``MemoryRBFNetwork(**get_params())`` is a copy."""
        return {
            "n_hidden": int(self.n_hidden),
            "compress": self.compress,
            "memory_fractions": tuple(float(v) for v in self.memory_fractions),
            "output_bounds": tuple(float(v) for v in self.output_bounds),
            "samples_per_trajectory": int(self.samples_per_trajectory),
            "max_iter": int(self.max_iter),
            "seed": int(self.seed),
        }

    def _residual_network(self) -> RBFNetwork | None:
        lo, hi = (float(v) for v in self.output_bounds)
        if not lo < hi:
            raise ValueError(f"output_bounds must satisfy lo < hi (V), got {self.output_bounds}")
        if not (isinstance(self.n_hidden, (int, np.integer)) and self.n_hidden >= 0):
            raise ValueError(f"n_hidden must be an integer >= 0, got {self.n_hidden!r}")
        if self.n_hidden == 0:
            return None
        return RBFNetwork(
            self.n_hidden,
            compress=self.compress,
            output_bounds=(lo - hi, hi - lo),
            max_iter=self.max_iter,
            seed=self.seed,
        )

    def fit(
        self,
        trajectories: Sequence[Any],
        tables: Sequence[Any],
        *,
        progress: Any = None,
    ) -> MemoryRBFNetwork:
        """Fit the tail, then the residual network, to training feedforward tables.

        Parameters
        ----------
        trajectories : sequence of Trajectory
            The training references (µm).
        tables : sequence of array_like
            Per trajectory the target feedforward of its last ``len(table)`` samples (V),
            e.g. ``RefinedData.feedforward_v``.
        progress : callable, optional
            ``progress(iteration, objective)`` of the residual fit (V²).

        Returns
        -------
        MemoryRBFNetwork
            ``self``.

        Raises
        ------
        ValueError
            As :meth:`MemoryTail.fit`, or for bad hyper-parameters.
        piezo_opt.training.solve.FitError
            The residual fit found no usable model (nothing is set).
        """
        trajs, tabs = list(trajectories), list(tables)
        net = self._residual_network()
        tail = MemoryTail.fit(trajs, tabs, memory_thresholds(trajs, self.memory_fractions))
        if net is not None:
            X, R, _ = residual_samples(tail, trajs, tabs, self.samples_per_trajectory)
            net.fit(X, R, progress=progress)
        self.tail_, self.network_ = tail, net
        self.fit_report_ = None if net is None else net.fit_report_
        return self

    @classmethod
    def from_parts(
        cls,
        tail: MemoryTail,
        network: RBFNetwork | None,
        *,
        output_bounds: tuple[float, float] = U_RANGE_V,
    ) -> MemoryRBFNetwork:
        """Build a fitted model from a tail and a fitted residual network (or None).

        E.g. a tail fitted offline and a residual network learned online on a trajectory
        (:class:`~piezo_opt.learning.learner.RunToRunLearner` with ``base``).
        """
        if not isinstance(tail, MemoryTail):
            raise TypeError(f"tail must be a MemoryTail, got {type(tail).__name__}")
        if network is not None and not isinstance(network, RBFNetwork):
            raise TypeError(f"network must be an RBFNetwork or None, got {type(network).__name__}")
        span = 2.0 * tail.half_range_um
        model = cls(
            0 if network is None else int(network.n_hidden),
            compress="asinh" if network is None else network.compress,
            memory_fractions=tuple(h / span for h in tail.thresholds_um),
            output_bounds=output_bounds,
        )
        model._residual_network()  # validates the bounds
        model.tail_, model.network_ = tail, network
        model.fit_report_ = None if network is None else getattr(network, "fit_report_", None)
        return model

    def _check_fitted(self) -> None:
        if not hasattr(self, "tail_"):
            raise NotFittedError(
                "this MemoryRBFNetwork is not fitted yet: call fit(trajectories, tables) or "
                "MemoryRBFNetwork.load(path)"
            )

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Tail plus network (V), not saturated, for raw features ``X`` in sample order.

        The same convention as :meth:`RBFNetwork.predict
        <piezo_opt.models.network.RBFNetwork.predict>`. The tail's play operators run over
        ``X[:, 0]`` from the first row on, every operator relaxed there (its state the first
        r), so ``X`` must be the reference's features in time order, e.g.
        ``trajectory.features()``; :meth:`feedforward` takes the trajectory itself.

        Parameters
        ----------
        X : numpy.ndarray, shape (N, 4)
            Features r (µm), v (µm/s), a (µm/s²), jerk (µm/s³), one row per sample in time
            order. A Trajectory is still accepted (its features are used) with a
            ``DeprecationWarning``.

        Returns
        -------
        numpy.ndarray, shape (N,)
            ``u_tail + U_n`` (V).
        """
        self._check_fitted()
        if callable(getattr(X, "features", None)):
            warnings.warn(
                "MemoryRBFNetwork.predict(trajectory) is deprecated: pass the features "
                "predict(trajectory.features()), or use feedforward(trajectory) for the "
                "saturated control",
                DeprecationWarning,
                stacklevel=2,
            )
            X = X.features()
        X = check_features(X)
        u = self.tail_._feature_regressors(X) @ np.asarray(self.tail_.coef)
        if self.network_ is not None:
            u = u + self.network_.predict(X)
        return u

    def feedforward(self, trajectory: Any) -> np.ndarray:
        """Feedforward control for a trajectory, saturated to ``output_bounds`` (V)."""
        lo, hi = self.output_bounds
        return np.clip(self.predict(trajectory.features()), lo, hi)

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form of the fitted model (JSON-ready)."""
        self._check_fitted()
        params = {k: list(v) if isinstance(v, tuple) else v for k, v in self.get_params().items()}
        return {
            "hyper_parameters": params,
            "tail": self.tail_.to_dict(),
            "network": None if self.network_ is None else self.network_.to_dict(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MemoryRBFNetwork:
        """Rebuild a fitted model from :meth:`to_dict` output, validating every field."""
        try:
            params = {
                k: tuple(v) if isinstance(v, list) else v
                for k, v in dict(data["hyper_parameters"]).items()
            }
            model = cls(**params)
            model._residual_network()  # validates the hyper-parameters
            tail = MemoryTail.from_dict(data["tail"])
            net = None if data["network"] is None else RBFNetwork.from_dict(data["network"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"not a valid memory RBF network model: {exc!r}") from None
        n_net = 0 if net is None else net.n_hidden
        if n_net != model.n_hidden:
            raise ValueError(
                f"memory RBF network model: n_hidden {model.n_hidden} but the residual network "
                f"has {n_net} nodes"
            )
        model.tail_, model.network_ = tail, net
        model.fit_report_ = None if net is None else getattr(net, "fit_report_", None)
        return model

    def save(self, path: str | os.PathLike) -> Path:
        """Save as JSON with a schema version (atomic write; no pickle)."""
        return write_json(path, self.to_dict(), kind=_MODEL_KIND)

    @classmethod
    def load(cls, path: str | os.PathLike) -> MemoryRBFNetwork:
        """Load a model saved by :meth:`save`; a wrong file gives a clear ``ValueError``."""
        return load_json(
            path,
            _MODEL_KIND,
            cls.from_dict,
            what="a memory RBF network model",
            writer="`MemoryRBFNetwork.save`",
        )
