import numpy as np
import pytest

from piezo_opt.plant.protocol import FunctionPlant, OpenLoopPlant, Plant, as_plant
from piezo_opt.plant.stage import PiezoStage


def test_piezo_stage_is_a_plant():
    st = PiezoStage()
    assert isinstance(st, Plant)
    assert as_plant(st) is st
    assert st.fs == 20_000.0


def test_function_plant_wraps_a_step_function_and_reset():
    state = {"y": 0.0, "seed": None}

    def step(u):
        state["y"] = 0.5 * state["y"] + 2.0 * u
        return state["y"]

    def reset(seed=None):
        state["y"] = 0.0
        state["seed"] = seed

    p = FunctionPlant(step, fs=1000.0, reset=reset)
    assert p.step(1.0) == 2.0
    assert p.step(1.0) == 3.0
    p.reset(4)
    assert state == {"y": 0.0, "seed": 4}
    assert p.step(0.5) == 1.0


def test_function_plant_reset_without_seed_argument():
    calls = []
    p = FunctionPlant(lambda u: u, fs=10.0, reset=lambda: calls.append(1))
    p.reset(3)
    assert calls == [1]


def test_as_plant_wraps_callable_and_requires_fs():
    p = as_plant(lambda u: 3 * u, fs=100.0)
    assert isinstance(p, FunctionPlant)
    assert p.step(2.0) == 6.0
    with pytest.raises(TypeError, match="needs fs"):
        as_plant(lambda u: u)


def test_as_plant_names_missing_attributes():
    class Half:
        def step(self, u):
            return u

    with pytest.raises(TypeError, match="lacks fs, reset"):
        as_plant(Half())
    with pytest.raises(TypeError, match="not a Plant"):
        as_plant(42)


def test_bad_fs_and_non_finite_output():
    with pytest.raises(ValueError, match="fs"):
        FunctionPlant(lambda u: u, fs=-1.0)
    p = FunctionPlant(lambda u: float("nan"), fs=10.0)
    with pytest.raises(ValueError, match="non-finite"):
        p.step(1.0)


def test_open_loop_plant_simulates_and_refuses_to_step():
    p = OpenLoopPlant(lambda u, fs: np.cumsum(u) / fs, fs=10.0)
    np.testing.assert_allclose(p.simulate(np.ones(4)), [0.1, 0.2, 0.3, 0.4])
    with pytest.raises(TypeError, match="open loop only"):
        p.step(1.0)
    bad = OpenLoopPlant(lambda u, fs: u[:-1], fs=10.0)
    with pytest.raises(ValueError, match="shape"):
        bad.simulate(np.ones(4))


def test_input_range_of_a_plant():
    from piezo_opt.plant.params import StageParams
    from piezo_opt.plant.protocol import input_range_v

    assert input_range_v(PiezoStage()) == (0.0, 10.0)
    assert input_range_v(PiezoStage(StageParams(u_min_v=-2.0, u_max_v=8.0))) == (-2.0, 8.0)
    assert input_range_v(FunctionPlant(lambda u: u, fs=1000.0)) == (0.0, 10.0)

    class Odd:
        u_range_v = (5.0, 1.0)

    with pytest.raises(ValueError, match="u_min < u_max"):
        input_range_v(Odd())
    Odd.u_range_v = "x"
    with pytest.raises(ValueError, match=r"\(u_min, u_max\) in V"):
        input_range_v(Odd())


def test_capabilities_are_asked_of_the_protocol_not_the_class():
    from piezo_opt.plant import (
        FunctionPlant,
        ModelledPlant,
        PiezoStage,
        WholeRunPlant,
        sensor_noise_um,
    )

    stage = PiezoStage(use_compiler=False)
    black_box = FunctionPlant(lambda u: 2.0 * u, fs=1000.0)
    assert isinstance(stage, ModelledPlant) and isinstance(stage, WholeRunPlant)
    assert not isinstance(black_box, ModelledPlant)
    assert not isinstance(black_box, WholeRunPlant)
    assert sensor_noise_um(stage) == stage.params.sensor_noise_um
    assert sensor_noise_um(black_box) is None

    class BadNoise:
        sensor_noise_um = float("nan")

    with pytest.raises(ValueError, match="sensor_noise_um"):
        sensor_noise_um(BadNoise())
