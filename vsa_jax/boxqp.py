"""Box-constrained quadratic programme of one backward-pass step ("box-DDP").

    minimise_du  1/2 du' H du + g' du   subject to  lo <= du <= hi

solved by projected Newton (Bertsekas 1982, as used by Tassa, Mansard & Todorov 2014):
each iteration splits the controls into *clamped* ones (at a bound with the gradient
pushing outwards) and *free* ones, takes a Newton step on the free subspace and a
projected Armijo line search. The gains of the box-DDP backward pass then live on the
free subspace: L = -[H_ff^-1 G_f ; 0].

The iteration count is fixed (static) so the solver runs unchanged under ``vmap`` and
inside ``lax.scan``; once converged an iteration is a no-op (the Newton step is zero).

For m <= 2 (the brachiator, the acrobot) the QP is instead solved exactly by enumerating
the 3^m faces of the box: on each face (every control free, at its lower or at its upper
bound) the minimiser has a closed form; the best *feasible* face minimiser is the global
minimiser of the convex QP. That is branch-free, exact and cheaper than iterating.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from .smallmat import inverse_spd

_ARMIJO = 0.1
_STEPS = 0.5 ** np.arange(10.0)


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


ENUMERATE_MAX = 2


def _solve_by_enumeration(H, g, lo, hi):
    m = H.shape[0]
    faces = np.array(list(itertools.product((0, 1, 2), repeat=m)))  # 0 free, 1 lo, 2 hi
    free = jnp.asarray(faces == 0)
    fixed = jnp.where(faces == 1, lo, jnp.where(faces == 2, hi, 0.0))
    fixed_finite = jnp.all(jnp.isfinite(jnp.where(free, 0.0, fixed)), axis=1)
    fixed = jnp.where(jnp.isfinite(fixed), fixed, 0.0)

    def face_minimiser(free_f, fixed_f):
        # Free part solves H_ff x_f = -(g_f + H_fc x_c); clamped part sits on its bound.
        rhs = g + H @ jnp.where(free_f, 0.0, fixed_f)
        x_free = -free_subspace_inverse(H, free_f) @ rhs
        return jnp.where(free_f, x_free, fixed_f)

    cands = jax.vmap(face_minimiser)(free, fixed)
    feasible = fixed_finite & jnp.all((cands >= lo) & (cands <= hi), axis=1)
    values = cands @ g + 0.5 * jnp.einsum("ci,ij,cj->c", cands, H, cands)
    best = jnp.argmin(jnp.where(feasible, values, jnp.inf))
    x = cands[best]
    return x, free[best]


def solve_box_qp(H, g, lo, hi, x0, iterations: int = 8):
    """Projected-Newton solution of the box QP above.

    Args:
        H: (m, m) symmetric positive definite.
        g: (m,) linear term.
        lo: (m,) lower bounds (lo <= hi, -inf allowed).
        hi: (m,) upper bounds (+inf allowed).
        x0: (m,) warm start.
        iterations: static iteration count.

    Returns:
        (x, free, H_free_inv): the minimiser, the boolean free set at the solution and
        H_ff^-1 embedded as in ``free_subspace_inverse``.
    """

    if H.shape[0] <= ENUMERATE_MAX:
        x, free = _solve_by_enumeration(H, g, lo, hi)
        return x, free, free_subspace_inverse(H, free)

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
