"""Unit-to-unit variation of the built-in stage: random but reproducible perturbed stages.

A :class:`StageVariation` describes how far a stage off the production line may differ from
the nominal :class:`~piezo_opt.plant.params.StageParams`; :func:`draw_stage` draws one such stage,
deterministically from ``(seed, index)`` alone, so stage 17 of a study is the same stage
whether it is drawn first, last, alone or on another machine.

Every quantity has its own uniform number from the draw's random stream, always drawn in the
same order whatever the ranges are. Narrowing one range therefore leaves the other drawn
quantities of a given ``(seed, index)`` unchanged (common random numbers), and a range of
zero width gives exactly its nominal value.

Drawn quantities (the keys of the dictionary :func:`draw_stage` returns, one table column
each):

=================================  =====================================================
``resonance_factor``               factor on the nominal mode frequency (dimensionless)
``load_mass_ratio``                added load mass over the moving mass, m_load / m_stage
``mode_freq_hz``                   resulting mode frequency (Hz)
``damping_factor``                 factor on the nominal damping ratio
``mode_damping``                   resulting damping ratio (dimensionless)
``hysteresis_weight_scale_mean``   mean of the play and dead-zone weight factors
``hysteresis_weight_scale_min``    smallest of them
``hysteresis_weight_scale_max``    largest of them
``creep_gamma``                    creep per time decade, per lag (dimensionless)
``amplifier_bandwidth_factor``     factor on the nominal amplifier corner frequency
``amplifier_bandwidth_hz``         resulting amplifier corner frequency (Hz)
``stroke_um``                      static stroke of the drawn stage at full voltage (µm)
=================================  =====================================================
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np

from piezo_opt.plant.params import StageParams
from piezo_opt.plant.stage import PiezoStage

__all__ = [
    "StageVariation",
    "draw_stage",
    "draw_stages",
]


#: Order in which the scalar quantities take their uniform numbers from a draw's stream;
#: the weight factors follow. Never reorder: it would change every drawn stage.
_SCALAR_ORDER = (
    "resonance_factor",
    "load_mass_ratio",
    "damping_factor",
    "creep_gamma",
    "amplifier_bandwidth_factor",
)


#: Ranges sampled log-uniformly (the others are uniform).
_LOG_UNIFORM = frozenset({"damping_factor", "amplifier_bandwidth_factor"})


@dataclass(frozen=True)
class StageVariation:
    """Ranges of the unit-to-unit variation of a piezo stage, validated on construction.

    Every range is a pair ``(lo, hi)`` with ``lo <= hi``; ``lo == hi`` fixes the quantity.
    Factors multiply the nominal value of :class:`~piezo_opt.plant.params.StageParams`.

    Parameters
    ----------
    resonance_factor : tuple of float, default (0.8, 1.2)
        Factor on ``mode_freq_hz`` (flexure stiffness, manufacturing), uniform: ±20 %.
        Must be > 0.
    load_mass_ratio : tuple of float, default (0.0, 0.3)
        Added load mass over the stage's moving mass, ``m_load / m_stage``, uniform; must be
        >= 0. The load keeps the flexure stiffness and lowers the mode by
        ``1 / sqrt(1 + ratio)`` on top of the resonance factor:
        ``mode_freq_hz = nominal · resonance_factor / sqrt(1 + load_mass_ratio)`` (Hz).
        The damping ratio is drawn on its own (``damping_factor``) and not rescaled by the
        load, and the mode keeps unit DC gain (a load does not change the static stroke).
    damping_factor : tuple of float, default (0.5, 2.0)
        Factor on ``mode_damping``, log-uniform (×0.5 to ×2). Must be > 0.
    hysteresis_weight_factor : tuple of float, default (0.9, 1.1)
        Factor on each play-operator weight and each dead-zone weight, drawn independently
        per weight, uniform: ±10 %. Must be > 0, so the first play and dead-zone weights
        stay > 0 as ``StageParams`` requires. It changes the loop shape and the stroke.
    creep_gamma : tuple of float or None, default (0.01, 0.02)
        Creep per time decade ``creep_gamma`` itself (not a factor, dimensionless), uniform;
        must be >= 0. None keeps the nominal value.
    amplifier_bandwidth_factor : tuple of float, default (0.5, 1.5)
        Factor on ``amplifier_bandwidth_hz`` (amplifier lag: a lower corner means more lag),
        log-uniform. Must be > 0; the drawn corner must stay below fs/2 (Hz).

    Examples
    --------
    >>> from piezo_opt.plant import StageParams
    >>> from piezo_opt.plant.variation import StageVariation, draw_stage
    >>> params, drawn = draw_stage(StageVariation(), StageParams(), seed=1, index=0)
    >>> sorted(drawn)[:3]
    ['amplifier_bandwidth_factor', 'amplifier_bandwidth_hz', 'creep_gamma']
    """

    resonance_factor: tuple[float, float] = (0.8, 1.2)
    load_mass_ratio: tuple[float, float] = (0.0, 0.3)
    damping_factor: tuple[float, float] = (0.5, 2.0)
    hysteresis_weight_factor: tuple[float, float] = (0.9, 1.1)
    creep_gamma: tuple[float, float] | None = (0.01, 0.02)
    amplifier_bandwidth_factor: tuple[float, float] = (0.5, 1.5)

    def __post_init__(self) -> None:
        minimum = {
            "resonance_factor": ("> 0", lambda lo: lo > 0),
            "load_mass_ratio": (">= 0", lambda lo: lo >= 0),
            "damping_factor": ("> 0", lambda lo: lo > 0),
            "hysteresis_weight_factor": ("> 0", lambda lo: lo > 0),
            "creep_gamma": (">= 0", lambda lo: lo >= 0),
            "amplifier_bandwidth_factor": ("> 0", lambda lo: lo > 0),
        }
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None and f.name == "creep_gamma":
                continue
            pair = _range_pair(f.name, value)
            lo, hi = pair
            if lo > hi:
                raise ValueError(
                    f"StageVariation.{f.name} = {value!r}: the lower bound {lo:g} exceeds "
                    f"the upper bound {hi:g}"
                )
            rule, ok = minimum[f.name]
            if not ok(lo):
                raise ValueError(f"StageVariation.{f.name} = {value!r}: the bounds must be {rule}")
            object.__setattr__(self, f.name, pair)

    @classmethod
    def none(cls) -> StageVariation:
        """Return the variation of zero spread: every drawn stage is the nominal stage."""
        return cls(
            resonance_factor=(1.0, 1.0),
            load_mass_ratio=(0.0, 0.0),
            damping_factor=(1.0, 1.0),
            hysteresis_weight_factor=(1.0, 1.0),
            creep_gamma=None,
            amplifier_bandwidth_factor=(1.0, 1.0),
        )

    def to_dict(self) -> dict[str, list[float] | None]:
        """Return the ranges as a JSON-ready dictionary (pairs as lists, e.g. for a config)."""
        return {k: (None if v is None else list(v)) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> StageVariation:
        """Build a variation from :meth:`to_dict` output; missing keys take the defaults.

        Raises
        ------
        ValueError
            For an unknown key or an invalid range.
        """
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(
                f"unknown StageVariation key(s) {', '.join(unknown)}; "
                f"expected some of {', '.join(sorted(known))}"
            )
        return cls(**data)


def _range_pair(name: str, value: object) -> tuple[float, float]:
    """Return ``value`` as a pair of finite floats or raise a ``ValueError`` naming it."""
    try:
        items = list(value)  # type: ignore[call-overload]
    except TypeError:
        items = None
    if items is None or len(items) != 2:
        raise ValueError(f"StageVariation.{name} must be a pair (lo, hi), got {value!r}")
    out = []
    for v in items:
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
            raise ValueError(
                f"StageVariation.{name} = {value!r}: the bounds must be finite numbers"
            )
        out.append(float(v))
    return out[0], out[1]


def _check_seed(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 0:
        raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
    return int(value)


def _map_uniform(u: float, pair: tuple[float, float], log: bool) -> float:
    """Map a uniform number in [0, 1) onto a range; a zero-width range gives its bound."""
    lo, hi = pair
    if lo == hi:
        return lo
    if log:
        return math.exp(math.log(lo) + u * (math.log(hi) - math.log(lo)))
    return lo + u * (hi - lo)


def draw_stage(
    variation: StageVariation,
    nominal: StageParams | None,
    seed: int,
    index: int,
) -> tuple[StageParams, dict[str, float]]:
    """Draw one perturbed stage, deterministically from ``(seed, index)``.

    The random stream is ``numpy.random.default_rng([seed, index])``: a draw does not depend
    on any other draw, on the order of the draws or on the process that makes it.

    Parameters
    ----------
    variation : StageVariation
        Ranges of the variation.
    nominal : StageParams or None
        Nominal stage; None is the built-in stage ``StageParams()``.
    seed : int
        Seed of the study (>= 0).
    index : int
        Number of the stage within the study (>= 0).

    Returns
    -------
    params : StageParams
        The perturbed stage: mode frequency (Hz) and damping, play and dead-zone weights,
        creep γ and amplifier corner (Hz) replaced, everything else nominal.
    drawn : dict of str to float
        The drawn quantities, flat, keys with units (see the module docstring).

    Raises
    ------
    TypeError
        If ``variation`` or ``nominal`` has the wrong type.
    ValueError
        For a negative or non-integer seed or index, or when the drawn stage violates a
        ``StageParams`` rule (e.g. a mode or amplifier corner above fs/2 for an unusual
        nominal stage); the message names the draw.
    """
    if not isinstance(variation, StageVariation):
        raise TypeError(f"variation must be a StageVariation, got {type(variation).__name__}")
    nominal = StageParams() if nominal is None else nominal
    if not isinstance(nominal, StageParams):
        raise TypeError(f"nominal must be a StageParams, got {type(nominal).__name__}")
    seed = _check_seed("seed", seed)
    index = _check_seed("index", index)
    rng = np.random.default_rng([seed, index])
    n_play, n_dz = len(nominal.play_weights), len(nominal.deadzone_weights)
    u = rng.random(len(_SCALAR_ORDER) + n_play + n_dz)
    scalar = {name: float(u[i]) for i, name in enumerate(_SCALAR_ORDER)}
    u_weights = u[len(_SCALAR_ORDER) :]

    def pick(name: str) -> float:
        return _map_uniform(scalar[name], getattr(variation, name), name in _LOG_UNIFORM)

    resonance = pick("resonance_factor")
    load = pick("load_mass_ratio")
    damping = pick("damping_factor")
    amp = pick("amplifier_bandwidth_factor")
    if variation.creep_gamma is None:
        gamma = nominal.creep_gamma
    else:
        gamma = _map_uniform(scalar["creep_gamma"], variation.creep_gamma, False)
    w_scale = np.array(
        [_map_uniform(float(x), variation.hysteresis_weight_factor, False) for x in u_weights]
    )
    mode_factor = resonance / math.sqrt(1.0 + load)
    try:
        params = replace(
            nominal,
            mode_freq_hz=nominal.mode_freq_hz * mode_factor,
            mode_damping=nominal.mode_damping * damping,
            play_weights=tuple(
                float(w * s) for w, s in zip(nominal.play_weights, w_scale[:n_play], strict=True)
            ),
            deadzone_weights=tuple(
                float(w * s)
                for w, s in zip(nominal.deadzone_weights, w_scale[n_play:], strict=True)
            ),
            creep_gamma=gamma,
            amplifier_bandwidth_hz=nominal.amplifier_bandwidth_hz * amp,
        )
    except ValueError as exc:
        raise ValueError(f"stage draw (seed={seed}, index={index}) is not valid: {exc}") from None
    drawn = {
        "resonance_factor": resonance,
        "load_mass_ratio": load,
        "mode_freq_hz": params.mode_freq_hz,
        "damping_factor": damping,
        "mode_damping": params.mode_damping,
        "hysteresis_weight_scale_mean": float(np.mean(w_scale)),
        "hysteresis_weight_scale_min": float(np.min(w_scale)),
        "hysteresis_weight_scale_max": float(np.max(w_scale)),
        "creep_gamma": params.creep_gamma,
        "amplifier_bandwidth_factor": amp,
        "amplifier_bandwidth_hz": params.amplifier_bandwidth_hz,
        "stroke_um": PiezoStage(params, use_compiler=False).stroke_um(),
    }
    return params, drawn


def draw_stages(
    variation: StageVariation,
    n: int,
    seed: int,
    nominal: StageParams | None = None,
) -> list[tuple[StageParams, dict[str, float]]]:
    """Draw stages ``0 … n-1`` of a study, see :func:`draw_stage`.

    Parameters
    ----------
    variation : StageVariation
        Ranges of the variation.
    n : int
        Number of stages (>= 0).
    seed : int
        Seed of the study (>= 0).
    nominal : StageParams, optional
        Nominal stage; default the built-in stage.

    Returns
    -------
    list of (StageParams, dict)
        ``[draw_stage(variation, nominal, seed, i) for i in range(n)]``.
    """
    n = _check_seed("n", n)
    return [draw_stage(variation, nominal, seed, i) for i in range(n)]
