"""Synthetic RBF problems shared by the network and training tests."""

import numpy as np
import pytest

from piezo_opt.models.network import RBFNetwork


def random_features(n, seed=0):
    """Features spanning the Table III range: r (µm), v (µm/s), a (µm/s²), jerk (µm/s³)."""
    rng = np.random.default_rng(seed)
    return np.column_stack(
        [
            rng.uniform(10, 90, n),
            rng.uniform(-2.5e4, 2.5e4, n),
            rng.uniform(-1.6e7, 1.6e7, n),
            rng.uniform(-1e10, 1e10, n),
        ]
    )


def known_network(j, seed=1, widths=(0.8, 1.5)):
    """Centres, widths and weights (V) of a known j-node network with outputs near 5 V."""
    rng = np.random.default_rng(seed)
    c = rng.uniform(-0.7, 0.7, (j, 4))
    b = rng.uniform(*widths, j)
    w = rng.uniform(0.5, 1.5, j) * 5 / j
    return c, b, w


def network_from(theta, scaler, n_hidden):
    """A fitted RBFNetwork with parameters θ and a FeatureScaler."""
    return RBFNetwork.from_theta(theta, scaler, n_hidden=n_hidden)


def assert_feasible(net, X, U):
    """The fitted network's output is inside [0, 10] V and its report's SSE is its own."""
    un = net.predict(X)
    rep = net.fit_report_
    assert un.min() >= -1e-6 and un.max() <= 10 + 1e-6
    assert rep.max_violation_v <= 1e-6
    assert rep.sse == pytest.approx(np.sum((U - un) ** 2), rel=1e-9)
