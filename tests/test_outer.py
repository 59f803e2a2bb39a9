"""The outer loop over an optimal cost (vsa_jax.outer), on optimal-cost functions known in
closed form: J*(theta) = min_u J(u; theta) of a quadratic inner problem, and multi-modal
1-D functions. No iLQR solve runs here."""

import math

import numpy as np
import optax
import pytest

from vsa_jax.ilqr import Status
from vsa_jax.outer import REASONS, Evaluation, OuterMethod, OuterOptions, acceptable, minimise, usable

# J*(theta) = min_u 0.5 u'u + 0.5 (u - A theta - b)' W (u - A theta - b) + 0.25 theta_0^4:
# the inner optimum is u* = (I + W)^-1 W (A theta + b), so J* = 0.5 r' M r + 0.25 theta_0^4
# with r = A theta + b and M = W (I + W)^-1 (the minimised quadratic's Schur complement).
A = np.array([[1.0, 0.5], [0.0, 2.0]])
B = np.array([-1.0, 3.0])
W = np.diag([4.0, 9.0])
M = W @ np.linalg.inv(np.eye(2) + W)


def optimal_cost(theta):
    r = A @ theta + B
    return 0.5 * r @ M @ r + 0.25 * theta[0] ** 4


def optimal_gradient(theta):
    return A.T @ M @ (A @ theta + B) + np.array([theta[0] ** 3, 0.0])


def policy_hessian(theta):
    """The Hessian of the cost at the inner optimum held fixed: W, not M, in r (an upper
    bound of J*'', as the envelope Hessian of a solve is)."""
    return A.T @ W @ A + np.diag([3.0 * theta[0] ** 2, 0.0])


def quadratic_evaluate(theta, warm):
    theta = np.asarray(theta, float)
    return Evaluation(optimal_cost(theta), optimal_gradient(theta), policy_hessian(theta), data=theta.copy())


def box_minimiser(lower, upper):
    """The minimiser of J* in the box by projected gradient descent with a small fixed step."""
    theta = np.clip(np.zeros(2), lower, upper)
    for _ in range(20000):
        theta = np.clip(theta - 0.05 * optimal_gradient(theta), lower, upper)
    return theta


@pytest.mark.parametrize("method, extra", [
    ("newton", {}),
    ("gradient", {"eta": 0.2, "max_iter": 400}),
    ("optax", {"optimizer": optax.sgd(0.2), "max_iter": 400}),
])
def test_two_dimensional_optimal_cost_reaches_its_minimiser(method, extra):
    options = OuterOptions(method=method, tol=1e-8, **{"max_iter": 60, **extra})
    res = minimise(quadratic_evaluate, [2.0, 0.0], options)
    free = box_minimiser(-np.inf, np.inf)
    assert res.status == Status.CONVERGED and res.reason == "settled"
    np.testing.assert_allclose(res.theta, free, atol=1e-5)
    assert np.all(np.diff(res.history["cost"]) <= 1e-15)  # monotone


def test_newton_with_bounds_stops_on_the_bound_at_the_box_minimiser():
    lower, upper = np.array([-5.0, -1.0]), np.array([5.0, 5.0])
    res = minimise(quadratic_evaluate, [0.0, 0.0], OuterOptions(tol=1e-9), lower=lower, upper=upper)
    expected = box_minimiser(lower, upper)
    assert expected[1] == -1.0  # the bound is active
    assert res.status == Status.CONVERGED
    np.testing.assert_allclose(res.theta, expected, atol=1e-6)
    assert np.all(res.theta >= lower) and np.all(res.theta <= upper)


def test_newton_corrects_the_over_estimated_first_curvature_by_secant_updates():
    """A policy Hessian that over-estimates J*'' makes the first step short; the BFGS
    updates make later ones longer, so the loop needs few iterations."""
    res = minimise(quadratic_evaluate, [2.0, 0.0], OuterOptions(tol=1e-10, max_step=None, max_iter=40))
    assert res.status == Status.CONVERGED
    assert res.iterations < 25


def test_newton_first_curvature_from_the_hessian_callback_or_the_guess():
    calls = []

    def hessian(ev):
        calls.append(np.copy(ev.theta))
        return policy_hessian(ev.theta)

    def no_curvature(theta, warm):
        return quadratic_evaluate(theta, warm)._replace(curvature=None)

    res = minimise(no_curvature, [1.0, 1.0], OuterOptions(tol=1e-9), hessian=hessian)
    assert len(calls) == 1 and np.array_equal(calls[0], [1.0, 1.0])
    assert res.status == Status.CONVERGED
    guessed = minimise(no_curvature, [1.0, 1.0], OuterOptions(tol=1e-9, curvature=10.0))
    np.testing.assert_allclose(guessed.theta, res.theta, atol=1e-6)
    with pytest.raises(ValueError, match="NEWTON needs a first curvature"):
        minimise(no_curvature, [1.0, 1.0], OuterOptions())


def test_an_indefinite_first_curvature_is_made_positive_definite():
    def evaluate(theta, warm):
        return quadratic_evaluate(theta, warm)._replace(curvature=-np.eye(2))

    res = minimise(evaluate, [2.0, 0.0], OuterOptions(tol=1e-9, max_iter=100))
    assert res.status == Status.CONVERGED
    np.testing.assert_allclose(res.theta, box_minimiser(-np.inf, np.inf), atol=1e-5)


def test_fixed_components_keep_their_value_exactly():
    res = minimise(quadratic_evaluate, [0.3, 0.7], OuterOptions(tol=1e-9), lower=[0.3, -10.0], upper=[0.3, 10.0])
    assert res.theta[0] == 0.3
    assert all(t[0] == 0.3 for t in res.history["theta"])
    assert all(g[0] == 0.0 for g in res.history["gradient"])
    everything = minimise(quadratic_evaluate, [0.3, 0.7], lower=[0.3, 0.7], upper=[0.3, 0.7])
    assert everything.reason == "fixed" and everything.status == Status.CONVERGED
    assert everything.history["evaluations"] == 1


# --------------------------------------------------------------------------------------
# The 1-D bracket mode: a global minimum among several
# --------------------------------------------------------------------------------------


def wells(x):
    """Three wells on [0, 3]; the deepest at x ~ 2.27 is not the one nearest a start at 0.5."""
    return math.sin(5.0 * x) + 0.1 * (x - 2.0) ** 2


def wells_gradient(x):
    return 5.0 * math.cos(5.0 * x) + 0.2 * (x - 2.0)


def wells_evaluate(x, warm):
    return Evaluation(wells(x), wells_gradient(x), -25.0 * math.sin(5.0 * x) + 0.2)


def _global_minimiser():
    x = min(np.linspace(0.0, 3.0, 30001), key=wells)
    for _ in range(20):  # Newton on the gradient from the best grid point
        x -= wells_gradient(x) / (-25.0 * math.sin(5.0 * x) + 0.2)
    return x


GLOBAL = _global_minimiser()


@pytest.mark.parametrize("method", ["golden", "secant"])
def test_bracket_mode_finds_the_global_minimum_among_several(method):
    options = OuterOptions(method=method, max_iter=40, tol=1e-7, max_step=None)
    res = minimise(wells_evaluate, options=options, lower=0.0, upper=3.0, grid=np.linspace(0.0, 3.0, 13))
    assert res.theta == pytest.approx(GLOBAL, abs=1e-4)
    assert res.evaluation.cost <= min(wells(x) for x in np.linspace(0.0, 3.0, 13))
    lo, hi = res.history["bracket"]
    assert lo < GLOBAL < hi and hi - lo <= 0.5 + 1e-12
    assert res.status == Status.CONVERGED and res.reason == "settled"
    # A local descent from 0.5 stays in the nearest well.
    local = minimise(lambda x, w: Evaluation(wells(x[0]), np.array([wells_gradient(x[0])])), [0.5],
                     OuterOptions(method="gradient", eta=0.01, tol=1e-9, max_iter=2000), lower=0.0, upper=3.0)
    assert abs(local.theta[0] - GLOBAL) > 0.5


def test_secant_without_a_grid_refines_from_the_start_in_the_bounds():
    def no_curvature(x, warm):
        return wells_evaluate(x, warm)._replace(curvature=None)

    res = minimise(no_curvature, 2.1, OuterOptions(method="secant", max_iter=30, tol=1e-9, max_step=0.1,
                                                     curvature=25.0), lower=1.9, upper=2.6)
    assert res.theta == pytest.approx(GLOBAL, abs=1e-6)
    assert res.history["bracket"] == (1.9, 2.6)


def test_grid_sweeps_warm_start_from_the_neighbours_and_keep_the_better():
    """Each point's evaluation depends on its warm start: the backward sweep's is kept
    where it is better (here: from the right neighbour)."""
    warms = []

    def evaluate(x, warm):
        warms.append((x, None if warm is None else warm.theta))
        bonus = -1.0 if warm is not None and warm.theta > x else 0.0
        return Evaluation((x - 1.0) ** 2 + bonus, 2.0 * (x - 1.0))

    res = minimise(evaluate, options=OuterOptions(method="golden", max_iter=0, sweep_back=True),
                   lower=0.0, upper=3.0, grid=[0.0, 1.0, 2.0, 3.0])
    assert warms[:4] == [(0.0, None), (1.0, 0.0), (2.0, 1.0), (3.0, 2.0)]
    assert warms[4:7] == [(2.0, 3.0), (1.0, 2.0), (0.0, 1.0)]
    assert [e.cost for e in res.history["grid"]] == [0.0, -1.0, 0.0, 4.0]


# --------------------------------------------------------------------------------------
# The acceptance rule and the statuses
# --------------------------------------------------------------------------------------


def test_the_acceptance_rule():
    cur = Evaluation(1.0, status=Status.CONVERGED)
    unconverged_cur = Evaluation(1.0, status=Status.MAX_ITER)
    for status in (Status.MAX_ITER, Status.STALLED, Status.REGULARISATION_LIMIT):
        cand = Evaluation(0.5, status=status)
        assert not acceptable(cand, cur)  # never trade converged for unconverged
        assert acceptable(cand, unconverged_cur)
    for status in (Status.NON_FINITE, Status.INVALID_INPUT):
        assert not usable(Evaluation(0.5, status=status), unconverged_cur)
    assert not usable(Evaluation(math.nan), cur)
    assert acceptable(Evaluation(1.0), cur) and not acceptable(Evaluation(1.0 + 1e-12), cur)


def test_a_converged_iterate_is_never_traded_for_a_cheaper_unconverged_one():
    """Beyond theta = 0.5 the inner solve 'does not converge' and reports a lower cost."""
    def evaluate(theta, warm):
        t = theta[0]
        status = Status.MAX_ITER if t > 0.5 else Status.CONVERGED
        cost = (t - 2.0) ** 2 - (10.0 if t > 0.5 else 0.0)
        return Evaluation(cost, np.array([2.0 * (t - 2.0)]), np.array([[2.0]]), status=status)

    res = minimise(evaluate, [0.0], OuterOptions(max_step=1.0, backtracks=3))
    assert res.evaluation.status == Status.CONVERGED and res.theta[0] <= 0.5
    tried = [c for its in res.history["candidates"] for c in its]
    assert any(c["status"] == Status.MAX_ITER and not c["accepted"] for c in tried)
    assert all(c["status"] == Status.CONVERGED for c in tried if c["accepted"])
    # From an unconverged start the cheaper unconverged candidates are progress.
    res = minimise(evaluate, [0.6], OuterOptions(max_step=1.0))
    assert res.theta[0] == pytest.approx(2.0) and res.status == Status.MAX_ITER
    assert res.reason == "settled"  # settled, but the inner solve did not converge


def test_no_improvement_is_stalled():
    """A kink: every step overshoots, halving once does not help."""
    def evaluate(theta, warm):
        return Evaluation(abs(theta[0] - 0.3) * 10.0, np.array([10.0 * np.sign(theta[0] - 0.3)]))

    res = minimise(evaluate, [0.0], OuterOptions(method="gradient", eta=1.0, max_step=1.0, backtracks=1))
    assert res.reason == "no_improvement" and res.status == Status.STALLED
    assert res.theta[0] == 0.5 and len(res.history["candidates"][-1]) == 2


def test_iteration_limit_and_non_finite_statuses():
    res = minimise(quadratic_evaluate, [2.0, 0.0], OuterOptions(max_iter=1, tol=1e-12))
    assert res.status == Status.MAX_ITER and res.reason == "max_iter" and res.iterations == 1

    def nan_gradient(theta, warm):
        return quadratic_evaluate(theta, warm)._replace(gradient=np.full(2, np.nan))

    res = minimise(nan_gradient, [2.0, 0.0])
    assert res.status == Status.NON_FINITE and res.reason == "non_finite_derivatives"

    def failing(theta, warm):
        return quadratic_evaluate(theta, warm) if warm is None else Evaluation(math.nan, status=Status.NON_FINITE)

    res = minimise(failing, [2.0, 0.0], OuterOptions(backtracks=2))
    assert res.reason == "candidates_failed" and res.status == Status.NON_FINITE
    assert np.array_equal(res.theta, [2.0, 0.0]) and len(res.history["candidates"][-1]) == 3
    assert set(REASONS) >= {"settled", "no_improvement", "candidates_failed", "fixed", "non_finite_derivatives",
                            "non_finite_step", "max_iter"}


def test_progress_and_history():
    seen = []
    res = minimise(quadratic_evaluate, [2.0, 0.0], OuterOptions(tol=1e-9),
                   progress=lambda k, theta, cost: seen.append((k, cost)))
    assert [k for k, _ in seen] == list(range(1, res.iterations + 1))
    assert [c for _, c in seen] == res.history["cost"]
    assert res.history["evaluations"] == 1 + sum(len(c) for c in res.history["candidates"])
    assert len(res.history["iterates"]) == res.iterations


@pytest.mark.parametrize("kw, match", [
    (dict(method="bisection"), r"OuterOptions\.method must be a OuterMethod"),
    (dict(max_iter=1.5), r"OuterOptions\.max_iter must be an int"),
    (dict(tol=-1.0), r"OuterOptions\.tol must lie in"),
    (dict(max_step=0.0), r"OuterOptions\.max_step must lie in"),
    (dict(curvature=-2.0), r"OuterOptions\.curvature must lie in"),
    (dict(method=OuterMethod.OPTAX), r"OPTAX needs OuterOptions\.optimizer"),
    (dict(optimizer=3), r"OuterOptions\.optimizer must be an optax"),
    (dict(sweep_back=1), r"OuterOptions\.sweep_back must be True or False"),
])
def test_bad_options_are_named(kw, match):
    with pytest.raises(ValueError, match=match):
        OuterOptions(**kw)


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="evaluate must be callable"):
        minimise(3, [0.0])
    with pytest.raises(ValueError, match="lower > upper"):
        minimise(quadratic_evaluate, [0.0, 0.0], lower=1.0, upper=0.0)
    with pytest.raises(ValueError, match="grid is for GOLDEN and SECANT"):
        minimise(quadratic_evaluate, [0.0, 0.0], grid=[0.0, 1.0])
    with pytest.raises(ValueError, match="grid must be a non-empty, finite, increasing"):
        minimise(wells_evaluate, options=OuterOptions(method="golden"), grid=[1.0, 0.0])
    with pytest.raises(ValueError, match="grid must lie in"):
        minimise(wells_evaluate, options=OuterOptions(method="golden"), lower=0.0, upper=1.0, grid=[0.0, 2.0])
    with pytest.raises(ValueError, match="evaluate must return an Evaluation"):
        minimise(lambda t, w: 1.0, [0.0])
    with pytest.raises(ValueError, match="theta0 is needed"):
        minimise(quadratic_evaluate)


def test_derivatives_given_as_functions_are_computed_only_where_needed():
    calls = {"gradient": 0, "curvature": 0}

    def evaluate(theta, warm):
        ev = quadratic_evaluate(theta, warm)

        def gradient():
            calls["gradient"] += 1
            return ev.gradient

        def curvature():
            calls["curvature"] += 1
            return ev.curvature

        return ev._replace(gradient=gradient, curvature=curvature)

    res = minimise(evaluate, [2.0, 0.0], OuterOptions(tol=1e-9))
    assert res.status == Status.CONVERGED
    assert calls == {"gradient": res.iterations, "curvature": 1}  # once per iterate, the first curvature
    calls.update(gradient=0, curvature=0)
    minimise(lambda x, w: evaluate(np.array([x, 0.0]), w)._replace(cost=wells(x)),
             options=OuterOptions(method="golden", max_iter=5), lower=0.0, upper=3.0, grid=[0.0, 1.5, 3.0])
    assert calls == {"gradient": 0, "curvature": 0}
