"""The Levenberg-Marquardt regularisation schedule of the backward pass.

mu is added to the (eigenvalue-clamped) control Hessian of every stage (2.30). It follows
the schedule of Tassa, Erez & Todorov (2012): after a successful iteration it shrinks
geometrically, faster on repeated success (the factor dmu compounds); after a failure it
grows the same way; below ``mu_min`` it is set to zero, above ``mu_max`` the solver gives
up (``Status.REGULARISATION_LIMIT``). Which iterations count as a success is decided by
the step length (as in Crocoddyl): only a long accepted step shows the local model is
trusted enough to regularise less; a short one asks for more.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..arraytypes import Array
from .options import ILQROptions

__all__ = ["lower_mu", "raise_mu", "schedule_mu"]


def raise_mu(mu: Array, dmu: Array, options: ILQROptions) -> tuple[Array, Array]:
    """(mu, dmu) after a failure: dmu = max(dmu f, f), mu = max(mu dmu, mu_min)."""
    f = options.mu_factor
    dmu_bad = jnp.maximum(dmu * f, f)
    return jnp.maximum(mu * dmu_bad, options.mu_min), dmu_bad


def lower_mu(mu: Array, dmu: Array, options: ILQROptions) -> tuple[Array, Array]:
    """(mu, dmu) after a success: dmu = min(dmu / f, 1 / f), mu = mu dmu (0 below mu_min)."""
    f = options.mu_factor
    dmu_ok = jnp.minimum(dmu / f, 1.0 / f)
    mu_ok = mu * dmu_ok
    return jnp.where(mu_ok < options.mu_min, 0.0, mu_ok), dmu_ok


def schedule_mu(mu: Array, dmu: Array, good: Array, bad: Array, options: ILQROptions) -> tuple[Array, Array]:
    """(mu, dmu) for the next iteration: lowered if ``good``, raised if ``bad``, else kept."""
    mu_ok, dmu_ok = lower_mu(mu, dmu, options)
    mu_bad, dmu_bad = raise_mu(mu, dmu, options)
    new_mu = jnp.where(good, mu_ok, jnp.where(bad, mu_bad, mu))
    new_dmu = jnp.where(good, dmu_ok, jnp.where(bad, dmu_bad, dmu))
    return new_mu, new_dmu
