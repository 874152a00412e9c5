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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from piezo_opt.baselines.hammerstein import HammersteinModel, identify_hammerstein
from piezo_opt.baselines.mpi import MPIModel
from piezo_opt.baselines.mpi_fit import identify_mpi, predict_delayed
from piezo_opt.io import RecordedRun, read_json, read_run_csv
from piezo_opt.paper import U_RANGE_V
from piezo_opt.progress import task

__all__ = [
    "MODEL_KINDS",
    "RecordedIdentification",
    "identify_recorded",
    "load_model",
]


#: JSON ``kind`` of each model type.
MODEL_KINDS: dict[str, str] = {"mpi": "mpi_model", "hammerstein": "hammerstein_model"}


@dataclass(frozen=True)
class RecordedIdentification:
    """A model identified from a recorded run (:func:`identify_recorded`).

    Attributes
    ----------
    model_type : {'mpi', 'hammerstein'}
        The kind of model.
    model : MPIModel or HammersteinModel
        The identified model.
    data : dict
        The record fitted: ``file``, ``n_samples``, ``fs_hz`` (Hz), the timestamp jitter
        (max and RMS, fraction of the sample period).
    fit_rmse_um : float
        RMSE of the model on the record fitted (µm).
    identification : dict
        The fit's report.
    dynamics_data : dict or None
        Hammerstein only: the broadband record of the linear part (``file``,
        ``n_samples``), when one was given.
    validation_rmse_um : float or None
        RMSE on the validation record (µm), when one was given ...
    validation : dict or None
        ... and that record (``file``, ``n_samples``).
    """

    model_type: str
    model: MPIModel | HammersteinModel
    data: dict[str, Any]
    fit_rmse_um: float
    identification: dict[str, Any]
    dynamics_data: dict[str, Any] | None = None
    validation_rmse_um: float | None = None
    validation: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        """Return the JSON payload ``piezo-opt identify`` writes (:func:`load_model` reads it)."""
        out: dict[str, Any] = {
            "model_type": self.model_type,
            "data": self.data,
            "fit_rmse_um": self.fit_rmse_um,
            "identification": self.identification,
        }
        if self.dynamics_data is not None:
            out["dynamics_data"] = self.dynamics_data
        out["model"] = self.model.to_dict()
        if self.validation is not None:
            out["validation_rmse_um"] = self.validation_rmse_um
            out["validation"] = self.validation
        return out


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
) -> RecordedIdentification:
    """Identify an MPI or Hammerstein model from a recorded run (CSV).

    Parameters
    ----------
    data : str or os.PathLike
        Recorded run (CSV of :func:`piezo_opt.io.read_run_csv`).
    model : {'mpi', 'hammerstein'}, default 'mpi'
        Static hysteresis, or hysteresis followed by linear dynamics.
    validate : str or os.PathLike, optional
        Another recorded run: the result gets the model's RMSE on it (µm).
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
    RecordedIdentification
        The model, its fit RMSE (µm) and report and, with ``validate``, its validation RMSE
        (µm); ``to_dict()`` is the JSON payload.

    Raises
    ------
    ValueError
        For an unknown model, bad limits, ``dynamics_data`` without a Hammerstein model, or
        a non-finite RMSE.
    """
    if model not in MODEL_KINDS:
        raise ValueError(f"model must be one of {tuple(MODEL_KINDS)}, got {model!r}")
    limits = tuple(u_limits_v or U_RANGE_V)
    if not limits[0] < limits[1]:
        raise ValueError(f"--u-limits-v must be LOW HIGH with LOW < HIGH, got {limits}")
    run, val, dyn = _read_runs(data, validate, dynamics_data, model, limits, quiet)
    u, fs, d = run.u_v, run.fs_hz, delay_samples
    opts: dict[str, Any] = {"n_play": n_play, "n_dz": n_dz, "delay_samples": d}
    if lowpass_hz is not None:
        opts.update(lowpass_hz=lowpass_hz, fs_hz=fs)
    info = {
        "file": str(data),
        "n_samples": int(u.size),
        "fs_hz": fs,
        "timestamp_jitter_max": run.clock.jitter_max,
        "timestamp_jitter_rms": run.clock.jitter_rms,
    }
    fitted, fit_rmse, report = _fit(model, run, dyn, opts, quiet)
    dyn_info = None
    if dyn is not None:
        dyn_info = {"file": str(dynamics_data), "n_samples": dyn.t_s.size}
    val_rmse, val_info = None, None
    if val is not None:
        val_rmse = _validation_rmse(fitted, val, d)
        val_info = {"file": str(validate), "n_samples": int(val.t_s.size)}
    for key, value in (("fit_rmse_um", fit_rmse), ("validation_rmse_um", val_rmse)):
        if value is not None and not math.isfinite(value):
            raise ValueError(f"the identified model gives a non-finite {key}")
    return RecordedIdentification(
        model_type=model,
        model=fitted,
        data=info,
        fit_rmse_um=fit_rmse,
        identification=report,
        dynamics_data=dyn_info,
        validation_rmse_um=val_rmse,
        validation=val_info,
    )


def _read_runs(
    data: str | os.PathLike,
    validate: str | os.PathLike | None,
    dynamics_data: str | os.PathLike | None,
    model: str,
    limits: tuple[float, ...],
    quiet: bool,
) -> tuple[RecordedRun, RecordedRun | None, RecordedRun | None]:
    """Read the identification run, the validation run and the dynamics run (if given)."""
    with task(f"reading {data}", quiet=quiet):
        run = read_run_csv(data, u_limits_v=limits)
    if not quiet:
        print(f"  {run.clock.describe()}", file=sys.stderr, flush=True)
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
    return run, val, dyn


def _fit(
    model: str,
    run: RecordedRun,
    dyn: RecordedRun | None,
    opts: dict[str, Any],
    quiet: bool,
) -> tuple[MPIModel | HammersteinModel, float, dict[str, Any]]:
    """Identify the model on ``run``: the model, its fit RMSE (µm) and its report."""
    u, y, fs = run.u_v, run.y_um, run.fs_hz
    if model == "mpi":
        with task(f"identifying an MPI model from {u.size} samples", quiet=quiet):
            fit = identify_mpi(u, y, **opts)
        return fit.model, fit.fit_rmse_um, fit.report()
    with task(f"identifying a Hammerstein model from {u.size} samples", quiet=quiet):
        hfit = identify_hammerstein(
            u,
            y,
            fs,
            u_dynamic_v=None if dyn is None else dyn.u_v,
            y_dynamic_um=None if dyn is None else dyn.y_um,
            **opts,
        )
    first = opts["delay_samples"]
    fit_rmse = _rmse(hfit.model.predict(u, fs)[first:], y[first:])
    return hfit.model, fit_rmse, hfit.report()


def _validation_rmse(
    fitted: MPIModel | HammersteinModel, val: RecordedRun, delay_samples: int
) -> float:
    """Return the model's RMSE on the validation run (µm), the first samples left out."""
    if isinstance(fitted, MPIModel):
        pred = predict_delayed(fitted, val.u_v, delay_samples)
    else:
        pred = fitted.predict(val.u_v, val.fs_hz)
    return _rmse(pred[delay_samples:], val.y_um[delay_samples:])
