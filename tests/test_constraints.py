"""Path, via and terminal constraints: the augmented-Lagrangian solve and the implicit
gradient through the active set, against central differences of re-solved problems."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsa_jax import HybridProblem, ILQROptions, Phase, Status, duration_derivatives, mpc, solve, solve_batch
from vsa_jax.ilqr import GradientCheck, gradient_check

OPTS = ILQROptions(max_iter=800, tol=1e-9, constraint_tol=1e-10)


def _damped(x, u, p):
    return jnp.array([x[1], u[0] - p["c"] * x[1]])


# One phase: reach p["target"] exactly (terminal equality) with the speed limited to
# p["vmax"] (a path inequality that is active on a stretch of the motion).
REACH = HybridProblem(
    (Phase(_damped, 60, lambda x, u, p: 1e-2 * u @ u + 0.1 * x[0] ** 2, -2.0, 2.0,
           inequality=lambda x, u, p: jnp.array([x[1] - p["vmax"]])),),
    lambda x, p: 0.0 * x[0], 2, 1, terminal_equality=lambda x, p: x - p["target"])
REACH_P = {"target": jnp.array([1.0, 0.0]), "vmax": jnp.array(0.6), "c": jnp.array(0.3)}

# Two phases with a non-identity transition: the state at the switch must sit on a bar
# (via equality, the bar's position a parameter), its speed is limited there (via
# inequality, inactive), the controls of the second phase are limited as path
# inequalities (active), and the final position is fixed (terminal equality).
SWITCH = HybridProblem(
    (Phase(_damped, 40, lambda x, u, p: 1e-2 * u @ u + 0.1 * x[1] ** 2, -3.0, 3.0,
           transition=lambda x, p: jnp.array([x[0] - p["bar"], -0.8 * x[1]]),
           via_equality=lambda x, p: jnp.array([x[0] - p["bar"]]),
           via_inequality=lambda x, p: jnp.array([x[1] - 0.4])),
     Phase(_damped, 40, lambda x, u, p: 1e-2 * u @ u + 0.1 * x[1] ** 2, -3.0, 3.0,
           inequality=lambda x, u, p: jnp.array([u[0] - 1.0, -u[0] - 1.0]))),
    lambda x, p: 10.0 * x @ x, 2, 1, terminal_equality=lambda x, p: jnp.array([x[0] - 0.5]))
SWITCH_P = {"bar": jnp.array(1.0), "c": jnp.array(0.3)}
SWITCH_T = jnp.array([1.5, 1.2])


def _loss(problem, options, params, durations):
    sol = solve(problem, jnp.zeros(2), jnp.zeros((problem.num_steps, 1)), params, durations, options=options)
    return sol.cost + 0.3 * jnp.sum(sol.x[problem.num_steps // 2] ** 2) + jnp.sum(sol.u[10])


def _central(fun, value, h=1e-5):
    """Central differences of fun at every entry of the array value."""
    value = np.asarray(value, np.float64)
    out = np.zeros(value.shape)
    for i in np.ndindex(value.shape):
        e = np.zeros(value.shape)
        e[i] = h
        out[i] = (float(fun(jnp.asarray(value + e))) - float(fun(jnp.asarray(value - e)))) / (2 * h)
    return out


@pytest.mark.parametrize("shooting", ["single", "multiple"])
def test_reach_converges_to_a_kkt_point(shooting):
    opts = ILQROptions(max_iter=800, tol=1e-9, constraint_tol=1e-10, shooting=shooting)
    sol = solve(REACH, jnp.zeros(2), jnp.zeros((60, 1)), REACH_P, 2.0, options=opts)
    assert int(sol.status) == Status.CONVERGED
    assert float(sol.constraint_violation) <= 1e-10
    np.testing.assert_allclose(sol.x[-1], REACH_P["target"], atol=1e-10)
    mu = sol.multipliers.inequality[0][:, 0]
    speed = sol.x[:-1, 1]
    assert int(jnp.sum(mu > 0)) > 5  # the limit is active on a stretch
    assert float(jnp.max(speed)) <= 0.6 + 1e-10
    assert float(jnp.max(jnp.abs(mu * (speed - 0.6)))) < 1e-9  # complementarity
    assert bool(jnp.all(mu >= 0))


@pytest.mark.parametrize("shooting", ["single", "multiple"])
def test_gradient_through_active_constraints_matches_central_differences(shooting):
    """Parameters inside the constraints (target, vmax), in the dynamics (c) and the
    duration: the implicit gradient equals central differences of re-solves."""
    opts = ILQROptions(max_iter=800, tol=1e-9, constraint_tol=1e-10, shooting=shooting)
    grad = jax.grad(lambda p, T: _loss(REACH, opts, p, T), argnums=(0, 1))(REACH_P, 2.0)
    for key in REACH_P:
        fd = _central(lambda v, key=key: _loss(REACH, opts, {**REACH_P, key: v}, 2.0), REACH_P[key])
        np.testing.assert_allclose(grad[0][key], fd, rtol=1e-5, atol=1e-6, err_msg=key)
    fd_T = _central(lambda T: _loss(REACH, opts, REACH_P, T), 2.0)
    np.testing.assert_allclose(grad[1], fd_T, rtol=1e-5)


def test_gradient_through_a_switch_with_via_and_terminal_constraints():
    """Two phases with an impact map: the bar position enters the via equality and the
    transition; the durations are differentiated too."""
    sol = solve(SWITCH, jnp.zeros(2), jnp.zeros((80, 1)), SWITCH_P, SWITCH_T, options=OPTS)
    assert int(sol.status) == Status.CONVERGED
    np.testing.assert_allclose(sol.x_pre[0, 0], 1.0, atol=1e-10)
    assert int(jnp.sum(sol.multipliers.inequality[1] > 0)) > 5
    assert gradient_check(SWITCH, sol, jnp.zeros(2), SWITCH_P, SWITCH_T, options=OPTS)[0] == GradientCheck.OK
    grad = jax.grad(lambda p, T: _loss(SWITCH, OPTS, p, T), argnums=(0, 1))(SWITCH_P, SWITCH_T)
    fd_bar = _central(lambda v: _loss(SWITCH, OPTS, {**SWITCH_P, "bar": v}, SWITCH_T), SWITCH_P["bar"])
    np.testing.assert_allclose(grad[0]["bar"], fd_bar, rtol=1e-5)
    fd_T = _central(lambda T: _loss(SWITCH, OPTS, SWITCH_P, T), SWITCH_T)
    np.testing.assert_allclose(grad[1], fd_T, rtol=1e-5)


def test_weakly_active_constraint_gives_nan_with_its_reason():
    """A speed limit exactly at the unconstrained optimum's peak speed is on its boundary
    with a zero multiplier: the solution map has a kink there, the gradient is NaN."""
    free = HybridProblem(REACH.phases[:0] + (Phase(_damped, 60, REACH.phases[0].running_cost, -2.0, 2.0),),
                         REACH.terminal_cost, 2, 1, terminal_equality=REACH.terminal_equality)
    peak = float(jnp.max(solve(free, jnp.zeros(2), jnp.zeros((60, 1)), REACH_P, 2.0, options=OPTS).x[:-1, 1]))
    params = {**REACH_P, "vmax": jnp.array(peak)}
    sol = solve(REACH, jnp.zeros(2), jnp.zeros((60, 1)), params, 2.0, options=OPTS)
    assert int(sol.status) == Status.CONVERGED
    code, reason = gradient_check(REACH, sol, jnp.zeros(2), params, 2.0, options=OPTS)
    assert code == GradientCheck.WEAKLY_ACTIVE, reason
    with pytest.warns(RuntimeWarning, match="weakly active"):
        g = jax.grad(lambda p: _loss(REACH, OPTS, p, 2.0))(params)
    assert np.isnan(float(g["vmax"]))


def test_loss_on_multipliers_is_reported_untracked():
    def loss(p):
        sol = solve(REACH, jnp.zeros(2), jnp.zeros((60, 1)), p, 2.0, options=OPTS)
        return jnp.sum(sol.multipliers.terminal_equality)

    with pytest.warns(RuntimeWarning, match="multipliers"):
        g = jax.grad(loss)(REACH_P)
    assert np.isnan(float(g["c"]))


def test_constrained_batch_equals_single_solves():
    """solve_batch over targets: every member is the single solve, under vmap."""
    targets = jnp.array([[1.0, 0.0], [0.8, 0.0], [0.9, 0.0]])
    batched = {"target": targets, "vmax": jnp.full(3, 0.6), "c": jnp.full(3, 0.3)}
    res = solve_batch(REACH, jnp.zeros(2), np.zeros((3, 60, 1)), batched, 2.0, options=OPTS, batch_params=True)
    for i in range(3):
        one = solve(REACH, jnp.zeros(2), jnp.zeros((60, 1)), {**REACH_P, "target": targets[i]}, 2.0, options=OPTS)
        assert int(res.solutions.status[i]) == Status.CONVERGED
        np.testing.assert_allclose(res.solutions.u[i], one.u, atol=1e-8)
        np.testing.assert_allclose(res.solutions.multipliers.terminal_equality[i], one.multipliers.terminal_equality,
                                   rtol=1e-6, atol=1e-9)


def test_infeasible_constraints_end_infeasible_with_the_least_violating_trajectory():
    """x_N = 1 and x_N <= 0.5 cannot both hold."""
    prob = HybridProblem(REACH.phases, REACH.terminal_cost, 2, 1,
                         terminal_equality=lambda x, p: jnp.array([x[0] - 1.0]),
                         terminal_inequality=lambda x, p: jnp.array([x[0] - 0.5]))
    sol = solve(prob, jnp.zeros(2), jnp.zeros((60, 1)), REACH_P, 2.0,
                options=ILQROptions(max_iter=2000, penalty_max=1e6))
    assert int(sol.status) == Status.INFEASIBLE
    assert np.all(np.isfinite(np.asarray(sol.x)))
    # the least violation of the pair is 0.25 (x_N = 0.75)
    np.testing.assert_allclose(float(sol.constraint_violation), 0.25, rtol=1e-3)


def test_warm_start_carries_the_multipliers_and_is_checked():
    first = solve(REACH, jnp.zeros(2), jnp.zeros((60, 1)), REACH_P, 2.0, options=OPTS)
    moved = {**REACH_P, "target": jnp.array([0.95, 0.0])}
    cold = solve(REACH, jnp.zeros(2), jnp.zeros((60, 1)), moved, 2.0, options=OPTS)
    warm = solve(REACH, jnp.zeros(2), None, moved, 2.0, options=OPTS, warm_start=first)
    assert int(warm.status) == Status.CONVERGED
    assert int(warm.iterations) < int(cold.iterations)
    np.testing.assert_allclose(warm.u, cold.u, atol=1e-7)
    foreign = first._replace(multipliers=first.multipliers._replace(terminal_equality=jnp.zeros(3)))
    with pytest.raises(ValueError, match="warm_start.multipliers"):
        solve(REACH, jnp.zeros(2), None, moved, 2.0, options=OPTS, warm_start=foreign)


def test_duration_envelope_of_a_constrained_solve_is_the_lagrangians():
    """Temporal optimisation's envelope derivative dJ*/dbeta (policy cost with the
    solution's multipliers) equals the implicit gradient through the constrained solve."""
    sol = solve(SWITCH, jnp.zeros(2), jnp.zeros((80, 1)), SWITCH_P, SWITCH_T, options=OPTS)
    J, g, _ = duration_derivatives(SWITCH, sol, jnp.zeros(2), SWITCH_P, SWITCH_T, hessian=False)
    dJ_dT = jax.grad(lambda T: solve(SWITCH, jnp.zeros(2), jnp.zeros((80, 1)), SWITCH_P, T, options=OPTS).cost)(
        SWITCH_T)
    np.testing.assert_allclose(float(J), float(sol.cost), rtol=1e-9)
    # durations T_j / beta_j: dJ/dbeta = -T dJ/dT
    np.testing.assert_allclose(g, -SWITCH_T * dJ_dT, rtol=1e-6)


def test_receding_horizon_windows_keep_the_constraints():
    """mpc.windowed carries every constraint: with every phase active it solves the task's
    own problem; a done phase's constraints read zero."""
    win = mpc.windowed(SWITCH)
    full = solve(SWITCH, jnp.zeros(2), jnp.zeros((80, 1)), SWITCH_P, SWITCH_T, options=OPTS)
    same = solve(win, jnp.zeros(2), jnp.zeros((80, 1)), mpc.window_params(SWITCH_P, jnp.ones(2)), SWITCH_T,
                 options=OPTS)
    np.testing.assert_allclose(same.u, full.u, atol=1e-12)
    done = win.phases[0]
    prm = mpc.window_params(SWITCH_P, jnp.array([0.0, 1.0]))
    assert float(jnp.max(jnp.abs(done.via_equality(jnp.array([3.0, 1.0]), prm)))) == 0.0
    assert win.terminal_equality(jnp.array([0.2, 0.0]), prm)[0] == pytest.approx(-0.3)


def test_receding_horizon_replans_start_from_the_shifted_multipliers():
    """A re-plan's augmented Lagrangian starts from the previous plan's multipliers shifted
    with it in time: path rows by the step that covers the same time, via and terminal
    multipliers of the same phase; done phases start at zero. From the shifted estimates a
    re-plan needs a fraction of the iterations it needs from zero."""
    opts = mpc.MPCOptions(ilqr=ILQROptions(max_iter=800, tol=1e-9, constraint_tol=1e-10, mu_init=1e-2))
    ref = mpc.Reference(jnp.zeros((80, 1)), SWITCH_T)
    plan = mpc.replan(SWITCH, mpc.start_plan(SWITCH, ref, options=opts), ref, mpc.Measurement(jnp.zeros(2), 0, 0.0),
                      SWITCH_P, options=opts)
    assert int(plan.status) == int(Status.CONVERGED)
    old = plan.multipliers
    assert float(jnp.max(old.inequality[1])) > 0 and float(jnp.abs(old.via_equality[0][0])) > 0
    # 0.3 s into phase 1: its remaining 0.9 s in 40 steps; step k covers s = 0.3 + 0.0225 k
    d, _ = mpc.phase_schedule(ref.durations, 1, 0.3, min_remaining=0.01)
    new = mpc.shift_multipliers(SWITCH, plan, ref, 1, 0.3, 0, d, opts)
    rows = np.floor((0.3 + 0.0225 * np.arange(40)) / 0.03 + 1e-6).astype(int)
    np.testing.assert_array_equal(new.inequality[1], np.asarray(old.inequality[1])[rows])
    np.testing.assert_array_equal(new.via_equality[0], 0.0)  # phase 0 is done
    np.testing.assert_array_equal(new.terminal_equality, old.terminal_equality)
    assert new.equality == (None, None) and new.via_inequality[1] is None
    solves = mpc.replan_compile_count()
    for phase, elapsed, k in [(0, 0.0, 0), (1, 0.3, 50)]:
        meas = mpc.Measurement(plan.x[k], phase, elapsed)
        shifted = mpc.replan(SWITCH, plan, ref, meas, SWITCH_P, options=opts)
        zero = mpc.replan(SWITCH, plan._replace(multipliers=None), ref, meas, SWITCH_P, options=opts)
        assert int(shifted.status) == int(zero.status) == int(Status.CONVERGED)
        assert int(shifted.iterations) * 4 < int(zero.iterations)
        np.testing.assert_allclose(shifted.u, zero.u, atol=1e-6)
    assert mpc.replan_compile_count() == solves  # a start plan and a solved plan: one program


def test_solve_starts_from_given_multipliers_and_names_wrong_ones():
    x0, u0 = jnp.zeros(2), jnp.zeros((60, 1))
    sol = solve(REACH, x0, u0, REACH_P, 2.0, options=OPTS)
    again = solve(REACH, x0, u0, REACH_P, 2.0, options=OPTS, multipliers=sol.multipliers)
    assert int(again.status) == int(Status.CONVERGED) and int(again.iterations) < int(sol.iterations)
    np.testing.assert_allclose(again.u, sol.u, atol=1e-6)
    other = solve(SWITCH, jnp.zeros(2), jnp.zeros((80, 1)), SWITCH_P, SWITCH_T, options=ILQROptions(max_iter=3))
    with pytest.raises(ValueError, match="^multipliers do not match"):
        solve(REACH, x0, u0, REACH_P, 2.0, multipliers=other.multipliers)
    with pytest.raises(TypeError, match="^multipliers must be a Multipliers"):
        solve(REACH, x0, u0, REACH_P, 2.0, multipliers={"lambda": 1.0})
    with pytest.raises(ValueError, match="not both"):
        solve(REACH, x0, u0, REACH_P, 2.0, warm_start=sol, multipliers=sol.multipliers)
    bad = sol.multipliers._replace(terminal_equality=jnp.zeros(3))
    with pytest.raises(ValueError, match=r"multipliers\.terminal_equality has shape \(3,\), expected \(2,\)"):
        solve(REACH, x0, u0, REACH_P, 2.0, multipliers=bad)
