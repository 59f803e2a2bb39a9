"""Forward simulation of the hybrid phases, the feedback law and the composite cost.

- :func:`simulate` is the one hybrid simulator: phase by phase a ``lax.scan`` over the
  steps x_{k+1} = F_j(x_k, u_k) (the problem's integrator on phase j's dynamics), the
  transition map x^+ = Delta_j(x^-) at every switch, and the composite cost (4.9) along
  the way. The open-loop :func:`rollout`, the closed-loop rollout of the forward pass, the
  multiple-shooting forward pass (which leaves a fraction of every defect open) and the
  linearised sweep of the adjoint are all this function with another control law.
- :func:`feedback_law` is the one feedback law u = clip(u_bar + alpha l + L (x - x_bar)),
  used by the forward passes, :func:`policy`, the receding-horizon controller and the
  task layer's plants.
- :func:`trajectory_cost` evaluates (4.9) on a given trajectory without simulating.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..arraytypes import Array, ArrayLike, PyTree
from ..checks import ArgumentTypeError, describe, is_int, is_traced, real_array
from ..problem import HybridProblem, Phase, require_problem
from .constraints import Penalty, node_penalty, path_penalty
from .types import Solution
from .validation import check_trajectory_args

__all__ = ["StepIndexError", "closed_loop_rollout", "feedback_law", "node_cost", "phase_dts", "phase_step", "policy",
           "rollout", "simulate", "trajectory_cost", "transition_of"]


def phase_dts(problem: HybridProblem, durations: Array) -> Array:
    """dt_j = T_j / N_j for each phase, shape (K+1,)."""
    return durations / jnp.asarray(problem.steps, dtype=durations.dtype)


def phase_step(problem: HybridProblem, phase: Phase) -> Callable[[Array, Array, Array, PyTree], Array]:
    """The discrete step x_{k+1} = F_j(x_k, u_k) of ``phase``: ``step(x, u, dt, params)``,
    the problem's integrator applied to the phase's dynamics (2.17)."""
    integrator = problem.integrator

    def step(x, u, dt, params):
        return integrator(phase.dynamics, x, u, dt, params)

    return step


def _identity(x: Array, params: PyTree) -> Array:
    return x


def transition_of(phase: Phase) -> Callable[[Array, PyTree], Array]:
    """The transition map x^+ = Delta_j(x^-) at the end of ``phase``: ``transition(x, params)``,
    the phase's own map, the identity where it has none (``Phase.transition`` is None)."""
    return _identity if phase.transition is None else phase.transition


def feedback_law(u_bar: ArrayLike, gains: ArrayLike, x: ArrayLike, x_bar: ArrayLike, lower: ArrayLike,
                 upper: ArrayLike, feedforward: ArrayLike | None = None, alpha: ArrayLike = 1.0) -> Array:
    """u = clip(u_bar + alpha l + L (x - x_bar), lower, upper) at one step.

    u_bar (m,), gains L (m, n), x and x_bar (n,), bounds (m,) (+-inf for none), the
    feedforward step l (m,) and its step size alpha (the forward pass of iLQR); without
    ``feedforward`` it is the time-indexed policy of a solution.
    """
    u = u_bar + gains @ (x - x_bar)
    if feedforward is not None:
        u = u + alpha * feedforward
    return jnp.clip(u, lower, upper)


def simulate(problem: HybridProblem, x0: Array, params: PyTree, durations: Array, control_law: Callable,
             defects: tuple[Array, Array, Array] | None = None,
             penalty: Penalty | None = None) -> tuple[Array, Array, Array, Array]:
    """The hybrid forward simulation (module docstring); ``control_law(k, x) -> u`` gives the
    control of global step k at state x.

    With ``defects`` = (d (N, n), d_t (K, n), c) every step lands at F(x_k, u_k) - c d_k
    and every switch at Delta_j(x^-_j) - c d_t[j] (the multiple-shooting forward pass,
    which leaves these defects open, c a scalar); None is the plain rollout. With
    ``penalty`` the cost is the augmented Lagrangian of the problem's constraints
    (:mod:`.constraints`) instead of J.

    Returns (x (N+1, n), x_pre (K, n), u (N, m), cost).
    """
    dts = phase_dts(problem, durations)
    xs, us, x_pres = [], [], []
    cost = jnp.zeros((), x0.dtype)
    x_start = x0
    last = problem.num_phases - 1
    for j, phase in enumerate(problem.phases):
        step = phase_step(problem, phase)
        dt = dts[j]
        sl = problem.phase_slice(j)
        ks = problem.offsets[j] + jnp.arange(phase.num_steps)
        d = None if defects is None else defects[0][sl]
        mults = (None, None) if penalty is None else (penalty.multipliers.equality[j],
                                                      penalty.multipliers.inequality[j])

        def body(carry, inp, step=step, dt=dt, phase=phase, j=j):
            k, d_k, lam, mu = inp
            x, c = carry
            u = control_law(k, x)
            x_next = step(x, u, dt, params)
            if d_k is not None:
                x_next = x_next - defects[2] * d_k
            c = c + phase.running_cost(x, u, params) * dt
            if penalty is not None:
                c = c + path_penalty(problem, j, x, u, params, lam, mu, penalty.rho)
            return (x_next, c), (x, u)

        (x_end, cost), (x_phase, u_phase) = jax.lax.scan(body, (x_start, cost), (ks, d, *mults))
        xs.append(x_phase)
        us.append(u_phase)
        if phase.via_cost is not None:
            cost = cost + phase.via_cost(x_end, params)
        if penalty is not None:
            cost = cost + node_penalty(problem, j, x_end, params, penalty, terminal=j == last)
        if j < last:
            x_pres.append(x_end)
            x_start = transition_of(phase)(x_end, params)
            if defects is not None:
                x_start = x_start - defects[2] * defects[1][j]
        else:
            cost = cost + problem.terminal_cost(x_end, params)
            xs.append(x_end[None])
    if problem.duration_cost is not None:
        cost = cost + problem.duration_cost(durations, params)
    n = x0.shape[0]
    x_pre = jnp.stack(x_pres) if x_pres else jnp.zeros((0, n), x0.dtype)
    return jnp.concatenate(xs), x_pre, jnp.concatenate(us), cost


@functools.partial(jax.jit, static_argnums=0)
def rollout(problem: HybridProblem, x0: ArrayLike, u: ArrayLike, params: PyTree,
            durations: ArrayLike) -> tuple[Array, Array, Array]:
    """Open-loop rollout of controls u (N, m). Returns (x, x_pre, cost).

    Shapes and dtypes of the arguments and of what the problem functions return are
    checked while tracing (a named ``ValueError``); values are not checked.
    """
    check_trajectory_args(problem, params, x0=x0, u=u, durations=durations)
    x, x_pre, _, cost = simulate(problem, x0, params, durations, lambda k, _x: u[k])
    return x, x_pre, cost



@functools.partial(jax.jit, static_argnums=0)
def closed_loop_rollout(problem: HybridProblem, x0: ArrayLike, u_bar: ArrayLike, x_bar: ArrayLike,
                        gains: ArrayLike, params: PyTree, durations: ArrayLike,
                        feedforward: ArrayLike | None = None,
                        alpha: ArrayLike = 1.0) -> tuple[Array, Array, Array, Array]:
    """Rollout of the feedback law u_k = clip(u_bar_k + alpha l_k + L_k (x_k - x_bar_k)).

    This is the forward pass of iLQR (with ``feedforward`` l) and, with l = None, the
    execution of a time-indexed feedback policy. Returns (x, x_pre, u, cost). Shapes are
    checked while tracing, as for :func:`rollout`.
    """
    check_trajectory_args(problem, params, x0=x0, u_bar=u_bar, x_bar=x_bar, gains=gains,
                           durations=durations, feedforward=feedforward)
    lower, upper = jnp.asarray(problem.lower), jnp.asarray(problem.upper)

    def law(k, x):
        ff = None if feedforward is None else feedforward[k]
        return feedback_law(u_bar[k], gains[k], x, x_bar[k], lower[k], upper[k], ff, alpha)

    return simulate(problem, x0, params, durations, law)



@functools.partial(jax.jit, static_argnums=0)
def trajectory_cost(problem: HybridProblem, x: ArrayLike, x_pre: ArrayLike, u: ArrayLike, params: PyTree,
                    durations: ArrayLike) -> Array:
    """The composite cost (4.9) of a given trajectory (no simulation); shapes are checked
    while tracing, as for :func:`rollout`."""
    check_trajectory_args(problem, params, x=x, x_pre=x_pre, u=u, durations=durations)
    return node_cost(problem, x, x_pre, u, params, durations)


def node_cost(problem: HybridProblem, x: Array, x_pre: Array, u: Array, params: PyTree, durations: Array,
              penalty: Penalty | None = None) -> Array:
    """The cost of :func:`trajectory_cost` without the argument checks; with ``penalty``
    the augmented Lagrangian of the constraints (as in :func:`simulate`)."""
    dts = phase_dts(problem, durations)
    cost = jnp.zeros((), x.dtype)
    last = problem.num_phases - 1
    for j, phase in enumerate(problem.phases):
        sl = problem.phase_slice(j)
        rates = jax.vmap(phase.running_cost, in_axes=(0, 0, None))(x[sl], u[sl], params)
        cost = cost + jnp.sum(rates) * dts[j]
        x_end = x_pre[j] if j < last else x[-1]
        if phase.via_cost is not None:
            cost = cost + phase.via_cost(x_end, params)
        if penalty is not None:
            lam, mu = penalty.multipliers.equality[j], penalty.multipliers.inequality[j]
            terms = jax.vmap(lambda xk, uk, lk, mk, j=j: path_penalty(problem, j, xk, uk, params, lk, mk,
                                                                      penalty.rho))(x[sl], u[sl], lam, mu)
            cost = cost + jnp.sum(terms) + node_penalty(problem, j, x_end, params, penalty, terminal=j == last)
    cost = cost + problem.terminal_cost(x[-1], params)
    if problem.duration_cost is not None:
        cost = cost + problem.duration_cost(durations, params)
    return cost


class StepIndexError(IndexError, ValueError):
    """A step index outside the horizon [0, N) (also a ``ValueError``)."""


def step_index(k: int | Array, N: int) -> int | Array:
    """A concrete step index checked against [0, N), or a traced integer clamped into it."""
    if is_traced(k):
        if not jnp.issubdtype(k.dtype, jnp.integer) or k.shape != ():
            raise ArgumentTypeError(f"k must be an integer scalar step index, got a traced "
                                    f"{k.dtype}{list(k.shape)}")
        return jnp.clip(k, 0, N - 1)
    if isinstance(k, (np.ndarray, jax.Array)) and k.shape == () and jnp.issubdtype(k.dtype, jnp.integer):
        k = int(k)
    if not is_int(k):
        raise ArgumentTypeError(f"k must be an integer step index in [0, {N}), got {describe(k)}")
    k = int(k)
    if not 0 <= k < N:
        raise StepIndexError(f"k = {k} is outside the horizon: step indices run from 0 to N - 1 = {N - 1} "
                             f"(N = {N} steps)")
    return k


def policy(problem: HybridProblem, solution: Solution, x: ArrayLike, k: int | Array) -> Array:
    """Time-indexed feedback law u = clip(u_opt[k] + L[k] (x - x_opt[k])) at global step k.

    Args:
        problem: the problem ``solution`` solves.
        solution: a (single, not batched) :class:`Solution` of ``problem``.
        x: (n,) the current state (real numbers; a concrete non-finite x is refused).
        k: the global step index, an int in [0, N). A concrete k outside that range
            (negative ones included: no wrap-around) raises :class:`StepIndexError`, an
            ``IndexError`` and ``ValueError``; a traced integer k (inside ``jit``/
            ``vmap``/``scan``) cannot be checked and is clamped into [0, N - 1].

    Shapes are checked while tracing, so ``policy`` stays jittable.
    """
    require_problem(problem)
    n, m, N = problem.state_dim, problem.control_dim, problem.num_steps
    expect = {"u": (N, m), "x": (N + 1, n), "gains": (N, m, n)}
    for field, shape in expect.items():
        value = getattr(solution, field, None)
        if value is None:
            raise ArgumentTypeError(f"solution must be a Solution, got {type(solution).__name__}")
        if tuple(np.shape(value)) != shape:
            raise ValueError(f"solution.{field} has shape {tuple(np.shape(value))}, expected {shape}: "
                             "solution must be a single (not batched) Solution of this problem")
    x, x_np = real_array(x, "x")
    if x.shape != (n,):
        raise ValueError(f"x must have shape ({n},), got {x.shape}")
    if x_np is not None and not np.all(np.isfinite(x_np)):
        raise ValueError("x contains non-finite values")
    k = step_index(k, N)
    return feedback_law(solution.u[k], solution.gains[k], x, solution.x[k], jnp.asarray(problem.lower)[k],
                        jnp.asarray(problem.upper)[k])
