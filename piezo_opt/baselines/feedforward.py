"""Inverse feedforward of the model-based baselines: inverse MPI and inverse Hammerstein.

Both controllers map a trajectory to the clipped input (V) that makes their identified model
follow it: :class:`MPIFeedforward` previews the reference by the identification delay
(:func:`preview_reference`) and applies the analytic inverse hysteresis
(:meth:`piezo_opt.baselines.mpi.MPIModel.inverse`); :class:`HammersteinFeedforward` applies the
inverse linear dynamics and then the inverse hysteresis
(:meth:`piezo_opt.baselines.hammerstein.HammersteinModel.inverse`).
"""

from __future__ import annotations

import numpy as np

from piezo_opt.baselines.hammerstein import HammersteinModel
from piezo_opt.baselines.mpi import MPIModel
from piezo_opt.paper import U_RANGE_V
from piezo_opt.signals.trajectories import Trajectory

__all__ = ["HammersteinFeedforward", "MPIFeedforward", "preview_reference"]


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


class HammersteinFeedforward:
    """Inverse Hammerstein feedforward (IFF): linear inverse, inverse MPI, clipping (V).

    Parameters
    ----------
    model : HammersteinModel
        Identified model.
    u_limits_v : tuple of float, default (0.0, 10.0)
        Clipping of the output (V).

    """

    def __init__(
        self, model: HammersteinModel, *, u_limits_v: tuple[float, float] = U_RANGE_V
    ) -> None:
        if not isinstance(model, HammersteinModel):
            raise TypeError(f"model must be a HammersteinModel, got {type(model).__name__}")
        self.model = model
        self.u_limits_v = (float(u_limits_v[0]), float(u_limits_v[1]))

    def feedforward(self, trajectory: Trajectory) -> np.ndarray:
        """Feedforward control for a trajectory (V), one value per sample."""
        return np.clip(self.model.inverse(trajectory), *self.u_limits_v)
