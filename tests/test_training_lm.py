"""The Levenberg–Marquardt fit of the reduced (variable projection) problem, method='lm'."""

import numpy as np
import pytest
from rbf_cases import assert_feasible, known_network, random_features

from piezo_opt.models.network import RBFNetwork
from piezo_opt.rbf.core import rbf_forward
from piezo_opt.rbf.scaler import FeatureScaler
from piezo_opt.training.problem import FitProblem, FitSettings
from piezo_opt.training.solve import FitInterrupted, fit_nlp


@pytest.fixture(scope="module")
def small():
    """400 samples of a known 9-node network plus 10 mV noise."""
    X = random_features(400)
    U = rbf_forward(FeatureScaler.from_data(X).transform(X), *known_network(9, widths=(0.6, 1.2)))
    return X, U + np.random.default_rng(5).normal(0.0, 0.01, U.size)


@pytest.fixture(scope="module")
def lm_fit(small):
    X, U = small
    seen = []
    net = RBFNetwork(9, seed=0, method="lm").fit(X, U, progress=lambda k, f: seen.append((k, f)))
    return net, seen


def _augmented_residual(problem, p):
    """r = [e; √λ_w w*; √λ_p p] (V) of the reduced problem, by the least-squares object."""
    ls = problem.reduced_least_squares()
    ls.evaluate(p)
    theta = ls.theta()
    j = problem.n_hidden
    e = problem.u - rbf_forward(
        problem.x, theta[: 4 * j].reshape(j, 4), theta[4 * j : 5 * j], theta[5 * j :]
    )
    lam = problem.lam_diag
    return np.concatenate([e, np.sqrt(lam[5 * j :]) * theta[5 * j :], np.sqrt(lam[: 5 * j]) * p])


def test_reduced_jacobian_is_exact_against_finite_differences():
    # Golub–Pereyra Jacobian (weights re-solved for every p), λ large enough to matter
    x = np.random.default_rng(2).uniform(-1, 1, (120, 4))
    c, b, w = known_network(3, seed=2)
    u = rbf_forward(x, c, b, w) + np.random.default_rng(3).normal(0, 0.05, 120)
    settings = FitSettings(n_hidden=3, lambdas=(1e-3, 2e-3, 5e-3))
    problem = FitProblem(x, u, settings)
    p = np.concatenate([c.ravel() + 0.05, np.asarray(b).ravel() * 1.1])
    ls = problem.reduced_least_squares()
    f = ls.evaluate(p)
    grad, m = ls.jacobian()
    r0 = _augmented_residual(problem, p)
    assert f == pytest.approx(0.5 * r0 @ r0, rel=1e-12)
    jac = np.empty((r0.size, p.size))
    for i in range(p.size):
        step = np.zeros_like(p)
        step[i] = 1e-6
        fwd, back = _augmented_residual(problem, p + step), _augmented_residual(problem, p - step)
        jac[:, i] = (fwd - back) / 2e-6
    np.testing.assert_allclose(grad, jac.T @ r0, rtol=1e-6, atol=1e-8 * np.abs(grad).max())
    np.testing.assert_allclose(m, jac.T @ jac, rtol=1e-5, atol=1e-7 * np.abs(m).max())
    np.testing.assert_array_equal(m, m.T)


def test_lm_fit_meets_the_bounds_and_reports_honestly(lm_fit, small):
    X, U = small
    net, seen = lm_fit
    rep = net.fit_report_
    assert rep.method == "lm" and rep.solver == "levenberg-marquardt"
    assert rep.hessian == "reduced-gauss-newton"
    assert rep.success and rep.converged
    assert rep.status in ("Solve_Succeeded", "Objective_Settled")
    assert rep.n_constraint_samples == 0 and rep.feasibility_step is None
    assert "levenberg-marquardt (reduced problem): " in rep.summary()
    assert rep.iterations == seen[-1][0]
    assert_feasible(net, X, U)
    assert np.all(net.widths_ >= 0.05) and np.all(net.widths_ <= 2.0)
    # the noise floor: 400 samples of 10 mV noise give an SSE of about 0.04 V²
    assert rep.sse < 0.06


def test_lm_objective_never_increases_and_the_sse_falls(lm_fit, small):
    net, seen = lm_fit
    f = np.array([v for _, v in seen])
    assert np.all(np.diff(f) <= 0)  # only decreasing steps are accepted
    assert f[-1] < 1e-2 * f[0]
    X, U = small
    short = RBFNetwork(9, seed=0, method="lm", max_iter=5).fit(X, U).fit_report_
    assert short.status == "Maximum_Iterations_Exceeded" and not short.converged
    assert short.success and short.iterations == 5 and short.sse > net.fit_report_.sse


def test_lm_is_deterministic_with_continuation():
    X = random_features(2000, seed=6)
    U = rbf_forward(FeatureScaler.from_data(X).transform(X), *known_network(9, widths=(0.6, 1.2)))
    U = U + np.random.default_rng(6).normal(0.0, 0.01, U.size)
    fits, messages = [], []
    for _ in range(2):
        net = RBFNetwork(9, seed=0, method="lm", continuation_samples=300)
        fits.append(net.fit(X, U, log=messages.append))
    # at least 100 samples per node: 900 of 2000
    assert sum(m.startswith("continuation: ") and "on 900 of 2000" in m for m in messages) == 2
    np.testing.assert_array_equal(fits[0].theta_, fits[1].theta_)
    assert fits[0].fit_report_.sse == fits[1].fit_report_.sse
    assert fits[0].fit_report_.success and fits[0].fit_report_.method == "lm"
    other = RBFNetwork(9, seed=1, method="lm", continuation_samples=300).fit(X, U)
    assert not np.array_equal(other.theta_, fits[0].theta_)


def test_keyboard_interrupt_in_lm_keeps_a_feasible_model(small):
    X, U = small

    def stop_at_4(k, f):
        if k == 4:
            raise KeyboardInterrupt

    net = RBFNetwork(9, seed=0, method="lm")
    with pytest.raises(FitInterrupted) as info:
        net.fit(X, U, progress=stop_at_4)
    rep = net.fit_report_
    assert info.value.network is net and rep.status == "interrupted" and not rep.success
    assert rep.iterations == 4
    assert_feasible(net, X, U)


def test_lm_passes_on_an_error_raised_by_progress(small):
    X, U = small

    def boom(k, f):
        if k == 2:
            raise RuntimeError("progress failed")

    with pytest.raises(RuntimeError, match="progress failed"):
        RBFNetwork(9, seed=0, method="lm").fit(X, U, progress=boom)


def test_lm_rejects_bad_input(small):
    X, U = small
    bad = X.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite value at row 3"):
        RBFNetwork(9, method="lm").fit(bad, U)
    with pytest.raises(ValueError, match="theta0 must be"):
        settings = FitSettings(n_hidden=9, method="lm")
        fit_nlp(settings, FeatureScaler.from_data(X).transform(X), U, theta0=np.zeros(3))


def test_lm_keeps_active_width_bounds(small):
    # the truth's widths are 0.6–1.2: with b ≤ 0.5 the upper bound is active
    X, U = small
    net = RBFNetwork(9, seed=0, method="lm", width_bounds=(0.3, 0.5)).fit(X, U)
    rep = net.fit_report_
    assert rep.success and rep.method == "lm"
    assert np.all(net.widths_ >= 0.3) and np.all(net.widths_ <= 0.5)
    assert np.any(net.widths_ == 0.5)
    short = RBFNetwork(9, seed=0, method="lm", width_bounds=(0.3, 0.5), max_iter=2).fit(X, U)
    assert rep.sse < short.fit_report_.sse
    assert_feasible(net, X, U)
