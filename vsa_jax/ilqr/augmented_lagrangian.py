"""The solver for problems with path, via and terminal constraints: an augmented Lagrangian
around the iLQR iterations.

Each outer iteration minimises the augmented Lagrangian of :mod:`.constraints` for fixed
multipliers and penalty rho with the unconstrained solver (:func:`.loop.run`: the same
backward pass with the box QP on u, line search, regularisation and stationarity test, in
single or multiple shooting, through the phases and their transition maps), warm-started
at the previous subproblem's trajectory. Then

- the multipliers take the first-order update lambda + rho h, max(0, mu + rho g), at which
  the gradient of the Lagrangian equals the subproblem's gradient (so a stationary
  subproblem is a stationary Lagrangian);
- rho grows by ``penalty_factor`` unless the violation fell to a quarter of the previous
  one or is within ``constraint_tol`` (the classical rule of the method of multipliers:
  the multipliers do the work while they make progress, the penalty only where they do
  not).

The solve is ``CONVERGED`` when the subproblem is stationary to ``tol`` (in multiple
shooting also dynamically feasible), the violation is at most ``constraint_tol`` and
complementarity holds to ``constraint_tol``: the KKT conditions. It is ``INFEASIBLE``
when rho would exceed ``penalty_max`` with the constraints still violated, returning the
least-violating trajectory met; an unconstrained stop of a subproblem other than a stall
(``MAX_ITER`` for the iterations of all subproblems together, ``REGULARISATION_LIMIT``,
``NON_FINITE``, ``INVALID_INPUT``) ends the solve with that status. A stalled subproblem
still updates the multipliers and goes on while the constraints are violated; a stalled
one whose constraints hold ends the solve ``STALLED`` (the outer loop has nothing left to
change).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..arraytypes import Array, PyTree
from ..problem import HybridProblem
from .constraints import (
    Multipliers,
    Penalty,
    complementarity,
    constraint_values,
    max_violation,
    update_multipliers,
    zero_multipliers,
)
from .loop import Carry, restart, run, solution_of, start
from .options import ILQROptions
from .rollout import node_cost
from .status import Status, code_of
from .types import Solution

__all__ = ["VIOLATION_DECREASE", "iterate_constrained"]

#: A subproblem that lowers the violation to this fraction of the previous one keeps rho.
VIOLATION_DECREASE = 0.25


class _Outer(NamedTuple):
    inner: Carry
    penalty: Penalty
    violation: Array  # at the inner carry's trajectory
    multipliers: Multipliers  # the estimates after the last update (what a Solution reports)
    status: Array
    best: Carry  # the least-violating trajectory met
    best_violation: Array
    best_multipliers: Multipliers


def _outer_step(problem: HybridProblem, options: ILQROptions, x0: Array, params: PyTree, durations: Array,
                s: _Outer) -> _Outer:
    """One outer iteration (module docstring)."""
    c = run(problem, options, x0, params, durations, s.inner, s.penalty)
    code = lambda status: code_of(status, c.status)  # noqa: E731
    values = constraint_values(problem, c.x, c.x_pre, c.u, params)
    violation = max_violation(values)
    multipliers = update_multipliers(values, s.penalty)
    converged = c.status == code(Status.CONVERGED)
    kkt = converged & (violation <= options.constraint_tol) & (
        complementarity(values, multipliers) <= options.constraint_tol)
    stalled = c.status == code(Status.STALLED)
    feasible = violation <= options.constraint_tol
    # A stalled subproblem goes on with updated multipliers, unless its constraints already
    # hold: then nothing is left for the outer loop to change.
    goes_on = converged | (stalled & ~feasible)
    # A feasible trajectory needs no more penalty (its violation cannot keep falling by a
    # factor once it is at the rounding of the constraint functions).
    grow = ~feasible & (violation > VIOLATION_DECREASE * s.violation)
    rho = jnp.where(grow, s.penalty.rho * options.penalty_factor, s.penalty.rho)
    infeasible = grow & (rho > options.penalty_max)
    status = jnp.select([kkt, ~goes_on, infeasible], [code(Status.CONVERGED), c.status, code(Status.INFEASIBLE)],
                        code(Status.RUNNING))
    better = jnp.isfinite(violation) & (violation < s.best_violation)
    pick = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(better, a, b), new, old)  # noqa: E731
    penalty = Penalty(multipliers, rho)
    inner = jax.lax.cond(status == code(Status.RUNNING), lambda: restart(problem, c, params, durations, penalty),
                         lambda: c)
    return _Outer(inner=inner, penalty=penalty, violation=violation, multipliers=multipliers, status=status,
                  best=pick(c, s.best), best_violation=jnp.where(better, violation, s.best_violation),
                  best_multipliers=pick(multipliers, s.best_multipliers))


def iterate_constrained(problem: HybridProblem, options: ILQROptions, x0: Array, u_init: Array, params: PyTree,
                        durations: Array, x_init: Array | None = None, x_pre_init: Array | None = None,
                        multipliers: Multipliers | None = None) -> Solution:
    """Solve a constrained problem (module docstring) from the initial guess and, if given,
    initial multiplier estimates (a warm start); traceable, the body of the solver's
    compiled programs for constrained problems."""
    dtype = x0.dtype
    if multipliers is None:
        multipliers = zero_multipliers(problem, params, dtype)
    penalty = Penalty(multipliers, jnp.asarray(options.penalty_init, dtype))
    c = start(problem, options, x0, u_init, params, durations, x_init, x_pre_init, penalty)
    violation = max_violation(constraint_values(problem, c.x, c.x_pre, c.u, params))
    # A start whose constraints cannot be evaluated is not finite.
    bad_start = (c.status == code_of(Status.RUNNING, c.status)) & ~jnp.isfinite(violation)
    c = c._replace(status=jnp.where(bad_start, code_of(Status.NON_FINITE, c.status), c.status))
    s = _Outer(inner=c, penalty=penalty, violation=violation, multipliers=multipliers, status=c.status, best=c,
               best_violation=jnp.where(jnp.isfinite(violation), violation, jnp.inf), best_multipliers=multipliers)
    s = jax.lax.while_loop(lambda s: s.status == code_of(Status.RUNNING, s.status),
                           lambda s: _outer_step(problem, options, x0, params, durations, s), s)
    infeasible = s.status == code_of(Status.INFEASIBLE, s.status)
    pick = lambda best, last: jax.tree_util.tree_map(lambda a, b: jnp.where(infeasible, a, b), best, last)  # noqa: E731
    c = pick(s.best, s.inner)
    # (the iteration count and history are those of the whole solve)
    c = c._replace(status=s.status, it=s.inner.it, history=s.inner.history)
    multipliers = pick(s.best_multipliers, s.multipliers)
    violation = jnp.where(infeasible, s.best_violation, s.violation)
    cost = node_cost(problem, c.x, c.x_pre, c.u, params, durations)
    return solution_of(options, c, durations, cost=cost, constraint_violation=violation, multipliers=multipliers)
