"""The robustness study's nominal controllers: :class:`NominalBundle`, :func:`nominal_bundle`."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from piezo_opt.control.design import FeedbackDesign
from piezo_opt.learning.filter import LearningFilter
from piezo_opt.learning.ilc import filter_for_trajectory
from piezo_opt.models.network import RBFNetwork
from piezo_opt.plant.params import StageParams
from piezo_opt.signals import trajectories
from piezo_opt.studies.reproduce import prepare, table3, table3_metrics
from piezo_opt.studies.robustness.config import FIXED_FEEDFORWARD, RobustnessConfig, freq_key

__all__ = ["NominalBundle", "nominal_bundle"]


@dataclass(frozen=True)
class NominalBundle:
    """The Table III controllers, designed and trained once on the nominal stage.

    Plain data that pickles cheaply to every worker: fixed feedforward signals are
    precomputed per frequency because the nominal controllers do not change per unit.

    Attributes
    ----------
    nominal : StageParams
        The nominal stage.
    design : FeedbackDesign
        The loop designed on the nominal stage (:func:`~piezo_opt.control.design.design_for_stage`).
    freqs_hz : tuple of float
        Frequencies of the precomputed feedforwards (Hz).
    feedforward_v : dict
        ``feedforward_v[controller][f"{f:g}"]``: the feedforward signal (V) of IFF, IFF+FB and
        OfflineRBFNN+FB on the Table III sine at f.
    network : dict
        The offline network, :meth:`RBFNetwork.to_dict` form.
    nominal_metrics : dict
        ``[controller][f"{f:g}"] = {e_max_um, e_rms_um}`` on the nominal stage (µm).
    seed : int
        Seed the bundle was made with.
    learning_filters : dict
        ``learning_filters[f"{f:g}"]``: the robust learning filter for one period of the
        online sine at f, designed once over the nominal loop's model set, in
        :meth:`LearningFilter.to_dict` form (workers do not redesign it).
    filter_reports : dict
        ``filter_reports[f"{f:g}"]``: its γ, ``Q`` cut-off (Hz) and the largest predicted
        contraction over the model set (-).
    """

    nominal: StageParams
    design: FeedbackDesign
    freqs_hz: tuple[float, ...]
    feedforward_v: dict[str, dict[str, np.ndarray]]
    network: dict[str, Any]
    nominal_metrics: dict[str, dict[str, dict[str, float]]]
    seed: int
    learning_filters: dict[str, dict[str, Any]] = field(default_factory=dict)
    filter_reports: dict[str, dict[str, float]] = field(default_factory=dict)

    def fingerprint(self) -> str:
        """SHA-256 of the controllers' data: a resumed sweep must use the same controllers.

        Covers what determines the results (the network's parameters, the loop design, the
        feedforward signals), not the training's fit report (it holds a wall time).
        """
        h = hashlib.sha256()
        network = {k: v for k, v in self.network.items() if k != "fit_report"}
        h.update(json.dumps(network, sort_keys=True).encode())
        h.update(json.dumps(self.design.to_dict(), sort_keys=True, default=str).encode())
        h.update(json.dumps(self.learning_filters, sort_keys=True).encode())
        for name in sorted(self.feedforward_v):
            for f in sorted(self.feedforward_v[name]):
                h.update(f"{name}/{f}".encode())
                h.update(np.ascontiguousarray(self.feedforward_v[name][f]).tobytes())
        return h.hexdigest()

    def network_model(self) -> RBFNetwork:
        """Return a fresh copy of the nominal offline network."""
        return RBFNetwork.from_dict(self.network)

    def learning_filter(self, freq_hz: float) -> LearningFilter:
        """Return the robust learning filter of the online sine at ``freq_hz`` (Hz).

        Raises
        ------
        ValueError
            If the bundle has no filter for that frequency.
        """
        key = freq_key(freq_hz)
        if key not in self.learning_filters:
            have = ", ".join(self.learning_filters) or "none"
            raise ValueError(f"the bundle has no learning filter for {key} Hz (has: {have})")
        return LearningFilter.from_dict(self.learning_filters[key])


def nominal_bundle(
    config: RobustnessConfig, *, progress: Callable[[str], None] | None = None
) -> NominalBundle:
    """Design, identify and train every Table III controller on the nominal stage.

    Parameters
    ----------
    config : RobustnessConfig
        Uses ``seed``, ``freqs_hz``, ``quick`` and, with online learning, ``online_freqs_hz``
        and ``online_periods`` (one learning filter per online frequency).
    progress : callable, optional
        Receives one line per step.

    Returns
    -------
    NominalBundle
        Same seed, same bundle (the fingerprint is compared on resume).
    """
    ctx = prepare(
        None, freqs_hz=config.freqs_hz, seed=config.seed, quick=config.quick, progress=progress
    )
    stage = ctx.plant
    ff: dict[str, dict[str, np.ndarray]] = {name: {} for name in FIXED_FEEDFORWARD}
    for f in config.freqs_hz:
        traj = trajectories.sine(f, fs_hz=stage.fs)
        ff["IFF"][freq_key(f)] = np.asarray(ctx.baselines.iff.feedforward(traj), dtype=float)
        ff["IFF+FB"][freq_key(f)] = np.asarray(ctx.baselines.iff_fb.feedforward(traj), dtype=float)
        ff["OfflineRBFNN+FB"][freq_key(f)] = np.asarray(ctx.network.feedforward(traj), dtype=float)
    metrics = table3_metrics(table3(ctx, config.freqs_hz)).to_dict()
    filters: dict[str, dict[str, Any]] = {}
    reports: dict[str, dict[str, float]] = {}
    for f in config.online_freqs_hz if config.online_runs else ():
        traj = trajectories.sine(f, n_periods=config.online_periods, fs_hz=stage.fs)
        # one robust filter over the loop design's model set (the unit-to-unit variation,
        # mode ±20 %): a filter identified on the nominal unit (reproduce's) does not hold on
        # units whose mode is 10 % away (docs/design.md §8)
        filt, report = filter_for_trajectory(traj, ctx.models, ctx.pid())
        filters[freq_key(f)] = filt.to_dict()
        reports[freq_key(f)] = {
            "gamma": float(filt.gamma),
            "q_cutoff_hz": float(filt.q_cutoff_hz),
            "max_contraction": float(report["max_contraction"]),
        }
    return NominalBundle(
        nominal=stage.params,
        design=ctx.design,
        freqs_hz=tuple(config.freqs_hz),
        feedforward_v=ff,
        network=ctx.network.to_dict(),
        nominal_metrics=metrics,
        seed=config.seed,
        learning_filters=filters,
        filter_reports=reports,
    )
