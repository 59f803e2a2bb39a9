"""Joining per-phase solutions into one multi-phase plan, and the plan's time grid."""

import jax.numpy as jnp
import numpy as np
import pytest

from vsa_jax import HybridProblem, ILQROptions, Phase, Status, rollout, solve
from vsa_jax.joining import join_solutions, time_grid


def f(x, u, p):
    return jnp.array([x[1], u[0] - 0.3 * x[1]])


def r(x, u, p):
    return 1e-2 * u @ u


def bounce(x, p):
    return jnp.array([x[0], -0.8 * x[1]])


def via(x, p):
    return 10.0 * (x[0] - p["a"]) ** 2


def end(x, p):
    return 10.0 * (x[0] - p["b"]) ** 2 + x[1] ** 2


def test_joined_phase_solutions_replay_on_the_joint_problem():
    n1, n2 = 30, 20
    first = HybridProblem((Phase(f, n1, r, -2.0, 2.0),), via, 2, 1)
    second = HybridProblem((Phase(f, n2, r, -2.0, 2.0),), end, 2, 1)
    joint = HybridProblem((Phase(f, n1, r, -2.0, 2.0, via_cost=via, transition=bounce),
                           Phase(f, n2, r, -2.0, 2.0)), end, 2, 1)
    params = {"a": jnp.asarray(1.0), "b": jnp.asarray(0.2)}
    opts = ILQROptions(max_iter=100)
    s1 = solve(first, jnp.zeros(2), jnp.zeros((n1, 1)), params, 1.0, options=opts)
    s2 = solve(second, bounce(s1.x[-1], params), jnp.zeros((n2, 1)), params, 0.5, options=opts)
    joined = join_solutions([s1, s2])
    assert joined.u.shape == (n1 + n2, 1) and joined.gains.shape == (n1 + n2, 1, 2)
    assert joined.x.shape == (n1 + n2 + 1, 2) and joined.x_pre.shape == (1, 2)
    np.testing.assert_allclose(joined.durations, [1.0, 0.5])
    assert int(joined.status) == Status.CONVERGED
    assert int(joined.iterations) == int(s1.iterations) + int(s2.iterations)
    x, x_pre, cost = rollout(joint, jnp.zeros(2), joined.u, params, joined.durations)
    np.testing.assert_allclose(x, joined.x, atol=1e-12)
    np.testing.assert_allclose(x_pre, joined.x_pre, atol=1e-12)
    assert float(cost) == pytest.approx(float(joined.cost), rel=1e-12)


def test_join_reports_the_first_part_that_did_not_converge():
    problem = HybridProblem((Phase(f, 10, r, -2.0, 2.0),), end, 2, 1)
    params = {"b": jnp.asarray(1.0)}
    ok = solve(problem, jnp.zeros(2), jnp.zeros((10, 1)), params, 1.0, options=ILQROptions(max_iter=50))
    stopped = solve(problem, jnp.zeros(2), jnp.zeros((10, 1)), params, 1.0, options=ILQROptions(max_iter=1))
    assert int(stopped.status) == Status.MAX_ITER
    assert int(join_solutions([ok, stopped, ok]).status) == Status.MAX_ITER
    with pytest.raises(TypeError, match="non-empty sequence of Solution"):
        join_solutions([])


def test_time_grid():
    np.testing.assert_allclose(time_grid([2, 3], [1.0, 3.0]), [0.0, 0.5, 1.0, 2.0, 3.0, 4.0])
    np.testing.assert_allclose(time_grid([4], 2.0), [0.0, 0.5, 1.0, 1.5, 2.0])
    with pytest.raises(ValueError, match="2 phases in steps but 1 durations"):
        time_grid([2, 3], [1.0])
