"""When the iterations stop, and with which :class:`~vsa_jax.ilqr.status.Status`.

A solve is ``CONVERGED`` when the first-order optimality conditions of the box-bounded
problem hold to ``ILQROptions.tol``: every free control has a vanishing gradient, and
every control on a bound is held there by a gradient that pushes outwards (a
non-negative bound multiplier). Both are read off one number, the projected gradient
(:func:`stationarity`), computed at the trajectory the solve returns from the exact
gradient dJ/du_k of the backward pass (its costate recursion). Slow progress is never
convergence: steps that lower the cost by almost nothing for ``stall_iterations``
iterations end the solve as ``STALLED``.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..arraytypes import Array
from ..problem import HybridProblem
from .options import ILQROptions
from .status import Status

__all__ = ["stationarity", "stop_status"]


def stationarity(problem: HybridProblem, u: Array, gradient: Array, cost: Array) -> Array:
    """The projected-gradient measure of first-order optimality, 0 exactly at a KKT point.

    With g_k = dJ/du_k (N, m) and G = N g / |J|, it is

        max_{k,i} | u_ki - clip(u_ki - G_ki, lower_ki, upper_ki) |,

    which is |G_ki| for a control inside its bounds (the free-control gradient), zero for
    one on a bound whose gradient pushes outwards (a non-negative multiplier) and the
    size of the inward push for one on a bound that should leave it. N g_k is
    independent of the step count (g_k is proportional to the step length), and N max|g|
    bounds the first-order change of J when every control moves by one unit, so the
    measure reads: the cost could still fall by this fraction of itself per unit of
    control (the measure does not change when the cost is scaled). Near a bound the
    projection limits it to the distance from the bound. (A cost of exactly zero with a
    zero gradient is stationary; one that tends to zero is judged relative to itself.)
    """
    G = problem.num_steps * gradient / jnp.maximum(jnp.abs(cost), jnp.finfo(cost.dtype).tiny)
    return jnp.max(jnp.abs(u - jnp.clip(u - G, problem.lower, problem.upper)))


def stop_status(stationary: Array, accepted: Array, stalled: Array, mu: Array, iteration: Array,
                options: ILQROptions) -> Array:
    """The status after an iteration: ``CONVERGED`` if the trajectory is stationary,
    ``REGULARISATION_LIMIT`` if no step was accepted and mu exceeds ``mu_max``,
    ``STALLED`` after ``stall_iterations`` iterations without measurable progress,
    ``MAX_ITER`` at the iteration limit, else ``RUNNING``."""
    return jnp.where(
        stationary, Status.CONVERGED,
        jnp.where(~accepted & (mu > options.mu_max), Status.REGULARISATION_LIMIT,
                  jnp.where(stalled, Status.STALLED,
                            jnp.where(iteration >= options.max_iter, Status.MAX_ITER, Status.RUNNING))))
