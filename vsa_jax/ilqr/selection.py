"""The one rule that picks the best of several solves (multi-start, batches, searches).

The lowest finite cost wins. A solve that failed (``NON_FINITE``, ``INVALID_INPUT``) or
whose cost is not finite is never picked, whatever its cost; among equal costs a
converged solve beats one that is not, then the first wins. An unconverged iterate
(``MAX_ITER``, ``STALLED``) counts by its cost: the iterations only ever lower the cost,
so a cheaper unconverged iterate is on its way to a cheaper local minimum than a
converged but costlier one, and is the better start to continue from (a caller that
needs a gradient, which only a converged solve has, continues it).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from ..arraytypes import Array, ArrayLike
from .status import Status
from .types import Solution

__all__ = ["best_index", "best_solution"]


def best_index(cost: ArrayLike, status: ArrayLike) -> Array:
    """Index of the best of a batch of solves by the rule of this module, -1 if none is
    usable. ``cost`` and ``status`` have shape (B,); traceable (an int32 array)."""
    cost = jnp.asarray(cost)
    status = jnp.asarray(status)
    usable = jnp.isfinite(cost) & (status != Status.NON_FINITE) & (status != Status.INVALID_INPUT)
    lowest = jnp.min(jnp.where(usable, cost, jnp.inf))
    at_lowest = usable & (cost == lowest)
    converged = at_lowest & (status == Status.CONVERGED)
    best = jnp.argmax(jnp.where(jnp.any(converged), converged, at_lowest)).astype(jnp.int32)
    return jnp.where(jnp.any(usable), best, jnp.int32(-1))


def best_solution(solutions: Sequence[Solution | None]) -> tuple[int, Solution | None]:
    """(index, solution) of the best of a list of single solves (None entries are
    skipped), (-1, None) if none is usable."""
    cost = np.array([np.inf if s is None else float(s.cost) for s in solutions])
    status = np.array([Status.NON_FINITE if s is None else int(s.status) for s in solutions])
    if cost.size == 0:
        return -1, None
    i = int(best_index(cost, status))
    return i, (solutions[i] if i >= 0 else None)
