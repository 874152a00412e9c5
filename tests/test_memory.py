"""Memory feedforward: play features, the linear tail, the residual network, the selection."""

import json

import numpy as np
import pytest
from rbf_cases import known_network

from piezo_opt.models.memory import (
    MEMORY_FRACTIONS,
    MemoryRBFNetwork,
    MemoryTail,
    memory_thresholds,
    play_features,
    residual_samples,
)
from piezo_opt.models.network import NotFittedError, RBFNetwork
from piezo_opt.models.selection import select_memory_capacity
from piezo_opt.rbf.core import pack_theta
from piezo_opt.rbf.scaler import FeatureScaler
from piezo_opt.signals import trajectories
from piezo_opt.signals.raster_scan import raster

FS = 10_000.0


def _sines(freqs=(5.0, 20.0, 50.0), amp=40.0, n_periods=3):
    return [
        trajectories.sine(f, offset_um=50.0, amplitude_um=amp, n_periods=n_periods, fs_hz=FS)
        for f in freqs
    ]


def _period(traj):
    return round(traj.period_s * traj.fs_hz)


def _true_tail(trajs, coef_seed=0):
    """A tail with known coefficients and the tables it produces on ``trajs``."""
    shape = MemoryTail.fit(trajs, [np.ones(_period(t)) for t in trajs], (1.0, 5.0, 20.0))
    rng = np.random.default_rng(coef_seed)
    scale = np.max(np.abs(np.vstack([shape.regressors(t) for t in trajs])), axis=0)
    coef = rng.normal(size=len(shape.coef)) / scale
    true = MemoryTail(
        shape.thresholds_um, shape.center_um, shape.half_range_um, shape.speed_um_per_s, coef
    )
    return true, [true.predict(t)[-_period(t) :] for t in trajs]


def test_play_features_follow_the_operator_by_hand():
    r = np.array([0.0, 3.0, 1.0, -2.0, 0.5])
    out = play_features(r, [0.0, 1.0])
    assert np.array_equal(out[:, 0], r)  # threshold 0: the input itself
    expected, z = [], 0.0
    for x in r:
        z = max(x - 1.0, min(x + 1.0, z))
        expected.append(z)
    assert np.allclose(out[:, 1], expected)
    assert np.allclose(out[:, 1], [0.0, 2.0, 2.0, -1.0, -0.5])


def test_play_features_reject_bad_input():
    with pytest.raises(ValueError, match=r"non-finite|NaN"):
        play_features([0.0, np.nan], [1.0])
    with pytest.raises(ValueError, match=">= 0"):
        play_features([0.0, 1.0], [-1.0])
    with pytest.raises(ValueError, match="one state per threshold"):
        play_features([0.0, 1.0], [1.0, 2.0], z0_um=[0.0])


def test_tail_recovers_known_coefficients():
    trajs = _sines()
    true, tables = _true_tail(trajs)
    fitted = MemoryTail.fit(trajs, tables, true.thresholds_um)
    for traj in trajs:
        assert np.allclose(fitted.predict(traj), true.predict(traj), atol=1e-6)
    assert len(fitted.coef) == 7 + 3 * 3
    assert fitted.regressor_names[:7] == (
        "1",
        "r_um",
        "v_um_per_s",
        "a_um_per_s2",
        "jerk_um_per_s3",
        "rho2",
        "rho3",
    )


def test_tail_scaling_comes_from_the_training_references():
    trajs = _sines()
    tail = MemoryTail.fit(trajs, [np.zeros(_period(t)) for t in trajs], (2.0,))
    assert tail.center_um == pytest.approx(50.0)
    assert tail.half_range_um == pytest.approx(40.0, rel=1e-3)
    assert tail.speed_um_per_s == pytest.approx(2 * np.pi * 50.0 * 40.0, rel=1e-3)
    assert np.allclose(tail.coef, 0.0)


def test_tail_errors_name_the_problem():
    trajs = _sines()
    with pytest.raises(ValueError, match="one table per trajectory"):
        MemoryTail.fit(trajs, [np.zeros(10)], (1.0,))
    with pytest.raises(ValueError, match="table 0 holds"):
        MemoryTail.fit(trajs[:1], [np.zeros(trajs[0].n_samples + 1)], (1.0,))
    with pytest.raises(ValueError, match="at least one"):
        MemoryTail.fit([], [], (1.0,))
    flat = trajectories.from_samples(np.arange(100) / FS, np.full(100, 5.0), fs_hz=FS)
    with pytest.raises(ValueError, match="do not move"):
        MemoryTail.fit([flat], [np.zeros(100)], (1.0,))
    with pytest.raises(ValueError, match="coefficients"):
        MemoryTail((1.0,), 50.0, 40.0, 1.0, (0.0,) * 3)
    with pytest.raises(ValueError, match="> 0"):
        MemoryTail((1.0,), 50.0, 0.0, 1.0, (0.0,) * 10)


def test_memory_thresholds_are_fractions_of_the_span():
    trajs = _sines()
    h = memory_thresholds(trajs)
    span = max(t.r.max() for t in trajs) - min(t.r.min() for t in trajs)
    assert np.allclose(h, np.asarray(MEMORY_FRACTIONS) * span)
    with pytest.raises(ValueError, match="memory fractions"):
        memory_thresholds(trajs, [])


def test_residual_samples_weight_every_trajectory_alike():
    trajs = _sines()
    true, tables = _true_tail(trajs)
    X, R, groups = residual_samples(true, trajs, tables, 100)
    assert X.shape == (R.size, 4)
    assert np.allclose(R, 0.0, atol=1e-9)  # the true tail leaves nothing
    counts = np.bincount(groups)
    assert counts.size == 3 and counts.min() >= 100 and counts.max() <= 200


def test_tail_only_network_reproduces_the_tail_and_round_trips(tmp_path):
    trajs = _sines()
    _, tables = _true_tail(trajs)
    tables = [np.clip(t + 5.0, 0.0, 10.0) for t in tables]
    model = MemoryRBFNetwork(0).fit(trajs, tables)
    assert model.network_ is None and model.fit_report_ is None
    assert np.allclose(model.predict(trajs[0].features()), model.tail_.predict(trajs[0]))
    ff = model.feedforward(trajs[1])
    assert ff.min() >= 0.0 and ff.max() <= 10.0
    path = model.save(tmp_path / "memory.json")
    data = json.loads(path.read_text())
    assert data["kind"] == "memory_rbf_network" and data["network"] is None
    again = MemoryRBFNetwork.load(path)
    for traj in trajs:
        assert np.array_equal(again.feedforward(traj), model.feedforward(traj))


def test_residual_network_fits_what_the_tail_leaves(tmp_path):
    trajs = _sines(n_periods=2)
    tables = []
    for t in trajs:
        n = _period(t)
        r, v = t.r[-n:], t.v[-n:]
        tables.append(0.1 * r + 0.2 * np.tanh(v / 2000.0) ** 3 + 0.05)  # not in the tail's span
    tail_only = MemoryRBFNetwork(0).fit(trajs, tables)
    model = MemoryRBFNetwork(5, samples_per_trajectory=200, max_iter=40).fit(trajs, tables)
    assert model.network_.n_hidden == 5
    assert model.network_.output_bounds == (-10.0, 10.0)

    def sse(m):
        return sum(
            float(np.sum((m.predict(t.features())[-_period(t) :] - u) ** 2))
            for t, u in zip(trajs, tables, strict=True)
        )

    assert sse(model) < sse(tail_only)
    again = MemoryRBFNetwork.load(model.save(tmp_path / "m.json"))
    assert np.allclose(
        again.predict(trajs[0].features()), model.predict(trajs[0].features()), rtol=0, atol=1e-12
    )


def test_memory_network_errors():
    with pytest.raises(NotFittedError, match="not fitted"):
        MemoryRBFNetwork().predict(_sines()[0].features())
    with pytest.raises(ValueError, match="n_hidden"):
        MemoryRBFNetwork(-1).fit(_sines(), [np.zeros(10)] * 3)
    with pytest.raises(ValueError, match="output_bounds"):
        MemoryRBFNetwork(0, output_bounds=(5.0, 1.0)).fit(_sines(), [np.zeros(10)] * 3)
    with pytest.raises(ValueError, match="not a valid memory"):
        MemoryRBFNetwork.from_dict({"hyper_parameters": {}})


def test_load_refuses_another_kind(tmp_path):
    path = tmp_path / "x.json"
    path.write_text(json.dumps({"schema_version": 1, "kind": "rbf_network"}))
    with pytest.raises(ValueError, match="memory RBF network"):
        MemoryRBFNetwork.load(path)


def test_selection_scores_held_out_trajectories_and_picks_the_lowest():
    trajs = _sines(freqs=(5.0, 20.0, 50.0, 80.0))
    _, tables = _true_tail(trajs)
    tables = [t + 5.0 for t in tables]
    calls = []

    def track(model, g):
        calls.append((model.n_hidden, g))
        idx = np.arange(trajs[g].n_samples - tables[g].size, trajs[g].n_samples)
        return (
            float(np.sqrt(np.mean((model.predict(trajs[g].features())[idx] - tables[g]) ** 2)))
            + 1e-9
        )

    sel = select_memory_capacity(
        trajs,
        tables,
        held_out=[1, 2],
        candidates=(0, 3),
        track=track,
        samples_per_trajectory=100,
        max_iter=20,
        memory_fractions=(1 / 80, 5 / 80, 20 / 80),  # the true tail's thresholds
    )
    assert sel.candidates == (0, 3) and sel.held_out == (1, 2)
    assert calls == [(0, 1), (0, 2), (3, 1), (3, 2)]
    assert sel.criterion == "closed-loop"
    # the data are a tail: the tail alone predicts the held-out tables exactly
    assert max(sel.val_sse_per_sample[0]) < 1e-10
    assert sel.best_n_hidden == int(np.argmin(sel.scores())) * 3
    assert sel.best_n_hidden == 0  # nothing is left for a residual network to learn
    d = sel.to_dict()
    assert d["best_n_hidden"] == sel.best_n_hidden and len(d["held_out_e_rms_um"]) == 2
    no_track = select_memory_capacity(trajs, tables, candidates=(0,))
    assert no_track.criterion == "V2" and no_track.held_out_e_rms_um is None
    assert no_track.held_out == (0, 1, 2, 3)


class _TableRms:
    """A picklable ``track``: the rms distance to the held-out table (V), plus 1e-9."""

    def __init__(self, trajs, tables):
        self.trajs, self.tables = trajs, tables

    def __call__(self, model, g):
        n = self.tables[g].size
        u = model.predict(self.trajs[g].features())[-n:]
        return float(np.sqrt(np.mean((u - self.tables[g]) ** 2))) + 1e-9


def test_selection_is_the_same_on_two_workers():
    trajs = _sines(freqs=(5.0, 20.0, 50.0, 80.0))
    _, tables = _true_tail(trajs)
    tables = [t + 5.0 + 0.05 * np.sin(np.arange(t.size)) for t in tables]
    kw = dict(held_out=[1, 2], candidates=(0, 3), samples_per_trajectory=100, max_iter=20)
    track = _TableRms(trajs, tables)
    one = select_memory_capacity(trajs, tables, track=track, workers=1, **kw)
    two = select_memory_capacity(trajs, tables, track=track, workers=2, **kw)
    assert one.val_sse_per_sample == two.val_sse_per_sample
    assert one.held_out_e_rms_um == two.held_out_e_rms_um
    assert one.best_n_hidden == two.best_n_hidden
    assert all(np.isfinite(one.held_out_e_rms_um[1]))  # the residual folds were fitted

    # a closure cannot be sent to the workers: its folds are fitted here, same result
    def closure(model, g):
        return track(model, g)

    local = select_memory_capacity(trajs, tables, track=closure, workers=2, **kw)
    assert local.held_out_e_rms_um == one.held_out_e_rms_um


def test_selection_errors():
    trajs = _sines()
    tables = [np.zeros(_period(t)) for t in trajs]
    with pytest.raises(ValueError, match="at least two"):
        select_memory_capacity(trajs[:1], tables[:1])
    with pytest.raises(ValueError, match="held_out"):
        select_memory_capacity(trajs, tables, held_out=[5])
    with pytest.raises(ValueError, match="candidates"):
        select_memory_capacity(trajs, tables, candidates=(-1,))


# -- one predict convention ------------------------------------------------------------------
def _memory_model_with_residual():
    """A fitted memory model: the true tail of the sines plus a known 6-node network."""
    trajs = _sines()
    tail, _ = _true_tail(trajs)
    scaler = FeatureScaler.from_data(np.vstack([t.features() for t in trajs]))
    net = RBFNetwork.from_theta(
        pack_theta(*known_network(6)), scaler, n_hidden=6, output_bounds=(-10.0, 10.0)
    )
    return MemoryRBFNetwork.from_parts(tail, net)


@pytest.mark.parametrize(
    "traj",
    [
        trajectories.sine(20.0, offset_um=50.0, amplitude_um=30.0, n_periods=2, fs_hz=FS),
        raster(10.0, n_periods=2, fs_hz=FS),
    ],
    ids=["sine", "raster"],
)
def test_memory_predict_takes_the_features_as_the_network_does(traj):
    model = _memory_model_with_residual()
    X = traj.features()
    new = model.predict(X)
    # the old call (a Trajectory) still works, deprecated, and gives the same volts
    with pytest.warns(DeprecationWarning, match="features"):
        old = model.predict(traj)
    np.testing.assert_allclose(new, old, rtol=0, atol=1e-12)
    # what the old predict computed: the tail on the trajectory plus the network on X
    by_parts = model.tail_.predict(traj) + model.network_.predict(X)
    np.testing.assert_allclose(new, by_parts, rtol=0, atol=1e-12)
    # the plays run from X[:, 0]'s first row: another start moves the tail's output
    assert np.max(np.abs(model.predict(X[1:]) - new[1:])) > 1e-9
    lo, hi = model.output_bounds
    np.testing.assert_array_equal(model.feedforward(traj), np.clip(new, lo, hi))


def test_memory_predict_rejects_features_of_the_wrong_shape():
    model = _memory_model_with_residual()
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        model.predict(np.zeros((10, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        model.predict(np.full((4, 4), np.nan))
