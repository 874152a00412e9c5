"""The loop a learning filter is designed over, as a file: plant models and controller (JSON).

A :class:`LearningLoop` holds the discrete models of a user's loop at the run's sample time:
plant models u (V) → y (µm), nominal first, and the feedback controller e (µm) → u (V). It
is saved as JSON (kind ``'learning_loop'``, schema-versioned, no code on load) and read by
``piezo-opt learn --loop LOOP.json`` (:mod:`piezo_opt.learning.recorded`);
:meth:`LearningLoop.for_stage` writes the built-in stage's.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import control
import numpy as np

from piezo_opt.control.design import design_for_stage
from piezo_opt.control.pid import controller_tf
from piezo_opt.io import load_json, write_json
from piezo_opt.learning.filter import LearningFilter, design_learning_filter
from piezo_opt.learning.ilc import identified_loop_models

__all__ = ["LOOP_KIND", "LearningLoop"]

#: ``kind`` of a saved :class:`LearningLoop` file.
LOOP_KIND = "learning_loop"


def _lti_to_dict(sys: Any) -> dict[str, Any]:
    """Return a discrete SISO LTI as plain data: state space ``A, B, C, D`` or ``num, den``."""
    if isinstance(sys, control.TransferFunction):
        return {
            "type": "tf",
            "num": np.asarray(sys.num[0][0], dtype=float).tolist(),
            "den": np.asarray(sys.den[0][0], dtype=float).tolist(),
        }
    ss = control.ss(sys)
    return {
        "type": "ss",
        "A": np.asarray(ss.A, dtype=float).tolist(),
        "B": np.asarray(ss.B, dtype=float).tolist(),
        "C": np.asarray(ss.C, dtype=float).tolist(),
        "D": np.asarray(ss.D, dtype=float).tolist(),
    }


def _numbers(name: str, value: Any, ndim: int) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float, ndmin=ndim)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must hold numbers, got {value!r}") from None
    if arr.ndim != ndim or arr.size == 0:
        raise ValueError(f"{name} must be a non-empty {ndim}-D list of numbers")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def _lti_from_dict(name: str, data: Any, dt: float) -> Any:
    """Rebuild a discrete SISO LTI (sample time ``dt`` s) from :func:`_lti_to_dict` data."""
    if not isinstance(data, dict) or data.get("type") not in ("ss", "tf"):
        raise ValueError(f"{name} must be an object with type 'ss' (A, B, C, D) or 'tf' (num, den)")
    try:
        if data["type"] == "tf":
            num = _numbers(f"{name}.num", data["num"], 1)
            den = _numbers(f"{name}.den", data["den"], 1)
            if den[0] == 0:
                raise ValueError(f"{name}.den: the leading coefficient is 0")
            if num.size > den.size:
                raise ValueError(f"{name}: more zeros than poles (not causal)")
            sys = control.tf(num, den, dt)
        else:
            a = _numbers(f"{name}.A", data["A"], 2)
            b = _numbers(f"{name}.B", data["B"], 2)
            c = _numbers(f"{name}.C", data["C"], 2)
            d = _numbers(f"{name}.D", data["D"], 2)
            sys = control.ss(a, b, c, d, dt)
    except KeyError as exc:
        raise ValueError(f"{name} lacks {exc.args[0]!r}") from None
    except (TypeError, np.linalg.LinAlgError) as exc:
        raise ValueError(f"{name}: not a valid model ({exc})") from None
    except ValueError as exc:
        if str(exc).startswith(name):
            raise
        raise ValueError(f"{name}: not a valid model ({exc})") from None
    if sys.ninputs != 1 or sys.noutputs != 1:
        raise ValueError(f"{name} must be SISO, got {sys.noutputs}×{sys.ninputs}")
    return sys


@dataclass(frozen=True, eq=False)
class LearningLoop:
    """The loop a learning filter is designed over: plant models and the feedback controller.

    Parameters
    ----------
    dt_s : float
        Sample period of the loop (s); a run must be sampled at it.
    plant_models : sequence of control.LTI
        Discrete SISO models u (V) → y (µm) at ``dt_s``, nominal first (e.g. identified at
        several operating points); the filter contracts on every one of them.
    controller : control.LTI
        The discrete feedback controller e = r − y (µm) → u_fb (V) at ``dt_s``.
    labels : sequence of str, optional
        A name per plant model (default ``model0``, ``model1``, …).
    gammas : sequence of float, default (1.0, 0.5)
        Candidate learning gains γ (-) of
        :func:`~piezo_opt.learning.filter.design_learning_filter`.
    margin : float, default 0.9
        Largest allowed predicted contraction (-).

    Notes
    -----
    Saved as JSON (kind ``'learning_loop'``): ``dt_s``, ``plant_models`` (a list of
    ``{"label", "type": "ss", "A", "B", "C", "D"}`` or ``{"label", "type": "tf", "num",
    "den"}``, polynomial coefficients in descending powers of z), ``controller`` (the same
    form), ``gammas`` and ``margin``.
    """

    dt_s: float
    plant_models: tuple[Any, ...]
    controller: Any
    labels: tuple[str, ...] = ()
    gammas: tuple[float, ...] = (1.0, 0.5)
    margin: float = 0.9
    _fs: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        dt = float(self.dt_s)
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt_s must be a finite sample period > 0 s, got {self.dt_s!r}")
        models = tuple(self.plant_models)
        if not models:
            raise ValueError("plant_models must hold at least one model (the nominal first)")
        labels = tuple(self.labels) or tuple(f"model{i}" for i in range(len(models)))
        if len(labels) != len(models):
            raise ValueError(f"{len(labels)} labels for {len(models)} plant models")
        object.__setattr__(self, "dt_s", dt)
        object.__setattr__(self, "plant_models", models)
        object.__setattr__(self, "labels", labels)
        object.__setattr__(self, "gammas", tuple(float(g) for g in self.gammas))
        object.__setattr__(self, "margin", float(self.margin))
        object.__setattr__(self, "_fs", 1.0 / dt)

    @property
    def fs_hz(self) -> float:
        """Sample rate ``1 / dt_s`` (Hz)."""
        return self._fs

    def design_filter(self, n_period: int) -> tuple[LearningFilter, dict[str, Any]]:
        """Design the learning filter for a period of ``n_period`` samples over the models.

        Returns the filter and its report
        (:func:`~piezo_opt.learning.filter.design_learning_filter`).
        """
        return design_learning_filter(
            list(self.plant_models),
            self.controller,
            self.fs_hz,
            n_period,
            gammas=self.gammas,
            margin=self.margin,
        )

    def to_dict(self) -> dict[str, Any]:
        """Return the loop as plain JSON-ready data (the layout of the class notes)."""
        return {
            "dt_s": self.dt_s,
            "plant_models": [
                {"label": lab, **_lti_to_dict(m)}
                for lab, m in zip(self.labels, self.plant_models, strict=True)
            ],
            "controller": _lti_to_dict(self.controller),
            "gammas": list(self.gammas),
            "margin": self.margin,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LearningLoop:
        """Rebuild a loop from :meth:`to_dict` data.

        Raises
        ------
        ValueError
            Naming the missing or invalid entry.
        """
        for key in ("dt_s", "plant_models", "controller"):
            if key not in data:
                raise ValueError(f"the learning loop lacks {key!r}")
        try:
            dt = float(data["dt_s"])
        except (TypeError, ValueError):
            raise ValueError(f"dt_s must be a number (s), got {data['dt_s']!r}") from None
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt_s must be a finite sample period > 0 s, got {data['dt_s']!r}")
        items = data["plant_models"]
        if not isinstance(items, list) or not items:
            raise ValueError("plant_models must be a non-empty list of models")
        models = [_lti_from_dict(f"plant_models[{i}]", m, dt) for i, m in enumerate(items)]
        labels = [str(m.get("label", f"model{i}")) for i, m in enumerate(items)]
        return cls(
            dt_s=dt,
            plant_models=tuple(models),
            controller=_lti_from_dict("controller", data["controller"], dt),
            labels=tuple(labels),
            gammas=tuple(data.get("gammas", (1.0, 0.5))),
            margin=float(data.get("margin", 0.9)),
        )

    def save(self, path: str | os.PathLike) -> Path:
        """Write the loop as JSON (kind ``'learning_loop'``, schema version), atomically."""
        return write_json(path, self.to_dict(), kind=LOOP_KIND)

    @classmethod
    def load(cls, path: str | os.PathLike) -> LearningLoop:
        """Read a loop written by :meth:`save` (or ``piezo-opt learn --write-loop``).

        Raises
        ------
        ValueError
            For a file that is not such a loop, naming the file and the problem.
        """
        return load_json(
            path,
            LOOP_KIND,
            cls.from_dict,
            what="a learning loop",
            writer="`piezo-opt learn --write-loop`",
        )

    @classmethod
    def for_stage(cls, stage: Any, *, seed: int | None = 0) -> LearningLoop:
        """Return the loop of a built-in stage: its identified models and designed controller.

        The models are those the in-process learner designs its filter over by default
        (:func:`~piezo_opt.learning.ilc.identified_loop_models`, the stage as a black box);
        the controller is :func:`~piezo_opt.control.design.design_for_stage`'s.

        Parameters
        ----------
        stage : PiezoStage
            The stage.
        seed : int, optional
            Seed of the identification experiments.
        """
        models = identified_loop_models(stage, seed=seed)
        ctrl = controller_tf(design_for_stage(stage).gains)
        return cls(dt_s=1.0 / stage.fs, plant_models=tuple(models), controller=ctrl)
