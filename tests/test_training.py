import argparse
import csv
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from rbf_cases import assert_feasible, known_network, random_features

from piezo_opt.cli.train import register as register_train
from piezo_opt.closed_loop import simulate
from piezo_opt.control.design import design_for_stage
from piezo_opt.io import RecordedRun, write_run_csv
from piezo_opt.models.network import NotFittedError, RBFNetwork
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.rbf.core import pack_theta, rbf_forward
from piezo_opt.rbf.scaler import FeatureScaler
from piezo_opt.signals import trajectories
from piezo_opt.training.folds import group_folds, interior_groups, kfold_indices
from piezo_opt.training.gradient_descent import (
    DEFAULT_LEARNING_RATES,
    LossGradient,
    fit_gradient_descent,
)
from piezo_opt.training.init import initial_theta
from piezo_opt.training.selection import select_capacity, select_hidden_nodes
from piezo_opt.training.solve import FitError, FitInterrupted

ROOT = Path(__file__).resolve().parents[1]


def _truth():
    return known_network(9, widths=(0.6, 1.2))


@pytest.fixture(scope="module")
def small():
    """400 samples of a known 9-node network plus 10 mV noise."""
    X = random_features(400)
    U = rbf_forward(FeatureScaler.from_data(X).transform(X), *_truth())
    U = U + np.random.default_rng(5).normal(0.0, 0.01, U.size)
    return X, U


@pytest.fixture(scope="module")
def gd_fit(small):
    X, U = small
    net = RBFNetwork(9, width_bounds=(0.3, 0.6), seed=0)
    fitted = fit_gradient_descent(net, X, U, max_iter=300)
    return fitted, fitted.fit_report_


# -- gradient descent --------------------------------------------------------------------
def test_gd_decreases_sse_monotonically_and_keeps_widths_in_bounds(gd_fit, small):
    X, U = small
    net, rep = gd_fit
    hist = net.fit_history_
    assert rep.solver == "gradient-descent"
    assert rep.status == "max_iter" and rep.iterations == 300 and not rep.converged
    assert hist.iteration.tolist() == list(range(301))
    assert np.all(np.diff(hist.objective) <= 0)
    assert np.all(np.diff(hist.sse) <= 1e-12 * hist.sse[:-1])
    assert hist.sse[-1] < 0.7 * hist.sse[0]
    assert np.all(np.diff(hist.wall_time_s) >= 0) and hist.wall_time_s[-1] <= rep.wall_time_s
    assert np.all(net.widths_ >= 0.3) and np.all(net.widths_ <= 0.6)
    assert np.any(net.widths_ == 0.3) or np.any(net.widths_ == 0.6)  # the projection acted
    assert rep.sse == pytest.approx(hist.sse[-1], rel=1e-12)
    assert rep.sse == pytest.approx(np.sum((U - net.predict(X)) ** 2), rel=1e-9)
    assert rep.rms_v == pytest.approx(np.sqrt(rep.sse / 400))
    assert net.fit_report_ is rep and rep.success and rep.max_violation_v == 0.0


def test_ipopt_reaches_lower_sse_than_gd_from_the_same_start(gd_fit, small):
    X, U = small
    _, rep_gd = gd_fit
    net = RBFNetwork(9, width_bounds=(0.3, 0.6), seed=0, max_iter=100).fit(X, U)
    assert net.fit_report_.sse <= rep_gd.sse
    assert net.fit_report_.sse < 0.5 * rep_gd.sse
    # same initialisation: the same loss at iteration 0 (widths inside their bounds, where
    # IPOPT does not move the starting point)
    f0 = []
    gd = RBFNetwork(9, seed=0)
    gd = fit_gradient_descent(gd, X, U, max_iter=0)
    RBFNetwork(9, seed=0, max_iter=1).fit(X, U, progress=lambda k, f: f0.append(f))
    assert f0[0] == pytest.approx(gd.fit_history_.objective[0], rel=1e-9)


def test_gd_gradient_equals_central_finite_differences(small):
    X, U = small
    x = FeatureScaler.from_data(X).transform(X[:60])
    u = U[:60]
    lam = (1e-3, 1e-2, 1e-1)  # also checks the λθ part, per group
    loss = LossGradient(9, x, u, lam)
    c, b, w = _truth()
    theta = pack_theta(c + 0.05, b * 1.1, w - 0.1)
    _, grad, sse = loss(theta)
    e = u - rbf_forward(x, c + 0.05, b * 1.1, w - 0.1)
    assert sse == pytest.approx(e @ e, rel=1e-12)
    h = 1e-6
    fd = np.array(
        [(loss(theta + h * d)[0] - loss(theta - h * d)[0]) / (2 * h) for d in np.eye(theta.size)]
    )
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def test_gd_target_sse_and_time_budget(small):
    X, U = small
    sse0 = fit_gradient_descent(RBFNetwork(9, seed=0), X, U, max_iter=0).fit_report_.sse
    target = 0.6 * sse0
    net = RBFNetwork(9, seed=0)
    net = fit_gradient_descent(net, X, U, max_iter=10_000, target_sse=target)
    rep = net.fit_report_
    hist = net.fit_history_
    assert rep.status == "target_reached" and rep.converged
    assert hist.sse[0] == sse0 and rep.sse <= target < hist.sse[-2]
    assert hist.time_to_reach(target) == pytest.approx(hist.wall_time_s[-1])
    assert hist.time_to_reach(0.0) is None
    assert hist.sse_at(hist.wall_time_s[-1]) == rep.sse
    assert hist.sse_at(-1.0) == np.inf
    rep0 = fit_gradient_descent(RBFNetwork(9), X, U, max_iter=10, time_budget_s=0.0).fit_report_
    assert rep0.status == "time_budget" and rep0.iterations == 0


def test_gd_armijo_decreases_with_steps_that_fixed_step_cannot_take(small):
    X, U = small
    big = tuple(64 * v for v in DEFAULT_LEARNING_RATES)
    net = RBFNetwork(9, seed=0)
    net = fit_gradient_descent(net, X, U, learning_rates=big, max_iter=60, step="armijo")
    rep = net.fit_report_
    assert np.all(np.diff(net.fit_history_.objective) <= 0)
    assert rep.sse < net.fit_history_.sse[0]
    assert rep.hessian == "none, armijo step"


def test_gd_divergence_raises_and_leaves_the_estimator_unfitted(small):
    X, U = small
    net = RBFNetwork(9, seed=0)
    with pytest.raises(FitError, match="diverged") as info:
        fit_gradient_descent(net, X, U, learning_rates=(0.0, 0.0, 1e3), max_iter=50)
    assert info.value.report.status == "diverged" and not info.value.report.success
    with pytest.raises(NotFittedError):
        net.predict(X)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"learning_rates": (0.1, 0.1)}, "learning_rates"),
        ({"learning_rates": (0.1, -1.0, 0.1)}, "learning_rates"),
        ({"step": "newton"}, "step"),
        ({"max_iter": -1}, "max_iter"),
    ],
)
def test_gd_rejects_bad_settings(small, kwargs, match):
    X, U = small
    with pytest.raises(ValueError, match=match):
        fit_gradient_descent(RBFNetwork(9), X, U, **kwargs)


def test_gd_seed_changes_the_start_and_is_reproducible(small):
    X, U = small
    runs = [
        fit_gradient_descent(RBFNetwork(9), X, U, max_iter=5, seed=s).fit_report_.sse
        for s in (0, 0, 3)
    ]
    assert runs[0] == runs[1] != runs[2]
    x = FeatureScaler.from_data(X).transform(X)
    th = initial_theta(x, U, 9, (0.05, 2.0), np.random.default_rng([0, 0]))
    net = RBFNetwork(9, max_iter=0)
    net = fit_gradient_descent(net, X, U, max_iter=0)
    np.testing.assert_array_equal(net.theta_, th)


# -- hidden-node selection ---------------------------------------------------------------
def test_kfold_indices_partition_and_determinism():
    folds = kfold_indices(103, 5, seed=7)
    assert len(folds) == 5 and sorted(len(f) for f in folds) == [20, 20, 21, 21, 21]
    np.testing.assert_array_equal(np.sort(np.concatenate(folds)), np.arange(103))
    again = kfold_indices(103, 5, seed=7)
    assert all(np.array_equal(a, b) for a, b in zip(folds, again, strict=True))
    other = kfold_indices(103, 5, seed=8)
    assert not all(np.array_equal(a, b) for a, b in zip(folds, other, strict=True))
    blocks = kfold_indices(10, 2, shuffle=False)
    np.testing.assert_array_equal(blocks[0], np.arange(5))
    with pytest.raises(ValueError, match="k_folds"):
        kfold_indices(10, 1)


def test_select_hidden_nodes_on_a_known_9_node_network(small, tmp_path):
    X, U = small
    seen = []
    sel = select_hidden_nodes(
        X,
        U,
        candidates=(3, 7, 9),
        k_folds=3,
        seed=0,
        max_iter=40,
        constraint_samples=50,
        progress=lambda j, f, rep: seen.append((j, f)),
    )
    assert [s.n_hidden for s in sel.scores] == [3, 7, 9]
    assert seen == [(j, f) for j in (3, 7, 9) for f in range(3)]
    for s in sel.scores:
        assert s.n_failed == 0 and len(s.fold_val_sse_per_sample) == 3
        assert np.isfinite(s.val_sse_per_sample_mean) and s.val_sse_per_sample_std > 0
        assert s.val_sse_per_sample_mean == pytest.approx(np.mean(s.fold_val_sse_per_sample))
        assert 0 < s.train_sse_per_sample_mean and s.fit_time_s > 0
    assert sel.best_n_hidden >= 7 and sel.best_n_hidden_1se >= 7
    three = sel.score(3).val_sse_per_sample_mean
    assert three > 2 * sel.score(sel.best_n_hidden).val_sse_per_sample_mean
    assert sel.n_samples == 400 and sel.k_folds == 3
    rows = list(csv.DictReader(sel.to_csv(tmp_path / "t.csv").open()))
    assert [int(r["n_hidden"]) for r in rows] == [3, 7, 9]
    assert float(rows[2]["val_sse_per_sample_mean_v2"]) == pytest.approx(
        sel.score(9).val_sse_per_sample_mean, rel=1e-9
    )
    # same seed, same folds, same scores
    again = select_hidden_nodes(
        X, U, candidates=(9,), k_folds=3, seed=0, max_iter=40, constraint_samples=50
    )
    assert again.score(9).fold_val_sse_per_sample == sel.score(9).fold_val_sse_per_sample
    assert sel.to_dict()["best_n_hidden"] == sel.best_n_hidden


def test_select_hidden_nodes_rejects_bad_candidates(small):
    X, U = small
    with pytest.raises(ValueError, match="candidates"):
        select_hidden_nodes(X, U, candidates=())
    with pytest.raises(ValueError, match="n_hidden"):
        select_hidden_nodes(X, U, candidates=(7,), n_hidden=3)


def test_group_folds_hold_out_each_group_once():
    groups = np.array([2, 0, 0, 1, 2, 2, 1, 0])
    folds, labels = group_folds(groups, 8)
    assert labels == [0, 1, 2]
    np.testing.assert_array_equal(np.sort(np.concatenate(folds)), np.arange(8))
    for fold, lab in zip(folds, labels, strict=True):
        assert np.all(groups[fold] == lab) and np.sum(groups == lab) == fold.size
    names, labels = group_folds(np.array(["b", "a", "b"]))
    assert labels == ["a", "b"] and [f.tolist() for f in names] == [[1], [0, 2]]
    with pytest.raises(ValueError, match="two distinct"):
        group_folds(np.zeros(5, dtype=int))
    with pytest.raises(ValueError, match="one label per sample"):
        group_folds(np.array([0, 1, 1]), 4)
    with pytest.raises(ValueError, match="1-D"):
        group_folds(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="NaN"):
        group_folds(np.array([0.0, 1.0, np.nan]))


def test_interior_groups_are_inside_the_others_feature_range():
    rng = np.random.default_rng(0)
    inner = rng.uniform(-1, 1, (50, 4))
    outer = 2.0 * inner
    far = 2.0 * inner
    far[0, 2] = 5.0  # one acceleration beyond every other group's
    X = np.vstack([inner, outer, far])
    groups = np.repeat(["inner", "outer", "far"], 50)
    assert interior_groups(X, groups) == ["inner", "outer"]
    assert interior_groups(X[:100], groups[:100]) == ["inner"]


def test_select_hidden_nodes_with_groups_holds_out_whole_groups(small):
    X, U = small
    groups = np.repeat([0, 1, 2, 3], 100)
    sel = select_hidden_nodes(
        X, U, candidates=(3, 9), groups=groups, max_iter=30, constraint_samples=50
    )
    assert sel.k_folds == 4 and sel.held_out_groups == (0, 1, 2, 3)
    assert all(len(s.fold_val_sse_per_sample) == 4 for s in sel.scores)
    assert sel.to_dict()["held_out_groups"] == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="k_folds"):
        select_hidden_nodes(X, U, candidates=(3,), groups=groups, k_folds=3)
    two = select_hidden_nodes(
        X, U, candidates=(3,), groups=groups, held_out=[1, 3], max_iter=5, constraint_samples=50
    )
    assert two.held_out_groups == (1, 3) and len(two.scores[0].fold_val_sse_per_sample) == 2
    with pytest.raises(ValueError, match="held_out"):
        select_hidden_nodes(X, U, candidates=(3,), groups=groups, held_out=[7])
    with pytest.raises(ValueError, match="held_out needs groups"):
        select_hidden_nodes(X, U, candidates=(3,), held_out=[0])
    with pytest.raises(ValueError, match="one label per sample"):
        select_hidden_nodes(X, U, candidates=(3,), groups=groups[:-1])


def test_select_capacity_picks_a_candidate_of_the_grid(small):
    X, U = small
    groups = np.repeat([0, 1, 2, 3], 100)
    seen = []
    cap = select_capacity(
        X,
        U,
        groups=groups,
        candidates=(3, 9),
        compressions=("asinh", "linear"),
        max_iter=30,
        constraint_samples=50,
        progress=lambda c, j, f, rep: seen.append((c, j, f)),
    )
    assert len(seen) == 2 * 2 * 4
    assert cap.best_n_hidden in (3, 9) and cap.best_compress in ("asinh", "linear")
    means = {
        (row["compress"], row["n_hidden"]): row["val_sse_per_sample_mean_v2"] for row in cap.curve()
    }
    assert len(means) == 4 and all(np.isfinite(v) for v in means.values())
    assert means[(cap.best_compress, cap.best_n_hidden)] == min(means.values())
    assert cap.best.val_sse_per_sample_mean == min(means.values())
    # the data come from a 9-node network on asinh-compressed features
    assert (cap.best_compress, cap.best_n_hidden) == ("asinh", 9)
    row = cap.curve()[0]
    assert set(row["fold_val_sse_per_sample_v2"]) == {"0", "1", "2", "3"}
    d = cap.to_dict()
    assert d["best_n_hidden"] == 9 and len(d["curve"]) == 4
    with pytest.raises(ValueError, match="compressions"):
        select_capacity(X, U, groups=groups, compressions=())


def _without_times(d):
    """A selection's plain data without its wall and fit times."""
    d = dict(d, wall_time_s=None)
    d["curve"] = [dict(row, fit_time_s=None) for row in d["curve"]]
    return d


def test_select_capacity_in_two_processes_gives_the_same_bits(small):
    X, U = small
    groups = np.repeat([0, 1, 2, 3], 100)
    kwargs = dict(
        groups=groups,
        held_out=[1, 2],
        candidates=(3, 9),
        compressions=("asinh", "linear"),
        max_iter=15,
        constraint_samples=50,
    )
    one = select_capacity(X, U, workers=1, **kwargs)
    seen = []
    two = select_capacity(
        X, U, workers=2, progress=lambda c, j, f, rep: seen.append((c, j, f)), **kwargs
    )
    assert json.dumps(_without_times(two.to_dict())) == json.dumps(_without_times(one.to_dict()))
    grid = [(c, j, f) for c in ("asinh", "linear") for j in (3, 9) for f in (0, 1)]
    assert sorted(seen) == sorted(grid)
    with pytest.raises(ValueError, match="workers"):
        select_hidden_nodes(X, U, candidates=(3,), workers=0)
    with pytest.raises(ValueError, match="workers"):
        select_capacity(X, U, groups=groups, candidates=(3,), workers=1.5)


# -- CLI -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """CSV exports of simulated closed-loop PID runs at 10 Hz and 50 Hz."""
    stage = PiezoStage(seed=0)
    pid = design_for_stage(stage).controller()
    folder = tmp_path_factory.mktemp("runs")
    paths = []
    for f, periods in ((10.0, 2), (50.0, 6)):
        res = simulate(stage, trajectories.sine(f, n_periods=periods, fs_hz=stage.fs), None, pid)
        paths.append(write_run_csv(folder / f"run_{f:g}hz.csv", RecordedRun.from_result(res)))
    return paths


def _train(argv):
    parser = argparse.ArgumentParser(prog="piezo-opt")
    sub = parser.add_subparsers(dest="command", required=True)
    register_train(sub)
    args = parser.parse_args(["train", *argv])
    return args.func(args)


def test_cli_train_writes_a_loadable_model(recorded, tmp_path, capsys):
    out = tmp_path / "model.json"
    argv = ["--data", str(recorded[0]), "--data", str(recorded[1]), "--out", str(out)]
    rc = _train([*argv, "--hidden", "7", "--max-iter", "25", "--seed", "1"])
    captured = capsys.readouterr()
    assert rc == 0
    assert "IPOPT iteration    0" in captured.err and "IPOPT iteration   20" in captured.err
    assert "IPOPT iteration    5" not in captured.err
    assert "ipopt (least-squares)" in captured.out and str(out) in captured.out
    net = RBFNetwork.load(out)
    assert net.n_hidden == 7 and net.seed == 1
    traj = trajectories.sine(10.0, n_periods=1)
    u = net.predict(traj.features())
    assert u.shape == (traj.n_samples,) and np.all(np.isfinite(u))
    assert 0.5 < np.mean(u) < 9.5


def _objective_at_iteration_0(err):
    line = next(x for x in err.splitlines() if "IPOPT iteration    0" in x)
    return float(line.split("=")[-1].split()[0])


def test_cli_train_init_starts_from_a_saved_model(recorded, tmp_path, capsys):
    first = tmp_path / "first.json"
    argv = ["--data", str(recorded[0]), "--hidden", "7"]
    assert _train([*argv, "--out", str(first), "--max-iter", "25"]) == 0
    cold = _objective_at_iteration_0(capsys.readouterr().err)
    saved = json.loads(first.read_text())["fit_report"]["sse"]
    refined = tmp_path / "refined.json"
    rc = _train([*argv, "--out", str(refined), "--max-iter", "10", "--init", str(first)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    warm = _objective_at_iteration_0(captured.err)
    # the warm start begins where the saved model ended (½ SSE + ½ λ‖θ‖²)
    start = RBFNetwork.load(first)
    objective = 0.5 * saved + 0.5 * float(start.theta_ @ (1e-6 * start.theta_))
    assert warm == pytest.approx(objective, rel=1e-4) and warm < 0.5 * cold
    assert RBFNetwork.load(refined).scaler_ == RBFNetwork.load(first).scaler_
    rc = _train(
        [*argv[:2], "--hidden", "9", "--out", str(tmp_path / "x.json"), "--init", str(first)]
    )
    assert rc == 2 and "hidden nodes" in capsys.readouterr().err


def test_cli_train_outputrandom_features(recorded, tmp_path, capsys):
    out = tmp_path / "model_out.json"
    argv = ["--data", str(recorded[1]), "--out", str(out), "--features", "output"]
    rc = _train([*argv, "--max-iter", "20", "--quiet"])
    assert rc == 0, capsys.readouterr().err
    net = RBFNetwork.load(out)
    assert np.all(np.isfinite(net.predict(trajectories.sine(50.0, n_periods=1).features())))


def test_cli_train_bad_csv_exits_2(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,r_um,u_fb_v,y_um\n0,1,2,3\n1,1,2,3\n2,1,2,3\n")
    out = tmp_path / "m.json"
    assert _train(["--data", str(bad), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "piezo-opt train: error:" in err and "missing column 'u_ff_v'" in err
    assert not out.exists()


def test_cli_train_missing_file_exits_2(tmp_path, capsys):
    missing = tmp_path / "nope.csv"
    assert _train(["--data", str(missing), "--out", str(tmp_path / "m.json"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "piezo-opt train: error:" in err and "nope.csv" in err


# -- the node-sweep study ----------------------------------------------------------------
def test_node_sweep_quick_writes_csv_and_png(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("node_sweep", ROOT / "studies" / "node_sweep.py")
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    assert study.main(["--quick", "--out", str(tmp_path)]) == 0
    rows = list(csv.DictReader((tmp_path / "node_sweep.csv").open()))
    assert [int(r["n_hidden"]) for r in rows] == list(study.QUICK["candidates"])
    assert all(float(r["val_sse_per_sample_mean_v2"]) > 0 for r in rows)
    png = (tmp_path / "node_sweep.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert "best:" in capsys.readouterr().out


# -- the offline fit's compiled least-squares pieces ---------------------------------------
def _ad_lagrangian(x, u, xc, lam_diag, n_hidden):
    """CasADi AD reference: (θ, σ, λ_g) -> (f, ∇f, triu ∇²(σ f + λ_gᵀ g))."""
    import casadi as ca

    from piezo_opt.rbf.core import unpack_theta

    th = ca.MX.sym("theta", 6 * n_hidden)
    sigma = ca.MX.sym("sigma")
    lam_g = ca.MX.sym("lam_g", xc.shape[0])
    c, b, w = unpack_theta(th, n_hidden)
    f = 0.5 * ca.sumsqr(u - rbf_forward(ca.DM(x), c, b, w)) + 0.5 * ca.sum1(ca.DM(lam_diag) * th**2)
    lag = sigma * f + ca.dot(lam_g, rbf_forward(ca.DM(xc), c, b, w))
    hess = ca.triu(ca.hessian(lag, th)[0])
    return ca.Function("ref", [th, sigma, lam_g], [f, ca.gradient(f, th), hess])


def test_least_squares_objective_gradient_and_hessian_equal_casadi_ad():
    """The callbacks IPOPT gets (compiled per-sample terms, padded chunks) against AD."""
    import casadi as ca

    from piezo_opt.training import least_squares, residuals
    from piezo_opt.training import problem as offline

    rng = np.random.default_rng(11)
    j, n, m = 5, 37, 6  # 37 samples in chunks of 8: the last chunk is padded
    x = rng.uniform(-1, 1, (n, 4))
    u = rng.uniform(0, 10, n)
    theta = pack_theta(rng.uniform(-0.7, 0.7, (j, 4)), rng.uniform(0.5, 1.5, j), rng.normal(size=j))
    lam_diag = np.concatenate([np.full(4 * j, 1e-3), np.full(j, 1e-2), np.full(j, 1e-1)])
    ref = _ad_lagrangian(x, u, x[:m], lam_diag, j)
    sigma, lam_g = 0.7, rng.normal(size=m)
    f_ref, g_ref, h_ref = (np.array(ca.DM(v)) for v in ref(theta, sigma, lam_g))
    res = residuals.Residuals(j, x, u, chunk=8)
    state = least_squares.LeastSquaresState(res, lam_diag, True)
    hess = least_squares.LeastSquaresHessian(state, x[:m], 4 * m, True)
    obj = least_squares.Objective(state)
    th = ca.MX.sym("theta", 6 * j)
    fg = ca.Function("fg", [th], [obj(th), ca.gradient(obj(th), th)])
    res.residuals(theta + 0.1)  # stale node outputs must not be reused
    f, g = (np.array(v) for v in fg(theta))
    h = np.array(ca.DM(hess(theta, x[:m].ravel(order="F"), sigma, lam_g)))
    scale = np.abs(h_ref).max()
    assert f == pytest.approx(f_ref, rel=1e-13)
    np.testing.assert_allclose(g, g_ref, rtol=0, atol=1e-12 * np.abs(g_ref).max())
    np.testing.assert_allclose(h, h_ref, rtol=0, atol=1e-12 * scale)
    # Jacobian and residuals also match the AD residual Jacobian used elsewhere
    e, jac = res(theta)
    ad = np.array(offline.residual_jacobian_function(j).map(n)(theta, np.column_stack([x, u]).T)).T
    np.testing.assert_allclose(e, ad[:, 0], rtol=0, atol=1e-13)
    np.testing.assert_allclose(jac, ad[:, 1:], rtol=0, atol=1e-13)


def test_output_hessian_function_equals_casadi_hessian():
    import casadi as ca

    from piezo_opt.rbf.core import unpack_theta
    from piezo_opt.training.residuals import output_hessian_function

    j = 4
    fun, rows, cols = output_hessian_function(j)
    assert rows.size == 20 * j and np.all(rows <= cols)
    th = ca.SX.sym("theta", 6 * j)
    xs = ca.SX.sym("x", 1, 4)
    c, b, w = unpack_theta(th, j)
    ref = ca.Function("h", [th, xs], [ca.hessian(rbf_forward(xs, c, b, w), th)[0]])
    rng = np.random.default_rng(2)
    theta = pack_theta(rng.uniform(-0.7, 0.7, (j, 4)), rng.uniform(0.3, 1.5, j), rng.normal(size=j))
    for xk in rng.uniform(-1, 1, (3, 4)):
        full = np.array(ref(theta, xk))
        got = np.zeros_like(full)
        got[rows, cols] = np.array(fun(theta, np.append(xk, 2.5))).ravel()
        tol = 1e-12 * np.abs(full).max()
        np.testing.assert_allclose(got, 2.5 * np.triu(full), rtol=0, atol=tol)


@pytest.mark.parametrize("hessian", ["least-squares", "gauss-newton", "exact", "limited-memory"])
def test_every_hessian_option_fits_within_bounds(small, hessian):
    X, U = small
    sse0 = fit_gradient_descent(RBFNetwork(9, seed=0), X, U, max_iter=0).fit_report_.sse
    net = RBFNetwork(9, seed=0, max_iter=40, hessian=hessian, method="full").fit(X, U)
    rep = net.fit_report_
    assert rep.success and rep.hessian == hessian and rep.iterations > 0
    assert rep.sse < 0.5 * sse0
    assert rep.sse == pytest.approx(np.sum((U - net.predict(X)) ** 2), rel=1e-9)
    assert np.all(net.widths_ >= 0.05) and np.all(net.widths_ <= 2.0)


def test_fit_runs_blas_single_threaded_and_restores_the_thread_counts(small):
    from piezo_opt.blas import openblas_libraries

    libs = openblas_libraries()
    if not libs:
        pytest.skip("no OpenBLAS found in this process")
    before = [get() for get, _ in libs]
    inside = []
    X, U = small
    RBFNetwork(9, seed=0, max_iter=3).fit(
        X, U, progress=lambda k, f: inside.append([get() for get, _ in libs])
    )
    assert inside and all(counts == [1] * len(libs) for counts in inside)
    assert [get() for get, _ in libs] == before


def test_memoize_builds_once_per_key_and_namespace():
    from piezo_opt.compiled import memoize, process_cache

    calls = []

    def build():
        calls.append(1)
        return object()

    a = memoize("test-memoize", ("k", 1), build)
    assert memoize("test-memoize", ("k", 1), build) is a and len(calls) == 1
    assert memoize("test-memoize-other", ("k", 1), build) is not a and len(calls) == 2
    assert process_cache("test-memoize")[("k", 1)] is a


# -- feasibility step, IPOPT failures and Ctrl-C -----------------------------------------
@pytest.fixture(scope="module")
def above_bound():
    """250 samples whose targets rise to 12 V, above the 10 V output bound."""
    X = random_features(250, seed=4)
    return X, 1.0 + 11.0 * (X[:, 0] - 10) / 80


def test_bounds_still_violated_after_refinement_end_in_the_weights_qp(above_bound):
    # The path is certain by construction, not hoped for: an unbounded fit overshoots the
    # 10 V bound (targets up to 12 V) and is the start of a bounded fit with max_iter=0, so
    # IPOPT takes no step, every refinement round sees the start's violations (54 of 250
    # samples, 1.9 V, on every OpenBLAS kernel tried) and the fit must end in the weights QP.
    # (Two starts of 60 iterations ended there on one machine and needed no QP step on
    # another, or under OPENBLAS_CORETYPE=Sandybridge.)
    X, U = above_bound
    free = RBFNetwork(6, seed=0, max_iter=60, method="full", output_bounds=(-100.0, 100.0))
    free.fit(X, U)
    assert free.predict(X).max() > 10.5  # measured 12.0 V
    messages = []
    net = RBFNetwork(6, seed=0, max_iter=0, method="full")
    net.fit(X, U, init=free, log=messages.append)
    rep = net.fit_report_
    assert_feasible(net, X, U)
    assert rep.success and rep.status == "Maximum_Iterations_Exceeded" and not rep.converged
    assert rep.iterations == 0
    assert rep.feasibility_step == "weights-qp" and rep.violation_before_step_v > 1e-3
    assert "feasibility step weights-qp" in rep.summary()
    assert rep.to_dict()["feasibility_step"] == "weights-qp"
    text = "\n".join(messages)
    assert "refinement round 1/3" in text and "after 3 refinement rounds" in text
    assert "re-solving the 6 weights as a QP with the bounds on all 250 samples" in text
    assert np.all(net.widths_ >= 0.05) and np.all(net.widths_ <= 2.0)


def test_a_fit_that_succeeds_takes_no_feasibility_step_and_ignores_the_callbacks(small):
    X, U = small
    plain = RBFNetwork(9, seed=0, max_iter=15).fit(X, U)
    seen = []
    watched = RBFNetwork(9, seed=0, max_iter=15).fit(
        X, U, progress=lambda k, f: seen.append(k), log=seen.append
    )
    assert plain.fit_report_.feasibility_step is None
    assert plain.fit_report_.violation_before_step_v is None
    assert seen == list(range(16))  # iterations 0..15, no log messages
    np.testing.assert_array_equal(watched.theta_, plain.theta_)


def test_ipopt_failure_keeps_the_best_iterate_made_feasible(above_bound, monkeypatch):
    from piezo_opt.training import solve

    # treat the iteration limit as a failure: the fit must go on from the iterates seen
    monkeypatch.setattr(solve, "_USABLE_STATUS", ())
    X, U = above_bound
    messages = []
    net = RBFNetwork(6, seed=0, max_iter=30, method="full").fit(X, U, log=messages.append)
    rep = net.fit_report_
    assert_feasible(net, X, U)
    assert rep.success and rep.status == "Maximum_Iterations_Exceeded" and rep.iterations == 30
    assert any("IPOPT failed (Maximum_Iterations_Exceeded)" in m for m in messages)


def test_a_failed_projection_goes_on_with_the_full_space_nlp(above_bound, monkeypatch):
    from piezo_opt.training import solve

    monkeypatch.setattr(solve, "_USABLE_STATUS", ())
    X, U = above_bound
    messages = []
    net = RBFNetwork(6, seed=0, max_iter=30, method="varpro").fit(X, U, log=messages.append)
    rep = net.fit_report_
    assert_feasible(net, X, U)
    assert rep.method == "varpro+full" and rep.iterations == 60 and not rep.converged
    assert any("variable projection (30 iterations" in m and "IPOPT failed" in m for m in messages)
    assert any("IPOPT failed (Maximum_Iterations_Exceeded)" in m for m in messages)


def test_keyboard_interrupt_in_progress_keeps_a_feasible_model(above_bound):
    X, U = above_bound

    def stop_at_5(k, f):
        if k == 5:
            raise KeyboardInterrupt

    net = RBFNetwork(6, seed=0, max_iter=200)
    with pytest.raises(KeyboardInterrupt) as info:  # a FitInterrupted
        net.fit(X, U, progress=stop_at_5)
    exc = info.value
    assert isinstance(exc, FitInterrupted) and exc.network is net
    rep = net.fit_report_
    assert rep is exc.report and rep.status == "interrupted" and not rep.success
    assert rep.iterations == 5
    assert_feasible(net, X, U)
    np.testing.assert_array_equal(net.theta_, exc.theta)


def test_sigint_during_a_fit_stops_ipopt_and_keeps_a_feasible_model(above_bound):
    import signal

    if signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        pytest.skip("SIGINT does not have Python's default handler here")
    X, U = above_bound
    iterations = []

    def ctrl_c_at_3(k, f):
        iterations.append(k)
        if k == 3:
            signal.raise_signal(signal.SIGINT)  # a real Ctrl-C, delivered in-process

    net = RBFNetwork(6, seed=0, max_iter=200)
    with pytest.raises(FitInterrupted):
        net.fit(X, U, progress=ctrl_c_at_3)
    assert iterations == [0, 1, 2, 3]  # IPOPT stopped at the next iteration
    assert net.fit_report_.status == "interrupted"
    assert_feasible(net, X, U)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_an_error_in_progress_is_raised_again(small):
    X, U = small

    def broken(k, f):
        raise ZeroDivisionError("in the progress callback")

    with pytest.raises(ZeroDivisionError, match="progress callback"):
        RBFNetwork(9, seed=0, max_iter=5).fit(X, U, progress=broken)


def test_cli_train_on_ctrl_c_saves_the_model_and_exits_130(recorded, tmp_path, capsys, monkeypatch):
    from piezo_opt.models import recorded as recorded_module

    def printer(stream):
        def show(k, f):
            if k == 5:
                raise KeyboardInterrupt

        return show

    monkeypatch.setattr(recorded_module, "ipopt_progress_printer", printer)
    out = tmp_path / "model.json"
    rc = _train(["--data", str(recorded[0]), "--out", str(out), "--hidden", "7"])
    captured = capsys.readouterr()
    assert rc == 130
    assert "interrupted; saved the best model so far" in captured.err and str(out) in captured.err
    assert "interrupted" in captured.out
    data = json.loads(out.read_text())
    assert data["fit_report"]["status"] == "interrupted"
    assert RBFNetwork.load(out).n_hidden == 7


# -- variable projection ------------------------------------------------------------------
def _scaled(X):
    return FeatureScaler.from_data(X).transform(X)


def test_projected_weights_solve_the_ridge_least_squares_problem(small):
    from piezo_opt.training.problem import FitProblem, FitSettings

    X, U = small
    x = _scaled(X)
    settings = FitSettings(n_hidden=9, lambdas=(1e-6, 1e-6, 1e-3))
    problem = FitProblem(x, U, settings)
    theta0 = initial_theta(x, U, 9, settings.width_bounds, np.random.default_rng(0))
    theta = problem.residuals.project_weights(theta0[:45], problem.lam_diag[45:])
    np.testing.assert_array_equal(theta[:45], theta0[:45])
    h = problem.node_outputs(theta)
    w = np.linalg.solve(h.T @ h + 1e-3 * np.eye(9), h.T @ U)
    np.testing.assert_allclose(theta[45:], w, rtol=1e-8, atol=1e-10)
    assert problem.sse(theta) == pytest.approx(np.sum((U - h @ w) ** 2), rel=1e-10)


def test_reduced_gradient_equals_central_finite_differences(small):
    from piezo_opt.training.problem import FitProblem, FitSettings

    X, U = small
    x = _scaled(X)
    problem = FitProblem(x, U, FitSettings(n_hidden=4, lambdas=(1e-3, 1e-3, 1e-2)))
    state = problem.projected_state()
    p = initial_theta(x, U, 4, (0.05, 2.0), np.random.default_rng(1))[:20]
    grad = state.gradient(p).copy()
    fd = np.zeros_like(p)
    for i in range(p.size):
        step = np.zeros_like(p)
        step[i] = 1e-6
        fd[i] = (state.objective(p + step) - state.objective(p - step)) / 2e-6
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())


def test_varpro_fit_meets_the_bounds_and_reports_honestly(small):
    X, U = small
    net = RBFNetwork(9, seed=0, method="varpro").fit(X, U)
    rep = net.fit_report_
    assert rep.method == "varpro" and rep.hessian == "reduced"
    assert rep.success and rep.converged
    assert rep.status in ("Solve_Succeeded", "Solved_To_Acceptable_Level", "Objective_Settled")
    assert rep.n_constraint_samples == 0 and rep.feasibility_step is None
    assert "ipopt (varpro): " in rep.summary()
    assert_feasible(net, X, U)
    assert np.all(net.widths_ >= 0.05) and np.all(net.widths_ <= 2.0)
    short = RBFNetwork(9, seed=0, max_iter=5).fit(X, U).fit_report_
    assert short.status == "Maximum_Iterations_Exceeded" and not short.converged
    assert short.success and short.iterations == 5 and short.sse > rep.sse


@pytest.mark.parametrize(
    ("method", "sse_rel", "predict_atol"), [("varpro", 1e-4, 1e-4), ("lm", 1e-6, 1e-5)]
)
def test_reduced_and_full_space_reach_the_same_sse_from_the_same_start(
    method, sse_rel, predict_atol
):
    # a 4-node network plus 10 mV noise, started at its parameters: one basin for both
    X = random_features(300, seed=1)
    scaler = FeatureScaler.from_data(X)
    truth = known_network(4, seed=1)
    U = rbf_forward(scaler.transform(X), *truth)
    U = U + np.random.default_rng(1).normal(0.0, 0.01, U.size)
    start = RBFNetwork.from_theta(pack_theta(*truth), scaler, n_hidden=4)
    fits = {m: RBFNetwork(4, method=m).fit(X, U, init=start) for m in (method, "full")}
    full, reduced = fits["full"].fit_report_, fits[method].fit_report_
    assert full.converged and reduced.converged and reduced.method == method
    assert reduced.sse == pytest.approx(full.sse, rel=sse_rel)
    np.testing.assert_allclose(fits[method].predict(X), fits["full"].predict(X), atol=predict_atol)


@pytest.mark.parametrize(
    ("method", "log_prefix"),
    [("varpro", "variable projection ("), ("lm", "Levenberg–Marquardt (")],
)
def test_reduced_fit_with_active_output_bounds_ends_in_the_full_space_nlp(
    above_bound, method, log_prefix
):
    X, U = above_bound
    messages = []
    net = RBFNetwork(6, seed=0, max_iter=100, method=method).fit(X, U, log=messages.append)
    rep = net.fit_report_
    assert_feasible(net, X, U)
    assert rep.method == f"{method}+full" and rep.solver == "ipopt"
    assert rep.hessian == "least-squares"
    assert rep.n_constraint_samples > 0
    assert any(m.startswith(log_prefix) and "the output bounds are violated" in m for m in messages)


def test_continuation_fits_a_subset_first_then_every_sample(small):
    X, U = small
    messages, seen = [], []
    net = RBFNetwork(9, seed=0, method="varpro", continuation_samples=150).fit(
        X, U, log=messages.append, progress=lambda k, f: seen.append(k)
    )
    rep = net.fit_report_
    assert any(m.startswith("continuation: ") and "on 150 of 400 samples" in m for m in messages)
    assert rep.success and rep.method == "varpro" and rep.n_samples == 400
    assert seen.count(0) == 2 and rep.iterations == len(seen) - 2  # two solves
    assert rep.sse == pytest.approx(np.sum((U - net.predict(X)) ** 2), rel=1e-9)
    again = RBFNetwork(9, seed=0, method="varpro", continuation_samples=150).fit(X, U)
    np.testing.assert_array_equal(again.theta_, net.theta_)  # seeded subset
    # no continuation at or below twice the subset size
    messages.clear()
    net = RBFNetwork(9, seed=0, method="varpro", max_iter=5, continuation_samples=200)
    net.fit(X, U, log=messages.append)
    assert not any(m.startswith("continuation") for m in messages)


def test_varpro_errors_still_raise(small):
    X, U = small
    bad = X.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite value at row 3"):
        RBFNetwork(9, method="varpro").fit(bad, U)


def test_ipopt_failure_without_an_iterate_raises_fit_error(small, monkeypatch):
    from piezo_opt.training import solve

    # every solve fails and no iterate is recorded: nothing usable to keep
    monkeypatch.setattr(solve, "_USABLE_STATUS", ())
    monkeypatch.setattr(solve._FitMonitor, "iteration", lambda self, k, theta, f, g: False)
    X, U = small
    net = RBFNetwork(9, seed=0, max_iter=5, method="varpro")
    with pytest.raises(FitError, match="IPOPT failed") as info:
        net.fit(X, U)
    assert info.value.report.method == "varpro+full" and not info.value.report.converged
    assert not hasattr(net, "weights_")  # the network stays unfitted


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"method": "lbfgs"}, "method must be one of"), ({"continuation_samples": -1}, ">= 0")],
)
def test_fit_settings_reject_bad_method_and_continuation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RBFNetwork(**kwargs).check_params()
