"""The one rule that picks the best of several solves (multi-start, batches, searches).

A converged solve beats one that is not, whatever their costs; among the converged ones,
or when none converged, the lowest finite cost wins; a solve that failed
(``NON_FINITE``, ``INVALID_INPUT``) or whose cost is not finite is never picked. Ties go
to the first. This is the rule by which the outer loop (:mod:`vsa_jax.outer`) accepts a
candidate as well: a converged solve is a solution of its problem, with an implicit
gradient; an unconverged iterate is neither, and a lower cost of one says only that it
stopped somewhere else (raise ``max_iter`` to let it converge).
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
    usable = jnp.isfinite(cost) & (status != int(Status.NON_FINITE)) & (status != int(Status.INVALID_INPUT))
    converged = usable & (status == int(Status.CONVERGED))
    pool = jnp.where(jnp.any(converged), converged, usable)
    best = jnp.argmin(jnp.where(pool, cost, jnp.inf)).astype(jnp.int32)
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
