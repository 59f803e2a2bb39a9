"""Joining solutions of consecutive phases into one multi-phase plan (and, re-exported
from :mod:`vsa_jax.problem`, the time grid of a plan)."""

from __future__ import annotations

from collections.abc import Sequence

import jax.numpy as jnp

from .ilqr import Solution, Status
from .problem import time_grid  # noqa: F401  (re-exported)


def join_solutions(parts: Sequence[Solution]) -> Solution:
    """One :class:`Solution` in the multi-phase layout from solutions of consecutive phases.

    Part i+1 must start where part i ended, after the transition map (its ``x[0]`` is the
    post-transition state). The result has the controls, gains and feedforward steps of
    the parts one after another; states ``x`` = each part's states but its last, then the
    last part's final state; ``x_pre`` = each part's own pre-transition states followed by
    its end state (the pre-transition state of the next switch); the durations of all
    parts; cost = the sum of the parts' costs (each part's cost must then be what it
    contributes: its running, via and terminal terms); status ``CONVERGED`` only if every
    part converged (else the first other status); iterations summed; the other fields
    (regularisation, history) from the last part.
    """
    parts = list(parts)
    if not parts or not all(isinstance(p, Solution) for p in parts):
        raise TypeError("join_solutions needs a non-empty sequence of Solution objects")
    x_pre = []
    for p in parts[:-1]:
        x_pre.extend([p.x_pre, p.x[-1:]])
    x_pre.append(parts[-1].x_pre)
    statuses = jnp.stack([jnp.asarray(p.status) for p in parts])
    not_converged = statuses != Status.CONVERGED
    status = jnp.where(jnp.any(not_converged), statuses[jnp.argmax(not_converged)], Status.CONVERGED)
    cat = lambda field: jnp.concatenate([jnp.atleast_1d(getattr(p, field)) for p in parts])  # noqa: E731
    return parts[-1]._replace(
        u=cat("u"), gains=cat("gains"), feedforward=cat("feedforward"), durations=cat("durations"),
        x=jnp.concatenate([p.x[:-1] for p in parts] + [parts[-1].x[-1:]]),
        x_pre=jnp.concatenate(x_pre),
        cost=sum(jnp.asarray(p.cost) for p in parts),
        status=status.astype(jnp.asarray(parts[-1].status).dtype),
        iterations=sum(jnp.asarray(p.iterations) for p in parts))
