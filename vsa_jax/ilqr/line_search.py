"""The forward pass: a line search over the step sizes alpha of the feedback law.

Single shooting rolls out u = clip(u_bar + alpha l + L (x - x_bar)) from x0; multiple
shooting (:func:`gapped_line_search`) does the same while leaving (1 - alpha) of every
defect open. Both share the step-size search :func:`choose_step` (backtracking, or all
alphas at once) and differ only in the rollout and the acceptance test.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from ..arraytypes import Array, ArrayLike, PyTree
from ..problem import HybridProblem
from .constraints import Penalty
from .options import GAP_TOL, ILQROptions
from .rollout import feedback_law, simulate
from .shooting import max_gap as largest_gap
from .types import BackwardResult, LineSearchResult

__all__ = ["choose_step", "gapped_line_search", "line_search", "sufficient_decrease"]


def _sanitise(cost):
    return jnp.where(jnp.isfinite(cost), cost, jnp.inf)


def line_search(problem: HybridProblem, x0: Array, x: Array, x_pre: Array, u: Array, bw: BackwardResult,
                cost: Array, params: PyTree, durations: Array, options: ILQROptions, *,
                gaps: tuple[Array, Array] | None = None, max_gap: ArrayLike | None = None,
                penalty: Penalty | None = None) -> LineSearchResult:
    """Forward passes u = u_bar + alpha l + L (x - x_bar) for the alphas of ``options``.

    A step is acceptable when its rollout is finite and the actual reduction is at least
    ``accept_ratio`` times the expected one, -(alpha dV1 + alpha^2 dV2).

    With ``gaps`` (the defects (f, t) the backward pass ``bw`` was computed with) this is
    the multiple-shooting forward pass of :func:`_gapped_line_search` (``max_gap``, the
    largest of them, may be given to save computing it). With ``penalty`` the costs are
    the augmented Lagrangian of the constraints.
    """
    if gaps is not None:
        return gapped_line_search(problem, x0, x, x_pre, u, bw, cost, params, durations, options, gaps,
                                   max_gap, penalty)
    alphas = jnp.asarray(options.alphas, dtype=x.dtype)
    lower, upper = jnp.asarray(problem.lower), jnp.asarray(problem.upper)

    def attempt(alpha):
        def law(k, xk):
            return feedback_law(u[k], bw.gains[k], xk, x[k], lower[k], upper[k], bw.feedforward[k], alpha)

        xn, xpn, un, cn = simulate(problem, x0, params, durations, law, penalty=penalty)
        # A rollout that leaves the finite numbers anywhere is rejected, even where the
        # cost happens not to look at the offending component.
        finite = jnp.all(jnp.isfinite(xn)) & jnp.all(jnp.isfinite(xpn))
        return xn, xpn, un, jnp.where(finite, _sanitise(cn), jnp.inf)

    def acceptable(alpha, c_new, _xn, _xpn):
        expected = -(alpha * bw.dV1 + alpha**2 * bw.dV2)
        return sufficient_decrease(cost, c_new, expected, options), expected

    def cheapest(ok, cs):
        return jnp.argmin(jnp.where(ok, cs, jnp.inf))

    return choose_step(alphas, attempt, acceptable, cheapest, x, x_pre, u, cost, options)


def sufficient_decrease(cost: Array, c_new: Array, expected: Array, options: ILQROptions) -> Array:
    """Whether a step from ``cost`` to ``c_new`` with model reduction ``expected`` is
    acceptable: a finite cost that falls by at least ``accept_ratio`` of the prediction
    (sufficient decrease). Where the model promises less than the rounding of the cost
    (``stall_tol`` relative) no decrease can be measured: the model is trusted and a step
    that does not raise the cost beyond that rounding is taken."""
    noise = options.stall_tol * jnp.abs(cost)
    ratio = (cost - c_new) / jnp.where(expected > 0, expected, 1.0)
    ok = jnp.where(expected > noise, ratio > options.accept_ratio, c_new <= cost + noise)
    return ok & jnp.isfinite(c_new)


def choose_step(alphas: Array, attempt: Callable, acceptable: Callable, best: Callable, x: Array, x_pre: Array,
                u: Array, cost: Array, options: ILQROptions) -> LineSearchResult:
    """The step-size search both forward passes share: with ``parallel_line_search`` every
    alpha is rolled out at once and ``best(ok, costs)`` picks the index; otherwise
    backtracking from the first alpha takes the first acceptable one (or returns the
    current trajectory, not accepted). ``attempt(alpha) -> (x, x_pre, u, cost)``,
    ``acceptable(alpha, cost, x, x_pre) -> (ok, expected reduction)``."""
    if options.parallel_line_search:
        xs, xps, us, cs = jax.vmap(attempt)(alphas)
        ok, expected = jax.vmap(acceptable)(alphas, cs, xs, xps)
        i = best(ok, cs)
        return LineSearchResult(xs[i], xps[i], us[i], cs[i], alphas[i], expected[i], ok[i])

    def cond(state):
        i, found = state[0], state[1]
        return (~found) & (i < alphas.shape[0])

    def body(state):
        i = state[0]
        xn, xpn, un, cn = attempt(alphas[i])
        ok, expected = acceptable(alphas[i], cn, xn, xpn)
        return (i + 1, ok, LineSearchResult(xn, xpn, un, cn, alphas[i], expected, ok))

    zero = jnp.zeros((), x.dtype)
    init = LineSearchResult(x, x_pre, u, cost, zero, zero, jnp.asarray(False))
    _, _, res = jax.lax.while_loop(cond, body, (0, jnp.asarray(False), init))
    return res


def gapped_line_search(problem: HybridProblem, x0: Array, x: Array, x_pre: Array, u: Array, bw: BackwardResult,
                       cost: Array, params: PyTree, durations: Array, options: ILQROptions,
                       gaps: tuple[Array, Array], max_gap: ArrayLike | None = None,
                       penalty: Penalty | None = None) -> LineSearchResult:
    """The forward pass of multiple shooting (FDDP): for each alpha

        u_k = clip(u_bar_k + alpha l_k + L_k (x_k - x_bar_k)),
        x_{k+1} = F(x_k, u_k) - (1 - alpha) f_k,   x^+ = Delta(x^-) - (1 - alpha) t,

    so the defects shrink by the factor 1 - alpha (a full step closes them exactly). The
    expected reduction is minus the model change of :class:`BackwardResult`. While the
    trajectory is infeasible (a defect of at least :data:`GAP_TOL`) a step is also
    acceptable when the model predicts a cost increase and the actual increase is at most
    ``gap_accept_ratio`` times the predicted one; once feasible the rule is single
    shooting's. Backtracking takes the first acceptable alpha; the parallel line search
    the cheapest acceptable one when feasible, the longest while not (the one that closes
    most of the defects). ``max_gap``: the largest defect, if known (else computed).
    """
    alphas = jnp.asarray(options.alphas, dtype=x.dtype)
    f, t = gaps
    feasible = (largest_gap(f, t) if max_gap is None else max_gap) < GAP_TOL
    lower, upper = jnp.asarray(problem.lower), jnp.asarray(problem.upper)
    ends = problem.switch_steps

    def node_term(xn, xpn):
        # sum_k dx_next(k)' S_{k+1} f_k + sum_j dx^+_j' S^+_j t_j, with the weights laid out
        # like x and x_pre: the node after step k carries S_{k+1} f_k, a post-transition
        # node S^+ t. Zero (and skipped) once the trajectory is feasible.
        w_x = jnp.concatenate([jnp.zeros((1, x.shape[1]), x.dtype), bw.Sf])
        if ends.size:
            w_x = w_x.at[ends + 1].set(bw.St)
        return jnp.vdot(xn - x, w_x) + jnp.vdot(xpn - x_pre, bw.Sf[ends])

    def law(k, xk, alpha):
        return feedback_law(u[k], bw.gains[k], xk, x[k], lower[k], upper[k], bw.feedforward[k], alpha)

    def attempt(alpha):
        xn, xpn, un, cn = simulate(problem, x0, params, durations, lambda k, xk: law(k, xk, alpha),
                                   defects=(f, t, 1.0 - alpha), penalty=penalty)
        finite = jnp.all(jnp.isfinite(xn)) & jnp.all(jnp.isfinite(xpn))
        return xn, xpn, un, jnp.where(finite, _sanitise(cn), jnp.inf)

    def acceptable(alpha, c_new, xn, xpn):
        nodes = jax.lax.cond(feasible, lambda: jnp.zeros((), x.dtype), lambda: node_term(xn, xpn))
        change = (alpha * (bw.dV1 + bw.gap1) + alpha**2 * bw.dV2 + (2.0 * alpha - alpha**2) * bw.gap2
                  - (1.0 - alpha) * nodes)
        expected = -change
        closing = ~feasible & (expected <= 0) & (cost - c_new > options.gap_accept_ratio * expected)
        return (sufficient_decrease(cost, c_new, expected, options) & (feasible | (expected > 0))) | closing, expected

    def best(ok, cs):  # the cheapest acceptable step once feasible, the longest before
        return jnp.where(feasible, jnp.argmin(jnp.where(ok, cs, jnp.inf)), jnp.argmax(ok))

    return choose_step(alphas, attempt, acceptable, best, x, x_pre, u, cost, options)
