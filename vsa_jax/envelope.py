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

With path, via or terminal constraints the optimal cost is that of the Lagrangian: the
policy cost is J + lambda*' c along the policy's rollout, with the solution's multipliers
held (at a KKT point the active constraints hold and the inactive multipliers are zero, so
it equals J*, and its derivative is dJ*/dtheta = dJ/dtheta + lambda*' dc/dtheta).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp

from .arraytypes import Array, ArrayLike, PyTree
from .ilqr import Solution, closed_loop_rollout, constraint_values
from .ilqr.constraints import pairing
from .problem import HybridProblem


def policy_cost(problem: HybridProblem, solution: Solution, x0: ArrayLike, params: PyTree,
                durations: ArrayLike) -> Array:
    """Cost of running the time-indexed feedback policy of ``solution`` (controls, states
    and gains held fixed) from ``x0`` with ``params`` and ``durations`` (for a constrained
    problem the Lagrangian, module docstring)."""
    x, x_pre, u, cost = closed_loop_rollout(problem, x0, solution.u, solution.x, solution.gains, params, durations)
    if problem.constrained and solution.multipliers is not None:
        cost = cost + pairing(solution.multipliers, constraint_values(problem, x, x_pre, u, params))
    return cost


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _derivatives(problem, vary, hessian, solution, x0, params, durations, theta):
    def J(t):
        p, d = vary(t, params, durations)
        return policy_cost(problem, solution, x0, p, d)

    value, grad = jax.value_and_grad(J)(theta)
    return value, grad, (jax.hessian(J)(theta) if hessian else None)


#: Relative step of the central differences of the gradient (``hessian="differences"``):
#: truncation ~ step^2 and rounding ~ 1e-16 / step, both below 1e-7 relative.
DIFFERENCE_STEP = 1e-4


def _difference_hessian(problem, vary, solution, x0, params, durations, theta):
    """Central differences of the autodiff gradient: the gradient program only, run 2p
    times, instead of a second program for the Hessian through the whole rollout."""
    theta = jnp.asarray(theta)
    flat = theta.reshape(-1)
    h = DIFFERENCE_STEP * jnp.maximum(jnp.abs(flat), 1.0)

    def grad(t):
        return jnp.reshape(_derivatives(problem, vary, False, solution, x0, params, durations,
                                        t.reshape(theta.shape))[1], -1)

    cols = []
    for i in range(flat.shape[0]):  # p columns; p is the number of parameters, not of steps
        e = jnp.zeros_like(flat).at[i].set(h[i])
        cols.append((grad(flat + e) - grad(flat - e)) / (2.0 * h[i]))
    H = jnp.stack(cols, axis=1)
    H = 0.5 * (H + H.T)
    return H.reshape(theta.shape + theta.shape)


def envelope_derivatives(problem: HybridProblem, solution: Solution, x0: ArrayLike, params: PyTree,
                         durations: ArrayLike, *, vary: Callable, theta: ArrayLike,
                         hessian: bool | str = True) -> tuple[Array, Array, Array | None]:
    """(J, dJ/dtheta, d2J/dtheta2) of the policy cost of ``solution`` at ``theta``.

    ``vary(theta, params, durations) -> (params, durations)`` says where theta enters; it
    must be a function defined once (a module-level function, not a new lambda per call),
    because it is part of the compiled program's identity. theta may be a scalar or an
    array; the Hessian has theta's shape twice. Derivatives come from autodiff through the
    whole closed-loop rollout. ``hessian``: True (autodiff, a second compiled program, the
    expensive part to compile), ``"differences"`` (central differences of the autodiff
    gradient: no second program, agreeing with autodiff to about 1e-7 relative) or False
    (the third entry is None).
    """
    if hessian == "differences":
        J, g, _ = _derivatives(problem, vary, False, solution, x0, params, durations, theta)
        return J, g, _difference_hessian(problem, vary, solution, x0, params, durations, theta)
    if not isinstance(hessian, bool):
        raise ValueError(f"hessian must be True, False or 'differences', got {hessian!r}")
    return _derivatives(problem, vary, hessian, solution, x0, params, durations, theta)
