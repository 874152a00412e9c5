"""Numbers from the paper: Table III frequencies (Hz), input range (V) and its Table III (µm).

The one place for the constants the studies and the defaults share.
"""

from __future__ import annotations

import math

__all__ = [
    "PAPER_TABLE3",
    "REFERENCE_RANGE_UM",
    "TABLE3_FREQS_HZ",
    "U_RANGE_V",
    "table3_periods",
]

#: Reference frequencies of the paper's Table III and Figs. 3–7 (Hz).
TABLE3_FREQS_HZ: tuple[float, ...] = (1.0, 10.0, 50.0, 100.0)


def table3_periods(freq_hz: float) -> int:
    """Periods of a Table III sine at ``freq_hz`` (Hz): the fewest whole ones, ≥ 2, covering 0.1 s.

    This repository's rule for the length of a Table III reference (the paper does not state
    one); the generalisation study uses it for its references too.
    """
    return max(2, math.ceil(0.1 * freq_hz - 1e-9))


#: Control input range of the paper's stage (V): the default wherever a plant does not say.
U_RANGE_V: tuple[float, float] = (0.0, 10.0)


#: Span of the Table III sine 50 − 40·cos(2πft) and of the polynomial profile (µm): the
#: default wherever a plant does not declare its own ``reference_range_um``.
REFERENCE_RANGE_UM: tuple[float, float] = (10.0, 90.0)


#: The paper's own Table III (e_max, e_rms in µm) for reference; its stage model differs.
PAPER_TABLE3: dict[str, dict[str, tuple[float, float]]] = {
    "IFF": {
        "1": (1.5648, 0.5973),
        "10": (2.3229, 0.7118),
        "50": (3.1484, 1.0548),
        "100": (4.8841, 1.7496),
    },
    "IFF+FB": {
        "1": (0.1396, 0.0361),
        "10": (0.5410, 0.2377),
        "50": (1.6544, 0.8004),
        "100": (2.3757, 1.3476),
    },
    "OfflineRBFNN+FB": {
        "1": (0.0605, 0.0163),
        "10": (0.0931, 0.0268),
        "50": (1.2890, 0.5899),
        "100": (1.9490, 0.9610),
    },
}
