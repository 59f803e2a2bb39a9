"""Derivatives of an optimal cost through the policy that attains it (the envelope theorem).

At a fixed point of iLQR the controls satisfy the stationarity conditions, so the
derivative of the optimal cost J*(theta) with respect to any parameter theta of the
problem (a time scale, a spring pre-tension, a damping command) equals the partial
derivative of the cost of running the *fixed* feedback policy
u_k = clip(u_bar_k + L_k (x_k - x_bar_k)) with theta changed: no re-solve is needed.
The policy cost's second derivative is not J*'' but bounds it from above (the policy cost
is at least the optimum, with equality at the expansion point), which makes a Newton step
on it conservative. Temporal optimisation (thesis (4.27)-(4.30)) is the case theta = the
phase time scales; the swing's constant pre-tension and the reaching task's damping
command use the same function.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax

from .ilqr import Solution, closed_loop_rollout
from .problem import HybridProblem


def policy_cost(problem: HybridProblem, solution: Solution, x0, params, durations):
    """Cost of running the time-indexed feedback policy of ``solution`` (controls, states
    and gains held fixed) from ``x0`` with ``params`` and ``durations``."""
    _, _, _, cost = closed_loop_rollout(problem, x0, solution.u, solution.x, solution.gains, params, durations)
    return cost


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _derivatives(problem, vary, hessian, solution, x0, params, durations, theta):
    def J(t):
        p, d = vary(t, params, durations)
        return policy_cost(problem, solution, x0, p, d)

    value, grad = jax.value_and_grad(J)(theta)
    return value, grad, (jax.hessian(J)(theta) if hessian else None)


def envelope_derivatives(problem: HybridProblem, solution: Solution, x0, params, durations, *,
                         vary: Callable, theta, hessian: bool = True):
    """(J, dJ/dtheta, d2J/dtheta2) of the policy cost of ``solution`` at ``theta``.

    ``vary(theta, params, durations) -> (params, durations)`` says where theta enters; it
    must be a function defined once (a module-level function, not a new lambda per call),
    because it is part of the compiled program's identity. theta may be a scalar or an
    array; the Hessian (None with ``hessian=False``, the expensive part) has theta's shape
    twice. Derivatives come from autodiff through the whole closed-loop rollout.
    """
    return _derivatives(problem, vary, bool(hessian), solution, x0, params, durations, theta)
