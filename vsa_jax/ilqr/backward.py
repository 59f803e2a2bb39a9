"""The backward pass (4.18)-(4.24): the Riccati recursion with box-constrained steps.

The value function v_k(dx) = 1/2 dx' S_k dx + dx' s_k is propagated from the terminal
cost backwards, one ``lax.scan`` per phase, through the transition update (4.23)-(4.24)
at every switch. At each step the control update du = l + L dx solves the stage QP with
Levenberg-Marquardt regularisation and the eigenvalue clamp (2.30), either as a box QP
(default: :mod:`vsa_jax.boxqp`, gains on the free subspace) or the thesis' clamp.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..arraytypes import Array, ArrayLike
from ..boxqp import solve_box_qp
from ..problem import HybridProblem
from ..smallmat import clamp_eigenvalues, inverse_spd
from .options import BoundsMode, ILQROptions
from .types import BackwardResult, Derivatives

__all__ = ["backward_pass"]


def _control_step(H, g, G, lo, hi, l_warm, mu, bounds: BoundsMode, qp_iterations: int):
    """The per-step control update du = l + L dx for one stage."""
    m = H.shape[0]
    H_reg = clamp_eigenvalues(H) + mu * jnp.eye(m, dtype=H.dtype)
    if bounds is BoundsMode.BOX_QP and m == 1:
        # One control: the box QP's solution is the clipped Newton step, and the control
        # is free unless it sits on a bound.
        h = H_reg[0, 0]
        l_free = -g / h
        l = jnp.clip(l_free, lo, hi)
        free = (l_free > lo) & (l_free < hi)
        L = jnp.where(free[:, None], -G / h, 0.0)
    elif bounds is BoundsMode.BOX_QP:
        l, _free, H_inv = solve_box_qp(H_reg, g, lo, hi, l_warm, qp_iterations)
        L = -H_inv @ G
    else:
        H_inv = inverse_spd(H_reg)
        l_free = -H_inv @ g
        l = jnp.clip(l_free, lo, hi)
        clamped = (l_free < lo) | (l_free > hi)
        L = jnp.where(clamped[:, None], 0.0, -H_inv @ G)
    return l, L, H_reg


def _exact_step(H, g, G, lo, hi):
    """The unregularised step on the free subspace {lo < hi} (fixed controls: lo = hi = 0).

    Used for the adjoint problem of :mod:`vsa_jax.adjoint`, where H is the exact
    second-order model: a free block that is not positive definite means the solution is
    not a strict local minimum, and the step is NaN so that no gradient is made from it.
    """
    m = H.shape[0]
    free = lo < hi
    ff = jnp.outer(free, free)
    Hf = jnp.where(ff, 0.5 * (H + H.T), 0.0) + jnp.diag(jnp.where(free, 0.0, 1.0))
    if m == 1:
        positive = Hf[0, 0] > 0
    elif m == 2:
        positive = (Hf[0, 0] > 0) & (Hf[0, 0] * Hf[1, 1] - Hf[0, 1] * Hf[1, 0] > 0)
    else:
        positive = jnp.all(jnp.isfinite(jnp.linalg.cholesky(Hf)))
    H_inv = jnp.where(ff, inverse_spd(Hf), 0.0)
    H_inv = jnp.where(positive, H_inv, jnp.nan)
    return -H_inv @ g, -H_inv @ G, H


def _packed(pieces: list) -> tuple[Array, Callable]:
    """The per-step arrays ``pieces`` [(array (N, ...), shape), ...] as one (N, P) array
    and the function that splits one row of it back into the pieces. Inside a scan every
    separate array costs a slice (or an update) kernel per step, which on CPU costs more
    than the arithmetic of small matrices, so the recursion reads and writes one row."""
    N = pieces[0][0].shape[0]
    packed = jnp.concatenate([a.reshape(N, -1) for a, _ in pieces], axis=1)
    offsets = np.cumsum([0] + [int(np.prod(shape)) for _, shape in pieces])

    def unpack(row):
        return [row[offsets[i]:offsets[i + 1]].reshape(shape) for i, (_, shape) in enumerate(pieces)]

    return packed, unpack


def backward_pass(problem: HybridProblem, d: Derivatives, u: ArrayLike, l_warm: Array, mu: ArrayLike,
                  options: ILQROptions, *, exact: bool = False, box: tuple[Array, Array] | None = None,
                  gaps: tuple[Array, Array] | None = None, costates: bool = False) -> BackwardResult:
    """Riccati recursion with box-constrained steps; the value function is
    v_k(dx) = 1/2 dx' S_k dx + dx' s_k, S_N = phi_xx, s_N = phi_x.

    Across the switch at the end of phase j (going backwards):
    S^- = psi_xx + Gamma' S^+ Gamma, s^- = psi_x + Gamma' s^+ (4.23)-(4.24).

    Alongside runs the first-order part of the same recursion with the controls held
    fixed, the costates lambda_k = dJ/dx_k: lambda_N = phi_x, lambda_k = lx_k +
    A_k' lambda_{k+1}, lambda^- = psi_x + Gamma' lambda^+ at a switch. They give the exact
    gradient of the cost with respect to every control, dJ/du_k = lu_k + B_k' lambda_{k+1}
    (``BackwardResult.gradient``), which the stopping test and the adjoint use; with
    ``costates`` the result also holds the costates themselves.

    ``box`` = (lower, upper), each (N, m), replaces the step bounds problem.lower - u and
    problem.upper - u. With ``exact`` the steps are neither regularised nor projected:
    each solves the stage QP exactly on the controls with lower < upper and keeps the
    others at zero (:func:`_exact_step`), as the adjoint problem needs.

    ``gaps`` = (f (N, n), t (K, n)), the defects of a multiple-shooting trajectory
    (:func:`~vsa_jax.ilqr.shooting.defects`), makes the linear model dx_{k+1} = A dx_k +
    B du_k + f_k and dx^+ = Gamma dx^- + t: a full step closes them. The value at the next
    node is then taken where the step lands, so s_{k+1} becomes s_{k+1} + S_{k+1} f_k in
    g, s_k (and s^+ becomes s^+ + S^+ t at a switch), and the result carries the gap
    terms of the expected change (:class:`BackwardResult`). None (default): single
    shooting.
    """
    if box is None:
        box = (jnp.asarray(problem.lower) - u, jnp.asarray(problem.upper) - u)
    n, m = problem.state_dim, problem.control_dim
    pieces = [(d.A, (n, n)), (d.B, (n, m)), (d.lx, (n,)), (d.lu, (m,)), (d.lxx, (n, n)),
              (d.luu, (m, m)), (d.lux, (m, n)), (box[0], (m,)), (box[1], (m,)), (l_warm, (m,))]
    if gaps is not None:
        pieces.append((gaps[0], (n,)))
    packed, unpack = _packed(pieces)

    def body(carry, row):
        S, s, lam = carry
        A, B, lx, lu, lxx, luu, lux, lo, hi, lw, *fk = unpack(row)
        # With gaps, the value gradient where the step lands: f_k from x_{k+1}.
        Sf = S @ fk[0] if fk else None
        s_next = s if not fk else s + Sf
        SA = S @ A
        SB = S @ B
        H = luu + B.T @ SB
        G = lux + B.T @ SA
        g = lu + B.T @ s_next
        if exact:
            l, L, H_reg = _exact_step(H, g, G, lo, hi)
        else:
            l, L, H_reg = _control_step(H, g, G, lo, hi, lw, mu, options.bounds, options.qp_iterations)
        LH = L.T @ H
        S_new = lxx + A.T @ SA + LH @ L + L.T @ G + G.T @ L
        s_new = lx + A.T @ s_next + LH @ l + L.T @ g + G.T @ l
        gap_out = [] if not fk else [Sf, (s @ fk[0])[None], (0.5 * fk[0] @ Sf)[None]]
        out = jnp.concatenate([l, L.reshape(-1), lu + B.T @ lam, *([lam] if costates else []), *gap_out,
                               (l @ g)[None], (0.5 * l @ (H_reg @ l))[None]])
        return (0.5 * (S_new + S_new.T), s_new, lx + A.T @ lam), out

    carry, switch, outs, lam_plus = (d.phi_xx, d.phi_x, d.phi_x), [], [], []
    for j in reversed(range(problem.num_phases)):
        if j < problem.num_phases - 1:
            carry, terms = _through_switch(d, j, carry, None if gaps is None else gaps[1][j])
            switch.insert(0, terms)
            lam_plus.insert(0, carry[3])
            carry = carry[:3]
        carry, out = jax.lax.scan(body, carry, packed[problem.phase_slice(j)], reverse=True)
        outs.insert(0, out)
    return _result(problem, jnp.concatenate(outs), carry, switch, lam_plus, costates, gaps is not None)


def _through_switch(d: Derivatives, j: int, carry: tuple, t: Array | None) -> tuple[tuple, tuple | None]:
    """(S, s, lambda) from after the switch at the end of phase j to before it (4.23)-(4.24),
    returned with lambda^+ appended; with the transition defect ``t`` also its terms
    (S^+ t, s^+' t, 1/2 t' S^+ t) of the expected change."""
    S, s, lam = carry
    Gm = d.Gamma[j]
    terms = None
    if t is not None:
        St = S @ t
        terms = (St, s @ t, 0.5 * t @ St)
        s = s + St
    return (d.psi_xx[j] + Gm.T @ S @ Gm, d.psi_x[j] + Gm.T @ s, d.psi_x[j] + Gm.T @ lam, lam), terms


def _result(problem: HybridProblem, out: Array, carry: tuple, switch: list, lam_plus: list, costates: bool,
            gapped: bool) -> BackwardResult:
    """The :class:`BackwardResult` from the packed per-step outputs of the recursion."""
    n, m, N = problem.state_dim, problem.control_dim, problem.num_steps
    l = out[:, :m]
    L = out[:, m:m + m * n].reshape(N, m, n)
    o = m + m * n
    gradient = out[:, o:o + m]
    o += m
    fields = {}
    if costates:
        fields["costates"] = out[:, o:o + n]
        fields["switch_costates"] = jnp.stack(lam_plus) if lam_plus else jnp.zeros((0, n), out.dtype)
        o += n
    if gapped:
        zero = jnp.zeros((), out.dtype)
        fields.update(
            Sf=out[:, o:o + n],
            St=jnp.stack([a for a, _, _ in switch]) if switch else jnp.zeros((0, n), out.dtype),
            gap1=jnp.sum(out[:, o + n]) + sum((b for _, b, _ in switch), zero),
            gap2=jnp.sum(out[:, o + n + 1]) + sum((c for _, _, c in switch), zero))
    ok = jnp.all(jnp.isfinite(l)) & jnp.all(jnp.isfinite(L))
    return BackwardResult(l, L, jnp.sum(out[:, -2]), jnp.sum(out[:, -1]), ok, carry[0], carry[1],
                          gradient=gradient, **fields)
