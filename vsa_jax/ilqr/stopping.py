"""When the iterations stop, and with which :class:`~vsa_jax.ilqr.status.Status`."""

from __future__ import annotations

import jax.numpy as jnp

from ..arraytypes import Array
from .options import ILQROptions
from .status import Status

__all__ = ["stop_status"]


def stop_status(converged: Array, accepted: Array, mu: Array, iteration: Array, options: ILQROptions) -> Array:
    """The status after an iteration: ``CONVERGED`` if it converged, ``REGULARISATION_LIMIT``
    if no step was accepted and mu exceeds ``mu_max``, ``MAX_ITER`` at the iteration limit,
    else ``RUNNING``."""
    return jnp.where(
        converged, Status.CONVERGED,
        jnp.where(~accepted & (mu > options.mu_max), Status.REGULARISATION_LIMIT,
                  jnp.where(iteration >= options.max_iter, Status.MAX_ITER, Status.RUNNING)))
