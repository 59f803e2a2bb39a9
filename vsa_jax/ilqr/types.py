"""The solver's result and intermediate types (all pytrees: they vmap, save and load)."""

from __future__ import annotations

from typing import NamedTuple

import jax

from .constraints import Multipliers

__all__ = ["BackwardResult", "Derivatives", "History", "LineSearchResult", "Solution"]


class History(NamedTuple):
    """Per-iteration record, fixed size ``max_iter`` (NaN after the last iteration)."""

    cost: jax.Array  # cost after the iteration
    mu: jax.Array  # regularisation used in the iteration
    alpha: jax.Array  # accepted step size (NaN if rejected)
    expected: jax.Array  # expected reduction of the accepted (or best) step
    actual: jax.Array  # actual reduction
    accepted: jax.Array  # bool
    max_gap: jax.Array = 0.0  # largest defect after the iteration (0 in single shooting)
    stationarity: jax.Array = float("nan")  # the stationarity measure at the iteration's start


class Solution(NamedTuple):
    """Result of :func:`solve` (a pytree: it vmaps and saves).

    u: (N, m) optimal controls. x: (N+1, n) states (post-transition at phase starts).
    x_pre: (K, n) pre-transition states. gains: (N, m, n) feedback gains L. feedforward:
    (N, m) last feedforward step l. cost: J (4.9) of (x, x_pre, u). status:
    :class:`Status` code. iterations: iterations run. mu: final regularisation.
    durations: (K+1,) phase durations used. history: :class:`History`. max_gap: the
    largest defect |F(x_k, u_k) - x_{k+1}| or |Delta_j(x^-_j) - x^+_{j+1}| of the
    returned trajectory (any component; 0 in single shooting, where x is the rollout
    of u, and below :data:`GAP_TOL` whenever a multiple-shooting solve converged).
    stationarity: the first-order optimality measure of the returned trajectory
    (:func:`vsa_jax.ilqr.stopping.stationarity`; at most ``ILQROptions.tol`` when the
    solve converged), NaN where it was not evaluated there (a solve that stopped right
    after a step with ``final_gains=False``, or one that ran no iteration).
    constraint_violation: the largest |h| and max(g, 0) of the problem's path, via and
    terminal constraints along the returned trajectory (0 for a problem without them; at
    most ``ILQROptions.constraint_tol`` when the solve converged). multipliers: the
    :class:`~vsa_jax.ilqr.constraints.Multipliers` of those constraints (None without
    them); for a converged solve the gradient of the Lagrangian J + sum lambda' h + sum
    mu' g vanishes on the free controls.
    """

    u: jax.Array
    x: jax.Array
    x_pre: jax.Array
    gains: jax.Array
    feedforward: jax.Array
    cost: jax.Array
    status: jax.Array
    iterations: jax.Array
    mu: jax.Array
    durations: jax.Array
    history: History
    max_gap: jax.Array = 0.0
    stationarity: jax.Array = float("nan")
    constraint_violation: jax.Array = 0.0
    multipliers: Multipliers | None = None


class Derivatives(NamedTuple):
    """Local model of the problem about a trajectory (all flat over the N steps)."""

    A: jax.Array  # (N, n, n)
    B: jax.Array  # (N, n, m)
    lx: jax.Array  # (N, n)     running-cost derivatives, already multiplied by dt
    lu: jax.Array  # (N, m)
    lxx: jax.Array  # (N, n, n)
    luu: jax.Array  # (N, m, m)
    lux: jax.Array  # (N, m, n)
    Gamma: jax.Array  # (K, n, n)  transition Jacobians (4.13)
    psi_x: jax.Array  # (K, n)     via-point cost derivatives at x^-
    psi_xx: jax.Array  # (K, n, n)
    phi_x: jax.Array  # (n,)       terminal cost derivatives
    phi_xx: jax.Array  # (n, n)


class BackwardResult(NamedTuple):
    """What the line search needs of a backward pass. The gap terms are None in single
    shooting; with gaps the expected change of a step alpha is

        alpha (dV1 + gap1) + alpha^2 dV2 + (2 alpha - alpha^2) gap2
            - (1 - alpha) (sum_k dx_next(k)' Sf_k + sum_j dx^+_j' St_j)

    (dx the deviation of the new trajectory's nodes from the current ones), the change
    of the quadratic model along the step, exact on linear-quadratic problems."""

    feedforward: jax.Array  # l (N, m)
    gains: jax.Array  # L (N, m, n)
    dV1: jax.Array  # sum_k l' g            (expected change is alpha dV1 + alpha^2 dV2)
    dV2: jax.Array  # sum_k 1/2 l' H l
    ok: jax.Array  # all gains finite
    S0: jax.Array  # (n, n) value Hessian at step 0 (after the recursion)
    s0: jax.Array  # (n,)   value gradient at step 0
    gap1: jax.Array | None = None  # sum_k s_{k+1}' f_k + sum_j s^+_j' t_j
    gap2: jax.Array | None = None  # sum_k 1/2 f_k' S_{k+1} f_k + sum_j 1/2 t_j' S^+_j t_j
    Sf: jax.Array | None = None  # (N, n) S_{k+1} f_k, the value Hessian at the next node times the gap
    St: jax.Array | None = None  # (K, n) S^+_j t_j at every switch
    gradient: jax.Array | None = None  # (N, m) dJ/du_k, the exact first-order gradient (fixed controls)
    costates: jax.Array | None = None  # (N, n) dJ/dx at the state step k produces (x_pre at a phase end)
    switch_costates: jax.Array | None = None  # (K, n) dJ/dx^+ at the post-transition states


class LineSearchResult(NamedTuple):
    x: jax.Array
    x_pre: jax.Array
    u: jax.Array
    cost: jax.Array
    alpha: jax.Array
    expected: jax.Array  # expected reduction (positive) for the chosen alpha
    accepted: jax.Array
