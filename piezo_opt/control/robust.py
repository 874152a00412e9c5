"""Model sets from the unit-to-unit variation and the evaluation of a loop on drawn units.

A robust design for the built-in stage must cover every unit a
:class:`~piezo_opt.plant.variation.StageVariation` can produce. :func:`variation_model_set`
builds the discrete linear models (u in V → y in µm: zero-order hold, amplifier lag, creep,
hysteresis slope, mode, one sample of delay, as :meth:`PiezoStage.linear_model`) at the
corners of the variation plus a seeded sample of drawn units, each at its smallest and
largest hysteresis slope. :func:`evaluate_units` measures a controller on ``n`` drawn units,
each from its own discrete model at both slope extremes: closed-loop stability (poles),
gain and phase margins, peak sensitivity, the −3 dB bandwidth of |T| and the damping of the
least damped closed-loop pole near the mode (docs/design.md §4, §6–7).

The frequency responses are evaluated in numpy from the state-space matrices on a dense
log grid; margins are read from that grid the way ``control.stability_margins`` reads an
FRD (crossings interpolated linearly), which a test checks against python-control.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import control
import numpy as np

from piezo_opt.control.frequency import SQRT_HALF
from piezo_opt.plant.params import StageParams
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.plant.variation import StageVariation, draw_stage

__all__ = [
    "LoopFigures",
    "UnitEvaluation",
    "evaluate_units",
    "loop_figures",
    "slope_extreme_models",
    "ss_freqresp",
    "variation_model_set",
]

#: Uniform grid size for the noise integral over [0, fs/2].
_N_NOISE = 8000


def slope_extreme_models(params: StageParams) -> tuple[control.StateSpace, control.StateSpace]:
    """Return one unit's discrete linear models at its smallest and largest hysteresis slope.

    Parameters
    ----------
    params : StageParams
        The unit.

    Returns
    -------
    tuple of control.StateSpace
        ``(min slope model, max slope model)``, u [V] → y [µm], ``dt = 1/fs_hz``.

    """
    stage = PiezoStage(params, use_compiler=False)
    lo, hi, _ = stage.slope_range_um_per_v()
    return stage.linear_model(lo), stage.linear_model(hi)


def variation_model_set(
    variation: StageVariation | None = None,
    nominal: StageParams | None = None,
    *,
    n_mode: int = 5,
    n_draws: int = 4,
    seed: int = 1000,
) -> dict[str, control.StateSpace]:
    """Discrete linear models a robust design for a variation must cover, nominal first.

    The corners combine ``n_mode`` mode frequencies spread log-uniformly over the reachable
    range (resonance factor and load mass: ``f_n·[lo/√(1+load_hi), hi/√(1+load_lo)]``), the
    lowest and highest damping, the lowest and highest amplifier corner, and the two slope
    extremes; the smallest slope is taken with all play/dead-zone weight factors at their
    low end and the largest creep (the smallest high-frequency gain), the largest slope with
    the weights at their high end and the smallest creep. ``n_draws`` units drawn with
    :func:`~piezo_opt.plant.variation.draw_stage` (seed ``seed``, not the evaluation seed)
    add both their slope extremes.

    Parameters
    ----------
    variation : StageVariation, optional
        Variation ranges; default ``StageVariation()``.
    nominal : StageParams, optional
        Nominal stage; default ``StageParams()``.
    n_mode : int, default 5
        Mode frequencies per corner grid (>= 2).
    n_draws : int, default 4
        Drawn units added to the corners (>= 0).
    seed : int, default 1000
        Seed of those draws.

    Returns
    -------
    dict of str to control.StateSpace
        Label → model (u [V] → y [µm]); the first is the nominal stage at its mean slope.

    """
    variation = StageVariation() if variation is None else variation
    nominal = StageParams() if nominal is None else nominal
    if n_mode < 2:
        raise ValueError(f"n_mode must be >= 2, got {n_mode!r}")
    models: dict[str, control.StateSpace] = {
        "nominal": PiezoStage(nominal, use_compiler=False).linear_model()
    }
    rf, lm = variation.resonance_factor, variation.load_mass_ratio
    f_lo = nominal.mode_freq_hz * rf[0] / math.sqrt(1.0 + lm[1])
    f_hi = nominal.mode_freq_hz * rf[1] / math.sqrt(1.0 + lm[0])
    freqs = np.geomspace(f_lo, f_hi, n_mode) if f_hi > f_lo else np.array([f_lo])
    zetas = sorted({nominal.mode_damping * d for d in variation.damping_factor})
    amps = sorted(
        {nominal.amplifier_bandwidth_hz * a for a in variation.amplifier_bandwidth_factor}
    )
    wf = variation.hysteresis_weight_factor
    gam = variation.creep_gamma or (nominal.creep_gamma, nominal.creep_gamma)
    slope_cases = (("min", wf[0], gam[1]), ("max", wf[1], gam[0]))
    for f_n in freqs:
        for zeta in zetas:
            for f_a in amps:
                for tag, w_scale, gamma in slope_cases:
                    prm = replace(
                        nominal,
                        mode_freq_hz=float(f_n),
                        mode_damping=float(zeta),
                        amplifier_bandwidth_hz=float(f_a),
                        play_weights=tuple(w * w_scale for w in nominal.play_weights),
                        deadzone_weights=tuple(w * w_scale for w in nominal.deadzone_weights),
                        creep_gamma=float(gamma),
                    )
                    stage = PiezoStage(prm, use_compiler=False)
                    lo, hi, _ = stage.slope_range_um_per_v()
                    label = f"corner f={f_n:.0f} Hz ζ={zeta:.3f} amp={f_a:.0f} Hz {tag} slope"
                    models[label] = stage.linear_model(lo if tag == "min" else hi)
    for i in range(int(n_draws)):
        params, _ = draw_stage(variation, nominal, seed, i)
        m_lo, m_hi = slope_extreme_models(params)
        models[f"draw {i} min slope"] = m_lo
        models[f"draw {i} max slope"] = m_hi
    return models


# --------------------------------------------------------------------------------------------
# fast frequency responses and loop figures
# --------------------------------------------------------------------------------------------
def _ss_matrices(sys: Any) -> tuple[np.ndarray, ...]:
    s = sys if isinstance(sys, control.StateSpace) else control.ss(sys)
    return (np.asarray(s.A, float), np.asarray(s.B, float), np.asarray(s.C, float),
            np.asarray(s.D, float))  # fmt: skip


def ss_freqresp(sys: Any, omega: np.ndarray) -> np.ndarray:
    """Frequency response of a discrete SISO system at ``z = exp(jωTs)`` (numpy, exact).

    Diagonalised when A has a well-conditioned eigenvector basis, else solved per frequency.

    Parameters
    ----------
    sys : control.StateSpace or control.TransferFunction
        Discrete SISO system.
    omega : numpy.ndarray
        Angular frequencies [rad/s].

    Returns
    -------
    numpy.ndarray of complex
        ``C (zI − A)⁻¹ B + D`` at each frequency.

    """
    a, b, c, d = _ss_matrices(sys)
    z = np.exp(1j * np.asarray(omega, float) * float(sys.dt))
    if a.size == 0:
        return np.full(z.shape, complex(d[0, 0]))
    lam, v = np.linalg.eig(a)
    if np.linalg.cond(v) < 1e8:
        cv = (c @ v).ravel()
        vb = np.linalg.solve(v, b).ravel()
        return d[0, 0] + ((cv * vb)[None, :] / (z[:, None] - lam[None, :])).sum(axis=1)
    # a defective A (e.g. a chain of delays) has no eigenvector basis: solve (zI − A) x = B
    n = a.shape[0]
    m = z[:, None, None] * np.eye(n)[None] - a[None]
    x = np.linalg.solve(m, np.broadcast_to(b[:, :1], (z.size, n, 1)))[..., 0]
    return d[0, 0] + x @ c[0]


@dataclass(frozen=True)
class LoopFigures:
    """Figures of one loop ``L = C·G`` (negative unity feedback).

    Attributes
    ----------
    stable : bool
        All closed-loop poles strictly inside the unit circle.
    gain_margin_db : float
        Smallest gain margin over the phase crossovers [dB] (``inf`` if none).
    phase_margin_deg : float
        Smallest signed phase margin over all gain crossovers [deg] (``inf`` if none);
        python-control reports one crossover's margin, which on an unstable loop can be
        positive while the mode's crossovers are negative.
    sensitivity_peak_db : float
        Peak of |S| on the grid [dB].
    bandwidth_hz : float
        First frequency where |T| drops below −3 dB [Hz].
    noise_nm_rms : float
        RMS of the position noise caused by the sensor noise through T [nm] (``nan`` if
        unstable).
    mode_damping : float
        Damping ratio of the least damped closed-loop pole above half the lowest mode
        frequency of the plant [-].

    """

    stable: bool
    gain_margin_db: float
    phase_margin_deg: float
    sensitivity_peak_db: float
    bandwidth_hz: float
    noise_nm_rms: float
    mode_damping: float


def _margins(l_resp: np.ndarray) -> tuple[float, float]:
    """Gain margin (linear) and phase margin (deg) from an FRD, crossings interpolated."""
    re, im = l_resp.real, l_resp.imag
    mag = np.abs(l_resp)
    # phase crossovers: Im L changes sign with Re L < 0
    s = np.sign(im)
    idx = np.nonzero((s[:-1] * s[1:] <= 0.0) & (re[:-1] < 0.0) & (re[1:] < 0.0))[0]
    gm = math.inf
    if idx.size:
        ya, yb = np.abs(im[idx]), np.abs(im[idx + 1])
        t = np.where(ya + yb > 0.0, ya / np.where(ya + yb > 0, ya + yb, 1.0), 0.0)
        m_cross = mag[idx] + t * (mag[idx + 1] - mag[idx])
        gm = float(np.min(1.0 / m_cross))
    # gain crossovers: |L| − 1 changes sign
    g = mag - 1.0
    jdx = np.nonzero(g[:-1] * g[1:] <= 0.0)[0]
    pm = math.inf
    if jdx.size:
        ga, gb = g[jdx], g[jdx + 1]
        t = np.where(ga != gb, ga / np.where(ga != gb, ga - gb, 1.0), 0.0)
        ph_a, ph_b = np.angle(l_resp[jdx]), np.angle(l_resp[jdx + 1])
        dph = np.angle(np.exp(1j * (ph_b - ph_a)))
        ph = ph_a + t * dph
        pm = float(np.min(np.degrees(np.angle(np.exp(1j * ph)) % (2 * np.pi) - np.pi)))
    return gm, pm


def _closed_loop(plant: Any, ctrl: Any) -> np.ndarray:
    """State matrix of the closed loop (negative unity feedback; plant D must be 0)."""
    ap, bp, cp, dp = _ss_matrices(plant)
    ac, bc, cc, dc = _ss_matrices(ctrl)
    if abs(dp[0, 0]) > 0.0:
        raise ValueError("the plant model must be strictly proper (it includes the delay)")
    top = np.hstack([ap - bp @ dc @ cp, bp @ cc])
    bot = np.hstack([-bc @ cp, ac])
    a_cl = np.vstack([top, bot])
    return a_cl


def loop_figures(
    plant: control.StateSpace,
    ctrl: control.StateSpace,
    omega: np.ndarray,
    *,
    g_resp: np.ndarray | None = None,
    c_resp: np.ndarray | None = None,
    sensor_noise_um: float = 0.0025,
    mode_hz: float | None = None,
) -> LoopFigures:
    """Evaluate the loop of a discrete controller on a discrete plant model.

    Parameters
    ----------
    plant : control.StateSpace
        Discrete plant u [V] → y [µm] (strictly proper).
    ctrl : control.StateSpace
        Discrete controller e [µm] → u [V], same ``dt``.
    omega : numpy.ndarray
        Dense log grid of angular frequencies [rad/s] up to just below Nyquist.
    g_resp, c_resp : numpy.ndarray, optional
        Precomputed responses of the plant / controller on ``omega``.
    sensor_noise_um : float, default 0.0025
        Standard deviation of the white sensor noise [µm].
    mode_hz : float, optional
        Lowest mode frequency of the plant [Hz]; poles above half of it count for
        ``mode_damping``. Default 1 kHz.

    Returns
    -------
    LoopFigures
        Stability, margins, |S| peak, bandwidth, noise, mode damping.

    """
    g = ss_freqresp(plant, omega) if g_resp is None else g_resp
    c = ss_freqresp(ctrl, omega) if c_resp is None else c_resp
    lr = g * c
    gm, pm = _margins(lr)
    with np.errstate(divide="ignore", invalid="ignore"):
        s_mag = 1.0 / np.abs(1.0 + lr)
        t_mag = np.abs(lr) * s_mag
    below = np.nonzero(t_mag < SQRT_HALF)[0]
    f = omega / (2.0 * np.pi)
    if below.size == 0:
        bw = float(f[-1])
    elif below[0] == 0:
        bw = float(f[0])
    else:
        j = int(below[0])
        ya, yb = 20.0 * np.log10(t_mag[j - 1 : j + 1])
        tgt = 20.0 * math.log10(SQRT_HALF)
        tt = (ya - tgt) / (ya - yb) if ya != yb else 0.0
        bw = float(10.0 ** (math.log10(f[j - 1]) + tt * math.log10(f[j] / f[j - 1])))
    a_cl = _closed_loop(plant, ctrl)
    lam = np.linalg.eigvals(a_cl)
    stable = bool(np.max(np.abs(lam)) < 1.0)
    fs = 1.0 / float(plant.dt)
    lam_nz = lam[np.abs(lam) > 1e-12]  # the delay's poles at z = 0 have no damping ratio
    s_poles = np.log(lam_nz.astype(complex)) * fs
    wn = np.abs(s_poles)
    f_lim = 0.5 * (1000.0 if mode_hz is None else mode_hz)
    sel = wn / (2.0 * np.pi) > f_lim
    zeta = float(np.min(-s_poles.real[sel] / wn[sel])) if np.any(sel) else math.nan
    noise = math.nan
    if stable:
        # σ·‖T‖₂ from the mean of |T|² over [0, fs/2] (the slow creep and integrator
        # poles near z = 1 make the Lyapunov route ill-conditioned)
        w_lin = (np.arange(_N_NOISE) + 0.5) * (np.pi * fs / _N_NOISE)  # midpoint rule
        l_lin = ss_freqresp(plant, w_lin) * ss_freqresp(ctrl, w_lin)
        mean_t2 = float(np.mean(np.abs(l_lin / (1.0 + l_lin)) ** 2))
        noise = 1e3 * sensor_noise_um * math.sqrt(mean_t2)
    return LoopFigures(
        stable=stable,
        gain_margin_db=20.0 * math.log10(gm) if math.isfinite(gm) else math.inf,
        phase_margin_deg=pm,
        sensitivity_peak_db=float(20.0 * np.log10(np.max(s_mag))),
        bandwidth_hz=bw,
        noise_nm_rms=noise,
        mode_damping=zeta,
    )


def analysis_grid(fs_hz: float, n: int = 3000, f_min_hz: float = 0.5) -> np.ndarray:
    """Log grid of angular frequencies [rad/s] from ``f_min_hz`` to just below Nyquist."""
    f_max = 0.5 * fs_hz * (1.0 - 1e-4)
    return 2.0 * np.pi * np.logspace(math.log10(f_min_hz), math.log10(f_max), n)


@dataclass(frozen=True, eq=False)
class UnitEvaluation:
    """A controller evaluated on drawn units, each at its smallest and largest slope.

    Attributes
    ----------
    nominal : LoopFigures
        Figures on the nominal stage at its mean slope.
    units : list of dict
        Per unit: ``index``, ``mode_freq_hz``, and for each of ``min``/``max`` slope the
        :class:`LoopFigures` fields prefixed ``min_``/``max_``.

    """

    nominal: LoopFigures
    units: list[dict[str, Any]]

    def _per_case(self, name: str) -> np.ndarray:
        return np.array([[u[f"min_{name}"], u[f"max_{name}"]] for u in self.units], dtype=float)

    def summary(self) -> dict[str, Any]:
        """Return counts and percentiles over units (a unit's figure is its worse slope extreme)."""
        stable = self._per_case("stable").min(axis=1) > 0.5
        gm = self._per_case("gain_margin_db").min(axis=1)
        pm = self._per_case("phase_margin_deg").min(axis=1)
        ms = self._per_case("sensitivity_peak_db").max(axis=1)
        zeta = self._per_case("mode_damping").min(axis=1)
        ok = stable & (gm >= 6.0) & (pm >= 30.0)
        n = len(self.units)
        return {
            "n_units": n,
            "n_stable": int(stable.sum()),
            "n_margins_met": int(ok.sum()),
            "fraction_margins_met": float(ok.mean()) if n else math.nan,
            "gain_margin_db_worst": float(np.min(gm)),
            "gain_margin_db_p05": float(np.percentile(gm, 5)),
            "phase_margin_deg_worst": float(np.min(pm)),
            "phase_margin_deg_p05": float(np.percentile(pm, 5)),
            "sensitivity_peak_db_worst": float(np.max(ms)),
            "sensitivity_peak_db_p95": float(np.percentile(ms, 95)),
            "mode_damping_worst": float(np.min(zeta)),
            "mode_damping_median": float(np.median(zeta)),
        }


def evaluate_units(
    ctrl: control.StateSpace | control.TransferFunction,
    variation: StageVariation | None = None,
    *,
    n_units: int = 200,
    seed: int = 0,
    nominal: StageParams | None = None,
    n_freq: int = 3000,
) -> UnitEvaluation:
    """Evaluate a linear discrete controller on ``n_units`` drawn units and the nominal stage.

    Each unit ``i`` is :func:`~piezo_opt.plant.variation.draw_stage` ``(variation, nominal,
    seed, i)``; its discrete models at the smallest and largest hysteresis slope
    (:func:`slope_extreme_models`) are analysed with :func:`loop_figures`.

    Parameters
    ----------
    ctrl : control.StateSpace or control.TransferFunction
        Discrete controller e [µm] → u [V] with the stage's ``dt``.
    variation : StageVariation, optional
        Default ``StageVariation()``.
    n_units : int, default 200
        Number of units.
    seed : int, default 0
        Seed of the draws (the robustness study's seed).
    nominal : StageParams, optional
        Nominal stage; default ``StageParams()``.
    n_freq : int, default 3000
        Size of the analysis grid.

    Returns
    -------
    UnitEvaluation
        Nominal figures and one row per unit.

    """
    variation = StageVariation() if variation is None else variation
    nominal = StageParams() if nominal is None else nominal
    ctrl_ss = ctrl if isinstance(ctrl, control.StateSpace) else control.ss(ctrl)
    omega = analysis_grid(nominal.fs_hz, n_freq)
    c_resp = ss_freqresp(ctrl_ss, omega)
    sigma = nominal.sensor_noise_um
    nom = loop_figures(
        PiezoStage(nominal, use_compiler=False).linear_model(),
        ctrl_ss,
        omega,
        c_resp=c_resp,
        sensor_noise_um=sigma,
        mode_hz=nominal.mode_freq_hz,
    )
    units: list[dict[str, Any]] = []
    for i in range(int(n_units)):
        params, drawn = draw_stage(variation, nominal, seed, i)
        row: dict[str, Any] = {"index": i, "mode_freq_hz": drawn["mode_freq_hz"]}
        for tag, model in zip(("min", "max"), slope_extreme_models(params), strict=True):
            fig = loop_figures(
                model, ctrl_ss, omega, c_resp=c_resp, sensor_noise_um=sigma,
                mode_hz=params.mode_freq_hz,
            )  # fmt: skip
            for key, value in fig.__dict__.items():
                row[f"{tag}_{key}"] = value
        units.append(row)
    return UnitEvaluation(nominal=nom, units=units)
