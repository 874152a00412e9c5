import numpy as np
import pytest

from piezo_opt.control.frf import measure_response, resonance_hz
from piezo_opt.plant.characterise import loop_width
from piezo_opt.plant.protocol import FunctionPlant


def test_loop_width_of_an_ellipse():
    """y = sin(θ − φ) against u = sin θ: the vertical width at u = 0 is 2 sin φ of a 2 range."""
    th = np.linspace(0, 2 * np.pi, 4001)[:-1]
    phi = 0.2
    width = loop_width(np.sin(th), np.sin(th - phi))
    assert width == pytest.approx(np.sin(phi), rel=1e-3)


def test_loop_width_needs_a_loop():
    with pytest.raises(ValueError, match="rise and fall"):
        loop_width(np.linspace(0, 1, 10), np.linspace(0, 1, 10))


def test_frequency_response_of_a_known_first_order_plant():
    a = 0.9
    state = {"y": 0.0}

    def step(u):
        state["y"] = a * state["y"] + (1 - a) * 2.0 * u
        return state["y"]

    plant = FunctionPlant(step, fs=1000.0, reset=lambda: state.update(y=0.0))
    # lines 10-200 Hz every 10 Hz (period 100 samples), 1 V around 0 V; after three skipped
    # periods the lag's transient (0.9^k) is below 1e-13 of the response
    r = measure_response(plant, 0.0, 1.0, 100, np.arange(1, 21), n_avg=1, n_skip=3)
    f, h = r.f_hz, r.response
    z = np.exp(2j * np.pi * f / 1000.0)
    expected = (1 - a) * 2.0 * z / (z - a)  # y after the sample: z·(1−a)·2/(z−a)
    np.testing.assert_allclose(h, expected, rtol=1e-6)
    assert resonance_hz(f, h) == 10.0
