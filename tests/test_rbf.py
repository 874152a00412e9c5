import json

import casadi as ca
import numpy as np
import pytest
from rbf_cases import known_network, network_from, random_features

from piezo_opt.models.network import NotFittedError, RBFNetwork
from piezo_opt.rbf.core import pack_theta, rbf_forward, unpack_theta
from piezo_opt.rbf.scaler import FeatureScaler
from piezo_opt.signals import trajectories
from piezo_opt.signals.raster_scan import raster
from piezo_opt.training.problem import residual_jacobian_function
from piezo_opt.training.solve import FitError


def _truth():
    return known_network(15)


@pytest.fixture(scope="module")
def fitted():
    X = random_features(400)
    sc = FeatureScaler.from_data(X)
    c, b, w = _truth()
    U = rbf_forward(sc.transform(X), c, b, w)
    net = RBFNetwork(seed=0, max_iter=60)
    return net.fit(X, U), X, U


def test_forward_numpy_equals_casadi():
    c, b, w = _truth()
    x = np.random.default_rng(2).uniform(-1, 1, (7, 4))
    theta = pack_theta(c, b, w)
    sym = ca.SX.sym("t", theta.size)
    cs, bs, ws = unpack_theta(sym, 15)
    xs = ca.SX.sym("x", 7, 4)
    f = ca.Function("f", [xs, sym], [rbf_forward(xs, cs, bs, ws)])
    np.testing.assert_allclose(np.array(f(x, theta)).ravel(), rbf_forward(x, c, b, w), rtol=1e-14)
    c2, b2, w2 = unpack_theta(theta, 15)
    for got, want in ((c2, c), (b2, b), (w2, w)):
        np.testing.assert_array_equal(got, want)


def test_eq3_and_eq7_by_hand():
    c = np.array([[0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    b = np.array([1.0, 0.5])
    w = np.array([2.0, 3.0])
    x = np.array([[0.5, 0.0, 0.0, 0.0]])
    expected = 2 * np.exp(-0.25 / 2) + 3 * np.exp(-0.25 / 0.5)
    assert rbf_forward(x, c, b, w)[0] == pytest.approx(expected, rel=1e-15)


def test_ad_gradient_equals_finite_differences():
    """∂/∂θ of ½ Σ (U − U_n)² from CasADi AD against central differences (rel. 1e-6)."""
    rng = np.random.default_rng(3)
    x = rng.uniform(-1, 1, (50, 4))
    u = rng.uniform(0, 10, 50)
    theta = pack_theta(*_truth())
    f = residual_jacobian_function(15)
    out = np.array(f.map(50)(theta, np.column_stack([x, u]).T)).T
    e, jac = out[:, 0], out[:, 1:]
    grad = jac.T @ e

    def loss(th):
        return 0.5 * np.sum((u - rbf_forward(x, *unpack_theta(th, 15))) ** 2)

    h = 1e-6
    fd = np.array(
        [(loss(theta + h * d) - loss(theta - h * d)) / (2 * h) for d in np.eye(theta.size)]
    )
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def test_scaler_maps_to_unit_box_and_compresses():
    X = random_features(1000)
    sc = FeatureScaler.from_data(X)
    xs = sc.transform(X)
    assert np.all(xs >= -1 - 1e-12) and np.all(xs <= 1 + 1e-12)
    assert xs[:, 0].min() == pytest.approx(-1) and xs[:, 0].max() == pytest.approx(1)
    small = X[:1].copy()
    small[0, 1:] = 1e-3 * np.array(sc.half_range[1:])
    expected = np.arcsinh(0.1) / np.arcsinh(100.0)
    assert sc.transform(small)[0, 1:] == pytest.approx([expected] * 3)
    cube = FeatureScaler.from_data(X, "cbrt")
    assert cube.transform(small)[0, 1:] == pytest.approx([0.1, 0.1, 0.1])
    lin = FeatureScaler.from_data(X, "linear")
    assert lin.transform(small)[0, 1:] == pytest.approx([1e-3, 1e-3, 1e-3])
    with pytest.raises(ValueError, match="compress"):
        FeatureScaler.from_data(X, "log")
    assert FeatureScaler.from_dict(sc.to_dict()) == sc


def test_fit_respects_bounds_and_reduces_sse(fitted):
    net, X, U = fitted
    rep = net.fit_report_
    assert rep.success
    b_min, b_max = net.width_bounds
    assert np.all(net.widths_ >= b_min - 1e-12) and np.all(net.widths_ <= b_max + 1e-12)
    un = net.predict(X)
    assert un.min() >= -1e-6 and un.max() <= 10 + 1e-6
    assert rep.max_violation_v <= 1e-6
    assert rep.sse == pytest.approx(np.sum((U - un) ** 2), rel=1e-9)
    assert rep.rms_v < 0.05 * np.std(U)
    assert net.centers_.shape == (15, 4) and net.weights_.shape == (15,)


def test_output_bound_is_enforced_on_every_sample():
    """Targets above 10 V: the fit saturates at the bound instead of following them."""
    X = random_features(250, seed=4)
    U = 1.0 + 11.0 * (X[:, 0] - 10) / 80  # 1 V .. 12 V
    net = RBFNetwork(n_hidden=6, seed=0, max_iter=300).fit(X, U)
    un = net.predict(X)
    assert un.max() <= 10 + 1e-6
    assert un.max() > 9.5
    assert net.fit_report_.max_violation_v <= 1e-6


def test_to_casadi_matches_predict(fitted):
    net, X, _ = fitted
    f = net.to_casadi()
    assert f.name() == "rbf_feedforward"
    assert f.name_in() == ["X", "theta"] and f.name_out() == ["u"]
    got = np.array([float(f(x, net.theta_)) for x in X[:20]])
    np.testing.assert_allclose(got, net.predict(X[:20]), rtol=1e-12)


def test_json_round_trip_is_exact(fitted, tmp_path):
    net, X, _ = fitted
    path = net.save(tmp_path / "model.json")
    back = RBFNetwork.load(path)
    np.testing.assert_array_equal(back.predict(X), net.predict(X))
    assert back.get_params() == net.get_params()
    data = json.loads(path.read_text())
    assert data["schema_version"] == 1 and data["kind"] == "rbf_network"
    assert data["fit_report"]["solver"] == "ipopt"


def test_bad_model_files(fitted, tmp_path):
    net, _, _ = fitted
    good = json.loads(net.save(tmp_path / "m.json").read_text())
    cases = {
        "kind": {**good, "kind": "mpi_model"},
        "schema": {**good, "schema_version": 99},
        "shape": {**good, "widths": good["widths"][:-1]},
        "zero width": {**good, "widths": [0.0] * 15},
        "missing": {k: v for k, v in good.items() if k != "scaler"},
    }
    for name, data in cases.items():
        p = tmp_path / f"{name}.json"
        p.write_text(json.dumps(data))
        with pytest.raises(ValueError):
            RBFNetwork.load(p)
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a JSON"):
        RBFNetwork.load(tmp_path / "junk.json")


def test_errors_before_fit_and_on_bad_input():
    net = RBFNetwork()
    with pytest.raises(NotFittedError):
        net.predict(random_features(3))
    with pytest.raises(NotFittedError):
        net.feedforward(trajectories.sine(10.0))
    X = random_features(50)
    bad = X.copy()
    bad[7, 2] = np.nan
    with pytest.raises(ValueError, match="row 7, column a_um_per_s2"):
        net.fit(bad, np.ones(50))
    with pytest.raises(ValueError, match=r"shape \(N, 4\)"):
        net.fit(X[:, :3], np.ones(50))
    with pytest.raises(ValueError, match="U must have shape"):
        net.fit(X, np.ones(49))
    with pytest.raises(ValueError, match="singularity"):
        RBFNetwork(width_bounds=(0.0, 2.0)).fit(X, np.ones(50))
    with pytest.raises(ValueError, match="hessian"):
        RBFNetwork(hessian="newton").fit(X, np.ones(50))


def test_failed_fit_raises_and_keeps_previous_parameters(fitted):
    net, X, U = fitted
    before = net.theta_.copy()
    bounds = net.output_bounds
    net.max_iter = 25
    net.output_bounds = (5.0, 5.001)  # infeasible: no weights keep every output in 1 mV
    with pytest.raises(FitError, match=r"bounds \[5, 5.001\] V") as exc:
        net.fit(X, U)
    net.max_iter = 60
    net.output_bounds = bounds
    assert exc.value.report.success is False
    np.testing.assert_array_equal(net.theta_, before)


def test_known_15_node_network_is_recovered_to_sse_1e_8():
    """Data of a known 15-node RBF; IPOPT from the truth perturbed by 5 % (seeded).

    Measured: the perturbed start has SSE ≈ 1 V²; the fit ends at ≈ 1e-9 V². From the
    k-means++ start the same problem stalls near 1e-6 V².
    """
    X = random_features(300)
    sc = FeatureScaler.from_data(X)
    c, b, w = _truth()
    U = rbf_forward(sc.transform(X), c, b, w)
    truth = pack_theta(c, b, w)
    start = truth * (1 + 0.05 * np.random.default_rng(0).normal(size=truth.size))
    init = network_from(start, sc, 15)
    sse0 = float(np.sum((U - init.predict(X)) ** 2))
    net = RBFNetwork(15, regularization=0.0, max_iter=300, seed=0).fit(X, U, init=init)
    rep = net.fit_report_
    assert sse0 > 0.1
    assert rep.success and rep.sse <= 1e-8
    assert rep.sse == pytest.approx(np.sum((U - net.predict(X)) ** 2), rel=1e-6, abs=1e-12)
    assert net.scaler_ is init.scaler_
    np.testing.assert_allclose(net.predict(X), U, atol=1e-4)


def test_warm_start_rejects_bad_init(fitted):
    net, X, U = fitted
    with pytest.raises(ValueError, match="hidden nodes"):
        RBFNetwork(7).fit(X, U, init=net)
    with pytest.raises(NotFittedError):
        RBFNetwork(15).fit(X, U, init=RBFNetwork(15))
    with pytest.raises(TypeError, match="fitted RBFNetwork"):
        RBFNetwork(15).fit(X, U, init=net.theta_)


# -- building from θ, scikit-learn parameters ------------------------------------------------
def test_from_theta_builds_the_fitted_network(fitted):
    net, X, _ = fitted
    params = net.get_params()
    back = RBFNetwork.from_theta(net.theta_, net.scaler_, **params)
    np.testing.assert_array_equal(back.theta_, net.theta_)
    np.testing.assert_array_equal(back.predict(X), net.predict(X))
    assert back.get_params() == params and back.scaler_ is net.scaler_
    assert back.fit_report_ is None
    with_report = RBFNetwork.from_theta(
        net.theta_, net.scaler_, fit_report=net.fit_report_, **params
    )
    assert with_report.fit_report_ is net.fit_report_


def test_from_theta_rejects_bad_input(fitted):
    net, _, _ = fitted
    theta, sc = net.theta_, net.scaler_
    with pytest.raises(ValueError, match="6·J = 90"):
        RBFNetwork.from_theta(theta[:-1], sc)
    bad = theta.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        RBFNetwork.from_theta(bad, sc)
    bad = theta.copy()
    bad[4 * 15] = 0.0
    with pytest.raises(ValueError, match="singularity"):
        RBFNetwork.from_theta(bad, sc)
    with pytest.raises(TypeError, match="FeatureScaler"):
        RBFNetwork.from_theta(theta, sc.to_dict())
    with pytest.raises(ValueError, match="unknown RBFNetwork hyper-parameter"):
        RBFNetwork.from_theta(theta, sc, n_nodes=15)
    with pytest.raises(ValueError, match="hessian"):
        RBFNetwork.from_theta(theta, sc, hessian="newton")
    with pytest.raises(ValueError, match="singularity"):
        RBFNetwork.from_theta(theta, sc, width_bounds=(0.0, 2.0))


def test_get_params_set_params_round_trip():
    net = RBFNetwork(9, regularization=(1e-3, 0.0, 1e-5), hessian="exact", compress="cbrt")
    params = net.get_params()
    assert RBFNetwork(**params).get_params() == params
    other = RBFNetwork().set_params(**params)
    assert other.get_params() == params
    assert params["regularization"] == (1e-3, 0.0, 1e-5)
    assert params["width_bounds"] == (0.05, 2.0) and params["n_hidden"] == 9
    assert RBFNetwork().set_params(max_iter=3) is not None
    with pytest.raises(ValueError, match="unknown RBFNetwork hyper-parameter"):
        RBFNetwork().set_params(n_nodes=3)


def test_check_params_names_the_bad_hyper_parameter():
    RBFNetwork().check_params()
    for kwargs, match in (
        ({"n_hidden": 0}, "n_hidden"),
        ({"width_bounds": (0.5, 0.1)}, "width_bounds"),
        ({"output_bounds": (10.0, 0.0)}, "output_bounds"),
        ({"regularization": -1.0}, "regularization"),
        ({"hessian": "newton"}, "hessian"),
        ({"compress": "log"}, "compress"),
    ):
        with pytest.raises(ValueError, match=match):
            RBFNetwork(**kwargs).check_params()
    settings = RBFNetwork(7, regularization=1e-4).fit_settings()
    assert settings.n_hidden == 7 and settings.lambdas == (1e-4, 1e-4, 1e-4)


# -- one θ layout: merged helpers against the formulas they replace ---------------------------
def test_theta_slices_and_unpack_match_the_old_layout():
    from piezo_opt.rbf.core import theta_slices

    j = 5
    theta = np.random.default_rng(4).normal(size=6 * j)
    sc, sb, sw = theta_slices(j)
    np.testing.assert_array_equal(theta[sc], theta[: 4 * j])
    np.testing.assert_array_equal(theta[sb], theta[4 * j : 5 * j])
    np.testing.assert_array_equal(theta[sw], theta[5 * j : 6 * j])
    c = unpack_theta(theta, j)[0]
    np.testing.assert_array_equal(c, theta[: 4 * j].reshape(j, 4))
    sym = ca.SX.sym("t", 6 * j)
    cs, bs, ws = unpack_theta(sym, j)
    f = ca.Function("f", [sym], [ca.vec(cs.T), bs, ws])
    old = (theta[: 4 * j], theta[4 * j : 5 * j], theta[5 * j :])
    for got, want in zip(f(theta), old, strict=True):
        np.testing.assert_array_equal(np.array(got).ravel(), want)


def test_node_positions_match_the_old_per_node_orders():
    from piezo_opt.rbf.core import node_positions
    from piezo_opt.training.residuals import hessian_pattern

    j = 4
    old_order = [
        idx
        for n in range(j)
        for idx in (4 * n, 4 * n + 1, 4 * n + 2, 4 * n + 3, 4 * j + n, 5 * j + n)
    ]
    np.testing.assert_array_equal(node_positions(j).ravel(), old_order)
    rows, cols = [], []
    for n in range(j):
        cj = [4 * n + i for i in range(4)]
        bj, wj = 4 * j + n, 5 * j + n
        pairs = [(cj[i], cj[k]) for i in range(4) for k in range(i, 4)]
        pairs += [(ci, bj) for ci in cj] + [(ci, wj) for ci in cj] + [(bj, bj), (bj, wj)]
        rows.extend(r for r, _ in pairs)
        cols.extend(c for _, c in pairs)
    got_rows, got_cols = hessian_pattern(j)
    np.testing.assert_array_equal(got_rows, rows)
    np.testing.assert_array_equal(got_cols, cols)


def test_per_group_matches_the_old_concatenation():
    from piezo_opt.rbf.core import per_group

    j, v = 6, (0.3, 1e-4, 7.0)
    old = np.concatenate([np.full(4 * j, v[0]), np.full(j, v[1]), np.full(j, v[2])])
    np.testing.assert_array_equal(per_group(v, j), old)
    lo = per_group((-np.inf, 0.05, -np.inf), j)
    old_lo = np.full(6 * j, -np.inf)
    old_lo[4 * j : 5 * j] = 0.05
    np.testing.assert_array_equal(lo, old_lo)


def test_rbf_jacobian_matches_ad_and_the_network_jacobian():
    from piezo_opt.rbf.core import network_jacobian, rbf_jacobian

    c, b, w = _truth()
    theta = pack_theta(c, b, w)
    x = np.random.default_rng(8).uniform(-1, 1, (9, 4))
    jac = rbf_jacobian(x, c, b, w)
    np.testing.assert_array_equal(network_jacobian(theta, x), jac)
    fun = residual_jacobian_function(15)
    ad = np.array([np.array(fun(theta, np.append(xk, 0.0))).ravel()[1:] for xk in x])
    np.testing.assert_allclose(-ad, jac, rtol=0, atol=1e-12 * np.abs(jac).max())


@pytest.mark.parametrize(
    "traj",
    [trajectories.sine(50.0, n_periods=1), raster(10.0, n_periods=1)],
    ids=["sine", "raster"],
)
def test_predict_takes_the_features_and_feedforward_the_trajectory(traj):
    # predict(X): X (N, 4) = (r, v, a, jerk), unsaturated; feedforward(trajectory): clipped
    X = traj.features()
    net = network_from(pack_theta(*known_network(5)), FeatureScaler.from_data(X), 5)
    u = net.predict(X)
    c, b, w = known_network(5)
    np.testing.assert_allclose(u, rbf_forward(net.scaler_.transform(X), c, b, w), rtol=1e-14)
    np.testing.assert_array_equal(net.feedforward(traj), np.clip(u, *net.output_bounds))
    # a memoryless network: each row's output depends on that row alone
    np.testing.assert_allclose(net.predict(X[::-1]), u[::-1], rtol=1e-13)
