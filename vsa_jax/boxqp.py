"""Box-constrained quadratic programme of one backward-pass step ("box-DDP").

    minimise_du  1/2 du' H du + g' du   subject to  lo <= du <= hi

solved by projected Newton (Bertsekas 1982, as used by Tassa, Mansard & Todorov 2014):
each iteration splits the controls into *clamped* ones (at a bound with the gradient
pushing outwards) and *free* ones, takes a Newton step on the free subspace and a
projected Armijo line search. The gains of the box-DDP backward pass then live on the
free subspace: L = -[H_ff^-1 G_f ; 0].

The iteration count is fixed (static) so the solver runs unchanged under ``vmap`` and
inside ``lax.scan``; once converged an iteration is a no-op (the Newton step is zero).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .smallmat import inverse_spd

_ARMIJO = 0.1
_STEPS = 0.5 ** jnp.arange(10.0)


def free_subspace_inverse(H, free):
    """H_ff^-1 embedded in an (m, m) matrix with zeros on clamped rows and columns.

    Clamped rows/columns are replaced by the identity before inverting so the matrix stays
    SPD and the free block of the inverse is exactly (H_ff)^-1.
    """
    ff = jnp.outer(free, free)
    masked = jnp.where(ff, H, 0.0) + jnp.diag(jnp.where(free, 0.0, 1.0))
    return jnp.where(ff, inverse_spd(masked), 0.0)


def _clamped(x, grad, lo, hi):
    return ((x <= lo) & (grad > 0.0)) | ((x >= hi) & (grad < 0.0))


def solve_box_qp(H, g, lo, hi, x0, iterations: int = 8):
    """Projected-Newton solution of the box QP above.

    Args:
        H: (m, m) symmetric positive definite. g: (m,). lo, hi: (m,) bounds (lo <= hi,
            +-inf allowed). x0: (m,) warm start. iterations: static iteration count.

    Returns:
        (x, free, H_free_inv): the minimiser, the boolean free set at the solution and
        H_ff^-1 embedded as in :func:`free_subspace_inverse`.
    """

    def objective(x):
        return g @ x + 0.5 * x @ (H @ x)

    def newton_step(x, _):
        grad = g + H @ x
        free = ~_clamped(x, grad, lo, hi)
        dx = -free_subspace_inverse(H, free) @ grad
        candidates = jnp.clip(x + _STEPS[:, None] * dx, lo, hi)
        q0 = objective(x)
        q = jax.vmap(objective)(candidates)
        decrease_ok = q <= q0 + _ARMIJO * (candidates - x) @ grad
        first = jnp.argmax(decrease_ok)
        x_new = jnp.where(decrease_ok[first], candidates[first], x)
        return x_new, None

    x, _ = jax.lax.scan(newton_step, jnp.clip(x0, lo, hi), None, length=iterations)
    free = ~_clamped(x, g + H @ x, lo, hi)
    return x, free, free_subspace_inverse(H, free)
