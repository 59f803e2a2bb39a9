"""The iLQR iterations: Algorithm 1 with the adaptive regularisation, one ``lax.while_loop``.

Each iteration linearises about the current trajectory (:mod:`.linearize`), runs the
backward pass (:mod:`.backward`), tests the trajectory for stationarity (:mod:`.stopping`)
and, unless it is stationary, searches a step along the new feedback law
(:mod:`.line_search`); :mod:`.regularisation` then updates mu. Convergence is tested at
the trajectory the iteration starts from, so a converged solve returns the gains of that
trajectory. In multiple shooting the carry also holds the defects, which an accepted
step alpha shrinks by the factor 1 - alpha.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..arraytypes import Array, PyTree
from ..problem import HybridProblem
from .backward import backward_pass
from .constraints import Multipliers, Penalty
from .line_search import line_search
from .linearize import linearize
from .options import GAP_TOL, ILQROptions, Shooting
from .regularisation import raise_mu, schedule_mu
from .rollout import node_cost, simulate
from .shooting import end_states, gaps_of, max_gap
from .status import Status
from .stopping import stationarity, stop_status
from .types import BackwardResult, History, LineSearchResult, Solution
from .validation import inputs_valid

__all__ = ["STALL_FACTOR", "Carry", "iterate", "iteration", "restart", "run", "solution_of", "start"]

#: A stationarity measure below this fraction of the lowest one met before counts as progress.
STALL_FACTOR = 0.999


class Carry(NamedTuple):
    """The state of the iterations."""

    u: jax.Array
    x: jax.Array
    x_pre: jax.Array
    cost: jax.Array
    l: jax.Array
    L: jax.Array
    mu: jax.Array
    dmu: jax.Array
    it: jax.Array
    status: jax.Array
    pending: jax.Array  # the stop status waiting for the gains at the final trajectory
    history: History
    stall: jax.Array  # accepted steps since the last measurable progress
    best: jax.Array  # the lowest stationarity measure met so far (feasible trajectories)
    stationarity: jax.Array  # the measure at the current trajectory (NaN: not evaluated there)
    gaps: jax.Array | None = None  # multiple shooting: (N, n) step defects f_k
    t_gaps: jax.Array | None = None  # multiple shooting: (K, n) transition defects t_j
    max_gap: jax.Array | None = None  # multiple shooting: their largest entry (absolute)


def start(problem: HybridProblem, options: ILQROptions, x0: Array, u_init: Array, params: PyTree, durations: Array,
          x_init: Array | None = None, x_pre_init: Array | None = None, penalty: Penalty | None = None) -> Carry:
    """The carry before the first iteration: the initial trajectory (the rollout of
    ``u_init``, or in multiple shooting the state guess with its defects) and its status
    (``RUNNING``, or ``INVALID_INPUT`` / ``NON_FINITE``)."""
    dtype = x0.dtype
    multiple = options.shooting is Shooting.MULTIPLE
    n, m, N = problem.state_dim, problem.control_dim, problem.num_steps
    valid = inputs_valid(x0, u_init, params, durations)
    if multiple and x_init is not None:
        # The start is not a decision variable: node 0 is x0 whatever the guess says.
        x = jnp.concatenate([x0[None], x_init[1:]])
        x_pre = end_states(problem, x, u_init, params, durations) if x_pre_init is None else x_pre_init
        valid = valid & jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(x_pre))
        cost = node_cost(problem, x, x_pre, u_init, params, durations, penalty)
        gaps, t_gaps = gaps_of(problem, x, x_pre, u_init, params, durations)
        # (x and x_pre are finite where valid: an invalid guess is INVALID_INPUT anyway)
        finite = jnp.isfinite(cost) & jnp.all(jnp.isfinite(gaps)) & jnp.all(jnp.isfinite(t_gaps))
    else:
        x, x_pre, _, cost = simulate(problem, x0, params, durations, lambda k, _x: u_init[k], penalty=penalty)
        finite = jnp.isfinite(cost) & jnp.all(jnp.isfinite(x))
        gaps = t_gaps = None
        if multiple:  # the rollout of the controls: no defects
            gaps, t_gaps = jnp.zeros((N, n), dtype), jnp.zeros_like(x_pre)
    status0 = jnp.where(valid, jnp.where(finite, Status.RUNNING, Status.NON_FINITE), Status.INVALID_INPUT)
    nan = jnp.full((options.max_iter,), jnp.nan, dtype)
    return Carry(
        u=u_init, x=x, x_pre=x_pre, cost=cost,
        l=jnp.zeros((N, m), dtype), L=jnp.zeros((N, m, n), dtype),
        mu=jnp.asarray(options.mu_init, dtype), dmu=jnp.asarray(1.0, dtype),
        it=jnp.asarray(0), status=status0,
        pending=jnp.asarray(Status.RUNNING),
        history=History(nan, nan, nan, nan, nan, jnp.zeros((options.max_iter,), bool),
                        max_gap=nan if multiple else None, stationarity=nan),
        stall=jnp.asarray(0), best=jnp.asarray(jnp.inf, dtype), stationarity=jnp.asarray(jnp.nan, dtype),
        gaps=gaps, t_gaps=t_gaps, max_gap=None if gaps is None else max_gap(gaps, t_gaps),
    )


def _backward(problem: HybridProblem, options: ILQROptions, c: Carry, params: PyTree,
              durations: Array, penalty: Penalty | None) -> tuple[Carry, BackwardResult]:
    """Linearise about the carry's trajectory and run the backward pass."""
    d = linearize(problem, c.x, c.x_pre, c.u, params, durations, penalty)
    gaps = (c.gaps, c.t_gaps) if options.shooting is Shooting.MULTIPLE else None
    bw = backward_pass(problem, d, c.u, c.l, c.mu, options, gaps=gaps)
    if gaps is None:
        return c, bw

    # As in Crocoddyl's FDDP: a backward pass that is not finite (an indefinite model
    # about a state guess far from any trajectory) is repeated at once with mu raised,
    # on the same linearisation and within the same iteration.
    def retry(state):
        mu, dmu, _ = state
        mu, dmu = raise_mu(mu, dmu, options)
        return mu, dmu, backward_pass(problem, d, c.u, c.l, mu, options, gaps=gaps)

    mu_it, dmu_it, bw = jax.lax.while_loop(
        lambda state: ~state[2].ok & (state[0] <= options.mu_max), retry, (c.mu, c.dmu, bw))
    finishing = c.pending != Status.RUNNING
    return c._replace(mu=jnp.where(finishing, c.mu, mu_it), dmu=jnp.where(finishing, c.dmu, dmu_it)), bw


def _usable(bw: BackwardResult, multiple: bool) -> tuple[BackwardResult, Array]:
    """The backward pass with zero steps where it is not finite, and the expected
    reduction of a full step."""
    zero = lambda a: jnp.where(bw.ok, a, 0.0)  # noqa: E731
    safe = bw._replace(feedforward=zero(bw.feedforward), gains=zero(bw.gains), dV1=zero(bw.dV1), dV2=zero(bw.dV2))
    full_expected = -(safe.dV1 + safe.dV2)
    if multiple:
        safe = safe._replace(gap1=zero(bw.gap1), gap2=zero(bw.gap2), Sf=zero(bw.Sf), St=zero(bw.St))
        full_expected = full_expected - (safe.gap1 + safe.gap2)
    return safe, full_expected


def _record(c: Carry, finishing: Array, **values) -> History:
    """The history with entry ``c.it`` set to ``values`` (unchanged while finishing)."""
    def record(arr, value):
        return arr if value is None else jnp.where(finishing, arr, arr.at[c.it].set(value))

    return History(**{field: record(getattr(c.history, field), values.get(field)) for field in History._fields})


def iteration(problem: HybridProblem, options: ILQROptions, x0: Array, params: PyTree, durations: Array,
              c: Carry, penalty: Penalty | None = None) -> Carry:
    """One iteration of the solver (module docstring); with ``penalty`` on the augmented
    Lagrangian of the constraints."""
    multiple = options.shooting is Shooting.MULTIPLE
    c, bw = _backward(problem, options, c, params, durations, penalty)
    finishing = c.pending != Status.RUNNING
    safe, full_expected = _usable(bw, multiple)
    # Only a dynamically feasible trajectory can be a solution; before, every iteration
    # steps (closing defects may have to raise the cost). Single shooting always is.
    feasible = c.max_gap < GAP_TOL if multiple else jnp.asarray(True)
    measure = stationarity(problem, c.u, bw.gradient, c.cost)
    stationary = feasible & (measure <= options.tol)
    skip = finishing | stationary | ~bw.ok
    ls = _step(problem, options, x0, params, durations, c, safe, skip, penalty)
    accepted = ls.accepted & ~skip
    reduction = jnp.where(accepted, c.cost - ls.cost, 0.0)
    good = accepted & (ls.alpha >= options.alpha_decrease)
    bad = (~accepted & ~stationary) | (accepted & (ls.alpha <= options.alpha_increase))
    new_mu, new_dmu = schedule_mu(c.mu, c.dmu, good, bad, options)
    # Short accepted steps (multiple shooting closing its defects takes many) raise mu but
    # must not carry it past mu_max: only a rejected step there ends the solve.
    new_mu = jnp.where(accepted, jnp.minimum(new_mu, options.mu_max), new_mu)
    # Progress is a measurable fall of the cost or of the stationarity measure (slow,
    # linear convergence lowers the measure long after the cost changes by less than its
    # rounding). An accepted step that makes neither counts towards a stall, a rejected
    # one does not (the regularisation rises instead). Closing defects may leave the cost
    # where it is: only feasible iterations can stall.
    improved = measure < STALL_FACTOR * c.best
    tiny = accepted & (reduction < options.stall_tol * jnp.abs(c.cost))
    stall = jnp.where(improved | (accepted & ~tiny) | ~feasible, 0, jnp.where(tiny, c.stall + 1, c.stall))
    it = c.it + 1
    stop = stop_status(stationary, accepted, stall >= options.stall_iterations, new_mu, it, options)
    # After an accepted step the gains of this iteration belong to the previous
    # trajectory: defer the stop by one (gains-only) iteration if asked to; that
    # iteration may still find the final trajectory stationary.
    defer = options.final_gains & accepted & (stop != Status.RUNNING)
    status = jnp.where(finishing, jnp.where(stationary, Status.CONVERGED, c.pending),
                       jnp.where(defer, Status.RUNNING, stop))
    new_gaps = new_t_gaps = new_max_gap = None
    if multiple:
        # The forward pass leaves (1 - alpha) of every defect; a full step none. (Scaling
        # by a positive number is monotonic in floating point: the largest entry scales.)
        shrink = jnp.where(accepted, 1.0 - ls.alpha, 1.0)
        new_gaps, new_t_gaps, new_max_gap = shrink * c.gaps, shrink * c.t_gaps, shrink * c.max_gap
    new_cost = jnp.where(accepted, ls.cost, c.cost)
    history = _record(c, finishing, cost=new_cost, mu=c.mu, alpha=jnp.where(accepted, ls.alpha, jnp.nan),
                      expected=jnp.where(skip, full_expected, ls.expected), actual=c.cost - ls.cost, accepted=accepted,
                      max_gap=new_max_gap, stationarity=measure)
    pick = lambda new, old: jnp.where(accepted, new, old)  # noqa: E731
    keep = lambda old, new: jnp.where(finishing, old, new)  # noqa: E731
    return Carry(
        u=pick(ls.u, c.u), x=pick(ls.x, c.x), x_pre=pick(ls.x_pre, c.x_pre), cost=new_cost,
        l=jnp.where(bw.ok, bw.feedforward, c.l), L=jnp.where(bw.ok, bw.gains, c.L),
        mu=keep(c.mu, new_mu), dmu=keep(c.dmu, new_dmu), it=keep(c.it, it), status=status,
        pending=jnp.where(defer, stop, c.pending), history=history, stall=stall,
        best=jnp.where(feasible, jnp.minimum(c.best, measure), c.best),
        stationarity=jnp.where(accepted, jnp.nan, measure), gaps=new_gaps, t_gaps=new_t_gaps,
        max_gap=new_max_gap)


def _step(problem: HybridProblem, options: ILQROptions, x0: Array, params: PyTree, durations: Array, c: Carry,
          bw: BackwardResult, skip: Array, penalty: Penalty | None) -> LineSearchResult:
    """The line search along ``bw`` from the carry's trajectory, or no step if ``skip`` (a
    real branch, except under vmap where both sides run)."""
    zero = jnp.zeros((), x0.dtype)
    no_step = LineSearchResult(c.x, c.x_pre, c.u, c.cost, zero, zero, jnp.asarray(False))
    gaps = (c.gaps, c.t_gaps) if options.shooting is Shooting.MULTIPLE else None
    return jax.lax.cond(skip, lambda: no_step,
                        lambda: line_search(problem, x0, c.x, c.x_pre, c.u, bw, c.cost, params, durations,
                                            options, gaps=gaps, max_gap=c.max_gap, penalty=penalty))


def run(problem: HybridProblem, options: ILQROptions, x0: Array, params: PyTree, durations: Array, c: Carry,
        penalty: Penalty | None = None) -> Carry:
    """Iterate from the carry until a stop status."""
    return jax.lax.while_loop(lambda c: c.status == Status.RUNNING,
                              lambda c: iteration(problem, options, x0, params, durations, c, penalty), c)


def restart(problem: HybridProblem, c: Carry, params: PyTree, durations: Array, penalty: Penalty) -> Carry:
    """The carry at the same trajectory, ready to iterate on a new augmented Lagrangian:
    its cost re-evaluated with ``penalty``, running again, the stall record and the
    stationarity measure cleared (the iteration count, the history and the defects go on)."""
    cost = node_cost(problem, c.x, c.x_pre, c.u, params, durations, penalty)
    return c._replace(cost=cost, status=jnp.asarray(Status.RUNNING, c.status.dtype),
                      pending=jnp.asarray(Status.RUNNING, c.pending.dtype), stall=jnp.zeros_like(c.stall),
                      best=jnp.full_like(c.best, jnp.inf), stationarity=jnp.full_like(c.stationarity, jnp.nan))


def solution_of(options: ILQROptions, c: Carry, durations: Array, cost: Array | None = None,
                **extra: Array | Multipliers | None) -> Solution:
    """The :class:`Solution` of a final carry (``cost`` replaces the carry's, ``extra``
    sets further fields)."""
    dtype = c.x.dtype
    if options.shooting is Shooting.MULTIPLE:
        gap, history = c.max_gap, c.history
    else:
        gap = jnp.zeros((), dtype)
        history = c.history._replace(max_gap=jnp.where(jnp.arange(options.max_iter) < c.it, 0.0, jnp.nan))
    return Solution(u=c.u, x=c.x, x_pre=c.x_pre, gains=c.L, feedforward=c.l, cost=c.cost if cost is None else cost,
                    status=c.status, iterations=c.it, mu=c.mu, durations=durations, history=history, max_gap=gap,
                    stationarity=c.stationarity, **extra)


def iterate(problem: HybridProblem, options: ILQROptions, x0: Array, u_init: Array, params: PyTree,
            durations: Array, x_init: Array | None = None, x_pre_init: Array | None = None) -> Solution:
    """Run the iterations from the initial guess until a stop status (traceable: this is
    the body of the solver's compiled programs)."""
    c = start(problem, options, x0, u_init, params, durations, x_init, x_pre_init)
    return solution_of(options, run(problem, options, x0, params, durations, c), durations)
