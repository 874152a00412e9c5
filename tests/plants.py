"""Black-box test plants: hysteresis (play operators) followed by simple linear dynamics.

Each class is a Plant (``fs``, ``reset(seed)``, ``step(u) -> y`` in µm, 0–10 V input) of a
class the black-box loop design must handle (docs/design.md §1):

* :class:`LagPlant` — no resonance, a first-order lag (20 kHz);
* :class:`FeedthroughPlant` — direct feed-through with slow creep drift (5 kHz);
* :class:`ModePlant` — a low, lightly damped mode below 50 Hz (1 kHz), valid for references
  below the mode (``reference_freqs_hz``);
* :class:`SmallStrokeLagPlant` (10 µm, 50 kHz) and :class:`LongStrokeModePlant` (1 mm);
* :class:`SwitchingGainPlant` — a gain that jumps at random: no linear model explains it;
* :class:`DelayPlant` — a lag behind a transport delay whose references need relaxed margins.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

_THRESHOLDS_V = (0.4, 1.2, 2.5)
_WEIGHTS = (1.0, 0.35, 0.3, 0.25)  # linear part, then one weight per play operator


class _Hysteresis:
    """Prandtl–Ishlinskii hysteresis: a linear part plus play operators, scaled to a stroke."""

    def __init__(self, stroke_um: float) -> None:
        rise = _WEIGHTS[0] * 10.0 + sum(
            w * (10.0 - r) for w, r in zip(_WEIGHTS[1:], _THRESHOLDS_V, strict=True)
        )
        self.scale = stroke_um / rise
        self.p = np.zeros(len(_THRESHOLDS_V))
        self.r = np.array(_THRESHOLDS_V)
        self.w = np.array(_WEIGHTS[1:])

    def reset(self) -> None:
        self.p[:] = 0.0

    def __call__(self, u: float) -> float:
        self.p = np.maximum(u - self.r, np.minimum(u + self.r, self.p))
        return self.scale * (_WEIGHTS[0] * u + float(self.w @ self.p))


class _Base:
    """Hysteresis, then a discrete linear system, then white sensor noise."""

    fs: float
    u_range_v = (0.0, 10.0)

    def __init__(self, fs: float, stroke_um: float, noise_um: float) -> None:
        self.fs = float(fs)
        self.noise_um = float(noise_um)
        self.hyst = _Hysteresis(stroke_um)
        self._rng = np.random.default_rng(0)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Relax the hysteresis and the dynamics; ``seed`` fixes the noise."""
        self.hyst.reset()
        self._rng = np.random.default_rng(0 if seed is None else seed)
        self._reset_dynamics()

    def _reset_dynamics(self) -> None:
        raise NotImplementedError

    def _dynamics(self, h: float) -> float:
        raise NotImplementedError

    def step(self, u: float) -> float:
        """Apply ``u`` (V) for one sample; return the measured position after it (µm)."""
        y = self._dynamics(self.hyst(float(u)))
        return y + self.noise_um * float(self._rng.standard_normal())


class LagPlant(_Base):
    """Hysteresis followed by a first-order lag (1 ms); no resonance. 20 kHz, 140 µm.

    References 20–120 µm: the descending branch ends at 8.8 µm at 0 V, so the paper's 10 µm
    bottom saturates every controller at 100 Hz (21 % of the samples).
    """

    reference_range_um = (20.0, 120.0)

    def __init__(
        self,
        fs: float = 20_000.0,
        tau_s: float = 1e-3,
        stroke_um: float = 140.0,
        noise_um: float = 0.002,
    ) -> None:
        self.a = math.exp(-1.0 / (fs * tau_s))
        super().__init__(fs, stroke_um, noise_um)

    def _reset_dynamics(self) -> None:
        self.x = 0.0

    def _dynamics(self, h: float) -> float:
        self.x = self.a * self.x + (1.0 - self.a) * h
        return self.x


class SmallStrokeLagPlant(LagPlant):
    """The lag plant with a 10 µm stroke at 50 kHz (0.3 ms lag), references 1–9 µm."""

    reference_range_um = (1.0, 9.0)

    def __init__(self) -> None:
        super().__init__(fs=50_000.0, tau_s=3e-4, stroke_um=10.0, noise_um=0.0005)


class FeedthroughPlant(_Base):
    """Hysteresis acting within the sample (direct feed-through) plus slow creep. 5 kHz.

    ``y = h + γ·c`` with ``c`` a 0.4 s low-pass of ``h``: flat, ~0° phase above a few Hz,
    drifting for seconds after a step.
    """

    reference_freqs_hz = (1.0, 10.0, 50.0, 100.0)

    def __init__(
        self, fs: float = 5_000.0, creep: float = 0.1, tau_s: float = 0.4, noise_um: float = 0.01
    ) -> None:
        self.creep = creep
        self.a = math.exp(-1.0 / (fs * tau_s))
        super().__init__(fs, 120.0 / (1.0 + creep), noise_um)

    def _reset_dynamics(self) -> None:
        self.c = 0.0

    def _dynamics(self, h: float) -> float:
        y = h + self.creep * self.c
        self.c = self.a * self.c + (1.0 - self.a) * h
        return y


class ModePlant(_Base):
    """Hysteresis followed by a lightly damped mode (36 Hz, ζ = 1 %). 1 kHz, 120 µm."""

    def __init__(
        self,
        fs: float = 1_000.0,
        mode_hz: float = 36.0,
        damping: float = 0.01,
        stroke_um: float = 120.0,
        noise_um: float = 0.002,
    ) -> None:
        w = 2.0 * math.pi * mode_hz
        a = np.array([[0.0, 1.0], [-w * w, -2.0 * damping * w]])
        b = np.array([0.0, w * w])
        big = np.zeros((3, 3))
        big[:2, :2] = a
        big[:2, 2] = b
        e = scipy.linalg.expm(big / fs)
        self.ad, self.bd = e[:2, :2], e[:2, 2]
        self.mode_hz = mode_hz
        super().__init__(fs, stroke_um, noise_um)

    @property
    def reference_freqs_hz(self) -> tuple[float, ...]:
        """Reference frequencies well below the mode (Hz)."""
        f = self.mode_hz
        return (f / 72.0, f / 36.0, f / 18.0, f / 9.0)

    def _reset_dynamics(self) -> None:
        self.x = np.zeros(2)

    def _dynamics(self, h: float) -> float:
        self.x = self.ad @ self.x + self.bd * h
        return float(self.x[0])


class LongStrokeModePlant(ModePlant):
    """The mode plant with a 1 mm stroke (40 Hz mode, 2 kHz), references 100–900 µm."""

    reference_range_um = (100.0, 900.0)

    def __init__(self) -> None:
        super().__init__(fs=2_000.0, mode_hz=40.0, damping=0.02, stroke_um=1000.0, noise_um=0.01)


class SwitchingGainPlant(LagPlant):
    """A lag plant whose gain jumps at random between 0.3× and 1.7× every ~20 ms."""

    def __init__(self) -> None:
        super().__init__(fs=2_000.0, tau_s=2e-3, stroke_um=100.0, noise_um=0.002)

    def _reset_dynamics(self) -> None:
        super()._reset_dynamics()
        self.k = 1.0

    def _dynamics(self, h: float) -> float:
        if self._rng.random() < 1.0 / (0.02 * self.fs):
            self.k = float(self._rng.uniform(0.3, 1.7))
        return super()._dynamics(self.k * h)


class DelayPlant(LagPlant):
    """The lag plant (2 ms) behind a two-sample transport delay at 1 kHz: a slow loop.

    The delay limits the bandwidth the default margins allow (~37 Hz); the default
    references up to 40 Hz ask for more, which the first relaxed margin step gives (~46 Hz).
    """

    reference_range_um = None  # the paper's 10–90 µm in its 100 µm stroke

    def __init__(self, reference_freqs_hz: tuple[float, ...] = (40.0,)) -> None:
        self.reference_freqs_hz = tuple(reference_freqs_hz)
        super().__init__(fs=1_000.0, tau_s=2e-3, stroke_um=100.0, noise_um=0.002)

    def _reset_dynamics(self) -> None:
        super()._reset_dynamics()
        self.line = [0.0, 0.0]

    def _dynamics(self, h: float) -> float:
        self.line.append(h)
        return super()._dynamics(self.line.pop(0))
