"""Central finite differences shared by the model tests (the oracle for autodiff)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np


@functools.cache
def _perturbed(fun, argnum, nargs):
    def g(z, *args):
        return fun(*args[:argnum], z, *args[argnum + 1 :])

    return jax.jit(jax.vmap(g, in_axes=(0,) + (None,) * nargs))


def central_jacobian(fun, argnum, *args, eps=1e-6):
    """Central differences of fun(*args) w.r.t. args[argnum], (m, n); compiled once per fun."""
    z = args[argnum]
    steps = eps * jnp.eye(z.shape[0])
    batched = _perturbed(fun, argnum, len(args))
    return np.asarray((batched(z + steps, *args) - batched(z - steps, *args)) / (2 * eps)).T
