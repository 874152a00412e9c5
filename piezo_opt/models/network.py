"""The RBF network estimator: hyper-parameters, fit, predict, save and load.

scikit-learn conventions; saved as plain JSON with a schema version (no pickle).
"""

from __future__ import annotations

import inspect
import os
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from piezo_opt.io import load_json, write_json
from piezo_opt.paper import U_RANGE_V
from piezo_opt.rbf.core import (
    FEATURE_NAMES,
    N_FEATURES,
    check_features,
    check_targets,
    pack_theta,
    rbf_forward,
    unpack_theta,
)
from piezo_opt.rbf.scaler import FeatureScaler
from piezo_opt.training.problem import FitSettings
from piezo_opt.training.solve import FitInterrupted, FitReport, fit_nlp

__all__ = [
    "NotFittedError",
    "RBFNetwork",
]


_MODEL_KIND = "rbf_network"


class NotFittedError(RuntimeError):
    """Raised when a network is used before ``fit`` (or ``load``)."""


class RBFNetwork:
    """Gaussian RBF network mapping trajectory features to feedforward voltage (V).

    scikit-learn conventions: hyper-parameters only here; ``fit`` sets the fitted
    attributes ``centers_`` (J×4, scaled features), ``widths_`` (J), ``weights_`` (J, V),
    ``scaler_`` and ``fit_report_``, and returns ``self``.

    Parameters
    ----------
    n_hidden : int, default 15
        Number of hidden nodes J.
    width_bounds : tuple of float, default (0.05, 2.0)
        Bounds on every width b_j (scaled-feature units). The paper's lower bound 0 is a
        singularity of eq. 3, so a small ``b_min > 0`` is used.
    output_bounds : tuple of float, default (0.0, 10.0)
        Bounds on the output U_n on the training samples (V).
    regularization : float or tuple of float, default 1e-6
        λ of eq. 15, one value or one per group (C, b, w).
    compress : {'asinh', 'cbrt', 'linear'}, default 'asinh'
        Feature compression (see :class:`FeatureScaler`); 'linear' is the paper's scaling.
    method : {'full', 'varpro', 'lm'}, default 'full'
        How the NLP is solved. 'full': IPOPT over all of θ with the output constraints and
        ``hessian``. 'varpro' (variable projection, opt-in: it extrapolates worse,
        docs/design.md §7): the output is linear in the weights, so for given centres and
        widths they are solved exactly (ridge least squares) and IPOPT optimises only the
        centres and widths, with the Hessian of that reduced problem (Gauss–Newton where the
        exact one is indefinite). 'lm' (opt-in): the same reduced problem solved by
        Levenberg–Marquardt with its exact Jacobian, the fastest to a low SSE
        (docs/design.md §7). With 'varpro' and 'lm', if the result violates
        ``output_bounds`` on some training sample, the full-space NLP with the output
        constraints follows from it.
    continuation_samples : int, default 3000
        With 'varpro' or 'lm' and more than twice this many samples, the centres and widths
        are first fitted on a seeded random subset of this many samples (with 'lm' at least
        100 per hidden node; a cheap start), then on all of them; 0 turns this off.
    hessian : {'least-squares', 'gauss-newton', 'exact', 'limited-memory'}
        Hessian given to IPOPT in the full-space NLP. Default 'least-squares': the exact
        Lagrangian Hessian assembled from the problem's structure (JᵀJ of the residual
        Jacobian plus the block-diagonal per-node output Hessians); 'gauss-newton'
        keeps only JᵀJ (damped); 'exact' lets CasADi differentiate the whole objective
        (much slower per iteration on large data sets, docs/design.md §7); 'limited-memory'
        is IPOPT's L-BFGS.
    max_iter : int, default 500
        Iteration limit of each solve (IPOPT, or Levenberg–Marquardt counting rejected
        steps; the continuation's subset, the full set, each refinement round).
    tol : float, default 1e-8
        IPOPT convergence tolerance.
    constraint_samples : int, default 200
        Largest number of samples carrying an explicit output-bound constraint; larger data
        sets use a subset (extremes plus an even spread), then every sample is checked and
        violators are added. Each constrained sample adds a dense row to IPOPT's KKT system,
        so the cost per iteration grows with this number (measured: docs/design.md §7).
    n_starts : int, default 1
        Number of initialisations tried (different k-means++ seeds); the lowest SSE wins.
    seed : int, default 0
        Seed of the initialisation.
    """

    def __init__(
        self,
        n_hidden: int = 15,
        *,
        width_bounds: tuple[float, float] = (0.05, 2.0),
        output_bounds: tuple[float, float] = U_RANGE_V,
        regularization: float | tuple[float, float, float] = 1e-6,
        compress: str = "asinh",
        method: str = "full",
        continuation_samples: int = 3000,
        hessian: str = "least-squares",
        max_iter: int = 500,
        tol: float = 1e-8,
        constraint_samples: int = 200,
        n_starts: int = 1,
        seed: int = 0,
    ) -> None:
        self.n_hidden = n_hidden
        self.width_bounds = width_bounds
        self.output_bounds = output_bounds
        self.regularization = regularization
        self.compress = compress
        self.method = method
        self.continuation_samples = continuation_samples
        self.hessian = hessian
        self.max_iter = max_iter
        self.tol = tol
        self.constraint_samples = constraint_samples
        self.n_starts = n_starts
        self.seed = seed

    # -- hyper-parameters ---------------------------------------------------------------
    @classmethod
    def _param_names(cls) -> list[str]:
        return [n for n in inspect.signature(cls.__init__).parameters if n != "self"]

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """Hyper-parameters as plain data; ``RBFNetwork(**net.get_params())`` is a copy.

        Bounds are tuples of float and ``regularization`` the three λ per group (C, b, w).
        ``deep`` is accepted for scikit-learn compatibility (there are no sub-estimators).
        """
        return {
            "n_hidden": int(self.n_hidden),
            "width_bounds": tuple(float(v) for v in self.width_bounds),
            "output_bounds": tuple(float(v) for v in self.output_bounds),
            "regularization": tuple(self.lambdas.tolist()),
            "compress": self.compress,
            "method": self.method,
            "continuation_samples": int(self.continuation_samples),
            "hessian": self.hessian,
            "max_iter": int(self.max_iter),
            "tol": float(self.tol),
            "constraint_samples": int(self.constraint_samples),
            "n_starts": int(self.n_starts),
            "seed": int(self.seed),
        }

    def set_params(self, **params: Any) -> RBFNetwork:
        """Set hyper-parameters by name (scikit-learn); an unknown name raises ``ValueError``.

        Returns
        -------
        RBFNetwork
            ``self``.
        """
        names = self._param_names()
        unknown = sorted(set(params) - set(names))
        if unknown:
            raise ValueError(f"unknown RBFNetwork hyper-parameter(s) {unknown}; valid: {names}")
        for name, value in params.items():
            setattr(self, name, value)
        return self

    def fit_settings(self) -> FitSettings:
        """Return the settings of the offline fit (validated) from the hyper-parameters."""
        return FitSettings(
            n_hidden=self.n_hidden,
            width_bounds=tuple(self.width_bounds),
            output_bounds=tuple(self.output_bounds),
            lambdas=tuple(self.lambdas),
            hessian=self.hessian,
            method=self.method,
            continuation_samples=self.continuation_samples,
            max_iter=self.max_iter,
            tol=self.tol,
            constraint_samples=self.constraint_samples,
            n_starts=self.n_starts,
            seed=self.seed,
        )

    def check_params(self) -> None:
        """Raise ``ValueError`` naming the first invalid hyper-parameter."""
        self.fit_settings()
        FeatureScaler((0.0,) * N_FEATURES, (1.0,) * N_FEATURES, self.compress)

    @property
    def lambdas(self) -> np.ndarray:
        """Regularisation λ per group (C, b, w) as a length-3 array."""
        return np.broadcast_to(np.asarray(self.regularization, dtype=float), (3,)).copy()

    # -- fitting --------------------------------------------------------------------------
    def fit(
        self,
        X: np.ndarray,
        U: np.ndarray,
        *,
        init: RBFNetwork | None = None,
        progress: Any = None,
        log: Any = None,
    ) -> RBFNetwork:
        """Fit the network to features ``X`` (N×4, raw units) and targets ``U`` (N, V).

        Solves the bounded NLP of :func:`piezo_opt.training.solve.fit_nlp` with IPOPT. The
        fitted output satisfies ``output_bounds`` on every training sample (to 1e-6 V): if
        the refinement rounds leave violations, or IPOPT fails after an iterate, the weights
        are re-solved as a QP with the bounds on every sample (``fit_report_``'s
        ``feasibility_step`` is then ``'weights-qp'``). If no weights can satisfy the bounds,
        or IPOPT fails before any iterate, the network keeps its previous parameters and a
        :class:`~piezo_opt.training.solve.FitError` carrying the report is raised. On
        Ctrl-C (or a KeyboardInterrupt raised by ``progress``) the network takes the best
        iterate so far, made feasible the same way, and
        :class:`~piezo_opt.training.solve.FitInterrupted` is raised with ``network`` set to
        ``self`` (``fit_report_.status == 'interrupted'``).

        Parameters
        ----------
        X : numpy.ndarray, shape (N, 4)
            Features r (µm), v (µm/s), a (µm/s²), jerk (µm/s³).
        U : numpy.ndarray, shape (N,)
            Target control (V), e.g. u_ff + u_fb of closed-loop runs.
        init : RBFNetwork, optional
            A fitted network with the same ``n_hidden`` to start from (warm start): its
            parameters replace the k-means++ initialisation and its feature scaling is kept,
            e.g. to refine a model on newly recorded data. Widths outside ``width_bounds``
            are clipped into them.
        progress : callable, optional
            ``progress(iteration, objective)`` called every IPOPT iteration (objective in
            V²).
        log : callable, optional
            ``log(message)`` called with one line per refinement round, feasibility step
            and interrupt.

        Returns
        -------
        RBFNetwork
            ``self``.

        Raises
        ------
        piezo_opt.training.solve.FitError
            No usable model (the network keeps its previous parameters).
        piezo_opt.training.solve.FitInterrupted
            Ctrl-C; the network holds the kept model.
        """
        settings = self.fit_settings()
        X = check_features(X)
        U = check_targets(U, X.shape[0])
        theta0 = None
        if init is None:
            scaler = FeatureScaler.from_data(X, self.compress)
        else:
            if not isinstance(init, RBFNetwork):
                raise TypeError(f"init must be a fitted RBFNetwork, got {type(init).__name__}")
            init._check_fitted()
            if init.n_hidden != self.n_hidden:
                raise ValueError(
                    f"init has {init.n_hidden} hidden nodes, this network {self.n_hidden}"
                )
            scaler = init.scaler_
            b = np.clip(init.widths_, *(float(v) for v in self.width_bounds))
            theta0 = pack_theta(init.centers_, b, init.weights_)
        try:
            theta, report = fit_nlp(
                settings, scaler.transform(X), U, theta0=theta0, progress=progress, log=log
            )
        except FitInterrupted as exc:
            self._set_fitted(scaler, exc.theta, exc.report)
            exc.network = self
            raise
        self._set_fitted(scaler, theta, report)
        return self

    def _set_fitted(self, scaler: FeatureScaler, theta: np.ndarray, report: Any) -> None:
        c, b, w = unpack_theta(theta, self.n_hidden)
        self.scaler_ = scaler
        self.centers_ = c.copy()
        self.widths_ = b.copy()
        self.weights_ = w.copy()
        self.fit_report_ = report

    def _check_fitted(self) -> None:
        if not hasattr(self, "weights_"):
            raise NotFittedError(
                "this RBFNetwork is not fitted yet: call fit(X, U) or RBFNetwork.load(path)"
            )

    @property
    def theta_(self) -> np.ndarray:
        """Fitted parameter vector θ = [C row-major, b, w]."""
        self._check_fitted()
        return pack_theta(self.centers_, self.widths_, self.weights_)

    # -- evaluation -----------------------------------------------------------------------
    def predict(self, X: np.ndarray) -> np.ndarray:
        """Network output U_n (V) for raw features ``X``, not saturated.

        The convention of both networks (:meth:`MemoryRBFNetwork.predict
        <piezo_opt.models.memory.MemoryRBFNetwork.predict>` too): ``X`` of shape (N, 4) holds
        r (µm), v (µm/s), a (µm/s²), jerk (µm/s³) per sample, e.g.
        ``trajectory.features()``; this network has no memory, so each row's output depends
        on that row alone. :meth:`feedforward` takes a trajectory and saturates.
        """
        self._check_fitted()
        X = check_features(X)
        return rbf_forward(self.scaler_.transform(X), self.centers_, self.widths_, self.weights_)

    def feedforward(self, trajectory: Any) -> np.ndarray:
        """Feedforward control for a trajectory, saturated to ``output_bounds`` (V)."""
        lo, hi = self.output_bounds
        return np.clip(self.predict(trajectory.features()), lo, hi)

    def to_casadi(self) -> ca.Function:
        """Symbolic network as a named SX function.

        Returns
        -------
        casadi.Function
            ``rbf_feedforward(X[4], theta[6J]) -> u``: raw features X (µm, µm/s, µm/s²,
            µm/s³), parameters θ, output U_n (V, not saturated). The fitted scaling is built
            in; the fitted θ is ``theta_``.
        """
        self._check_fitted()
        x = ca.SX.sym("X", N_FEATURES)
        theta = ca.SX.sym("theta", 6 * self.n_hidden)
        c, b, w = unpack_theta(theta, self.n_hidden)
        u = rbf_forward(self.scaler_.transform(x.T), c, b, w)
        return ca.Function("rbf_feedforward", [x, theta], [u], ["X", "theta"], ["u"])

    # -- persistence ----------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain-data form of the fitted network (JSON-ready)."""
        self._check_fitted()
        report = getattr(self, "fit_report_", None)
        return {
            "hyper_parameters": {
                k: list(v) if isinstance(v, tuple) else v for k, v in self.get_params().items()
            },
            "feature_names": list(FEATURE_NAMES),
            "scaler": self.scaler_.to_dict(),
            "centers": self.centers_.tolist(),
            "widths": self.widths_.tolist(),
            "weights_v": self.weights_.tolist(),
            "fit_report": report.to_dict() if hasattr(report, "to_dict") else None,
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Save as JSON with a schema version (atomic write; no pickle)."""
        return write_json(path, self.to_dict(), kind=_MODEL_KIND)

    @classmethod
    def from_theta(
        cls,
        theta: Any,
        scaler: FeatureScaler,
        *,
        fit_report: FitReport | None = None,
        **hyper_parameters: Any,
    ) -> RBFNetwork:
        """Build a fitted network from parameters θ and a feature scaling, validated.

        Parameters
        ----------
        theta : array_like, shape (6J,)
            θ = [C (J×4, row-major), b, w] with finite entries and widths b > 0.
        scaler : FeatureScaler
            The feature scaling the parameters belong to.
        fit_report : FitReport, optional
            Stored as ``fit_report_``.
        **hyper_parameters
            Hyper-parameters of :class:`RBFNetwork` (``n_hidden`` sets J).

        Returns
        -------
        RBFNetwork
            The fitted network.
        """
        unknown = sorted(set(hyper_parameters) - set(cls._param_names()))
        if unknown:
            raise ValueError(f"unknown RBFNetwork hyper-parameter(s) {unknown}")
        net = cls(**hyper_parameters)
        net.check_params()
        if not isinstance(scaler, FeatureScaler):
            raise TypeError(f"scaler must be a FeatureScaler, got {type(scaler).__name__}")
        theta = np.asarray(theta, dtype=float)
        j = int(net.n_hidden)
        if theta.shape != (6 * j,):
            raise ValueError(f"theta must have 6·J = {6 * j} entries, got shape {theta.shape}")
        if not np.all(np.isfinite(theta)):
            raise ValueError("theta contains NaN or inf")
        if np.any(unpack_theta(theta, j)[1] <= 0):
            raise ValueError("the widths in theta must be > 0 (b = 0 is a singularity)")
        net._set_fitted(scaler, theta, fit_report)
        return net

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RBFNetwork:
        """Rebuild a fitted network from :meth:`to_dict` output, validating every field."""
        try:
            hyper = {
                k: tuple(v) if isinstance(v, list) else v
                for k, v in dict(data["hyper_parameters"]).items()
            }
            j = int(hyper["n_hidden"])
            cls(**hyper).check_params()
            scaler = FeatureScaler.from_dict(data["scaler"])
            c = np.asarray(data["centers"], dtype=float)
            b = np.asarray(data["widths"], dtype=float)
            w = np.asarray(data["weights_v"], dtype=float)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"not a valid RBF network model: {exc!r}") from None
        if c.shape != (j, N_FEATURES) or b.shape != (j,) or w.shape != (j,):
            raise ValueError(
                f"RBF network model: centers must be ({j}, 4), widths and weights ({j},); "
                f"got {c.shape}, {b.shape}, {w.shape}"
            )
        try:
            return cls.from_theta(pack_theta(c, b, w), scaler, **hyper)
        except ValueError as exc:
            raise ValueError(f"RBF network model: {exc}") from None

    @classmethod
    def load(cls, path: str | os.PathLike) -> RBFNetwork:
        """Load a network saved by :meth:`save`; a wrong file gives a clear ``ValueError``."""
        return load_json(
            path,
            _MODEL_KIND,
            cls.from_dict,
            what="an RBF network model",
            writer="`RBFNetwork.save`",
        )
