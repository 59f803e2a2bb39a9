"""Tests for vsa_jax.orbit: saltation matrices against finite differences of an event
flow with a closed form (a bouncing ball), and the periodic Riccati fixed point against
an independent discrete algebraic Riccati iteration."""

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import pytest

from vsa_jax import orbit
from vsa_jax.ilqr import Status
from vsa_jax.problem import HybridProblem, Phase

G, E = 9.81, 0.8  # gravity, restitution of the ball


def _ball_flow(x, t):
    """Free fall of the state (h, v) for time t (exact)."""
    return np.array([x[0] + x[1] * t - 0.5 * G * t**2, x[1] - G * t])


def _bounce(x):
    return np.array([x[0], -E * x[1]])


def _event_time(x):
    """Time until h = 0 moving down from x (can be negative: already below)."""
    h, v = x
    return (v + np.sqrt(v**2 + 2 * G * h)) / G


@pytest.mark.parametrize("clock_reset", [True, False])
def test_saltation_matrix_matches_the_event_flow(clock_reset):
    x_minus = np.array([0.0, -3.0])  # at the ground, falling
    x_plus = _bounce(x_minus)
    f_minus, f_plus = np.array([x_minus[1], -G]), np.array([x_plus[1], -G])
    D = np.diag([1.0, -E])
    xi = np.asarray(orbit.saltation_matrix(jnp.asarray(D), jnp.asarray(f_minus), jnp.asarray(f_plus),
                                           jnp.array([1.0, 0.0]), clock_reset=clock_reset))
    eps, h = 1e-6, 0.05
    fd = np.zeros((2, 2))
    for i in range(2):
        cols = []
        for sgn in (1.0, -1.0):
            xp = x_minus + sgn * eps * np.eye(2)[i]  # deviation at the nominal event time
            s = _event_time(xp)  # the perturbed event happens s later (s < 0: earlier)
            # its state at its own event (s < 0: free fall backwards, where it still flew)
            xe = _bounce(_ball_flow(xp, s))
            if clock_reset:  # compare at the events themselves
                cols.append(xe)
            else:  # compare at the same time h after the nominal event
                cols.append(_ball_flow(xe, h - s))
        d = (cols[0] - cols[1]) / (2 * eps)
        if not clock_reset:  # undo the common free-fall flow of length h: d(x_h) = Phi d(x+)
            d = np.linalg.solve(np.array([[1.0, h], [0.0, 1.0]]), d)
        fd[:, i] = d
    np.testing.assert_allclose(xi, fd, rtol=1e-6, atol=1e-6)
    if clock_reset:  # a shift along the flow only moves the event
        np.testing.assert_allclose(xi @ f_minus, 0.0, atol=1e-12)
    else:
        assert not np.allclose(xi @ f_minus, 0.0)


class _Plan(NamedTuple):
    u: jnp.ndarray
    x: jnp.ndarray
    x_pre: jnp.ndarray
    durations: jnp.ndarray


def test_periodic_gains_of_a_linear_cycle_are_the_infinite_horizon_lqr():
    # x' = Ac x + Bc u with Euler steps, cost (x'Qx + u'Ru) dt, no terminal cost: the cycle
    # repeated for ever is the infinite-horizon discrete LQR.
    Ac = np.array([[0.0, 1.0], [2.0, -0.3]])  # unstable
    Bc = np.array([[0.0], [1.0]])
    Q, R = np.diag([3.0, 0.5]), np.array([[0.2]])
    N, T = 20, 0.4
    dt = T / N

    phase = Phase(lambda x, u, p: jnp.asarray(Ac) @ x + jnp.asarray(Bc) @ u, N,
                  lambda x, u, p: x @ jnp.asarray(Q) @ x + u @ jnp.asarray(R) @ u)
    problem = HybridProblem((phase,), lambda x, p: jnp.zeros(()), 2, 1)
    plan = _Plan(jnp.zeros((N, 1)), jnp.zeros((N + 1, 2)), jnp.zeros((0, 2)), jnp.array([T]))
    res = orbit.periodic_gains(problem, plan, {}, (None,), None, tol=1e-12, max_cycles=500)
    assert bool(res.converged) and int(res.status) == Status.CONVERGED and float(res.residual) <= 1e-12

    # independent: value iteration of the DARE (the 1/2 x'Sx convention: S = 2 P_cost)
    A, B = np.eye(2) + dt * Ac, dt * Bc
    Qd, Rd = 2 * Q * dt, 2 * R * dt
    P = np.zeros((2, 2))
    for _ in range(20000):
        K = np.linalg.solve(Rd + B.T @ P @ B, B.T @ P @ A)
        P = Qd + A.T @ P @ (A - B @ K)
    np.testing.assert_allclose(np.asarray(res.S0), P, rtol=1e-7)
    # stationary gains at every step of the cycle, u = -K x
    np.testing.assert_allclose(np.asarray(res.gains), np.broadcast_to(-K, (N, 1, 2)), rtol=1e-6)
    assert np.max(np.abs(np.linalg.eigvals(A - B @ K))) < 1.0


def _scalar_cycle(a, b, N=20, T=1.0):
    """x' = a x + b u (Euler steps), cost (x^2 + u^2) dt, no terminal cost: one phase."""
    phase = Phase(lambda x, u, p: a * x + b * u, N, lambda x, u, p: x @ x + u @ u)
    problem = HybridProblem((phase,), lambda x, p: jnp.zeros(()), 1, 1)
    return problem, _Plan(jnp.zeros((N, 1)), jnp.zeros((N + 1, 1)), jnp.zeros((0, 1)), jnp.array([T]))


def test_periodic_gains_status_says_why_the_iteration_stopped():
    problem, plan = _scalar_cycle(-1.0, 1.0)
    done = orbit.periodic_gains(problem, plan, {}, (None,), tol=1e-12, max_cycles=500)
    assert int(done.status) == Status.CONVERGED and bool(done.converged)
    assert 1 < int(done.cycles) < 500

    # the same fixed point, with too few backward passes to reach it
    short = orbit.periodic_gains(problem, plan, {}, (None,), tol=1e-12, max_cycles=2)
    assert int(short.status) == Status.MAX_ITER and not bool(short.converged)
    assert int(short.cycles) == 2 and float(short.residual) > 1e-12

    # an unstable state the control cannot reach (b = 0): S0 grows by (1 + a dt)^(2N) per
    # cycle and overflows, an orbit the linearisation cannot stabilise
    problem, plan = _scalar_cycle(50.0, 0.0)
    diverged = orbit.periodic_gains(problem, plan, {}, (None,), tol=1e-12, max_cycles=200)
    assert int(diverged.status) == Status.NON_FINITE and not bool(diverged.converged)
    assert int(diverged.cycles) < 200
    assert diverged.status.dtype == jnp.int32


def test_periodic_gains_reject_bad_input_naming_the_argument():
    phase = Phase(lambda x, u, p: u, 3, lambda x, u, p: u @ u)
    problem = HybridProblem((phase,), lambda x, p: x @ x, 1, 1)
    plan = _Plan(jnp.zeros((3, 1)), jnp.zeros((4, 1)), jnp.zeros((0, 1)), jnp.array([1.0]))
    with pytest.raises(ValueError, match="guards"):
        orbit.periodic_gains(problem, plan, {}, (None, None))
    with pytest.raises(ValueError, match="solution.x must have shape"):
        orbit.periodic_gains(problem, plan._replace(x=jnp.zeros((3, 1))), {}, (None,))
    with pytest.raises(ValueError, match="solution.x contains non-finite"):
        orbit.periodic_gains(problem, plan._replace(x=jnp.full((4, 1), jnp.nan)), {}, (None,))
    with pytest.raises(ValueError, match="solution.u must have shape"):
        orbit.periodic_gains(problem, plan._replace(u=jnp.zeros((2, 1))), {}, (None,))
    with pytest.raises(ValueError, match="durations must be positive"):
        orbit.periodic_gains(problem, plan._replace(durations=jnp.array([-1.0])), {}, (None,))
