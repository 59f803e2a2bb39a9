"""Multiple shooting (feasibility-driven DDP): exact on LQ problems from any state guess,
the optima of single shooting on nonlinear models, closed defects, bounds, gradients and
the checks of its options and arguments."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_ilqr import N_U, N_X, _dense_lq, _lq_case, _lq_data, _lq_problem

from vsa_jax import HybridProblem, ILQROptions, Phase, Status, ilqr, solve, solve_batch, status_name
from vsa_jax.ilqr import GAP_TOL, Shooting, defects
from vsa_jax.models import acrobot
from vsa_jax.models import brachiation as br
from vsa_jax.tasks import brachiation as bt
from vsa_jax.timing import TimingOptions, optimise_durations

MS = "multiple"


def _assert_feasible(problem, sol, params, durations):
    """The returned trajectory has (recomputed) defects below GAP_TOL and says so."""
    gaps, t_gaps = defects(problem, sol.x, sol.x_pre, sol.u, params, jnp.atleast_1d(jnp.asarray(durations)))
    assert float(jnp.max(jnp.abs(gaps))) < GAP_TOL
    assert t_gaps.size == 0 or float(jnp.max(jnp.abs(t_gaps))) < GAP_TOL
    assert float(sol.max_gap) < GAP_TOL


# --------------------------------------------------------------------------------------
# Linear-quadratic problems: one Newton step from any guess
# --------------------------------------------------------------------------------------


def _random_guess(problem, seed=3, scale=2.0):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(problem.num_steps + 1, N_X)) * scale,
            rng.normal(size=(problem.num_phases - 1, N_X)) * scale)


@pytest.mark.parametrize("num_phases, steps", [(1, (40,)), (3, (15, 10, 20))])
def test_lq_is_solved_in_one_iteration_from_an_infeasible_state_guess(num_phases, steps):
    term, durations, problem, u_ref, J_ref = _lq_case(num_phases, steps)
    x_guess, x_pre_guess = _random_guess(problem)
    opts = ILQROptions(mu_init=0.0, mu_min=0.0, max_iter=5, shooting=MS)
    for x_pre in (x_pre_guess, None):  # given, or derived from the guess
        sol = solve(problem, term["x0"], None, {}, durations, options=opts, x_init=x_guess, x_pre_init=x_pre)
        assert int(sol.status) == Status.CONVERGED
        # The first (full) step closes every defect, transitions included, and lands on the optimum.
        assert bool(sol.history.accepted[0]) and float(sol.history.alpha[0]) == 1.0
        assert float(sol.history.max_gap[0]) == 0.0
        assert abs(float(sol.history.cost[0]) - J_ref) <= 1e-9 * J_ref
        np.testing.assert_allclose(np.asarray(sol.u), u_ref, rtol=1e-6, atol=1e-8)
        # The gap terms make the predicted change exact on a quadratic model.
        np.testing.assert_allclose(sol.history.expected[0], sol.history.actual[0], rtol=1e-9)
        _assert_feasible(problem, sol, {}, durations)


def test_lq_expected_change_of_a_partial_step_is_exact():
    """With alpha < 1 the defects shrink to (1 - alpha) f and the model change of the step,
    including the term in the new nodes, equals the actual one."""
    ph, term = _lq_data(3)
    durations = jnp.array([0.8, 0.5, 0.6])
    problem = _lq_problem(ph, term, (15, 10, 20))
    x, x_pre = map(jnp.asarray, _random_guess(problem))
    x = x.at[0].set(term["x0"])
    u = jnp.asarray(np.random.default_rng(4).normal(size=(problem.num_steps, N_U)))
    opts = ILQROptions(shooting=MS, alphas=(0.3,), alpha_decrease=0.3)
    gaps = defects(problem, x, x_pre, u, {}, durations)
    cost = ilqr.trajectory_cost(problem, x, x_pre, u, {}, durations)

    @jax.jit
    def step(x, x_pre, u, gaps, cost):
        d = ilqr.linearize(problem, x, x_pre, u, {}, durations)
        bw = ilqr.backward_pass(problem, d, u, jnp.zeros_like(u), 0.0, opts, gaps=gaps)
        return ilqr.line_search(problem, jnp.asarray(term["x0"]), x, x_pre, u, bw, cost, {}, durations, opts,
                                gaps=gaps)

    ls = step(x, x_pre, u, gaps, cost)
    np.testing.assert_allclose(float(ls.expected), float(cost - ls.cost), rtol=1e-9)
    new_gaps = defects(problem, ls.x, ls.x_pre, ls.u, {}, durations)
    for new, old in zip(new_gaps, gaps):
        np.testing.assert_allclose(new, 0.7 * old, atol=1e-9)


def test_box_constrained_lq_from_a_state_guess_matches_the_dense_solution():
    ph, term = _lq_data(3, seed=1)
    steps, bound = (12, 10, 14), 0.6
    durations = np.array([0.8, 0.5, 0.6])
    base = _lq_problem(ph, term, steps)
    phases = tuple(Phase(p.dynamics, p.num_steps, p.running_cost, -bound, bound, p.via_cost, p.transition)
                   for p in base.phases)
    problem = HybridProblem(phases, base.terminal_cost, N_X, N_U)
    nvar = sum(steps) * N_U
    u_ref, J_ref = _dense_lq(ph, term, steps, durations, -bound * np.ones(nvar), bound * np.ones(nvar))
    x_guess, x_pre_guess = _random_guess(problem, seed=5)
    sol = solve(problem, term["x0"], None, {}, durations, options=ILQROptions(max_iter=200, tol=1e-9, shooting=MS),
                x_init=x_guess, x_pre_init=x_pre_guess)
    assert int(sol.status) == Status.CONVERGED
    u = np.asarray(sol.u)
    assert np.sum(np.abs(u) >= bound - 1e-12) > 10  # bounds active
    assert np.all(np.abs(u) <= bound + 1e-12)
    assert abs(float(sol.cost) - J_ref) <= 1e-7 * J_ref
    np.testing.assert_allclose(u, u_ref, atol=1e-4)
    _assert_feasible(problem, sol, {}, durations)


# --------------------------------------------------------------------------------------
# Nonlinear models: the single-shooting optimum from state guesses
# --------------------------------------------------------------------------------------


def pendulum(x, u, p):
    return jnp.array([x[1], -9.81 * jnp.sin(x[0]) - 0.1 * x[1] + u[0]])


N_P = 60
PENDULUM = HybridProblem((Phase(pendulum, N_P, lambda x, u, p: 1e-2 * u @ u, -4.0, 4.0),),
                         lambda x, p: 100.0 * ((x[0] - p["target"]) ** 2 + 0.1 * x[1] ** 2), 2, 1)
P_PARAMS = {"target": jnp.asarray(np.pi)}
P_OPTS = ILQROptions(max_iter=300, tol=1e-9)
P_MS = ILQROptions(max_iter=300, tol=1e-9, shooting=MS)
# A state-only guess: the angle rising linearly from the start to the target, at rest.
P_GUESS = jnp.linspace(0.0, 1.0, N_P + 1)[:, None] * jnp.array([np.pi, 0.0])


def test_pendulum_from_a_state_only_guess_reaches_the_single_shooting_optimum():
    single = solve(PENDULUM, jnp.zeros(2), jnp.zeros((N_P, 1)), P_PARAMS, 3.0, options=P_OPTS)
    multi = solve(PENDULUM, jnp.zeros(2), None, P_PARAMS, 3.0, options=P_MS, x_init=P_GUESS)
    assert int(single.status) == int(multi.status) == Status.CONVERGED
    assert np.sum(np.abs(np.asarray(multi.u)) >= 4.0) > 3  # bounds active
    np.testing.assert_allclose(float(multi.cost), float(single.cost), rtol=1e-9)
    np.testing.assert_allclose(multi.u, single.u, atol=1e-5)
    _assert_feasible(PENDULUM, multi, P_PARAMS, 3.0)
    # The defects were open at the start and closed by the iterations.
    gaps = defects(PENDULUM, jnp.asarray(P_GUESS), jnp.zeros((0, 2)), jnp.zeros((N_P, 1)), P_PARAMS,
                   jnp.array([3.0]))[0]
    assert float(jnp.max(jnp.abs(gaps))) > 0.05
    # The returned states are the rollout of the returned controls.
    x, _, cost = ilqr.rollout(PENDULUM, jnp.zeros(2), multi.u, P_PARAMS, jnp.array([3.0]))
    np.testing.assert_allclose(x, multi.x, atol=1e-9)
    # A previous multiple-shooting Solution warm-starts states and controls: nothing left to do.
    again = solve(PENDULUM, jnp.zeros(2), None, P_PARAMS, 3.0, options=P_MS, warm_start=multi)
    assert int(again.status) == Status.CONVERGED and int(again.iterations) <= 2
    np.testing.assert_allclose(float(again.cost), float(multi.cost), rtol=1e-9)
    # Single shooting reports no defects.
    assert float(single.max_gap) == 0.0


def test_acrobot_from_its_start_state_everywhere_reaches_the_single_shooting_optimum():
    N = 100  # the benchmark's 0.8 s with dt = 8 ms
    problem, params = acrobot.problem(False, N), acrobot.default_params()
    opts = ILQROptions(max_iter=300)
    single = solve(problem, acrobot.X0, jnp.zeros((N, 1)), params, 0.8, options=opts)
    multi = solve(problem, acrobot.X0, None, params, 0.8, options=ILQROptions(max_iter=300, shooting=MS),
                  x_init=jnp.tile(acrobot.X0, (N + 1, 1)))
    assert int(single.status) == int(multi.status) == Status.CONVERGED
    np.testing.assert_allclose(float(multi.cost), float(single.cost), rtol=1e-6)
    np.testing.assert_allclose(multi.u, single.u, atol=1e-2 * float(jnp.max(jnp.abs(single.u))))
    _assert_feasible(problem, multi, params, 0.8)


def test_brachiation_swing_from_an_interpolated_guess_reaches_the_single_shooting_optimum():
    N, T = 50, 0.806
    problem, x0, params = bt.single_swing(N)
    single = solve(problem, x0, jnp.zeros((N, 2)), params, T, options=ILQROptions(max_iter=500, tol=1e-8))
    # States interpolated from the start to (what becomes) the end state, controls zero.
    guess = x0 + jnp.linspace(0.0, 1.0, N + 1)[:, None] * (single.x[-1] - x0)
    multi = solve(problem, x0, None, params, T, options=ILQROptions(max_iter=500, tol=1e-8, shooting=MS),
                  x_init=guess)
    assert int(single.status) == int(multi.status) == Status.CONVERGED, status_name(multi.status)
    np.testing.assert_allclose(float(multi.cost), float(single.cost), rtol=1e-6)
    np.testing.assert_allclose(multi.u, single.u, atol=1e-2)
    _assert_feasible(problem, multi, params, T)


# --------------------------------------------------------------------------------------
# Gradients, batches and temporal optimisation
# --------------------------------------------------------------------------------------


def test_gradient_through_a_multiple_shooting_solve_matches_finite_differences():
    x0, T = jnp.zeros(2), 3.0
    c = jnp.array([3.0, 0.1])

    def loss(target, T):
        s = solve(PENDULUM, x0, None, {"target": target}, T, options=P_MS, x_init=P_GUESS)
        return jnp.sum((s.x[-1] - c) ** 2) + jnp.sum(s.u**2) + s.cost, s

    (_, sol), (g_target, g_T) = jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)(jnp.pi, T)
    assert int(sol.status) == Status.CONVERGED
    value = lambda *a: float(loss(*a)[0])  # noqa: E731
    eps = 1e-5
    fd_target = (value(np.pi + eps, T) - value(np.pi - eps, T)) / (2 * eps)
    fd_T = (value(np.pi, T + eps) - value(np.pi, T - eps)) / (2 * eps)
    np.testing.assert_allclose(float(g_target), fd_target, rtol=1e-4)
    np.testing.assert_allclose(float(g_T), fd_T, rtol=1e-4)
    # A loss on the defects is not differentiated: NaN, not a wrong number, and a warning says why.
    with pytest.warns(RuntimeWarning, match="not differentiated"):
        g = jax.grad(lambda t: solve(PENDULUM, x0, None, {"target": t}, T, options=P_MS, x_init=P_GUESS).max_gap)(
            jnp.pi)
    assert np.isnan(float(g))


def test_batches_and_temporal_optimisation_run_in_multiple_shooting():
    opts = ILQROptions(max_iter=300, tol=1e-8, shooting=MS)
    us = np.stack([np.zeros((N_P, 1)), np.full((N_P, 1), 0.5)])
    res = solve_batch(PENDULUM, jnp.zeros(2), us, P_PARAMS, 3.0, options=opts)
    assert np.all(np.asarray(res.solutions.status) == Status.CONVERGED)
    assert np.all(np.asarray(res.solutions.max_gap) == 0.0)
    single = solve(PENDULUM, jnp.zeros(2), jnp.zeros((N_P, 1)), P_PARAMS, 3.0, options=P_OPTS)
    np.testing.assert_allclose(float(res.solutions.cost[0]), float(single.cost), rtol=1e-8)
    r = optimise_durations(PENDULUM, jnp.zeros(2), jnp.zeros((N_P, 1)), P_PARAMS, 3.0,
                           options=TimingOptions(ilqr=opts, max_outer=3))
    assert r.outer_iterations >= 1 and np.isfinite(r.cost) and r.cost <= float(single.cost)
    assert float(r.solution.max_gap) < GAP_TOL


# --------------------------------------------------------------------------------------
# Options and arguments
# --------------------------------------------------------------------------------------


def test_options_and_state_guess_are_validated_by_name():
    assert ILQROptions().shooting is Shooting.SINGLE
    assert ILQROptions(shooting="Multiple").shooting is Shooting.MULTIPLE
    assert ILQROptions(shooting=Shooting.MULTIPLE, gap_accept_ratio=3).gap_accept_ratio == 3.0
    with pytest.raises(ValueError, match=r"ILQROptions\.shooting must be a Shooting or one of"):
        ILQROptions(shooting="triple")
    with pytest.raises(TypeError, match=r"ILQROptions\.shooting"):
        ILQROptions(shooting=2)
    with pytest.raises(ValueError, match=r"ILQROptions\.gap_accept_ratio must lie in \[1, inf\]"):
        ILQROptions(gap_accept_ratio=0.5)
    with pytest.raises(ValueError, match=r"ILQROptions\.gap_accept_ratio must be a finite number"):
        ILQROptions(gap_accept_ratio=np.inf)
    with pytest.raises(TypeError, match=r"ILQROptions\.gap_accept_ratio must be a real number"):
        ILQROptions(gap_accept_ratio="2")

    def call(options=P_MS, u=None, **kw):
        return solve(PENDULUM, jnp.zeros(2), u, P_PARAMS, 3.0, options=options, **kw)

    with pytest.raises(ValueError, match=r"x_init .*needs ILQROptions\(shooting='multiple'\)"):
        call(options=P_OPTS, x_init=P_GUESS)
    with pytest.raises(ValueError, match=r"x_init must have shape \(61, 2\)"):
        call(x_init=P_GUESS[:-1])
    with pytest.raises(ValueError, match="x_init contains non-finite values"):
        call(x_init=P_GUESS.at[5, 1].set(np.nan))
    with pytest.raises(TypeError, match="x_init must hold real numbers"):
        call(x_init=np.zeros((N_P + 1, 2), bool))
    with pytest.raises(ValueError, match=r"x_pre_init must have shape \(0, 2\)"):
        call(x_init=P_GUESS, x_pre_init=np.zeros((1, 2)))
    with pytest.raises(ValueError, match="x_pre_init needs x_init"):
        call(x_pre_init=np.zeros((0, 2)), u=np.zeros((N_P, 1)))
    with pytest.raises(TypeError, match="u_init must be an array of real numbers, got None"):
        call()
    sol = call(x_init=P_GUESS)
    with pytest.raises(ValueError, match="either warm_start or x_init"):
        call(warm_start=sol, x_init=P_GUESS)
    # Guesses only known inside a caller's transformation are checked at run time.
    bad = jax.jit(lambda guess: solve(PENDULUM, jnp.zeros(2), jnp.zeros((N_P, 1)), P_PARAMS, jnp.array([3.0]),
                                      options=P_MS, x_init=guess, x_pre_init=jnp.zeros((0, 2))))(
        P_GUESS.at[3, 0].set(np.inf))
    assert int(bad.status) == Status.INVALID_INPUT and int(bad.iterations) == 0


def test_short_accepted_steps_never_carry_mu_past_its_limit():
    """Closing the defects of a poor state guess takes many short accepted steps, each of
    which raises mu; mu stays at or below mu_max (never compounding to inf) and the solve
    goes on to converge."""
    N = 200
    task = bt.swing_task(N)

    def end(x, p):
        robot = p["robot"][0]
        return (10.0 * jnp.sum(br.gripper_velocity(x, robot) ** 2)
                + 0.5 * jnp.sum((br.gripper_position(x, robot) - p["target"][0, :2]) ** 2))

    problem = HybridProblem(task.problem.phases, end, 8, 2)
    mirror = br.start_state(0.46, task.params["robot"][0])
    goal = jnp.zeros(8).at[0].set(-mirror[0]).at[1].set(-mirror[1]).at[4].set(-mirror[1])
    lam = jnp.linspace(0.0, 1.0, N + 1)[:, None]
    opts = ILQROptions(max_iter=1000, shooting="multiple")
    sol = solve(problem, task.x0, jnp.zeros((N, 2)), task.params, jnp.array([0.81]), options=opts,
                x_init=(1.0 - lam) * task.x0 + lam * goal)
    k = int(sol.iterations)
    assert np.all(np.asarray(sol.history.mu)[:k] <= opts.mu_max)
    assert np.isfinite(float(sol.mu))
    assert int(sol.status) == Status.CONVERGED
