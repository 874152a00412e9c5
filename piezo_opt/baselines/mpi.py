"""Modified Prandtl–Ishlinskii (MPI) hysteresis: model and analytic inverse.

Model (Kuhnen), input u in V, output y in µm::

    z_i(k) = max(u(k) − r_i, min(u(k) + r_i, z_i(k−1)))        play operators, r_0 = 0
    p(k)   = Σ_i w_i z_i(k)                                     (V)
    Γ(k)   = ws_0 (p − d_0) + Σ_{j≥1} ws_j max(p − d_j, 0)       one-sided dead zones (V)
    y(k)   = offset_um + gain_um · Γ(k)                          (µm)

The first dead zone acts linearly: it equals Kuhnen's one-sided ``ws_0 max(p − d_0, 0)``
for ``p ≥ d_0`` (where the built-in stage always works, ``d_0 = 0`` and ``p ≥ 0``) and
extends the model invertibly below ``d_0``. The built-in stage's hysteresis is exactly such a
model: ``y = k (Γ − Γ_0)`` is ``gain_um = k``, ``offset_um = −k Γ_0``
(:meth:`MPIModel.from_stage_params`, for tests only — the baselines are identified from data,
:mod:`piezo_opt.baselines.mpi_fit`).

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

from piezo_opt.plant.hysteresis import deadzone_superposition, play_update

__all__ = [
    "MPIModel",
    "check_invertible",
    "default_play_thresholds",
    "mpi_forward_step",
    "mpi_inverse_step",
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
        params : piezo_opt.plant.params.StageParams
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
        map unchanged; this is the canonical form that
        :func:`~piezo_opt.baselines.mpi_fit.identify_mpi` returns.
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
# model size and play thresholds from data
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
