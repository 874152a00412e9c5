"""Modified Prandtl–Ishlinskii (MPI) hysteresis: model, analytic inverse, identification.

Model (Kuhnen), input u in V, output y in µm::

    z_i(k) = max(u(k) − r_i, min(u(k) + r_i, z_i(k−1)))        play operators, r_0 = 0
    p(k)   = Σ_i w_i z_i(k)                                     (V)
    Γ(k)   = ws_0 (p − d_0) + Σ_{j≥1} ws_j max(p − d_j, 0)       one-sided dead zones (V)
    y(k)   = offset_um + gain_um · Γ(k)                          (µm)

The first dead zone acts linearly: it equals Kuhnen's one-sided ``ws_0 max(p − d_0, 0)``
for ``p ≥ d_0`` (where the built-in stage always works, ``d_0 = 0`` and ``p ≥ 0``) and
extends the model invertibly below ``d_0``. The built-in stage's hysteresis is exactly such a
model: ``y = k (Γ − Γ_0)`` is ``gain_um = k``, ``offset_um = −k Γ_0``
(:meth:`MPIModel.from_stage_params`, for tests only — the baselines are identified from data).

Analytic inverse (closed form; K. Kuhnen, Eur. J. Control 9(4), 2003). With partial sums
``S_i = Σ_{j≤i} w_j`` and ``W_j = Σ_{k≤j} ws_k``:

* inverse dead zones: ``p = d_0 + Σ_j ws'_j S'_{δ_j}(γ)``, ``γ = (y − offset)/gain``, with
  ``δ_j = Σ_{k<j} ws_k (d_j − d_k)`` (= Γ(d_j)), ``ws'_0 = 1/ws_0``,
  ``ws'_j = −ws_j / (W_j W_{j−1})``, the first term again linear;
* inverse play operators: ``u = Σ_i w'_i F_{r'_i}[p]`` with ``r'_i = Σ_{j≤i} w_j (r_i − r_j)``,
  ``w'_0 = 1/w_0``, ``w'_i = −w_i / (S_i S_{i−1})``, and initial states
  ``z'_i = S_i z_i + Σ_{j>i} w_j z_j`` from the forward states ``z``.

Invertibility (checked on construction, ``ValueError`` naming the violated condition):
``w_0 > 0`` and every ``S_i > 0``; ``ws_0 > 0`` and every ``W_j > 0``; ``gain_um > 0``;
``r_0 = 0`` and strictly increasing play thresholds; strictly increasing dead-zone
thresholds.

Identification (:func:`identify_mpi`) uses the fact that the *inverse* dead zones make the
error linear in all weights: with output thresholds ``h_j`` (µm) chosen from the data range,
``Σ_i a_i z_i[u] + c = (y − h_0) + Σ_{j≥1} β_j max(y − h_j, 0)``; the play weights ``a`` (µm/V),
the constant ``c`` (µm, absorbs any output offset) and the inverse dead-zone weights ``β`` are
one bounded linear least-squares problem (``scipy.optimize.lsq_linear``, BVLS; ``β_0 = 1``
fixes the scale) once the variables are the partial sums, on which the invertibility
conditions are simple bounds. The forward model follows from the closed-form inverse of the
dead zones and is returned in the canonical scaling ``Σ w_i = 1``, ``ws_0 = 1``
(:meth:`MPIModel.normalized`).

Every expression builder here works on numpy values and on CasADi ``SX`` symbols alike and
reuses :func:`piezo_opt.plant.hysteresis.play_update` and
:func:`~piezo_opt.plant.hysteresis.deadzone_superposition`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import casadi as ca
import numpy as np
from scipy import signal
from scipy.optimize import lsq_linear

from piezo_opt.paper import U_RANGE_V
from piezo_opt.plant.hysteresis import deadzone_superposition, play_update
from piezo_opt.signals.trajectories import Trajectory

__all__ = [
    "MPIFeedforward",
    "MPIFit",
    "MPIModel",
    "check_invertible",
    "default_play_thresholds",
    "identify_mpi",
    "mpi_forward_step",
    "mpi_inverse_step",
    "predict_delayed",
    "preview_reference",
    "wiped_out_index",
]


#: Default number of play operators (r_0 = 0 included) identified from data.
DEFAULT_N_PLAY = 7


#: Default number of dead zones (the linear first one included) identified from data.
DEFAULT_N_DZ = 3


def _floats(values: Any, name: str) -> tuple[float, ...]:
    arr = np.atleast_1d(np.asarray(values, dtype=float))
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D sequence, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr}")
    return tuple(float(v) for v in arr)


def check_invertible(
    thresholds_v: Any,
    weights: Any,
    dz_thresholds_v: Any,
    dz_weights: Any,
    gain_um: float = 1.0,
) -> None:
    """Check the invertibility conditions of an MPI parameter set.

    Parameters
    ----------
    thresholds_v, weights : array_like, shape (n,)
        Play thresholds (V) and weights.
    dz_thresholds_v, dz_weights : array_like, shape (m,)
        Dead-zone thresholds (V) and weights.
    gain_um : float, default 1.0
        Output gain (µm per unit Γ).

    Raises
    ------
    ValueError
        Naming the first violated condition: thresholds not starting at 0 V or not strictly
        increasing, ``w_0 ≤ 0``, a partial sum ``w_0 + … + w_i ≤ 0``, ``ws_0 ≤ 0``, a partial
        sum ``ws_0 + … + ws_j ≤ 0``, a non-positive gain, or mismatched lengths.

    """
    r = np.asarray(thresholds_v, dtype=float)
    w = np.asarray(weights, dtype=float)
    d = np.asarray(dz_thresholds_v, dtype=float)
    ws = np.asarray(dz_weights, dtype=float)
    if w.shape != r.shape:
        raise ValueError(f"weights has {w.size} values but thresholds_v has {r.size}")
    if ws.shape != d.shape:
        raise ValueError(f"dz_weights has {ws.size} values but dz_thresholds_v has {d.size}")
    if r[0] != 0.0:
        raise ValueError(f"play thresholds must start at r_0 = 0 V (the linear term), got {r[0]}")
    if np.any(np.diff(r) <= 0):
        raise ValueError(f"play thresholds must increase strictly, got {r}")
    if np.any(np.diff(d) <= 0):
        raise ValueError(f"dead-zone thresholds must increase strictly, got {d}")
    if not w[0] > 0:
        raise ValueError(f"not invertible: the first play weight w_0 = {w[0]:.6g} must be > 0")
    s = np.cumsum(w)
    bad = np.flatnonzero(s <= 0)
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"not invertible: the play-weight partial sum w_0 + … + w_{i} = {s[i]:.6g} must be "
            f"> 0 (the loading curve would stop rising)"
        )
    if not ws[0] > 0:
        raise ValueError(
            f"not invertible: the first dead-zone weight ws_0 = {ws[0]:.6g} must be > 0"
        )
    sd = np.cumsum(ws)
    bad = np.flatnonzero(sd <= 0)
    if bad.size:
        j = int(bad[0])
        raise ValueError(
            f"not invertible: the dead-zone partial sum ws_0 + … + ws_{j} = {sd[j]:.6g} must "
            f"be > 0 (the dead-zone superposition would stop rising)"
        )
    if not (math.isfinite(gain_um) and gain_um > 0):
        raise ValueError(f"not invertible: the output gain must be > 0 µm, got {gain_um}")


def _as_dm(values: Any) -> Any:
    """Return numpy data unchanged, but as ``DM`` when combined with symbols."""
    return ca.DM(np.asarray(values, dtype=float))


def _gamma(p: Any, d: np.ndarray, ws: np.ndarray, symbolic: bool) -> Any:
    """Dead-zone output ``ws_0 (p − d_0) + Σ_{j≥1} ws_j max(p − d_j, 0)`` (V)."""
    out = ws[0] * (p - d[0])
    if d.size > 1:
        if symbolic:
            out = out + deadzone_superposition(p, _as_dm(d[1:]), _as_dm(ws[1:]))
        else:
            out = out + deadzone_superposition(p, d[1:], ws[1:])
    return out


@dataclass(frozen=True)
class MPIModel:
    """Rate-independent MPI hysteresis model from control voltage (V) to position (µm).

    Parameters
    ----------
    thresholds_v : tuple of float
        Play thresholds r_i (V), ``r_0 = 0``, strictly increasing.
    weights : tuple of float
        Play weights w_i (dimensionless); ``w_0 > 0`` and all partial sums > 0.
    dz_thresholds_v : tuple of float
        Dead-zone thresholds d_j (V) on the play sum p, strictly increasing; the first dead
        zone acts linearly (see the module notes).
    dz_weights : tuple of float
        Dead-zone weights ws_j (dimensionless); ``ws_0 > 0`` and all partial sums > 0.
    gain_um : float
        Output gain (µm per V of Γ), > 0.
    offset_um : float
        Output offset (µm): ``y = offset_um + gain_um · Γ``.

    Raises
    ------
    ValueError
        If the set is not invertible (see :func:`check_invertible`).

    """

    thresholds_v: tuple[float, ...]
    weights: tuple[float, ...]
    dz_thresholds_v: tuple[float, ...] = field(default=(0.0,))
    dz_weights: tuple[float, ...] = field(default=(1.0,))
    gain_um: float = 1.0
    offset_um: float = 0.0

    def __post_init__(self) -> None:
        for name in ("thresholds_v", "weights", "dz_thresholds_v", "dz_weights"):
            object.__setattr__(self, name, _floats(getattr(self, name), name))
        for name in ("gain_um", "offset_um"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value}")
            object.__setattr__(self, name, value)
        check_invertible(
            self.thresholds_v, self.weights, self.dz_thresholds_v, self.dz_weights, self.gain_um
        )

    # -- construction --------------------------------------------------------------------
    @classmethod
    def from_stage_params(cls, params: Any) -> MPIModel:
        """Return the rate-independent hysteresis of a ``StageParams`` as an MPI model.

        For tests and diagnostics only: the baselines are identified from measured data.

        Parameters
        ----------
        params : piezo_opt.plant.stage.StageParams
            Stage parameters; the rate dependence, creep and dynamics are not included.

        Returns
        -------
        MPIModel
            ``y = k (Γ − Γ_0)`` with ``k = params.output_gain_um`` (µm).

        """
        return cls(
            thresholds_v=params.play_thresholds_v,
            weights=params.play_weights,
            dz_thresholds_v=params.deadzone_thresholds_v,
            dz_weights=params.deadzone_weights,
            gain_um=params.output_gain_um,
            offset_um=-params.output_gain_um * params.gamma0(),
        )

    def to_dict(self) -> dict[str, Any]:
        """Return the parameters as plain JSON-ready data (V, µm)."""
        return {
            "type": "mpi",
            "thresholds_v": list(self.thresholds_v),
            "weights": list(self.weights),
            "dz_thresholds_v": list(self.dz_thresholds_v),
            "dz_weights": list(self.dz_weights),
            "gain_um": self.gain_um,
            "offset_um": self.offset_um,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MPIModel:
        """Build a model from :meth:`to_dict` output, checking keys and invertibility.

        Parameters
        ----------
        data : dict
            Plain data as written by :meth:`to_dict`.

        Returns
        -------
        MPIModel
            The model.

        Raises
        ------
        ValueError
            On a missing key, a wrong ``type`` or a non-invertible parameter set.

        """
        if not isinstance(data, dict):
            raise ValueError(f"an MPI model must be a JSON object, got {type(data).__name__}")
        if data.get("type", "mpi") != "mpi":
            raise ValueError(f"not an MPI model: type {data.get('type')!r}")
        keys = ("thresholds_v", "weights", "dz_thresholds_v", "dz_weights", "gain_um", "offset_um")
        missing = [k for k in keys if k not in data]
        if missing:
            raise ValueError(f"MPI model is missing {', '.join(missing)}")
        return cls(**{k: data[k] for k in keys})

    # -- derived quantities --------------------------------------------------------------
    @property
    def n_play(self) -> int:
        """Number of play operators (the linear one included)."""
        return len(self.thresholds_v)

    @property
    def n_dz(self) -> int:
        """Number of dead zones (the linear first one included)."""
        return len(self.dz_thresholds_v)

    @cached_property
    def _arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return (
            np.asarray(self.thresholds_v),
            np.asarray(self.weights),
            np.asarray(self.dz_thresholds_v),
            np.asarray(self.dz_weights),
        )

    @cached_property
    def inverse_parameters(self) -> dict[str, np.ndarray]:
        """Closed-form inverse parameters (Kuhnen).

        Returns
        -------
        dict
            ``thresholds_v`` r'_i and ``weights`` w'_i of the inverse play operators (on p,
            V), ``dz_thresholds`` δ_j and ``dz_weights`` ws'_j of the inverse dead zones (on
            Γ, V).

        """
        r, w, d, ws = self._arrays
        s = np.cumsum(w)
        r_inv = np.array([np.dot(w[: i + 1], r[i] - r[: i + 1]) for i in range(r.size)])
        w_inv = np.empty_like(w)
        w_inv[0] = 1.0 / w[0]
        w_inv[1:] = -w[1:] / (s[1:] * s[:-1])
        sd = np.cumsum(ws)
        delta = np.array([np.dot(ws[:j], d[j] - d[:j]) for j in range(d.size)])
        ws_inv = np.empty_like(ws)
        ws_inv[0] = 1.0 / ws[0]
        ws_inv[1:] = -ws[1:] / (sd[1:] * sd[:-1])
        return {
            "thresholds_v": r_inv,
            "weights": w_inv,
            "dz_thresholds": delta,
            "dz_weights": ws_inv,
        }

    def invertibility_margins(self) -> dict[str, float]:
        """Return the quantities the invertibility conditions require to be positive.

        Returns
        -------
        dict of str to float
            ``w_0``, the smallest play-weight partial sum, ``ws_0``, the smallest dead-zone
            partial sum (dimensionless) and bounds on the local slope of the model,
            ``gain · min S_i · min W_j`` and ``gain · max S_i · max W_j`` (µm/V).

        """
        _, w, _, ws = self._arrays
        return {
            "w_0": float(w[0]),
            "min_play_partial_sum": float(np.cumsum(w).min()),
            "ws_0": float(ws[0]),
            "min_dz_partial_sum": float(np.cumsum(ws).min()),
            "min_slope_um_per_v": float(self.gain_um * np.cumsum(w).min() * np.cumsum(ws).min()),
            "max_slope_um_per_v": float(self.gain_um * np.cumsum(w).max() * np.cumsum(ws).max()),
        }

    def output_thresholds_um(self) -> np.ndarray:
        """Positions (µm) at which the dead-zone kinks lie, ``offset + gain · Γ(d_j)``."""
        return self.offset_um + self.gain_um * self.inverse_parameters["dz_thresholds"]

    def relaxed_state(self) -> np.ndarray:
        """Play state after a descent to 0 V, ``z_i = r_i`` (V): the relaxed stage."""
        return np.asarray(self.thresholds_v, dtype=float).copy()

    def descended_state(self, u_v: float) -> np.ndarray:
        """Play state after a long descent to ``u_v`` (V), ``z_i = u_v + r_i``."""
        return float(u_v) + np.asarray(self.thresholds_v, dtype=float)

    def inverse_state(self, z: np.ndarray) -> np.ndarray:
        """Inverse play states ``z'_i = S_i z_i + Σ_{j>i} w_j z_j`` for forward states z (V)."""
        _, w, _, _ = self._arrays
        z = np.asarray(z, dtype=float)
        s = np.cumsum(w)
        tail = np.concatenate([np.cumsum((w * z)[::-1])[::-1][1:], [0.0]])
        return s * z + tail

    def normalized(self) -> MPIModel:
        """Return the equivalent model with ``Σ w_i = 1`` and ``ws_0 = 1``.

        Scaling p by a constant and the dead-zone weights by another leaves the input–output
        map unchanged; this is the canonical form that :func:`identify_mpi` returns.
        """
        _, w, d, ws = self._arrays
        sw = float(w.sum())
        return MPIModel(
            thresholds_v=self.thresholds_v,
            weights=w / sw,
            dz_thresholds_v=d / sw,
            dz_weights=ws / ws[0],
            gain_um=self.gain_um * ws[0] * sw,
            offset_um=self.offset_um,
        )

    # -- evaluation ----------------------------------------------------------------------
    def static_output(self, p: Any) -> Any:
        """Memoryless part: position (µm) for a play sum p (V); numpy or CasADi."""
        _, _, d, ws = self._arrays
        sym = isinstance(p, (ca.SX, ca.MX, ca.DM))
        if not sym and np.ndim(p) > 0:
            return np.array([self.static_output(float(v)) for v in np.ravel(p)])
        return self.offset_um + self.gain_um * _gamma(p, d, ws, sym)

    def static_inverse(self, y: Any) -> Any:
        """Inverse of :meth:`static_output`: play sum p (V) for a position y (µm)."""
        _, _, d, _ = self._arrays
        inv = self.inverse_parameters
        sym = isinstance(y, (ca.SX, ca.MX, ca.DM))
        if not sym and np.ndim(y) > 0:
            return np.array([self.static_inverse(float(v)) for v in np.ravel(y)])
        g = (y - self.offset_um) / self.gain_um
        return d[0] + _gamma(g, inv["dz_thresholds"], inv["dz_weights"], sym)

    def forward(self, u: Any, z0: np.ndarray | None = None) -> np.ndarray:
        """Position (µm) for an input sequence (V), numpy.

        Parameters
        ----------
        u : array_like, shape (N,)
            Input voltage (V).
        z0 : numpy.ndarray, optional
            Play state before the first sample (V); default :meth:`relaxed_state`.

        Returns
        -------
        numpy.ndarray, shape (N,)
            Model output after each sample (µm).

        """
        y, _ = self.forward_with_state(u, z0)
        return y

    def forward_with_state(
        self, u: Any, z0: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Like :meth:`forward`, also returning the final play state (V)."""
        u = np.atleast_1d(np.asarray(u, dtype=float))
        z = self.relaxed_state() if z0 is None else np.asarray(z0, dtype=float).copy()
        y = np.empty(u.size)
        for k, uk in enumerate(u.tolist()):
            z, y[k] = mpi_forward_step(z, uk, self)
        return y, z

    def play_states(self, u: Any, z0: np.ndarray | None = None) -> np.ndarray:
        """Play-operator outputs for every sample, shape (N, n_play) (V)."""
        r, _, _, _ = self._arrays
        u = np.atleast_1d(np.asarray(u, dtype=float))
        z = self.relaxed_state() if z0 is None else np.asarray(z0, dtype=float).copy()
        out = np.empty((u.size, r.size))
        for k, uk in enumerate(u.tolist()):
            z = play_update(z, uk, r)
            out[k] = z
        return out

    def inverse(self, y: Any, z0: np.ndarray | None = None) -> np.ndarray:
        """Input (V) that makes the model output follow ``y`` (µm): the analytic inverse.

        Parameters
        ----------
        y : array_like, shape (N,)
            Desired position (µm).
        z0 : numpy.ndarray, optional
            *Forward* play state before the first sample (V), default
            :meth:`relaxed_state`; the inverse operators start in the matching state.

        Returns
        -------
        numpy.ndarray, shape (N,)
            Input voltage (V), unclipped; ``forward(inverse(y)) = y``.

        """
        y = np.atleast_1d(np.asarray(y, dtype=float))
        zf = self.relaxed_state() if z0 is None else np.asarray(z0, dtype=float)
        zi = self.inverse_state(zf)
        u = np.empty(y.size)
        for k, yk in enumerate(y.tolist()):
            zi, u[k] = mpi_inverse_step(zi, yk, self)
        return u

    # -- CasADi ----------------------------------------------------------------------------
    def casadi_forward(self) -> ca.Function:
        """Symbolic forward step as a named SX function.

        Returns
        -------
        casadi.Function
            ``mpi_forward_step(z, u) -> (z_next, y)``: play state (V), input (V), next state
            and position (µm). ``.mapaccum`` runs it over a sequence.

        """
        z = ca.SX.sym("z", self.n_play)
        u = ca.SX.sym("u")
        z_next, y = mpi_forward_step(z, u, self)
        return ca.Function("mpi_forward_step", [z, u], [z_next, y], ["z", "u"], ["z_next", "y"])

    def casadi_inverse(self) -> ca.Function:
        """Symbolic inverse step as a named SX function.

        Returns
        -------
        casadi.Function
            ``mpi_inverse_step(zi, y) -> (zi_next, u)``: inverse play state (V, see
            :meth:`inverse_state`), desired position (µm), next state and input (V).

        """
        zi = ca.SX.sym("zi", self.n_play)
        y = ca.SX.sym("y")
        zi_next, u = mpi_inverse_step(zi, y, self)
        return ca.Function("mpi_inverse_step", [zi, y], [zi_next, u], ["zi", "y"], ["zi_next", "u"])


def mpi_forward_step(z: Any, u: Any, model: MPIModel) -> tuple[Any, Any]:
    """One forward sample of an MPI model; numpy or CasADi ``SX``.

    Parameters
    ----------
    z : numpy.ndarray or casadi.SX
        Play state before the sample (V).
    u : float or casadi.SX
        Input (V).
    model : MPIModel
        The model.

    Returns
    -------
    z_next : numpy.ndarray or casadi.SX
        Play state after the sample (V).
    y : float or casadi.SX
        Position (µm).

    """
    r, w, _, _ = model._arrays
    if isinstance(z, (ca.SX, ca.MX)) or isinstance(u, (ca.SX, ca.MX)):
        z_next = play_update(z, u, _as_dm(r))
        p = ca.dot(_as_dm(w), z_next)
    else:
        z_next = play_update(z, u, r)
        p = float(w @ z_next)
    return z_next, model.static_output(p)


def mpi_inverse_step(zi: Any, y: Any, model: MPIModel) -> tuple[Any, Any]:
    """One sample of the analytic MPI inverse; numpy or CasADi ``SX``.

    Parameters
    ----------
    zi : numpy.ndarray or casadi.SX
        Inverse play state before the sample (V), see :meth:`MPIModel.inverse_state`.
    y : float or casadi.SX
        Desired position (µm).
    model : MPIModel
        The model.

    Returns
    -------
    zi_next : numpy.ndarray or casadi.SX
        Inverse play state after the sample (V).
    u : float or casadi.SX
        Input (V) that gives ``y``.

    """
    inv = model.inverse_parameters
    p = model.static_inverse(y)
    if isinstance(zi, (ca.SX, ca.MX)) or isinstance(y, (ca.SX, ca.MX)):
        zi_next = play_update(zi, p, _as_dm(inv["thresholds_v"]))
        u = ca.dot(_as_dm(inv["weights"]), zi_next)
    else:
        zi_next = play_update(zi, p, inv["thresholds_v"])
        u = float(inv["weights"] @ zi_next)
    return zi_next, u


# ------------------------------------------------------------------------------------------
# identification
# ------------------------------------------------------------------------------------------
def default_play_thresholds(u_v: np.ndarray, n_play: int = DEFAULT_N_PLAY) -> np.ndarray:
    """Play thresholds from the data range: ``r_i = i (max u − min u) / (2 n_play)`` (V).

    The largest threshold stays below half the input range, so every operator reverses
    fully on the data and its weight is identifiable.
    """
    if n_play < 1:
        raise ValueError(f"n_play must be >= 1, got {n_play}")
    span = float(np.max(u_v) - np.min(u_v))
    if not span > 0:
        raise ValueError("the input u is constant: no hysteresis can be identified")
    return np.arange(n_play) * span / (2.0 * n_play)


def wiped_out_index(u_v: np.ndarray, r_max_v: float) -> int | None:
    """First sample after which the initial play state no longer matters, or None.

    After the input has swept down from its running maximum by more than ``2 r_max`` (or
    up from its running minimum), every operator with threshold ≤ ``r_max`` has been driven
    into contact, erasing the unknown initial state (wiping-out property).

    Parameters
    ----------
    u_v : numpy.ndarray
        Input (V).
    r_max_v : float
        Largest play threshold (V).

    Returns
    -------
    int or None
        Index of the first sample with a known state, None if never reached.

    """
    u = np.asarray(u_v, dtype=float)
    run_max = np.maximum.accumulate(u)
    run_min = np.minimum.accumulate(u)
    ok = (run_max - u >= 2.0 * r_max_v) | (u - run_min >= 2.0 * r_max_v)
    idx = np.flatnonzero(ok)
    return int(idx[0]) if idx.size else None


@dataclass(frozen=True, eq=False)
class MPIFit:
    """Result of :func:`identify_mpi`.

    Attributes
    ----------
    model : MPIModel
        Identified model in canonical form (``Σ w = 1``, ``ws_0 = 1``).
    fit_rmse_um : float
        RMS of ``y − model output`` over the fitted samples (µm).
    equation_rmse_um : float
        RMS residual of the linear least-squares problem (µm, in the inverse domain).
    n_samples, n_fit_samples : int
        Samples given and samples fitted (after the delay and the initial transient).
    first_fit_sample : int
        Index of the first fitted sample of ``y``.
    delay_samples : int
        Samples between an input and its effect in y that the fit assumed.
    output_thresholds_um : numpy.ndarray
        Output-side dead-zone thresholds h_j used in the fit (µm).
    active_constraints : int
        Number of invertibility bounds active at the solution.

    """

    model: MPIModel
    fit_rmse_um: float
    equation_rmse_um: float
    n_samples: int
    n_fit_samples: int
    first_fit_sample: int
    delay_samples: int
    output_thresholds_um: np.ndarray
    active_constraints: int

    def predict(self, u_v: np.ndarray) -> np.ndarray:
        """Model prediction of y for input u with the fit's delay and initial state (µm).

        The play state starts relaxed (:meth:`MPIModel.relaxed_state`); the first
        ``delay_samples`` outputs repeat the first prediction.
        """
        return predict_delayed(self.model, u_v, self.delay_samples)

    def report(self) -> dict[str, Any]:
        """Identification report as plain JSON-ready data."""
        return {
            "model": self.model.to_dict(),
            "fit_rmse_um": self.fit_rmse_um,
            "equation_rmse_um": self.equation_rmse_um,
            "n_samples": self.n_samples,
            "n_fit_samples": self.n_fit_samples,
            "first_fit_sample": self.first_fit_sample,
            "delay_samples": self.delay_samples,
            "output_thresholds_um": [float(v) for v in self.output_thresholds_um],
            "active_invertibility_bounds": self.active_constraints,
            "invertibility": self.model.invertibility_margins(),
        }


def predict_delayed(model: MPIModel, u_v: np.ndarray, delay_samples: int = 1) -> np.ndarray:
    """Predict measured positions ``y[k] = model(u)[k − delay]`` (µm) from the relaxed state.

    Parameters
    ----------
    model : MPIModel
        The hysteresis model.
    u_v : numpy.ndarray
        Applied input (V).
    delay_samples : int, default 1
        Samples between an input and its effect in y (1 for runs recorded by
        :func:`piezo_opt.closed_loop.simulate`).

    Returns
    -------
    numpy.ndarray
        Predicted positions (µm), same length as ``u_v``.

    """
    u = np.asarray(u_v, dtype=float)
    x = model.forward(u)
    if delay_samples <= 0:
        return x
    return np.concatenate([np.full(delay_samples, x[0]), x[:-delay_samples]])[: u.size]


def identify_mpi(
    u_v: Any,
    y_um: Any,
    *,
    n_play: int = DEFAULT_N_PLAY,
    n_dz: int = DEFAULT_N_DZ,
    thresholds_v: Any = None,
    output_thresholds_um: Any = None,
    delay_samples: int = 1,
    skip_transient: bool = True,
    min_partial_sum: float = 1e-3,
    lowpass_hz: float | None = None,
    fs_hz: float | None = None,
) -> MPIFit:
    """Identify an invertible MPI model from measured input and output.

    Thresholds come from the data range (:func:`default_play_thresholds`; output
    thresholds ``h_j = min y + j (max y − min y) / n_dz``), the weights from one bounded
    linear least-squares problem in the inverse dead-zone domain (see the module notes),
    with the invertibility conditions imposed as bounds on the partial sums (each
    ``≥ min_partial_sum`` times its natural scale). Any output offset is absorbed.

    Parameters
    ----------
    u_v : array_like, shape (N,)
        Applied input (V).
    y_um : array_like, shape (N,)
        Measured position (µm), noisy.
    n_play : int, default 7
        Play operators (with the linear one) when ``thresholds_v`` is not given.
    n_dz : int, default 3
        Dead zones (with the linear one) when ``output_thresholds_um`` is not given.
    thresholds_v : array_like, optional
        Play thresholds (V), ``r_0 = 0``, increasing.
    output_thresholds_um : array_like, optional
        Output-side dead-zone thresholds h_j (µm), increasing; h_0 is only a reference.
    delay_samples : int, default 1
        Samples between an input and its effect in y: y[k + delay] is paired with u[k].
        1 for runs recorded by :func:`piezo_opt.closed_loop.simulate` (and CSV files from
        :class:`~piezo_opt.io.RecordedRun`), where y[k] is the position before u[k] acts.
    skip_transient : bool, default True
        Fit only samples after the unknown initial play state is wiped out
        (:func:`wiped_out_index`); all samples if that never happens. The play state
        starts relaxed (a descent to 0 V, ``z_i = r_i``: a stage after reset or switched
        off) either way.
    min_partial_sum : float, default 1e-3
        Relative lower bound on the partial sums (invertibility margin).
    lowpass_hz : float, optional
        Filter both sides of the (linear) fit equation with a zero-phase 4th-order
        Butterworth low-pass at this frequency (Hz) before solving, so that dynamics in a
        record (a resonance excited by broadband content) do not bias the static model.
        Needs ``fs_hz``. Default: no filtering.
    fs_hz : float, optional
        Sample rate (Hz), needed with ``lowpass_hz``.

    Returns
    -------
    MPIFit
        The canonical model, fit RMSE (µm) and the fit details.

    Raises
    ------
    ValueError
        On mis-shaped or non-finite data, a constant input, an output falling with the
        input, too few samples, or non-increasing thresholds.

    """
    u, y, delay = _check_records(u_v, y_um, delay_samples)
    r = _play_thresholds(u, n_play, thresholds_v)
    # pair u[k] with y[k + delay]
    u_fit = u[: u.size - delay]
    y_fit = y[delay:]
    start = _first_fit_sample(u_fit, r, skip_transient)
    _check_rising(u_fit, y_fit)
    z = _play_regressors(u_fit, r)[start:]
    yf = y_fit[start:]
    n_par = r.size + n_dz + 1
    if yf.size < 2 * n_par:
        raise ValueError(f"too few samples to fit: {yf.size} for {n_par} parameters")
    h = _output_thresholds(yf, n_dz, output_thresholds_um)
    a_mat, b = _fit_equation(z, yf, h)
    a_eq, b_eq = _lowpass_equation(a_mat, b, lowpass_hz, fs_hz)
    slope = float(np.ptp(yf) / max(np.ptp(u_fit), 1e-12))
    coef, active = _solve_partial_sums(a_eq, b_eq, r.size, h.size, slope, min_partial_sum)
    n = r.size
    a = coef[:n]
    c = float(coef[n])
    beta = np.concatenate([[1.0], coef[n + 1 :]])
    eq_rmse = float(np.sqrt(np.mean((a_mat @ coef - b) ** 2)))
    model = _model_from_equation(r, a, c, h, beta)
    x_pred = model.forward(u_fit)
    fit_rmse = float(np.sqrt(np.mean((x_pred[start:] - yf) ** 2)))
    return MPIFit(
        model=model,
        fit_rmse_um=fit_rmse,
        equation_rmse_um=eq_rmse,
        n_samples=int(u.size),
        n_fit_samples=int(yf.size),
        first_fit_sample=int(start + delay),
        delay_samples=delay,
        output_thresholds_um=h,
        active_constraints=active,
    )


def _check_records(u_v: Any, y_um: Any, delay_samples: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Return input (V), output (µm) and delay checked: 1-D, equal length, finite."""
    u = np.asarray(u_v, dtype=float)
    y = np.asarray(y_um, dtype=float)
    if u.ndim != 1 or y.shape != u.shape:
        raise ValueError(f"u and y must be 1-D of equal length, got {u.shape} and {y.shape}")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise ValueError("u and y must be finite")
    delay = int(delay_samples)
    if delay < 0 or delay >= u.size:
        raise ValueError(f"delay_samples must be in [0, {u.size}), got {delay_samples}")
    return u, y, delay


def _play_thresholds(u: np.ndarray, n_play: int, thresholds_v: Any) -> np.ndarray:
    """Play thresholds (V): given, or :func:`default_play_thresholds` of the input range."""
    r = (
        default_play_thresholds(u, n_play)
        if thresholds_v is None
        else np.asarray(thresholds_v, dtype=float)
    )
    if r[0] != 0.0 or np.any(np.diff(r) <= 0):
        raise ValueError(f"thresholds_v must start at 0 V and increase strictly, got {r}")
    return r


def _first_fit_sample(u_fit: np.ndarray, r: np.ndarray, skip_transient: bool) -> int:
    """First fitted sample: after the initial play state is wiped out, if enough remain."""
    if skip_transient:
        idx = wiped_out_index(u_fit, float(r[-1]))
        if idx is not None and u_fit.size - idx >= max(10 * (r.size + 4), u_fit.size // 5):
            return idx
    return 0


def _check_rising(u_fit: np.ndarray, y_fit: np.ndarray) -> None:
    """Refuse a constant record or an output falling with the input."""
    if np.ptp(u_fit) == 0 or np.ptp(y_fit) == 0:
        raise ValueError("u or y is constant: no hysteresis can be identified")
    if np.corrcoef(u_fit, y_fit)[0, 1] <= 0:
        raise ValueError(
            "y does not increase with u (negative correlation): an MPI model needs a "
            "rising input-output map; check the sign of the sensor or of u"
        )


def _output_thresholds(yf: np.ndarray, n_dz: int, output_thresholds_um: Any) -> np.ndarray:
    """Output-side dead-zone thresholds h_j (µm): given, or ``n_dz`` even steps over y."""
    if output_thresholds_um is None:
        y_lo, y_hi = float(np.min(yf)), float(np.max(yf))
        if not y_hi > y_lo:
            raise ValueError("the output y is constant: no hysteresis can be identified")
        return y_lo + np.arange(n_dz) * (y_hi - y_lo) / n_dz
    h = np.asarray(output_thresholds_um, dtype=float)
    if h.ndim != 1 or h.size == 0 or np.any(np.diff(h) <= 0):
        raise ValueError(f"output_thresholds_um must increase strictly, got {h}")
    return h


def _fit_equation(z: np.ndarray, yf: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear fit equation ``Σ a_i z_i + c − Σ_{j≥1} β_j φ_j = y − h_0``, φ_j = max(y − h_j, 0).

    Returns the matrix (columns z, 1, −φ) and the right-hand side (µm).
    """
    phi = np.maximum(yf[:, None] - h[None, 1:], 0.0)
    a_mat = np.hstack([z, np.ones((yf.size, 1)), -phi])
    return a_mat, yf - h[0]


def _lowpass_equation(
    a_mat: np.ndarray, b: np.ndarray, lowpass_hz: float | None, fs_hz: float | None
) -> tuple[np.ndarray, np.ndarray]:
    """Both sides of the fit equation, zero-phase low-passed at ``lowpass_hz`` if given."""
    if lowpass_hz is None:
        return a_mat, b
    if fs_hz is None or not 0 < lowpass_hz < fs_hz / 2:
        raise ValueError(f"lowpass_hz = {lowpass_hz} needs fs_hz and must lie in (0, fs/2)")
    sos = signal.butter(4, lowpass_hz, fs=fs_hz, output="sos")
    return signal.sosfiltfilt(sos, a_mat, axis=0), signal.sosfiltfilt(sos, b)


def _partial_sum_map(n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Linear map ``[a, c, β] = T x + t0`` from the partial-sum variables of the fit.

    x holds the play partial sums s (n), the offset c and the inverse dead-zone partial
    sums B_1.. (m − 1), with B_0 = 1.
    """
    t_mat = np.zeros((n + 1 + m - 1, n + 1 + m - 1))
    t0 = np.zeros(n + 1 + m - 1)
    for i in range(n):
        t_mat[i, i] = 1.0
        if i > 0:
            t_mat[i, i - 1] = -1.0
    t_mat[n, n] = 1.0
    for j in range(1, m):
        col = n + j
        t_mat[col, col] = 1.0
        if j > 1:
            t_mat[col, col - 1] = -1.0
        else:
            t0[col] = -1.0
    return t_mat, t0


def _solve_partial_sums(
    a_eq: np.ndarray, b_eq: np.ndarray, n: int, m: int, slope: float, min_partial_sum: float
) -> tuple[np.ndarray, int]:
    """Solve the fit for the partial sums under the invertibility bounds (BVLS).

    The play partial sums are bounded below by ``min_partial_sum · slope`` (µm/V), the
    inverse dead-zone ones by ``min_partial_sum``; columns are scaled to unit norm.

    Returns
    -------
    coef : numpy.ndarray
        ``[a, c, β_1..]``: play weights, offset and inverse dead-zone weights.
    active : int
        Number of bounds active at the solution.
    """
    t_mat, t0 = _partial_sum_map(n, m)
    a_x = a_eq @ t_mat
    b_x = b_eq - a_eq @ t0
    lower = np.concatenate(
        [
            np.full(n, min_partial_sum * slope),
            [-np.inf],
            np.full(m - 1, min_partial_sum),
        ]
    )
    scale = np.linalg.norm(a_x, axis=0)
    scale[scale == 0] = 1.0
    sol = lsq_linear(
        a_x / scale,
        b_x,
        bounds=(lower * scale, np.full(lower.size, np.inf)),
        method="bvls",
        tol=1e-14,
    )
    x = sol.x / scale
    active = int(np.sum(np.isclose(x, lower, rtol=1e-9, atol=0) & np.isfinite(lower)))
    return t_mat @ x + t0, active


def _play_regressors(u: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Play outputs for every sample from the relaxed state ``z = r`` (V), shape (N, n)."""
    z = r.copy()
    out = np.empty((u.size, r.size))
    for k, uk in enumerate(u.tolist()):
        z = play_update(z, uk, r)
        out[k] = z
    return out


def _model_from_equation(
    r: np.ndarray, a: np.ndarray, c: float, h: np.ndarray, beta: np.ndarray
) -> MPIModel:
    """Canonical forward model from ``Σ a_i z_i + c = (y − h_0) + Σ β_j max(y − h_j, 0)``."""
    s = float(a.sum())
    bsum = np.cumsum(beta)
    # kinks of the inverse dead zones in q = Σ a z + c (µm): δ_j = S'(h_j)
    delta = np.array([np.dot(beta[:j], h[j] - h[:j]) for j in range(h.size)])
    ws = np.empty_like(beta)
    ws[0] = 1.0 / beta[0]
    ws[1:] = -beta[1:] / (bsum[1:] * bsum[:-1])
    return MPIModel(
        thresholds_v=r,
        weights=a / s,
        dz_thresholds_v=(delta - c) / s,
        dz_weights=ws / ws[0],
        gain_um=s * ws[0],
        offset_um=float(h[0]),
    )


# ------------------------------------------------------------------------------------------
# feedforward
# ------------------------------------------------------------------------------------------
def preview_reference(trajectory: Trajectory, shift_s: float) -> np.ndarray:
    """Return the reference shifted ahead by ``shift_s`` (s), ``r(t + shift)`` (µm).

    A Taylor series in the trajectory's analytic derivatives up to the jerk.
    """
    h = float(shift_s)
    return trajectory.r + h * trajectory.v + h**2 / 2 * trajectory.a + h**3 / 6 * trajectory.jerk


class MPIFeedforward:
    """Inverse-MPI feedforward: ``u_ff = clip(MPI⁻¹(r(t + delay)), u_min, u_max)`` (V).

    The reference is previewed by the delay the model was identified with (one sample for
    closed-loop records, where y[k] is the position before u[k] acts) so that the position
    after the sample equals the reference. The inverse starts in the relaxed state (a
    descent to 0 V), the state of a stage after ``reset``.

    Parameters
    ----------
    model : MPIModel
        Identified hysteresis model.
    delay_samples : int, default 1
        Preview in samples.
    u_limits_v : tuple of float, default (0.0, 10.0)
        Clipping of the output (V).

    """

    def __init__(
        self,
        model: MPIModel,
        *,
        delay_samples: int = 1,
        u_limits_v: tuple[float, float] = U_RANGE_V,
    ) -> None:
        if not isinstance(model, MPIModel):
            raise TypeError(f"model must be an MPIModel, got {type(model).__name__}")
        self.model = model
        self.delay_samples = int(delay_samples)
        self.u_limits_v = (float(u_limits_v[0]), float(u_limits_v[1]))

    def feedforward(self, trajectory: Trajectory) -> np.ndarray:
        """Feedforward control for a trajectory (V), one value per sample."""
        x = preview_reference(trajectory, self.delay_samples / trajectory.fs_hz)
        return np.clip(self.model.inverse(x), *self.u_limits_v)
