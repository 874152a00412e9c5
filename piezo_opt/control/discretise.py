"""Prewarped Tustin discretisation of the controller's filter sections.

A continuous section in the normalised variable ``x = s/w`` becomes, with
``x = c (z − 1)/(z + 1)`` and ``c = 1/tan(w T/2)``, a discrete section whose response at ``w``
[rad/s] is exact. Coefficients are those of z⁻¹, normalised so that ``a0 = 1``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

__all__ = ["tustin1", "tustin2"]


def tustin2(
    num: Sequence[float], den: Sequence[float], w: float, ts: float
) -> tuple[float, float, float, float, float]:
    """Prewarped Tustin of ``(n2 x² + n1 x + n0)/(d2 x² + d1 x + d0)``, ``x = s/w``.

    Parameters
    ----------
    num, den : sequence of float
        Numerator and denominator coefficients, highest power first.
    w : float
        Prewarping frequency [rad/s].
    ts : float
        Sample period [s].

    Returns
    -------
    tuple of float
        ``(b0, b1, b2, a1, a2)``.

    """
    c = 1.0 / math.tan(0.5 * w * ts)  # x = c (z − 1)/(z + 1)
    c2 = c * c

    def coeffs(p: Sequence[float]) -> tuple[float, float, float]:
        p2, p1, p0 = p
        return (p2 * c2 + p1 * c + p0, 2.0 * (p0 - p2 * c2), p2 * c2 - p1 * c + p0)

    n0, n1, n2 = coeffs(num)
    d0, d1, d2 = coeffs(den)
    return (n0 / d0, n1 / d0, n2 / d0, d1 / d0, d2 / d0)


def tustin1(
    num: Sequence[float], den: Sequence[float], w: float, ts: float
) -> tuple[float, float, float]:
    """Prewarped Tustin of ``(n1 x + n0)/(d1 x + d0)``, ``x = s/w`` (w in rad/s, ts in s).

    Returns ``(b0, b1, a1)``.
    """
    c = 1.0 / math.tan(0.5 * w * ts)
    n1, n0 = num
    d1, d0 = den
    e0, e1 = n1 * c + n0, n0 - n1 * c
    f0, f1 = d1 * c + d0, d0 - d1 * c
    return (e0 / f0, e1 / f0, f1 / f0)
