"""Gaussian RBF network: the model-free feedforward of the paper (eqs. 1, 3, 7).

Inputs are the trajectory features X = [r (µm), v (µm/s), a (µm/s²), jerk (µm/s³)]
(eq. 1), mapped by a :class:`FeatureScaler` to scaled features x ∈ [−1, 1]⁴. Hidden node j
is ``h_j = exp(−‖x − C_j‖² / (2 b_j²))`` (eq. 3) and the output voltage is
``U_n = Σ_j w_j h_j`` (eq. 7), in V.

The parameter vector θ used by the solvers, the symbolic functions and the generated C code
is ``θ = [C (J×4, row-major), b (J), w (J)]``.

:func:`rbf_forward` is the one definition of eqs. 3 and 7; it evaluates numpy arrays and
CasADi ``SX``/``MX`` matrices alike, so training, prediction, the symbolic ``to_casadi``
function and the online update law share it.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from piezo_opt.io import SCHEMA_VERSION, atomic_write

__all__ = [
    "FEATURE_NAMES",
    "FeatureScaler",
    "NotFittedError",
    "RBFNetwork",
    "pack_theta",
    "rbf_forward",
    "unpack_theta",
]

#: Names and units of the four input features (eq. 1).
FEATURE_NAMES: tuple[str, ...] = ("r_um", "v_um_per_s", "a_um_per_s2", "jerk_um_per_s3")
N_FEATURES = 4
#: Compressions of the scaled derivative features (see FeatureScaler).
COMPRESSIONS = ("asinh", "cbrt", "linear")
_ASINH_EPS = 0.01
#: Hessian options of the offline fit.
HESSIANS = ("least-squares", "gauss-newton", "exact", "limited-memory")
_MODEL_KIND = "rbf_network"


class NotFittedError(RuntimeError):
    """Raised when a network is used before ``fit`` (or ``load``)."""


def _is_casadi(x: Any) -> bool:
    return isinstance(x, (ca.SX, ca.MX, ca.DM))


def rbf_forward(x: Any, centers: Any, widths: Any, weights: Any) -> Any:
    """Evaluate the network on scaled features (eqs. 3 and 7).

    Parameters
    ----------
    x : numpy.ndarray or casadi.SX/MX, shape (N, 4)
        Scaled features, one row per sample.
    centers : shape (J, 4)
        Centres C_j in scaled-feature space.
    widths : shape (J,) or (J, 1)
        Widths b_j (> 0).
    weights : shape (J,) or (J, 1)
        Output weights w_j (V).

    Returns
    -------
    numpy.ndarray of shape (N,) or casadi matrix of shape (N, 1)
        Network output U_n (V).
    """
    if _is_casadi(x) or _is_casadi(centers):
        n = x.shape[0]
        j = centers.shape[0]
        d2 = 0
        for i in range(N_FEATURES):
            d2 = d2 + (ca.repmat(x[:, i], 1, j) - ca.repmat(centers[:, i].T, n, 1)) ** 2
        b = ca.reshape(widths, 1, j)
        h = ca.exp(-d2 / (2 * ca.repmat(b, n, 1) ** 2))
        return ca.mtimes(h, ca.reshape(weights, j, 1))
    x = np.asarray(x, dtype=float)
    d2 = np.sum((x[:, None, :] - np.asarray(centers)[None, :, :]) ** 2, axis=2)
    h = np.exp(-d2 / (2.0 * np.asarray(widths).reshape(1, -1) ** 2))
    return h @ np.asarray(weights).reshape(-1)


def pack_theta(centers: np.ndarray, widths: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Pack (C, b, w) into θ = [C row-major, b, w]."""
    return np.concatenate([np.asarray(centers).ravel(), np.ravel(widths), np.ravel(weights)])


def unpack_theta(theta: Any, n_hidden: int) -> tuple[Any, Any, Any]:
    """Split θ into (C (J×4), b (J), w (J)); numpy or CasADi."""
    j = n_hidden
    if _is_casadi(theta):
        return ca.reshape(theta[: 4 * j], 4, j).T, theta[4 * j : 5 * j], theta[5 * j : 6 * j]
    theta = np.asarray(theta, dtype=float)
    return theta[: 4 * j].reshape(j, 4), theta[4 * j : 5 * j], theta[5 * j : 6 * j]


@dataclass(frozen=True)
class FeatureScaler:
    """Map raw features [r, v, a, jerk] to scaled features in [−1, 1].

    Each feature is shifted and divided so that its training range maps onto [−1, 1]
    (``x = (X − center) / half_range``); the scaled v, a and jerk are then compressed.
    Dividing the derivatives by their maxima over a 1–100 Hz data set leaves the 1 Hz
    features at 1e-2…1e-6, too small for the network to tell a rising from a falling branch
    (DESIGN.md §5). ``'asinh'`` (default) maps x to ``asinh(x/ε)/asinh(1/ε)`` with ε = 0.01:
    smooth, odd, 1 → 1, and 0.01 → 0.17; ``'cbrt'`` (signed cube root, 0.01 → 0.22) lifts as
    much but has an infinite slope at 0, so the feedforward jumps when the velocity changes
    sign (measured: 1 Hz e_max 0.23 µm against e_rms 0.006 µm); ``'linear'`` is the paper's
    plain scaling.

    Parameters
    ----------
    center : tuple of float
        Centre of each feature's training range (µm, µm/s, µm/s², µm/s³).
    half_range : tuple of float
        Half of each feature's training range (same units), > 0.
    compress : {'asinh', 'cbrt', 'linear'}
        Compression of the derivative features after scaling.
    """

    center: tuple[float, ...]
    half_range: tuple[float, ...]
    compress: str = "asinh"

    def __post_init__(self) -> None:
        c = np.asarray(self.center, dtype=float)
        s = np.asarray(self.half_range, dtype=float)
        if c.shape != (N_FEATURES,) or s.shape != (N_FEATURES,):
            raise ValueError("FeatureScaler needs 4 centres and 4 half ranges (r, v, a, jerk)")
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(s)) and np.all(s > 0)):
            raise ValueError(f"FeatureScaler half ranges must be finite and > 0, got {s}")
        if self.compress not in COMPRESSIONS:
            raise ValueError(f"compress must be one of {COMPRESSIONS}, got {self.compress!r}")
        object.__setattr__(self, "center", tuple(float(v) for v in c))
        object.__setattr__(self, "half_range", tuple(float(v) for v in s))

    @classmethod
    def from_data(cls, X: np.ndarray, compress: str = "asinh") -> FeatureScaler:
        """Fit the scaling to training features ``X`` (N×4, raw units).

        The position is scaled by its range; the derivatives are scaled symmetrically by
        their largest magnitude (so zero velocity stays at zero).
        """
        X = check_features(X)
        lo, hi = X.min(axis=0), X.max(axis=0)
        center = np.zeros(N_FEATURES)
        half = np.max(np.abs(X), axis=0)
        center[0] = 0.5 * (lo[0] + hi[0])
        half[0] = 0.5 * (hi[0] - lo[0])
        half = np.where(half > 0, half, 1.0)
        return cls(tuple(center), tuple(half), compress)

    def transform(self, X: Any) -> Any:
        """Scale raw features ``X`` (N×4, numpy or CasADi) to the network's inputs."""
        if _is_casadi(X):
            n = X.shape[0]
            cols = []
            for i in range(N_FEATURES):
                xi = (X[:, i] - self.center[i]) / self.half_range[i]
                if i > 0 and self.compress == "asinh":
                    xi = ca.asinh(xi / _ASINH_EPS) / math.asinh(1.0 / _ASINH_EPS)
                elif i > 0 and self.compress == "cbrt":
                    xi = ca.sign(xi) * ca.power(ca.fabs(xi), 1.0 / 3.0)
                cols.append(xi)
            return ca.horzcat(*cols) if n else X
        xs = (np.asarray(X, dtype=float) - np.asarray(self.center)) / np.asarray(self.half_range)
        if self.compress == "asinh":
            xs[:, 1:] = np.arcsinh(xs[:, 1:] / _ASINH_EPS) / math.asinh(1.0 / _ASINH_EPS)
        elif self.compress == "cbrt":
            xs[:, 1:] = np.cbrt(xs[:, 1:])
        return xs

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON)."""
        return {
            "center": list(self.center),
            "half_range": list(self.half_range),
            "compress": self.compress,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FeatureScaler:
        """Rebuild from :meth:`to_dict` output."""
        return cls(tuple(data["center"]), tuple(data["half_range"]), str(data["compress"]))


def check_features(X: Any, name: str = "X") -> np.ndarray:
    """Return ``X`` as a finite (N, 4) float array or raise ``ValueError`` naming the problem."""
    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or X.shape[1] != N_FEATURES:
        raise ValueError(
            f"{name} must have shape (N, 4) with columns r (µm), v (µm/s), a (µm/s²), "
            f"jerk (µm/s³); got {X.shape}"
        )
    if X.shape[0] == 0:
        raise ValueError(f"{name} has no samples")
    bad = np.argwhere(~np.isfinite(X))
    if bad.size:
        k, i = bad[0]
        raise ValueError(f"{name} has a non-finite value at row {k}, column {FEATURE_NAMES[i]}")
    return X


def check_targets(U: Any, n: int) -> np.ndarray:
    """Return control targets ``U`` (V) as a finite length-``n`` array or raise."""
    U = np.asarray(U, dtype=float)
    if U.shape != (n,):
        raise ValueError(
            f"U must have shape ({n},) (one control value in V per sample), got {U.shape}"
        )
    bad = np.flatnonzero(~np.isfinite(U))
    if bad.size:
        raise ValueError(f"U has a non-finite value at sample {bad[0]}")
    return U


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
    hessian : {'least-squares', 'gauss-newton', 'exact', 'limited-memory'}
        Hessian given to IPOPT. Default 'least-squares': the exact Lagrangian Hessian
        assembled from the problem's structure (JᵀJ of the residual Jacobian plus the
        block-diagonal per-node output Hessians), milliseconds per iteration; 'gauss-newton'
        keeps only JᵀJ (damped); 'exact' lets CasADi differentiate the whole objective
        (about a second per iteration at N = 20,000); 'limited-memory' is IPOPT's L-BFGS.
    max_iter : int, default 500
        IPOPT iteration limit.
    tol : float, default 1e-8
        IPOPT convergence tolerance.
    constraint_samples : int, default 200
        Largest number of samples carrying an explicit output-bound constraint; larger data
        sets use a subset (extremes plus an even spread), then every sample is checked and
        violators are added. Each constrained sample adds a dense row to IPOPT's KKT system
        (at N = 20,000: 0.42 s per iteration with 2,000 rows).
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
        output_bounds: tuple[float, float] = (0.0, 10.0),
        regularization: float | tuple[float, float, float] = 1e-6,
        compress: str = "asinh",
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
        self.hessian = hessian
        self.max_iter = max_iter
        self.tol = tol
        self.constraint_samples = constraint_samples
        self.n_starts = n_starts
        self.seed = seed

    # -- hyper-parameter checks -------------------------------------------------------------
    def _check_hyper(self) -> None:
        if not (isinstance(self.n_hidden, (int, np.integer)) and self.n_hidden >= 1):
            raise ValueError(f"n_hidden must be a positive integer, got {self.n_hidden!r}")
        b_min, b_max = (float(v) for v in self.width_bounds)
        if not (0 < b_min < b_max and math.isfinite(b_max)):
            raise ValueError(
                f"width_bounds must satisfy 0 < b_min < b_max (b = 0 is a singularity of "
                f"eq. 3), got {self.width_bounds}"
            )
        lo, hi = (float(v) for v in self.output_bounds)
        if not lo < hi:
            raise ValueError(f"output_bounds must satisfy lo < hi (V), got {self.output_bounds}")
        lam = np.broadcast_to(np.asarray(self.regularization, dtype=float), (3,))
        if np.any(lam < 0) or not np.all(np.isfinite(lam)):
            raise ValueError(f"regularization must be >= 0, got {self.regularization}")
        if self.hessian not in HESSIANS:
            raise ValueError(f"hessian must be one of {HESSIANS}, got {self.hessian!r}")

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
    ) -> RBFNetwork:
        """Fit the network to features ``X`` (N×4, raw units) and targets ``U`` (N, V).

        Solves the bounded NLP of :func:`piezo_opt.training.offline.fit_nlp` with IPOPT.
        On failure the network keeps its previous parameters and a
        :class:`~piezo_opt.training.offline.FitError` carrying the report is raised.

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
            ``progress(iteration, objective)`` called during the solve.

        Returns
        -------
        RBFNetwork
            ``self``.
        """
        from piezo_opt.training.offline import fit_nlp  # training depends on this module

        self._check_hyper()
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
        theta, report = fit_nlp(self, scaler.transform(X), U, theta0=theta0, progress=progress)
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
        """Network output U_n (V) for raw features ``X`` (N×4), not saturated."""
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
    def get_params(self) -> dict[str, Any]:
        """Hyper-parameters as a plain dict."""
        return {
            "n_hidden": int(self.n_hidden),
            "width_bounds": [float(v) for v in self.width_bounds],
            "output_bounds": [float(v) for v in self.output_bounds],
            "regularization": self.lambdas.tolist(),
            "compress": self.compress,
            "hessian": self.hessian,
            "max_iter": int(self.max_iter),
            "tol": float(self.tol),
            "constraint_samples": int(self.constraint_samples),
            "n_starts": int(self.n_starts),
            "seed": int(self.seed),
        }

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form of the fitted network (JSON-ready)."""
        self._check_fitted()
        report = getattr(self, "fit_report_", None)
        return {
            "hyper_parameters": self.get_params(),
            "feature_names": list(FEATURE_NAMES),
            "scaler": self.scaler_.to_dict(),
            "centers": self.centers_.tolist(),
            "widths": self.widths_.tolist(),
            "weights_v": self.weights_.tolist(),
            "fit_report": report.to_dict() if hasattr(report, "to_dict") else None,
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Save as JSON with a schema version (atomic write; no pickle)."""
        data = {"schema_version": SCHEMA_VERSION, "kind": _MODEL_KIND, **self.to_dict()}
        text = json.dumps(data, indent=2, allow_nan=False) + "\n"
        return atomic_write(path, lambda fh: fh.write(text.encode()))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RBFNetwork:
        """Rebuild a fitted network from :meth:`to_dict` output, validating every field."""
        try:
            hyper = dict(data["hyper_parameters"])
            hyper["width_bounds"] = tuple(hyper["width_bounds"])
            hyper["output_bounds"] = tuple(hyper["output_bounds"])
            hyper["regularization"] = tuple(hyper["regularization"])
            n_hidden = hyper.pop("n_hidden")
            net = cls(n_hidden, **hyper)
            net._check_hyper()
            scaler = FeatureScaler.from_dict(data["scaler"])
            c = np.asarray(data["centers"], dtype=float)
            b = np.asarray(data["widths"], dtype=float)
            w = np.asarray(data["weights_v"], dtype=float)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"not a valid RBF network model: {exc!r}") from None
        j = net.n_hidden
        if c.shape != (j, N_FEATURES) or b.shape != (j,) or w.shape != (j,):
            raise ValueError(
                f"RBF network model: centers must be ({j}, 4), widths and weights ({j},); "
                f"got {c.shape}, {b.shape}, {w.shape}"
            )
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(b)) and np.all(np.isfinite(w))):
            raise ValueError("RBF network model: parameters contain NaN or inf")
        if np.any(b <= 0):
            raise ValueError("RBF network model: widths must be > 0 (b = 0 is a singularity)")
        net._set_fitted(scaler, pack_theta(c, b, w), None)
        return net

    @classmethod
    def load(cls, path: str | os.PathLike) -> RBFNetwork:
        """Load a network saved by :meth:`save`; a wrong file gives a clear ``ValueError``."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not a JSON file ({exc})") from None
        if not isinstance(data, dict) or data.get("kind") != _MODEL_KIND:
            kind = data.get("kind") if isinstance(data, dict) else type(data).__name__
            raise ValueError(f"{path}: not an RBF network model (kind = {kind!r})")
        if data.get("schema_version") != SCHEMA_VERSION:
            raise ValueError(
                f"{path}: schema_version {data.get('schema_version')!r} is not supported "
                f"(expected {SCHEMA_VERSION})"
            )
        try:
            return cls.from_dict(data)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
