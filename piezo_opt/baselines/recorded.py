"""Identification of an MPI or Hammerstein model from a recorded run (``piezo-opt identify``).

The record is a CSV as read by :func:`piezo_opt.io.read_run_csv` (columns ``t_s, r_um,
u_ff_v, u_fb_v, y_um``); the applied input is ``u = u_ff + u_fb`` (V) and y the measured
position (µm), with y[k] the position before u[k] acts (the convention of
:func:`piezo_opt.closed_loop.simulate`; ``delay_samples`` changes it). Thresholds come
from the data range and any output offset is absorbed, so a record from a real actuator
works as well as a simulated one. :func:`identify_recorded` returns the model as JSON data
(written with a schema version, no pickle) with ``fit_rmse_um`` and, with ``validate``,
``validation_rmse_um``: the model run on the other record's input and compared with its
measured output. :func:`load_model` reads a written model back.
"""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from piezo_opt.baselines.hammerstein import HammersteinModel, identify_hammerstein
from piezo_opt.baselines.mpi import MPIModel
from piezo_opt.baselines.mpi_fit import identify_mpi, predict_delayed
from piezo_opt.io import read_json, read_run_csv
from piezo_opt.paper import U_RANGE_V
from piezo_opt.progress import task

__all__ = [
    "MODEL_KINDS",
    "identify_recorded",
    "load_model",
]


#: JSON ``kind`` of each model type.
MODEL_KINDS: dict[str, str] = {"mpi": "mpi_model", "hammerstein": "hammerstein_model"}


def load_model(path: str | Path) -> MPIModel | HammersteinModel:
    """Load a model written by ``piezo-opt identify``.

    Parameters
    ----------
    path : str or pathlib.Path
        JSON file.

    Returns
    -------
    MPIModel or HammersteinModel
        The model, validated (invertibility included).

    Raises
    ------
    ValueError
        If the file is not JSON, has another schema version, holds another kind of data
        (e.g. a benchmark or a feedback design) or an invalid model; the message names the
        file and what was found.
    OSError
        If the file cannot be read.

    """
    path = Path(path)
    data = read_json(
        path, tuple(MODEL_KINDS.values()), what="a baseline model", writer="`piezo-opt identify`"
    )
    kind = data["kind"]
    if "model" not in data:
        raise ValueError(f"{path}: the {kind} file has no 'model' entry")
    try:
        if kind == MODEL_KINDS["mpi"]:
            return MPIModel.from_dict(data["model"])
        return HammersteinModel.from_dict(data["model"])
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: invalid {kind}: {exc}") from None


def _rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)))


def identify_recorded(
    data: str | os.PathLike,
    *,
    model: str = "mpi",
    validate: str | os.PathLike | None = None,
    dynamics_data: str | os.PathLike | None = None,
    n_play: int = 7,
    n_dz: int = 3,
    delay_samples: int = 1,
    lowpass_hz: float | None = None,
    u_limits_v: tuple[float, float] = U_RANGE_V,
    quiet: bool = False,
) -> dict[str, Any]:
    """Identify an MPI or Hammerstein model from a recorded run (CSV).

    Parameters
    ----------
    data : str or os.PathLike
        Recorded run (CSV of :func:`piezo_opt.io.read_run_csv`).
    model : {'mpi', 'hammerstein'}, default 'mpi'
        Static hysteresis, or hysteresis followed by linear dynamics.
    validate : str or os.PathLike, optional
        Another recorded run: the payload gets the model's RMSE on it (µm).
    dynamics_data : str or os.PathLike, optional
        Hammerstein only: a broadband record for the linear part (default ``data``).
    n_play, n_dz : int, default 7, 3
        Play operators and dead zones.
    delay_samples : int, default 1
        Samples between u and its effect in y.
    lowpass_hz : float, optional
        Low-pass the static fit equation at this frequency (Hz).
    u_limits_v : (float, float), default (0, 10)
        Admissible range of u_ff + u_fb (V).
    quiet : bool, default False
        No progress messages on standard error.

    Returns
    -------
    dict
        The JSON payload: ``model_type``, ``data``, ``fit_rmse_um``, ``identification``,
        ``model`` and, with ``validate``, ``validation_rmse_um`` and ``validation``.
    """
    if model not in MODEL_KINDS:
        raise ValueError(f"model must be one of {tuple(MODEL_KINDS)}, got {model!r}")
    limits = tuple(u_limits_v or U_RANGE_V)
    if not limits[0] < limits[1]:
        raise ValueError(f"--u-limits-v must be LOW HIGH with LOW < HIGH, got {limits}")
    with task(f"reading {data}", quiet=quiet):
        run = read_run_csv(data, u_limits_v=limits)
    clock = run.clock
    if not quiet:
        print(f"  {clock.describe()}", file=sys.stderr, flush=True)
    val = None
    if validate is not None:
        with task(f"reading {validate}", quiet=quiet):
            val = read_run_csv(validate, u_limits_v=limits)
    dyn = None
    if dynamics_data is not None:
        if model != "hammerstein":
            raise ValueError("--dynamics-data is only used with --model hammerstein")
        with task(f"reading {dynamics_data}", quiet=quiet):
            dyn = read_run_csv(dynamics_data, u_limits_v=limits)
    u, y, fs = run.u_v, run.y_um, run.fs_hz
    d = delay_samples
    opts: dict[str, Any] = {"n_play": n_play, "n_dz": n_dz, "delay_samples": d}
    if lowpass_hz is not None:
        opts.update(lowpass_hz=lowpass_hz, fs_hz=fs)
    payload: dict[str, Any] = {
        "model_type": model,
        "data": {
            "file": str(data),
            "n_samples": int(u.size),
            "fs_hz": fs,
            "timestamp_jitter_max": clock.jitter_max,
            "timestamp_jitter_rms": clock.jitter_rms,
        },
    }
    if model == "mpi":
        with task(f"identifying an MPI model from {u.size} samples", quiet=quiet):
            fit = identify_mpi(u, y, **opts)
        fitted: MPIModel | HammersteinModel = fit.model
        payload["fit_rmse_um"] = fit.fit_rmse_um
        payload["identification"] = fit.report()
    else:
        with task(f"identifying a Hammerstein model from {u.size} samples", quiet=quiet):
            hfit = identify_hammerstein(
                u,
                y,
                fs,
                u_dynamic_v=None if dyn is None else dyn.u_v,
                y_dynamic_um=None if dyn is None else dyn.y_um,
                **opts,
            )
        fitted = hfit.model
        first = d
        payload["fit_rmse_um"] = _rmse(fitted.predict(u, fs)[first:], y[first:])
        payload["identification"] = hfit.report()
        if dyn is not None:
            payload["dynamics_data"] = {"file": str(dynamics_data), "n_samples": dyn.t_s.size}
    payload["model"] = fitted.to_dict()
    if val is not None:
        if isinstance(fitted, MPIModel):
            pred = predict_delayed(fitted, val.u_v, d)
        else:
            pred = fitted.predict(val.u_v, val.fs_hz)
        payload["validation_rmse_um"] = _rmse(pred[d:], val.y_um[d:])
        payload["validation"] = {"file": str(validate), "n_samples": int(val.t_s.size)}
    for key in ("fit_rmse_um", "validation_rmse_um"):
        if key in payload and not math.isfinite(payload[key]):
            raise ValueError(f"the identified model gives a non-finite {key}")
    return payload
