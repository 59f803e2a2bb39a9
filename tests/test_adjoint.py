"""Reverse-mode gradients through solve (implicit, at the converged solution) against
independent references: the sensitivity of a dense solve of LQ problems, and central
finite differences of tightly re-solved nonlinear problems."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsa_jax import GradientCheck, HybridProblem, ILQROptions, Phase, Status, gradient_check, rollout, solve
from vsa_jax.ilqr.adjoint import solution_vjp
from vsa_jax.models import acrobot
from vsa_jax.models import brachiation as br
from vsa_jax.tasks import brachiation as bt

# The gradients are taken at the default tolerance; the finite differences they are
# compared with re-solve to a tight one.
DEFAULT = ILQROptions(max_iter=1000)
TIGHT = ILQROptions(max_iter=2000, tol=1e-11)
# Unregularised steps are exact Newton steps on an LQ problem: a few iterations (to settle
# the active set) reach its optimum to rounding.
EXACT = ILQROptions(max_iter=400, tol=1e-12, mu_init=0.0)

# --------------------------------------------------------------------------------------
# LQ problems: every parameter enters the dynamics, costs, via costs or transitions
# --------------------------------------------------------------------------------------

N_X, N_U = 3, 2


def _lq(num_phases, steps, seed=0, bound=2.0):
    rng = np.random.default_rng(seed)
    phases = []
    for j in range(num_phases):
        Ac = rng.normal(size=(N_X, N_X)) * 0.6
        Bc = rng.normal(size=(N_X, N_U))
        Qh = np.diag(rng.uniform(0.5, 2.0, N_X))
        Rh = np.diag(rng.uniform(0.3, 0.6, N_U))
        Gm = np.eye(N_X) + 0.3 * rng.normal(size=(N_X, N_X))
        Wh = np.diag(rng.uniform(1.0, 3.0, N_X))
        last = j == num_phases - 1

        def f(x, u, p, Ac=Ac, Bc=Bc, j=j):
            return Ac @ x + Bc @ u + p["c"][j]

        def r(x, u, p, Qh=Qh, Rh=Rh, j=j):
            ex = Qh @ (x - p["xr"][j])
            return ex @ ex + (Rh @ u) @ (Rh @ u)

        via = None if last else (lambda x, p, Wh=Wh, j=j: jnp.sum((Wh @ (x - p["a"][j])) ** 2))
        tr = None if last else (lambda x, p, Gm=Gm, j=j: Gm @ x + p["g"][j])
        # Tight bounds on the second control so that part of it sits on a bound.
        phases.append(Phase(f, steps[j], r, np.array([-np.inf, -bound]), np.array([np.inf, bound]), via, tr))
    phi = lambda x, p: jnp.sum((np.diag([10.0, 5.0, 3.0]) @ (x - p["xT"])) ** 2)  # noqa: E731
    problem = HybridProblem(tuple(phases), phi, N_X, N_U)
    params = {"c": jnp.asarray(rng.normal(size=(num_phases, N_X)) * 0.3),
              "xr": jnp.asarray(rng.normal(size=(num_phases, N_X))),
              "a": jnp.asarray(rng.normal(size=(num_phases, N_X))),
              "g": jnp.asarray(rng.normal(size=(num_phases, N_X)) * 0.5),
              "xT": jnp.asarray(rng.normal(size=N_X) * 2.0)}
    x0 = jnp.asarray(rng.normal(size=N_X))
    durations = jnp.asarray(rng.uniform(0.6, 1.0, num_phases))
    return problem, x0, params, durations


def _dense_solution(problem, x0, params, durations, active, bound):
    """The LQ optimum by one dense solve of the reduced KKT system: the cost is exactly
    quadratic in u, the controls flagged ``active`` are held at ``bound``. Also returns
    the cost gradient there (the bound multipliers)."""
    N, m = problem.num_steps, problem.control_dim

    def cost(u_flat):
        return rollout(problem, x0, u_flat.reshape(N, m), params, durations)[2]

    z = jnp.zeros(N * m)
    H = jax.hessian(cost)(z)
    g = jax.grad(cost)(z)
    act = active.reshape(-1)
    bound = jnp.where(act, bound.reshape(-1), 0.0)
    Hff = jnp.where(act[:, None] | act[None, :], 0.0, H) + jnp.diag(act.astype(H.dtype))
    rhs = jnp.where(act, bound, -(g + H @ bound))
    u = jnp.linalg.solve(Hff, rhs)
    return u.reshape(N, m), (g + H @ u).reshape(N, m)


def _loss(x, x_pre, u, cost, target):
    return (jnp.sum((x[-1] - target) ** 2) + 0.3 * jnp.sum(x_pre**2) + jnp.sum(u**2) + 0.5 * cost
            + jnp.sum(jnp.sin(x[::7])))


@pytest.mark.parametrize("num_phases, steps", [(1, (16,)), (3, (6, 5, 7))])
def test_lq_gradients_equal_the_dense_kkt_sensitivity(num_phases, steps):
    problem, x0, params, durations = _lq(num_phases, steps)
    target = jnp.array([0.5, -0.2, 0.1])
    u0 = jnp.zeros((problem.num_steps, N_U))
    sol = solve(problem, x0, u0, params, durations, options=EXACT)
    assert int(sol.status) == Status.CONVERGED
    lower, upper = problem.lower, problem.upper
    at_lower, at_upper = np.asarray(sol.u <= lower), np.asarray(sol.u >= upper)
    active, bound = at_lower | at_upper, np.where(at_lower, lower, upper)
    assert 0 < active.sum() < active[:, 1].size  # some controls on a bound, not all
    u_dense, grad = _dense_solution(problem, x0, params, durations, active, bound)
    np.testing.assert_allclose(u_dense, sol.u, atol=1e-9)
    # The active set is optimal: the cost gradient pushes every bound control outwards.
    assert np.all(np.asarray(grad)[at_lower] > 0) and np.all(np.asarray(grad)[at_upper] < 0)

    def via_solver(x0, params, durations):
        s = solve(problem, x0, u0, params, durations, options=EXACT)
        return _loss(s.x, s.x_pre, s.u, s.cost, target)

    def via_dense(x0, params, durations):
        u = _dense_solution(problem, x0, params, durations, active, bound)[0]
        x, x_pre, cost = rollout(problem, x0, u, params, durations)
        return _loss(x, x_pre, u, cost, target)

    got = jax.grad(via_solver, argnums=(0, 1, 2))(x0, params, durations)
    want = jax.grad(via_dense, argnums=(0, 1, 2))(x0, params, durations)
    for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        np.testing.assert_allclose(g, w, rtol=1e-8, atol=1e-8 * (1 + np.max(np.abs(w))))


def test_gradient_of_the_optimal_cost_is_the_envelope_partial():
    problem, x0, params, durations = _lq(3, (6, 5, 7), seed=3)
    u0 = jnp.zeros((problem.num_steps, N_U))
    sol = solve(problem, x0, u0, params, durations, options=EXACT)
    got = jax.grad(lambda p, d: solve(problem, x0, u0, p, d, options=EXACT).cost, argnums=(0, 1))(params, durations)
    partial = jax.grad(lambda p, d: rollout(problem, x0, sol.u, p, d)[2], argnums=(0, 1))(params, durations)
    for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(partial)):
        np.testing.assert_allclose(g, w, rtol=1e-8, atol=1e-9)


# --------------------------------------------------------------------------------------
# Nonlinear problems against finite differences of re-solved problems
# --------------------------------------------------------------------------------------


def _central(f, x, h):
    return (f(x + h) - f(x - h)) / (2 * h)


def _assert_rel(ad, fd, rtol=1e-4):
    assert np.isfinite(ad)
    assert abs(ad - fd) <= rtol * max(abs(fd), 1e-3), (ad, fd)


def _pendulum(N=120):
    def f(x, u, p):
        return jnp.array([x[1], -9.81 / p["length"] * jnp.sin(x[0]) - 0.1 * x[1] + u[0] / p["mass"]])

    phase = Phase(f, N, lambda x, u, p: 1e-2 * u @ u, -4.0, 4.0)
    phi = lambda x, p: 100 * ((x[0] - p["target"]) ** 2 + 0.1 * x[1] ** 2)  # noqa: E731
    return HybridProblem((phase,), phi, 2, 1)


def test_pendulum_swing_up_with_active_bounds_matches_finite_differences():
    problem = _pendulum()
    N = problem.num_steps
    base = {"target": jnp.pi, "mass": 1.0, "length": 1.0}
    x0, T = jnp.array([0.1, 0.0]), 3.0
    c = jnp.array([3.0, 0.1])

    def loss(p, x0, T, options=DEFAULT):
        s = solve(problem, x0, jnp.zeros((N, 1)), p, T, options=options)
        return jnp.sum((s.x[-1] - c) ** 2) + jnp.sum(s.u**2), s

    (_, sol), (g_p, g_x0, g_T) = jax.value_and_grad(lambda *a: loss(*a), argnums=(0, 1, 2), has_aux=True)(
        base, x0, T)
    assert int(sol.status) == Status.CONVERGED
    assert np.sum(np.abs(np.asarray(sol.u)) >= 4.0) > 5  # bounds are active
    value = lambda *a: float(loss(*a, options=TIGHT)[0])  # noqa: E731
    for name in ("target", "mass"):
        fd = _central(lambda v: value({**base, name: v}, x0, T), base[name], 1e-5)
        _assert_rel(float(g_p[name]), fd)
    fd = _central(lambda v: value(base, x0, v), T, 1e-5)
    _assert_rel(float(g_T), fd)
    for i in range(2):
        e = jnp.zeros(2).at[i].set(1.0)
        fd = _central(lambda v: value(base, x0 + v * e, T), 0.0, 1e-5)
        _assert_rel(float(g_x0[i]), fd)


def test_pendulum_mostly_on_its_bounds_gradient_in_the_damping_is_exact():
    """72 % of the controls on their bounds: the held set comes from the bound multipliers,
    and dJ*/d(damping, mass, length, target) equals central differences of re-solves to 1e-5."""
    def f(x, u, p):
        return jnp.array([x[1], -9.81 / p["length"] * jnp.sin(x[0]) - p["b"] * x[1] + u[0] / p["mass"]])

    N = 120
    problem = HybridProblem((Phase(f, N, lambda x, u, p: 1e-2 * u @ u, -4.0, 4.0),),
                            lambda x, p: 100 * ((x[0] - p["target"]) ** 2 + 0.1 * x[1] ** 2), 2, 1)
    base = {"target": jnp.array(jnp.pi), "mass": jnp.array(1.0), "length": jnp.array(1.0), "b": jnp.array(0.1)}
    x0, opts = jnp.array([0.1, 0.0]), ILQROptions(max_iter=5000, tol=1e-10)

    def cost(p):
        return solve(problem, x0, jnp.zeros((N, 1)), p, 3.0, options=opts).cost

    sol = solve(problem, x0, jnp.zeros((N, 1)), base, 3.0, options=opts)
    assert int(sol.status) == Status.CONVERGED
    assert 0.6 < float(np.mean(np.abs(np.asarray(sol.u)) >= 4.0)) < 0.8
    grad = jax.grad(cost)(base)
    for name in base:
        fd = _central(lambda v, name=name: float(cost({**base, name: v})), base[name], 1e-5)
        _assert_rel(float(grad[name]), fd, rtol=1e-5)


def _with_design(params, d_R, kappa):
    robot = params["robot"][0]
    robot = robot._replace(maccepa=robot.maccepa._replace(kappa_s=kappa))
    return {**params, "robot": (robot,), "target": br.target(d_R)[None]}


def test_brachiation_swing_gradients_in_the_bar_the_duration_and_the_spring_match_re_solves():
    """The swing (box-bounded commands, on their bounds for part of the swing): dJ*/d(d_R,
    T, kappa_s) and a trajectory loss at the default tolerance, against central
    differences of tightly re-solved swings warm-started from the solution (so that they
    stay on the same local minimum)."""
    problem, x0, params = bt.single_swing(num_steps=100)
    u0 = jnp.tile(jnp.array([0.0, 0.3]), (problem.num_steps, 1))
    k0 = float(params["robot"][0].maccepa.kappa_s)

    def loss(d_R, T, kappa, u_init=u0, options=DEFAULT):
        s = solve(problem, x0, u_init, _with_design(params, d_R, kappa), T, options=options)
        return s.cost + 0.1 * jnp.sum(s.x[-1, :2] ** 2), s

    theta = (bt.SWING_D_R, 0.8, k0)
    (_, sol), grads = jax.value_and_grad(loss, argnums=(0, 1, 2), has_aux=True)(*theta)
    assert int(sol.status) == Status.CONVERGED
    assert np.any(np.asarray(sol.u) >= np.asarray(problem.upper))  # bounds are active
    value = lambda *a: float(loss(*a, u_init=sol.u, options=TIGHT)[0])  # noqa: E731
    for i, h in enumerate((1e-5, 1e-6, 1e-3)):
        fd = _central(lambda v: value(*(v if j == i else t for j, t in enumerate(theta))), theta[i], h)
        _assert_rel(float(grads[i]), fd)


def test_box_bounded_acrobot_gradient_in_the_start_state_matches_re_solves():
    """The acrobot with |u| <= 5 N m, most controls on their bounds (N = 200): from the
    unconstrained optimum clipped into the bounds it converges at the default tolerance,
    and its implicit dJ*/dx0 matches central differences of tight re-solves."""
    N, T = 200, 0.8
    params = acrobot.default_params()
    x0 = jnp.asarray(acrobot.X0)
    free = solve(acrobot.problem(False, N), x0, jnp.zeros((N, 1)), params, T, options=DEFAULT)
    start = jnp.clip(free.u, -acrobot.TORQUE_LIMIT, acrobot.TORQUE_LIMIT)
    problem = acrobot.problem(True, N)
    options = ILQROptions(max_iter=4000)

    def cost(x0, u_init=start, options=options):
        return solve(problem, x0, u_init, params, T, options=options).cost

    sol = solve(problem, x0, start, params, T, options=options)
    assert int(sol.status) == Status.CONVERGED
    assert np.mean(np.abs(np.asarray(sol.u)) >= acrobot.TORQUE_LIMIT) > 0.3
    g = jax.grad(cost)(x0)
    tight = ILQROptions(max_iter=4000, tol=1e-10)
    for i in range(4):
        e = jnp.zeros(4).at[i].set(1.0)
        fd = _central(lambda v: float(cost(x0 + v * e, sol.u, tight)), 0.0, 1e-6)
        _assert_rel(float(g[i]), fd)


def test_three_phase_task_gradients_in_the_durations_and_a_bar_match_re_solves():
    """The swing-up and two swings (two handhold changes, their impact maps and via
    costs): dJ*/dT_j and dJ*/d(position of the last bar) against re-solves."""
    steps = (200, 60, 60)
    task = bt.multiphase_swing_task(steps)
    omega = bt.natural_frequency(task.params["robot"][0])
    u1 = bt.pumping_starts(steps[0], float(task.durations[0]), omega, [0.6], [0.0])[0][1]
    u0 = jnp.concatenate([jnp.asarray(u1), jnp.zeros((steps[1] + steps[2], 2))])

    def cost(durations, bar, u_init=u0, options=DEFAULT):
        params = {**task.params, "target": task.params["target"].at[2].set(br.target(bar))}
        return solve(task.problem, task.x0, u_init, params, durations, options=options)

    sol = cost(task.durations, bt.MULTI_BARS[2])
    assert int(sol.status) == Status.CONVERGED
    g_T, g_bar = jax.grad(lambda d, b: cost(d, b).cost, argnums=(0, 1))(task.durations, bt.MULTI_BARS[2])
    value = lambda d, b: float(cost(d, b, sol.u, TIGHT).cost)  # noqa: E731
    for j in range(3):
        e = jnp.zeros(3).at[j].set(1.0)
        _assert_rel(float(g_T[j]), _central(lambda v: value(task.durations + v * e, bt.MULTI_BARS[2]), 0.0, 1e-6))
    _assert_rel(float(g_bar), _central(lambda v: value(task.durations, v), bt.MULTI_BARS[2], 1e-6))


# --------------------------------------------------------------------------------------
# Transformations and honest answers
# --------------------------------------------------------------------------------------


def test_vjp_vmaps_over_a_batch_and_solve_runs_inside_jit():
    problem = _pendulum(N=80)
    N = problem.num_steps
    x0 = jnp.array([0.1, 0.0])

    def cost(target):
        return solve(problem, x0, jnp.zeros((N, 1)), {"target": target, "mass": 1.0, "length": 1.0},
                     3.0, options=TIGHT).cost

    targets = jnp.array([2.5, 3.0, jnp.pi])
    batched = jax.vmap(jax.grad(cost))(targets)
    one_by_one = jnp.stack([jax.grad(cost)(t) for t in targets])
    np.testing.assert_allclose(batched, one_by_one, rtol=1e-8)
    np.testing.assert_allclose(jax.jit(cost)(targets[0]), cost(targets[0]), rtol=1e-10)


def test_non_converged_or_untracked_outputs_give_nan_and_a_warning_not_a_wrong_number():
    problem = _pendulum(N=80)
    N = problem.num_steps
    x0 = jnp.array([0.1, 0.0])
    p = {"target": jnp.pi, "mass": 1.0, "length": 1.0}

    def cost(target, options):
        return solve(problem, x0, jnp.zeros((N, 1)), {**p, "target": target}, 3.0, options=options)

    short = ILQROptions(max_iter=3)
    assert int(cost(jnp.pi, short).status) == Status.MAX_ITER
    with pytest.warns(RuntimeWarning, match="did not converge"):
        assert np.isnan(jax.grad(lambda t: cost(t, short).cost)(jnp.pi))
    with pytest.warns(RuntimeWarning, match="not differentiated"):
        assert np.isnan(jax.grad(lambda t: jnp.sum(cost(t, DEFAULT).gains))(jnp.pi))
    assert np.isfinite(jax.grad(lambda t: cost(t, DEFAULT).cost)(jnp.pi))
    # The same reasons, outside jax.grad.
    assert gradient_check(problem, cost(jnp.pi, short), x0, p, 3.0)[0] is GradientCheck.NOT_CONVERGED
    assert gradient_check(problem, cost(jnp.pi, DEFAULT), x0, p, 3.0, options=DEFAULT)[0] is GradientCheck.OK


def test_the_adjoint_verifies_stationarity_itself():
    """A solution that claims to be converged but is not stationary (its controls moved
    after the solve) gets no gradient: the adjoint recomputes the projected gradient."""
    problem = _pendulum(N=80)
    x0, p = jnp.array([0.1, 0.0]), {"target": jnp.pi, "mass": 1.0, "length": 1.0}
    sol = solve(problem, x0, jnp.zeros((80, 1)), p, 3.0, options=DEFAULT)
    assert int(sol.status) == Status.CONVERGED and float(sol.stationarity) <= DEFAULT.tol
    u = jnp.clip(sol.u + 1e-3, -4.0, 4.0)
    x, x_pre, J = rollout(problem, x0, u, p, jnp.array([3.0]))
    moved = sol._replace(u=u, x=x, x_pre=x_pre, cost=J)
    code, reason = gradient_check(problem, moved, x0, p, 3.0, options=DEFAULT)
    assert code is GradientCheck.NOT_STATIONARY and "stationary" in reason
    zero = jax.tree_util.tree_map(jnp.zeros_like, moved)
    g = solution_vjp(problem, moved, x0, p, jnp.array([3.0]), zero._replace(cost=jnp.ones(())), options=DEFAULT)
    assert all(np.all(np.isnan(np.asarray(leaf))) for leaf in jax.tree_util.tree_leaves(g))


def test_traced_invalid_input_is_reported_and_concrete_one_raises_inside_jit():
    problem = _pendulum(N=40)
    p = {"target": jnp.pi, "mass": 1.0, "length": 1.0}
    u0 = jnp.zeros((40, 1))
    sol = jax.jit(lambda T: solve(problem, jnp.zeros(2), u0, p, T))(-1.0)
    assert int(sol.status) == Status.INVALID_INPUT
    assert int(sol.iterations) == 0
    with pytest.raises(ValueError, match="durations must be positive"):
        jax.jit(lambda x0: solve(problem, x0, u0, p, -1.0))(jnp.zeros(2))
    with pytest.raises(ValueError, match="x0 must have shape"):
        jax.jit(lambda T: solve(problem, jnp.zeros(3), u0, p, T))(1.0)
