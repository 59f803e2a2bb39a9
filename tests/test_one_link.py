"""Tests for vsa_jax.models.one_link and the reaching task vsa_jax.tasks.one_link (thesis ch. 3),
its settling-time definition included."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from finite_differences import central_jacobian
from scipy.optimize import brentq

from vsa_jax import ILQROptions, rollout, solve
from vsa_jax import actuators as act
from vsa_jax.integrators import rk4
from vsa_jax.models import one_link as ol
from vsa_jax.tasks import one_link as tasks

P = ol.OneLinkParams()


def _random_inputs(rng, n_state):
    x = rng.uniform(-1.0, 1.0, n_state)
    u = rng.uniform(ol.U_MIN, ol.U_MAX)
    return jnp.asarray(x), jnp.asarray(u)


def test_defaults_and_bounds():
    assert P.maccepa == act.MaccepaParams(kappa_s=566.0, B=0.03, C=0.13, r_d=0.01)
    assert (P.M, P.damping.b_min, P.damping.b_max) == (0.00545, 0.0, 0.06)
    np.testing.assert_allclose(ol.U_MIN, [-np.pi / 2, 0, 0])
    np.testing.assert_allclose(ol.U_MAX, [np.pi / 2, np.pi / 2, 1])


def test_dynamics_equation():
    x, u = jnp.array([0.2, -1.5]), jnp.array([0.5, 0.3, 0.7])
    tau = act.maccepa_torque(0.2, 0.5, 0.3, P.maccepa) - 0.7 * 0.06 * -1.5
    np.testing.assert_allclose(ol.dynamics(x, u, P), [-1.5, tau / P.M], rtol=1e-13)


def test_servo_variant_matches_ideal_when_motors_at_command():
    rng = np.random.default_rng(3)
    x, u = _random_inputs(rng, 2)
    xs = jnp.concatenate([x, u[:2], jnp.zeros(2)])
    xd = ol.dynamics_servo(xs, u, P)
    np.testing.assert_allclose(xd[:2], ol.dynamics(x, u, P), rtol=1e-13)
    np.testing.assert_allclose(xd[2:], 0.0, atol=1e-13)
    # motors accelerate towards the command
    xd2 = ol.dynamics_servo(xs.at[2].add(-0.1), u, P)
    np.testing.assert_allclose(xd2[4], P.servo_a**2 * 0.1, rtol=1e-13)


def test_jacobians_match_finite_differences():
    rng = np.random.default_rng(4)
    for fun, n in ((ol.dynamics, 2), (ol.dynamics_servo, 6)):
        jac = jax.jit(jax.jacfwd(fun, argnums=(0, 1)))
        for _ in range(3):
            x, u = _random_inputs(rng, n)
            jx, ju = jac(x, u, P)
            np.testing.assert_allclose(jx, central_jacobian(fun, 0, x, u, P), rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(ju, central_jacobian(fun, 1, x, u, P), rtol=1e-6, atol=1e-6)


def test_damping_ratio_and_coupled_command():
    x = jnp.array([0.1, 0.0])
    u = jnp.array([np.pi / 6, np.pi / 8, 0.3])
    k = ol.joint_stiffness(x, u, P)
    np.testing.assert_allclose(k, act.maccepa_stiffness(0.1, np.pi / 6, np.pi / 8, P.maccepa))
    np.testing.assert_allclose(ol.damping_ratio(x, u, P), 0.3 * 0.06 / (2 * np.sqrt(k * P.M)), rtol=1e-13)
    u3 = ol.coupled_damping_command(x, u, P, xi=0.5)
    assert 0.0 < u3 < 1.0
    np.testing.assert_allclose(ol.damping_ratio(x, u.at[2].set(u3), P), 0.5, rtol=1e-12)
    # clipped at the damping range; zero damping where the joint has no stiffness
    np.testing.assert_allclose(ol.coupled_damping_command(x, u, P, xi=5.0), 1.0)
    x_far, u_far = jnp.array([-2.8, 0.0]), jnp.array([0.0, 0.0, 0.4])  # alpha = 2.8: k < 0
    assert ol.joint_stiffness(x_far, u_far, P) < 0.0
    np.testing.assert_allclose(ol.coupled_damping_command(x_far, u_far, P), 0.0)
    assert np.isinf(ol.damping_ratio(x_far, u_far, P))
    grad = jax.grad(ol.coupled_damping_command, argnums=1)(x_far, u_far, P)
    assert np.all(np.isfinite(grad))
    # the servo-state layout reads the motor angles from the state
    xs = jnp.array([0.1, 0.0, np.pi / 6, np.pi / 8, 0.0, 0.0])
    np.testing.assert_allclose(ol.joint_stiffness(xs, jnp.zeros(3), P), k)


def test_undamped_joint_conserves_energy_and_damping_dissipates():
    u = jnp.array([np.pi / 6, np.pi / 8, 0.0])
    x0 = jnp.zeros(2)

    def energy(x):
        return 0.5 * P.M * x[1] ** 2 + act.spring_energy(x[0], u[0], u[1], P.maccepa)

    @jax.jit
    def run(u):
        def step(x, _):
            x = rk4(ol.dynamics, x, u, 1e-3, P)
            return x, energy(x)

        return jax.lax.scan(step, x0, None, length=2000)[1]

    e = run(u)
    assert np.max(np.abs(e - energy(x0))) < 1e-8 * energy(x0)
    e_damped = run(u.at[2].set(1.0))
    assert np.all(np.diff(np.asarray(e_damped)) <= 1e-15)
    assert e_damped[-1] < 0.5 * energy(x0)


# --------------------------------------------------------------------------------------
# The reaching task (vsa_jax.tasks.one_link)
# --------------------------------------------------------------------------------------


def test_coupled_scheme_is_critically_damped_where_not_clipped():
    """Scheme (i): xi = 1 wherever 0 < u3 < 1, b = b_max where the command saturates."""
    N = 200
    task = tasks.reaching_task(N)
    prm = tasks.r1_params("fixed_xi")
    u = tasks.held_controls(N, tasks.U1_FIXED, tasks.U2_FIXED, 0.0)
    x, _, _ = rollout(task.problem, task.x0, u, prm, task.durations)
    ue, b, _, xi = (np.asarray(a) for a in tasks.actuator_profiles(x, u, prm))
    inside = (ue[:, 2] > 1e-9) & (ue[:, 2] < 1 - 1e-9)
    saturated = ue[:, 2] >= 1 - 1e-9
    assert inside.sum() > N // 2 and saturated.any()  # both regimes occur on this motion
    np.testing.assert_allclose(xi[inside], 1.0, rtol=1e-10)
    np.testing.assert_allclose(b[saturated], 0.06, rtol=1e-12)
    assert np.all(xi[saturated] < 1.0)


def test_held_commands_replace_the_decisions_and_problem_is_built_once():
    prm = tasks.r1_params("variable_b")
    ue = tasks.applied_controls(jnp.zeros(2), jnp.array([0.9, 0.1, 0.4]), prm)
    np.testing.assert_allclose(ue, [tasks.U1_FIXED, tasks.U2_FIXED, 0.4])
    ue = tasks.applied_controls(jnp.zeros(6), jnp.array([0.9, 0.1, 0.4]), tasks.r2_params(u3=0.25))
    np.testing.assert_allclose(ue, [0.9, 0.1, 0.25])
    assert tasks.reaching_problem(50, False) is tasks.reaching_problem(50, False)
    assert tasks.reaching_task(50, True).problem is tasks.reaching_problem(num_steps=50, servo=True)
    assert tasks.reaching_task(50, integrator="rk4").problem.integrator is rk4
    with pytest.raises(ValueError, match="scheme"):
        tasks.r1_params("fixed")


def test_fully_held_scheme_solves_to_the_rollout_of_its_commands():
    """With every command held nothing is left to optimise: the solver returns the rollout
    of the held commands with zero feedback gains (the open-loop policy)."""
    N = 200  # the quick experiment's problem and options: one compiled solver for both
    task = tasks.reaching_task(N)
    for scheme in ("fixed_xi", "fixed_b"):
        prm = tasks.r1_params(scheme, u3=0.4)
        u = tasks.held_controls(N, tasks.U1_FIXED, tasks.U2_FIXED, 0.4 * (scheme == "fixed_b"))
        sol = solve(task.problem, task.x0, u, prm, task.durations, options=ILQROptions(max_iter=40))
        x, _, cost = rollout(task.problem, task.x0, u, prm, task.durations)
        np.testing.assert_array_equal(sol.u, u)
        np.testing.assert_allclose(sol.x, x, rtol=1e-14, atol=1e-15)
        assert float(sol.cost) == pytest.approx(float(cost), rel=1e-14)
        np.testing.assert_array_equal(sol.gains, 0.0)
    # the two schemes' costs differ (the held u3 = 0.4 is not the coupled command)
    assert float(sol.cost) != pytest.approx(float(rollout(task.problem, task.x0, u, tasks.r1_params("fixed_xi"),
                                                          task.durations)[2]), rel=1e-3)


Q_STAR, E0 = 0.5, 0.5  # oscillators start at q = 0 at rest, target q* = 0.5


def _oscillator(t, omega, zeta):
    """Closed-form q(t), q'(t) of q'' + 2 zeta omega q' + omega^2 (q - q*) = 0 from rest at 0."""
    if zeta < 1.0:
        wd = omega * math.sqrt(1.0 - zeta**2)
        ex = np.exp(-zeta * omega * t)
        e = -E0 * ex * (np.cos(wd * t) + zeta * omega / wd * np.sin(wd * t))
        v = E0 * ex * (omega**2 / wd) * np.sin(wd * t)
    elif zeta == 1.0:
        ex = np.exp(-omega * t)
        e = -E0 * (1.0 + omega * t) * ex
        v = E0 * omega**2 * t * ex
    else:
        s = math.sqrt(zeta**2 - 1.0)
        r1, r2 = -omega * (zeta - s), -omega * (zeta + s)
        c1, c2 = -E0 * r2 / (r2 - r1), E0 * r1 / (r2 - r1)
        e = c1 * np.exp(r1 * t) + c2 * np.exp(r2 * t)
        v = c1 * r1 * np.exp(r1 * t) + c2 * r2 * np.exp(r2 * t)
    return Q_STAR + e, v


def _last_exit(f, t_end):
    """Last time f(t) = |signal| - tol crosses zero (root of the closed form by brentq)."""
    t = np.linspace(0.0, t_end, 200_001)
    vals = f(t)
    idx = np.flatnonzero(vals >= 0.0)
    if idx.size == 0:
        return 0.0
    i = idx[-1]
    assert i < t.size - 1, "not settled within the record"
    return brentq(f, t[i], t[i + 1], xtol=1e-12)


@pytest.mark.parametrize("omega, zeta", [(6.0, 0.3), (6.0, 1.0), (6.0, 2.5), (15.0, 0.1)])
def test_settling_time_matches_closed_form(omega, zeta):
    t_end = 12.0
    ref = max(
        _last_exit(lambda t: np.abs(_oscillator(t, omega, zeta)[0] - Q_STAR) - tasks.SETTLING_POS_TOL, t_end),
        _last_exit(lambda t: np.abs(_oscillator(t, omega, zeta)[1]) - tasks.SETTLING_VEL_TOL, t_end),
    )
    dt = 1e-3
    t = np.arange(0.0, t_end, dt)
    q, qd = _oscillator(t, omega, zeta)
    got = tasks.settling_time(t, q, qd, Q_STAR)
    assert abs(got - ref) < 0.2 * dt, (got, ref)
    # a coarse sampling still lands within one step
    t = np.arange(0.0, t_end, 0.02)
    q, qd = _oscillator(t, omega, zeta)
    assert abs(tasks.settling_time(t, q, qd, Q_STAR) - ref) < 0.02


def test_settling_time_edge_cases():
    t = np.linspace(0.0, 1.0, 11)
    assert tasks.settling_time(t, np.full(11, Q_STAR), np.zeros(11), Q_STAR) == 0.0
    q = np.full(11, Q_STAR)
    q[-1] += 0.05
    assert tasks.settling_time(t, q, np.zeros(11), Q_STAR) == math.inf
