"""Box-constrained quadratic programme of one backward-pass step ("box-DDP").

    minimise_du  1/2 du' H du + g' du   subject to  lo <= du <= hi

solved by a primal active-set Newton method (the structure of Bertsekas' projected
Newton, 1982, as used for box-DDP by Tassa, Mansard & Todorov 2014, with an exact step
length): each iteration splits the controls into *clamped* ones (at a bound with the
gradient pushing outwards) and *free* ones, takes the Newton step on the free subspace and
follows it up to the first bound it meets (the ratio test), where that control stops.
Along a Newton step the quadratic decreases monotonically up to the full step, so no line
search is needed, and stopping at the first bound makes progress however ill-conditioned
H is: a backtracking search on the projected arc stalls when the Newton step crosses a
nearby bound at a tiny fraction of its length. Free controls that sit on a bound while
the Newton step points out of the box are clamped and the step recomputed, so a step
never starts with length zero. The gains of the box-DDP backward pass then live on the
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

from .arraytypes import Array, ArrayLike
from .smallmat import inverse_spd


def free_subspace_inverse(H: ArrayLike, free: ArrayLike) -> Array:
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


def solve_box_qp(H: Array, g: ArrayLike, lo: ArrayLike, hi: ArrayLike, x0: ArrayLike,
                 iterations: int = 8) -> tuple[Array, Array, Array]:
    """Active-set Newton solution of the box QP above (module docstring).

    Args:
        H: (m, m) symmetric positive definite.
        g: (m,) linear term.
        lo: (m,) lower bounds (lo <= hi, -inf allowed).
        hi: (m,) upper bounds (+inf allowed).
        x0: (m,) warm start.
        iterations: static iteration count; each adds at most one bound to the active
            set (and may release several), so ``m`` plus a few reach the minimiser from a
            cold start, and a warm start from a nearby solution needs one or two.

    Returns:
        (x, free, H_free_inv): the minimiser, the boolean free set at the solution and
        H_ff^-1 embedded as in ``free_subspace_inverse``.
    """

    if H.shape[0] <= ENUMERATE_MAX:
        x, free = _solve_by_enumeration(H, g, lo, hi)
        return x, free, free_subspace_inverse(H, free)

    m = H.shape[0]

    def blocked(x, free, dx):
        # free controls on a bound whose Newton step leaves the box: they cannot move
        return free & (((x <= lo) & (dx < 0.0)) | ((x >= hi) & (dx > 0.0)))

    def direction(x, grad):
        """The Newton step on the free subspace, controls that block it clamped (at most m
        rounds; almost always none)."""
        free = ~_clamped(x, grad, lo, hi)
        dx = -free_subspace_inverse(H, free) @ grad

        def more(carry):
            free, dx, k = carry
            return jnp.any(blocked(x, free, dx)) & (k < m)

        def clamp(carry):
            free, dx, k = carry
            free = free & ~blocked(x, free, dx)
            return free, -free_subspace_inverse(H, free) @ grad, k + 1

        free, dx, _ = jax.lax.while_loop(more, clamp, (free, dx, 0))
        return free, dx

    def newton_step(x, _):
        free, dx = direction(x, g + H @ x)
        # ratio test: the fraction of the step at which each free control meets a bound
        bound = jnp.where(dx > 0.0, hi, lo)
        moving = free & (dx != 0.0)
        t_hit = jnp.where(moving, (bound - x) / jnp.where(moving, dx, 1.0), jnp.inf)
        t = jnp.minimum(1.0, jnp.min(t_hit))
        # the controls that meet their bound at t land on it exactly, not a rounding inside
        x_new = jnp.where(moving & (t_hit <= t), bound, x + t * dx)
        return jnp.clip(x_new, lo, hi), None

    x, _ = jax.lax.scan(newton_step, jnp.clip(x0, lo, hi), None, length=iterations)
    free = ~_clamped(x, g + H @ x, lo, hi)
    return x, free, free_subspace_inverse(H, free)
