"""The hybrid iLQR against independent solutions and its contracts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import lsq_linear

import vsa_jax
from vsa_jax import (
    BoundsMode,
    HybridProblem,
    ILQROptions,
    Phase,
    Status,
    compile_count,
    integrators,
    linearize,
    rollout,
    solve,
)

# --------------------------------------------------------------------------------------
# A linear-quadratic hybrid problem and its dense least-squares solution
# --------------------------------------------------------------------------------------

N_X, N_U = 3, 2


def _lq_data(num_phases, seed=0):
    rng = np.random.default_rng(seed)
    ph = []
    for _ in range(num_phases):
        ph.append(dict(
            Ac=rng.normal(size=(N_X, N_X)) * 0.8,
            Bc=rng.normal(size=(N_X, N_U)),
            cc=rng.normal(size=N_X) * 0.3,
            Qh=np.diag(rng.uniform(0.5, 2.0, N_X)),
            xr=rng.normal(size=N_X),
            Rh=np.diag(rng.uniform(0.1, 0.5, N_U)),
            Gm=np.eye(N_X) + 0.3 * rng.normal(size=(N_X, N_X)),
            gm=rng.normal(size=N_X) * 0.5,
            Wh=np.diag(rng.uniform(1.0, 3.0, N_X)),
            a=rng.normal(size=N_X),
        ))
    return ph, dict(Ph=np.diag([10.0, 5.0, 3.0]), xT=rng.normal(size=N_X), x0=rng.normal(size=N_X))


def _lq_problem(ph, term, steps):
    phases = []
    K1 = len(ph)
    for j, d in enumerate(ph):
        def f(x, u, p, d=d):
            return jnp.asarray(d["Ac"]) @ x + jnp.asarray(d["Bc"]) @ u + d["cc"]

        def r(x, u, p, d=d):
            ex = jnp.asarray(d["Qh"]) @ (x - d["xr"])
            eu = jnp.asarray(d["Rh"]) @ u
            return ex @ ex + eu @ eu

        last = j == K1 - 1
        via = None if last else (lambda x, p, d=d: jnp.sum((jnp.asarray(d["Wh"]) @ (x - d["a"])) ** 2))
        tr = None if last else (lambda x, p, d=d: jnp.asarray(d["Gm"]) @ x + d["gm"])
        phases.append(Phase(f, steps[j], r, -np.inf, np.inf, via, tr))
    phi = lambda x, p: jnp.sum((jnp.asarray(term["Ph"]) @ (x - term["xT"])) ** 2)  # noqa: E731
    return HybridProblem(tuple(phases), phi, N_X, N_U)


def _lq_residual(ph, term, steps, durations, u_flat):
    """Plain-NumPy simulation of the same problem; J = |residual|^2 (affine in u)."""
    u = u_flat.reshape(-1, N_U)
    res = []
    x = term["x0"].copy()
    k = 0
    for j, d in enumerate(ph):
        dt = durations[j] / steps[j]
        for _ in range(steps[j]):
            res.append(np.sqrt(dt) * d["Qh"] @ (x - d["xr"]))
            res.append(np.sqrt(dt) * d["Rh"] @ u[k])
            x = x + dt * (d["Ac"] @ x + d["Bc"] @ u[k] + d["cc"])
            k += 1
        if j < len(ph) - 1:
            res.append(d["Wh"] @ (x - d["a"]))
            x = d["Gm"] @ x + d["gm"]
    res.append(term["Ph"] @ (x - term["xT"]))
    return np.concatenate(res)


def _dense_lq(ph, term, steps, durations, lo=None, hi=None):
    nvar = sum(steps) * N_U
    r0 = _lq_residual(ph, term, steps, durations, np.zeros(nvar))
    M = np.stack([_lq_residual(ph, term, steps, durations, e) - r0 for e in np.eye(nvar)], axis=1)
    if lo is None:
        u = np.linalg.lstsq(M, -r0, rcond=None)[0]
    else:
        u = lsq_linear(M, -r0, bounds=(lo, hi), method="bvls", tol=1e-14).x
    return u.reshape(-1, N_U), float(np.sum((M @ u + r0) ** 2))


def _lq_case(num_phases, steps):
    """(term, durations, problem, u_ref, J_ref): a random unconstrained LQ problem of
    ``num_phases`` phases and its dense least-squares solution."""
    ph, term = _lq_data(num_phases)
    durations = np.array([0.8, 0.5, 0.6][:num_phases])
    u_ref, J_ref = _dense_lq(ph, term, steps, durations)
    return term, durations, _lq_problem(ph, term, steps), u_ref, J_ref


@pytest.mark.parametrize("num_phases, steps", [(1, (40,)), (3, (15, 10, 20))])
def test_unconstrained_lq_matches_dense_solution_in_one_iteration(num_phases, steps):
    term, durations, problem, u_ref, J_ref = _lq_case(num_phases, steps)
    opts = ILQROptions(mu_init=0.0, mu_min=0.0, max_iter=5)
    sol = solve(problem, term["x0"], np.zeros((sum(steps), N_U)), {}, durations, options=opts)
    assert int(sol.status) == Status.CONVERGED
    # A single Newton step of iLQR is exact on an LQ problem.
    assert abs(float(sol.history.cost[0]) - J_ref) <= 1e-8 * J_ref
    assert bool(sol.history.accepted[0]) and float(sol.history.alpha[0]) == 1.0
    np.testing.assert_allclose(np.asarray(sol.u), u_ref, rtol=1e-6, atol=1e-8)
    # The expected reduction of the step equals the actual one for a quadratic cost.
    np.testing.assert_allclose(sol.history.expected[0], sol.history.actual[0], rtol=1e-8)


@pytest.mark.parametrize("mode", [BoundsMode.BOX_QP, BoundsMode.CLAMP])
def test_box_constrained_lq(mode):
    ph, term = _lq_data(3, seed=1)
    steps = (12, 10, 14)
    durations = np.array([0.8, 0.5, 0.6])
    bound = 0.6
    phases = tuple(Phase(p.dynamics, p.num_steps, p.running_cost, -bound, bound, p.via_cost, p.transition)
                   for p in _lq_problem(ph, term, steps).phases)
    base = _lq_problem(ph, term, steps)
    problem = HybridProblem(phases, base.terminal_cost, N_X, N_U)
    nvar = sum(steps) * N_U
    u_ref, J_ref = _dense_lq(ph, term, steps, durations, -bound * np.ones(nvar), bound * np.ones(nvar))
    u_free, J_free = _dense_lq(ph, term, steps, durations)
    assert np.max(np.abs(u_free)) > 1.5 * bound, "test problem must have active bounds"
    sol = solve(problem, term["x0"], np.zeros((sum(steps), N_U)), {}, durations,
                options=ILQROptions(bounds=mode, max_iter=200, tol=1e-8))
    u = np.asarray(sol.u)
    assert np.all(u <= bound + 1e-12) and np.all(u >= -bound - 1e-12)
    assert np.isfinite(float(sol.cost))
    if mode is BoundsMode.BOX_QP:
        assert int(sol.status) == Status.CONVERGED
        assert abs(float(sol.cost) - J_ref) <= 1e-7 * J_ref
        np.testing.assert_allclose(u, u_ref, atol=1e-4)
    else:
        # The thesis' clamping is feasible but only approximately optimal.
        assert float(sol.cost) <= 1.05 * J_ref
        assert float(sol.cost) >= J_ref * (1 - 1e-9)


def test_cost_history_of_constrained_lq_is_monotone():
    ph, term = _lq_data(1, seed=3)
    problem = _lq_problem(ph, term, (30,))
    sol = solve(problem, term["x0"], np.zeros((30, N_U)), {}, 1.0, options=ILQROptions(max_iter=50))
    c = np.asarray(sol.history.cost)[: int(sol.iterations)]
    assert np.all(np.diff(c) <= 1e-12 * np.abs(c[:-1]))


# --------------------------------------------------------------------------------------
# Nonlinear models: derivatives and a swing-up
# --------------------------------------------------------------------------------------


def cartpole(x, u, p):
    """Cart-pole (cart mass mc, pole mass mp, length l); x = [s, th, s', th']."""
    mc, mp, l, g = p["mc"], p["mp"], p["l"], 9.81
    s, th, sd, thd = x
    sin, cos = jnp.sin(th), jnp.cos(th)
    den = mc + mp * sin**2
    sdd = (u[0] + mp * sin * (l * thd**2 + g * cos)) / den
    thdd = (-u[0] * cos - mp * l * thd**2 * cos * sin - (mc + mp) * g * sin) / (l * den)
    return jnp.array([sd, thd, sdd, thdd])


def impact(x, p):
    """A nonlinear reset map (velocity-dependent restitution)."""
    return jnp.array([x[0], jnp.sin(x[1]) + x[1], -0.5 * x[2] * jnp.cos(x[1]), x[3] ** 2 * 0.1 - x[3]])


@pytest.mark.parametrize("integrator", [integrators.euler, integrators.rk4,
                                        integrators.SemiImplicitEuler((0, 1), (2, 3))])
def test_autodiff_jacobians_match_finite_differences(integrator):
    params = {"mc": 1.0, "mp": 0.3, "l": 0.5}
    run = lambda x, u, p: jnp.sum(u**2) + jnp.sum(x**2)  # noqa: E731
    phases = (Phase(cartpole, 5, run, transition=impact, via_cost=lambda x, p: jnp.sum(x**2)),
              Phase(cartpole, 5, run))
    problem = HybridProblem(phases, lambda x, p: jnp.sum(x**2), 4, 1, integrator=integrator)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(11, 4)))
    x_pre = jnp.asarray(rng.normal(size=(1, 4)))
    u = jnp.asarray(rng.normal(size=(10, 1)))
    durations = jnp.array([0.1, 0.1])
    d = jax.jit(linearize, static_argnums=0)(problem, x, x_pre, u, params, durations)
    eps = 1e-6
    dt = 0.02
    for k in (0, 3, 7):
        step = lambda xx, uu: integrator(cartpole, xx, uu, dt, params)  # noqa: E731
        A_fd = np.stack([(step(x[k] + eps * e, u[k]) - step(x[k] - eps * e, u[k])) / (2 * eps)
                         for e in np.eye(4)], axis=1)
        B_fd = np.stack([(step(x[k], u[k] + eps * e) - step(x[k], u[k] - eps * e)) / (2 * eps)
                         for e in np.eye(1)], axis=1)
        np.testing.assert_allclose(d.A[k], A_fd, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(d.B[k], B_fd, rtol=1e-6, atol=1e-8)
    G_fd = np.stack([(impact(x_pre[0] + eps * e, params) - impact(x_pre[0] - eps * e, params)) / (2 * eps)
                     for e in np.eye(4)], axis=1)
    np.testing.assert_allclose(d.Gamma[0], G_fd, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(d.psi_x[0], 2 * x_pre[0], rtol=1e-12)


def pendulum(x, u, p):
    return jnp.array([x[1], -p["g_over_l"] * jnp.sin(x[0]) - 0.1 * x[1] + u[0]])


def _swingup_problem(umax=5.0, N=150):
    running = lambda x, u, p: 1e-2 * u @ u  # noqa: E731
    terminal = lambda x, p: 100.0 * ((x[0] - p["target"]) ** 2 + 0.1 * x[1] ** 2)  # noqa: E731
    return HybridProblem((Phase(pendulum, N, running, -umax, umax),), terminal, 2, 1)


@pytest.mark.parametrize("parallel", [True, False])
def test_pendulum_swing_up_converges_monotonically(parallel):
    problem = _swingup_problem()
    params = {"g_over_l": 9.81, "target": jnp.pi}
    sol = solve(problem, jnp.zeros(2), np.zeros((150, 1)), params, 3.0,
                options=ILQROptions(max_iter=300, parallel_line_search=parallel))
    assert int(sol.status) == Status.CONVERGED, vsa_jax.status_name(sol.status)
    c = np.asarray(sol.history.cost)[: int(sol.iterations)]
    assert np.all(np.diff(c) <= 0.0)
    assert abs(float(sol.x[-1, 0]) - np.pi) < 0.05
    assert np.all(np.abs(np.asarray(sol.u)) <= 5.0 + 1e-12)
    # The returned trajectory is the rollout of the returned controls.
    x, _, cost = rollout(problem, jnp.zeros(2), sol.u, params, jnp.array([3.0]))
    np.testing.assert_allclose(x, sol.x, atol=1e-12)
    np.testing.assert_allclose(cost, sol.cost, rtol=1e-12)


def test_feedback_policy_reproduces_the_optimum_and_rejects_disturbance():
    problem = _swingup_problem()
    params = {"g_over_l": 9.81, "target": jnp.pi}
    sol = solve(problem, jnp.zeros(2), np.zeros((150, 1)), params, 3.0, options=ILQROptions(max_iter=300))
    u0 = vsa_jax.policy(problem, sol, sol.x[0], 0)
    np.testing.assert_allclose(u0, sol.u[0], atol=1e-12)
    x0_pert = jnp.array([0.05, 0.0])
    _, _, _, cost_fb = vsa_jax.closed_loop_rollout(problem, x0_pert, sol.u, sol.x, sol.gains, params,
                                                   jnp.array([3.0]))
    _, _, cost_ol = rollout(problem, x0_pert, sol.u, params, jnp.array([3.0]))
    assert float(cost_fb) < float(cost_ol)


def test_warm_start_from_a_solution_converges_immediately():
    problem = _swingup_problem()
    params = {"g_over_l": 9.81, "target": jnp.pi}
    sol = solve(problem, jnp.zeros(2), np.zeros((150, 1)), params, 3.0, options=ILQROptions(max_iter=300))
    again = solve(problem, jnp.zeros(2), None, params, 3.0, options=ILQROptions(max_iter=300, mu_init=1e-6),
                  warm_start=sol)
    assert int(again.iterations) <= 3
    assert float(again.cost) <= float(sol.cost) * (1 + 1e-9)


def test_model_with_nan_region_gives_finite_result_and_honest_status():
    def f(x, u, p):
        # sqrt of a negative number: NaN once x[0] > 1.
        return jnp.array([x[1], u[0] - jnp.sqrt(1.0 - x[0])])

    problem = HybridProblem((Phase(f, 50, lambda x, u, p: 1e-3 * u @ u),),
                            lambda x, p: 100.0 * (x[0] - 2.0) ** 2, 2, 1)
    sol = solve(problem, jnp.zeros(2), np.zeros((50, 1)), {}, 1.0, options=ILQROptions(max_iter=60))
    assert np.isfinite(float(sol.cost))
    assert np.all(np.isfinite(np.asarray(sol.x))) and np.all(np.isfinite(np.asarray(sol.u)))
    assert int(sol.status) in (Status.CONVERGED, Status.MAX_ITER, Status.REGULARISATION_LIMIT)
    accepted = np.asarray(sol.history.cost)[np.asarray(sol.history.accepted)]
    assert np.all(np.isfinite(accepted))


def test_non_finite_initial_rollout_is_reported():
    f = lambda x, u, p: jnp.array([x[1], jnp.log(u[0])])  # noqa: E731
    problem = HybridProblem((Phase(f, 10, lambda x, u, p: u @ u),), lambda x, p: x @ x, 2, 1)
    sol = solve(problem, jnp.zeros(2), -np.ones((10, 1)), {}, 1.0)
    assert int(sol.status) == Status.NON_FINITE
    assert int(sol.iterations) == 0


# --------------------------------------------------------------------------------------
# Bad input and recompilation
# --------------------------------------------------------------------------------------


def test_bad_inputs_name_the_argument():
    problem = _swingup_problem(N=20)
    params = {"g_over_l": 9.81, "target": jnp.pi}
    good = dict(x0=jnp.zeros(2), u_init=np.zeros((20, 1)), params=params, durations=1.0)

    def call(**kw):
        a = dict(good, **kw)
        return solve(problem, a["x0"], a["u_init"], a["params"], a["durations"])

    with pytest.raises(ValueError, match="x0 must have shape"):
        call(x0=jnp.zeros(3))
    with pytest.raises(ValueError, match="u_init must have shape"):
        call(u_init=np.zeros((19, 1)))
    with pytest.raises(ValueError, match="x0 contains non-finite"):
        call(x0=jnp.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="u_init contains non-finite"):
        call(u_init=np.full((20, 1), np.inf))
    with pytest.raises(ValueError, match="durations must be positive"):
        call(durations=-1.0)
    with pytest.raises(ValueError, match="durations must have shape"):
        call(durations=[1.0, 2.0])
    with pytest.raises(ValueError, match=r"params\['target'\] contains non-finite"):
        call(params={"g_over_l": 9.81, "target": np.nan})
    with pytest.raises(ValueError, match=r"u_min > u_max"):
        HybridProblem((Phase(pendulum, 10, lambda x, u, p: 0.0, 1.0, -1.0),), lambda x, p: 0.0, 2, 1)
    with pytest.raises(ValueError, match="num_steps must be a positive int"):
        Phase(pendulum, 0, lambda x, u, p: 0.0)
    with pytest.raises(ValueError, match="last phase cannot have a transition"):
        HybridProblem((Phase(pendulum, 3, lambda x, u, p: 0.0, transition=lambda x, p: x),),
                      lambda x, p: 0.0, 2, 1)


def test_new_targets_parameters_durations_do_not_recompile():
    problem = _swingup_problem(N=30)
    opts = ILQROptions(max_iter=5)
    solve(problem, jnp.zeros(2), np.zeros((30, 1)), {"g_over_l": 9.81, "target": 3.0}, 2.0, options=opts)
    before = compile_count()
    solve(problem, jnp.array([0.1, 0.0]), np.ones((30, 1)), {"g_over_l": 5.0, "target": 2.0}, 2.5, options=opts)
    solve(problem, jnp.zeros(2), np.zeros((30, 1)), {"g_over_l": 9.0, "target": -1.0}, 1.5, options=opts)
    assert compile_count() == before
