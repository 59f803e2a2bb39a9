"""Small dense linear algebra for the per-step control Hessians (m <= 4 typically).

Inside a ``lax.scan`` step every LAPACK call costs on the order of a microsecond of
dispatch on CPU, more than the arithmetic of a 2x2 solve.
So for small m we unroll the algebra into scalar operations that XLA fuses, and fall back
to LAPACK only for larger matrices.
"""

from __future__ import annotations

import jax.numpy as jnp

from .arraytypes import Array, ArrayLike

UNROLL_MAX = 4


def inverse_spd(H: Array) -> Array:
    """Inverse of a symmetric positive-definite (m, m) matrix.

    Unrolled Gauss-Jordan elimination without pivoting for m <= UNROLL_MAX (pivoting is
    unnecessary for SPD matrices: every pivot is a Schur complement, hence positive).
    The input is not checked: a zero pivot gives non-finite entries; an indefinite input
    with non-zero pivots gives its ordinary inverse. Callers check definiteness themselves.
    """
    m = H.shape[-1]
    if m == 1:
        return 1.0 / H
    if m > UNROLL_MAX:
        return jnp.linalg.inv(H)
    a = [[H[i, j] for j in range(m)] for i in range(m)]
    e = [[jnp.asarray(1.0 if i == j else 0.0, H.dtype) for j in range(m)] for i in range(m)]
    for p in range(m):
        inv_piv = 1.0 / a[p][p]
        a[p] = [v * inv_piv for v in a[p]]
        e[p] = [v * inv_piv for v in e[p]]
        for i in range(m):
            if i == p:
                continue
            f = a[i][p]
            a[i] = [vi - f * vp for vi, vp in zip(a[i], a[p])]
            e[i] = [vi - f * vp for vi, vp in zip(e[i], e[p])]
    return jnp.stack([jnp.stack(row) for row in e])


def clamp_eigenvalues(H: ArrayLike, floor: float = 0.0) -> Array:
    """V max(Lambda, floor max|Lambda|) V' for symmetric H: the eigenvalue clamp of (2.30).

    With ``floor = 0`` (the backward pass) negative eigenvalues become zero: the nearest
    positive semi-definite matrix. A ``floor`` in (0, 1) raises every eigenvalue to at
    least that fraction of the largest magnitude, which makes H positive definite with a
    condition number of at most 1 / floor (the curvature model of a Newton step on an
    outer variable, :mod:`vsa_jax.outer`); a zero matrix stays zero. H may be a NumPy or
    a JAX (m, m) matrix (only its symmetric part is used); the result is a JAX array.
    Closed form for m <= 2 (spectral projectors of a 2x2 matrix), ``eigh`` otherwise.
    """
    if not 0.0 <= floor < 1.0:
        raise ValueError(f"floor must lie in [0, 1), got {floor!r}")
    H = jnp.asarray(H)
    m = H.shape[-1]
    if m == 1:
        return jnp.maximum(H, floor * jnp.abs(H)) if floor else jnp.maximum(H, 0.0)
    if m == 2:
        a, b, c = H[0, 0], 0.5 * (H[0, 1] + H[1, 0]), H[1, 1]
        mean = 0.5 * (a + c)
        radius = jnp.hypot(0.5 * (a - c), b)  # no under- or overflow of the squares
        lam1, lam2 = mean + radius, mean - radius
        low = floor * (jnp.abs(mean) + radius) if floor else 0.0  # floor * max |lambda|
        eye = jnp.eye(2, dtype=H.dtype)
        sym = jnp.array([[a, b], [b, c]])
        # Projector onto the eigenvector of lam1: (H - lam2 I) / (lam1 - lam2).
        safe = jnp.where(radius > 0.0, 2.0 * radius, 1.0)
        p1 = (sym - lam2 * eye) / safe
        p2 = eye - p1
        split = jnp.maximum(lam1, low) * p1 + jnp.maximum(lam2, low) * p2
        return jnp.where(radius > 1e-300, split, jnp.maximum(mean, low) * eye)
    w, v = jnp.linalg.eigh(0.5 * (H + H.T))
    low = floor * jnp.max(jnp.abs(w)) if floor else 0.0
    return (v * jnp.maximum(w, low)) @ v.T
