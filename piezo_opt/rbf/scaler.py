"""Feature scaling of the RBF network inputs (µm, µm/s, µm/s², µm/s³ to [−1, 1]⁴)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from piezo_opt.rbf.core import N_FEATURES, check_features, is_casadi

__all__ = [
    "FeatureScaler",
]


#: Compressions of the scaled derivative features (see FeatureScaler).
COMPRESSIONS = ("asinh", "cbrt", "linear")


_ASINH_EPS = 0.01


@dataclass(frozen=True)
class FeatureScaler:
    """Map raw features [r, v, a, jerk] to scaled features in [−1, 1].

    Each feature is shifted and divided so that its training range maps onto [−1, 1]
    (``x = (X − center) / half_range``); the scaled v, a and jerk are then compressed.
    Dividing the derivatives by their maxima over a 1–100 Hz data set leaves the 1 Hz
    features at 1e-2…1e-6, too small for the network to tell a rising from a falling branch
    (docs/design.md §5). ``'asinh'`` (default) maps x to ``asinh(x/ε)/asinh(1/ε)`` with ε = 0.01:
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
        if is_casadi(X):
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
