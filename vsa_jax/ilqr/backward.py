"""The backward pass (4.18)-(4.24): the Riccati recursion with box-constrained steps.

The value function v_k(dx) = 1/2 dx' S_k dx + dx' s_k is propagated from the terminal
cost backwards, one ``lax.scan`` per phase, through the transition update (4.23)-(4.24)
at every switch. At each step the control update du = l + L dx solves the stage QP with
Levenberg-Marquardt regularisation and the eigenvalue clamp (2.30), either as a box QP
(default: :mod:`vsa_jax.boxqp`, gains on the free subspace) or the thesis' clamp.
"""

from __future__ import annotations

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


def backward_pass(problem: HybridProblem, d: Derivatives, u: ArrayLike, l_warm: Array, mu: ArrayLike,
                  options: ILQROptions, *, exact: bool = False, box: tuple[Array, Array] | None = None,
                  gaps: tuple[Array, Array] | None = None) -> BackwardResult:
    """Riccati recursion with box-constrained steps; the value function is
    v_k(dx) = 1/2 dx' S_k dx + dx' s_k, S_N = phi_xx, s_N = phi_x.

    Across the switch at the end of phase j (going backwards):
    S^- = psi_xx + Gamma' S^+ Gamma, s^- = psi_x + Gamma' s^+ (4.23)-(4.24).

    ``box`` = (lower, upper), each (N, m), replaces the step bounds problem.lower - u and
    problem.upper - u. With ``exact`` the steps are neither regularised nor projected:
    each solves the stage QP exactly on the controls with lower < upper and keeps the
    others at zero (:func:`_exact_step`), as the adjoint problem needs.

    ``gaps`` = (f (N, n), t (K, n)), the defects of a multiple-shooting trajectory
    (:func:`defects`), makes the linear model dx_{k+1} = A dx_k + B du_k + f_k and
    dx^+ = Gamma dx^- + t: a full step closes them. The value at the next node is then
    taken where the step lands, so s_{k+1} becomes s_{k+1} + S_{k+1} f_k in
    g, s_k (and s^+ becomes s^+ + S^+ t at a switch), and the result carries the gap
    terms of the expected change (:class:`BackwardResult`). None (default): single
    shooting.
    """
    if box is None:
        lower = jnp.asarray(problem.lower) - u
        upper = jnp.asarray(problem.upper) - u
    else:
        lower, upper = box
    n, m = problem.state_dim, problem.control_dim
    N = problem.num_steps
    # All per-step inputs travel as one row of a packed (N, P) array and all outputs as
    # one packed row: inside a scan every separate array costs a slice (or an update)
    # kernel per step, which on CPU costs more than the arithmetic of small matrices.
    pieces = [(d.A, (n, n)), (d.B, (n, m)), (d.lx, (n,)), (d.lu, (m,)), (d.lxx, (n, n)),
              (d.luu, (m, m)), (d.lux, (m, n)), (lower, (m,)), (upper, (m,)), (l_warm, (m,))]
    if gaps is not None:
        f, t = gaps
        pieces.append((f, (n,)))
    packed = jnp.concatenate([a.reshape(N, -1) for a, _ in pieces], axis=1)
    offsets = np.cumsum([0] + [int(np.prod(shape)) for _, shape in pieces])

    def unpack(row):
        return [row[offsets[i]:offsets[i + 1]].reshape(shape) for i, (_, shape) in enumerate(pieces)]

    def body(carry, row):
        S, s = carry
        if gaps is None:
            A, B, lx, lu, lxx, luu, lux, lo, hi, lw = unpack(row)
            s_next = s
        else:
            A, B, lx, lu, lxx, luu, lux, lo, hi, lw, fk = unpack(row)
            Sf = S @ fk
            s_next = s + Sf  # the value gradient where the step lands, f_k from x_{k+1}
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
        S_new = 0.5 * (S_new + S_new.T)
        gap_out = [] if gaps is None else [Sf, (s @ fk)[None], (0.5 * fk @ Sf)[None]]
        out = jnp.concatenate([l, L.reshape(-1), *gap_out, (l @ g)[None], (0.5 * l @ (H_reg @ l))[None]])
        return (S_new, s_new), out

    S, s = d.phi_xx, d.phi_x
    outs, switch = [], []
    for j in reversed(range(problem.num_phases)):
        if j < problem.num_phases - 1:
            Gm = d.Gamma[j]
            if gaps is not None:
                St = S @ t[j]
                switch.insert(0, (St, s @ t[j], 0.5 * t[j] @ St))
                s = s + St
            S = d.psi_xx[j] + Gm.T @ S @ Gm
            s = d.psi_x[j] + Gm.T @ s
        (S, s), out = jax.lax.scan(body, (S, s), packed[problem.phase_slice(j)], reverse=True)
        outs.insert(0, out)
    out = jnp.concatenate(outs)
    l = out[:, :m]
    L = out[:, m:m + m * n].reshape(N, m, n)
    dV1, dV2 = jnp.sum(out[:, -2]), jnp.sum(out[:, -1])
    ok = jnp.all(jnp.isfinite(l)) & jnp.all(jnp.isfinite(L))
    if gaps is None:
        return BackwardResult(l, L, dV1, dV2, ok, S, s)
    o = m + m * n
    zero = jnp.zeros((), out.dtype)
    St = jnp.stack([a for a, _, _ in switch]) if switch else jnp.zeros((0, n), out.dtype)
    gap1 = jnp.sum(out[:, o + n]) + sum((b for _, b, _ in switch), zero)
    gap2 = jnp.sum(out[:, o + n + 1]) + sum((c for _, _, c in switch), zero)
    return BackwardResult(l, L, dV1, dV2, ok, S, s, gap1=gap1, gap2=gap2, Sf=out[:, o:o + n], St=St)
