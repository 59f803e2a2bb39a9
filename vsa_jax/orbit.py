"""Feedback gains that stabilise a periodic hybrid plan (gaits: one cycle repeated).

The iLQR gains of a one-cycle problem (``vsa_jax.ilqr.solve``) answer "how to reach
the end of *this* cycle", and they do so for *time-based* switching: the linearised
transition at a switch is the Jacobian Gamma = dDelta/dx of the impact map at the fixed
switching time (4.23)-(4.24). A gait executed on a real robot repeats the cycle, and its
switches are *events* (the foot reaches the ground, the leg reaches its rest length)
whose time moves with the state. Two corrections turn the one-cycle gains into gains
for the repeated, event-switched cycle:

1. Saltation matrices. With the event at the guard g(x) = 0 instead of a fixed time,
   a deviation dx^- before the switch maps to

       dx^+ = Xi dx^-,  Xi = DDelta + (f^+ - DDelta f^-) g_x' / (g_x' f^-)      (clock kept)

   when the controller after the switch is indexed by the time since the start of the
   cycle, and to

       dx^+ = Xi_r dx^-,  Xi_r = DDelta (I - f^- g_x' / (g_x' f^-))            (clock reset)

   when it is indexed by the time since the event (the controller is re-indexed to the
   phase the robot is actually in, its clock restarted at the event); f^-, f^+ are the
   vector fields just before and after the switch, DDelta the impact map's Jacobian.
   Xi_r f^- = 0: a deviation along the flow only changes when the event happens, which
   the reset clock absorbs.

2. The periodic Riccati equation. The value function at the end of the cycle is the
   per-cycle terminal cost plus the value of the next cycle, S_N = phi_xx + Xi_c' S_0
   Xi_c with Xi_c the saltation of the cycle's closing event (e.g. lift-off) onto the
   first phase. Iterating the backward pass (4.18)-(4.24) to the fixed point of S_0
   gives the gains of the infinite-horizon problem: the LQR of the cycle repeated for
   ever, which stabilises the orbit where the linearisation is stabilisable.

Only the second-order terms change; the first-order terms (and so the set of controls
that the box QP holds on their bounds) are those of the one-cycle problem at its
optimum. Everything is linearisation of the existing problem by autodiff; nothing is
model-specific.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .arraytypes import Array, ArrayLike, PyTree
from .ilqr import ILQROptions, Solution, Status, backward_pass, linearize
from .problem import HybridProblem


def saltation_matrix(transition_jacobian: ArrayLike, f_minus: Array, f_plus: ArrayLike, guard_gradient: ArrayLike,
                     *, clock_reset: bool = True) -> Array:
    """Saltation matrix of an event at the guard g(x) = 0 (module docstring, item 1).

    Args:
        transition_jacobian: DDelta (n, n) at x^- (identity for a continuous state).
        f_minus: the vector field x' (n,) just before the event (at x^-).
        f_plus: the vector field x' (n,) just after the event (at x^+ = Delta(x^-)).
        guard_gradient: g_x (n,) at x^-; the event is reached moving with g_x' f^- != 0.
        clock_reset: True: the controller after the event runs on the time since the event
            (Xi_r); False: on the time of the nominal switch (the classic Xi).

    Returns:
        (n, n) matrix mapping dx^- to dx^+.
    """
    rate = guard_gradient @ f_minus
    if clock_reset:
        n = f_minus.shape[0]
        return transition_jacobian @ (jnp.eye(n, dtype=f_minus.dtype) - jnp.outer(f_minus, guard_gradient) / rate)
    return transition_jacobian + jnp.outer(f_plus - transition_jacobian @ f_minus, guard_gradient) / rate


class PeriodicGains(NamedTuple):
    """Result of ``periodic_gains``.

    Attributes:
        gains: (N, m, n) feedback gains L of the repeated cycle.
        S0: (n, n) value Hessian at the start of the cycle (the fixed point).
        saltations: (K + 1, n, n), the switch matrices used (the K phase switches, then
            the cycle's closing event).
        cycles: backward passes run.
        residual: relative change of S0 in the last one (converged when <= tol).
        converged: residual <= tol and everything finite (status == CONVERGED).
        status: () int32 ``vsa_jax.ilqr.Status`` code: ``CONVERGED`` when the fixed
            point of S0 was reached to ``tol``, ``NON_FINITE`` when S0 or the gains are not
            finite (the iteration diverged), ``MAX_ITER`` when ``max_cycles`` backward
            passes ran out first.
    """

    gains: jax.Array
    S0: jax.Array
    saltations: jax.Array
    cycles: jax.Array
    residual: jax.Array
    converged: jax.Array
    status: jax.Array


def _event_matrix(phase_before, phase_after, transition, guard, x_minus, u_minus, u_plus,
                  params, clock_reset):
    n = x_minus.shape[0]
    if transition is None:
        x_plus, D = x_minus, jnp.eye(n, dtype=x_minus.dtype)
    else:
        x_plus, D = transition(x_minus, params), jax.jacfwd(transition)(x_minus, params)
    if guard is None:  # a time-based switch: the impact map's own Jacobian
        return D
    f_minus = phase_before.dynamics(x_minus, u_minus, params)
    f_plus = phase_after.dynamics(x_plus, u_plus, params)
    return saltation_matrix(D, f_minus, f_plus, jax.grad(guard)(x_minus, params), clock_reset=clock_reset)


def periodic_gains(problem: HybridProblem, solution: Solution, params: PyTree, guards: Sequence[Callable | None],
                   cycle_map: Callable | None = None, *, clock_reset: bool = True,
                   options: ILQROptions = ILQROptions(), max_cycles: int = 200, tol: float = 1e-10,
                   durations: ArrayLike | None = None) -> PeriodicGains:
    """Feedback gains of the plan ``solution`` repeated as a periodic, event-switched cycle.

    Args:
        problem: the one-cycle HybridProblem the plan solves (its last phase is followed by
            the first phase of the next cycle).
        solution: a converged ``vsa_jax.ilqr.Solution`` (or anything with u, x,
            x_pre and durations) of ``problem``.
        params: the problem's parameter pytree.
        guards: K + 1 entries, one per phase end (the last one closes the cycle): the guard
            ``g(x, params)`` of the event that ends the phase (g > 0 inside the phase,
            crossing 0 at its end), or None where the switch is time-based.
        cycle_map: the impact map from the end of the last phase onto the next cycle's
            first phase (e.g. lift-off), None for identity.
        clock_reset: the controller is re-indexed at every event (time since the event);
            False: indexed by the time since the start of the cycle.
        options: solver options of the backward pass (bounds handling, QP iterations).
        max_cycles: the fixed-point iteration of S0 stops after at most this many
            backward passes.
        tol: relative tolerance: the iteration stops earlier once
            ||S0_new - S0|| <= tol ||S0_new|| (Frobenius norms).
        durations: phase durations (default ``solution.durations``).

    Returns:
        ``PeriodicGains``. Diverging S0 (an orbit the linearisation cannot stabilise)
        shows as status ``NON_FINITE`` (converged False).
    """
    if len(guards) != problem.num_phases:
        raise ValueError(f"guards must have one entry per phase end ({problem.num_phases}), got {len(guards)}")
    n, m, N, K = problem.state_dim, problem.control_dim, problem.num_steps, problem.num_phases - 1
    durations = solution.durations if durations is None else durations
    arrays = {"solution.u": (solution.u, (N, m)), "solution.x": (solution.x, (N + 1, n)),
              "solution.x_pre": (solution.x_pre, (K, n)), "durations": (durations, (K + 1,))}
    checked = {}
    for name, (value, shape) in arrays.items():
        arr = jnp.asarray(value, dtype=jnp.float64)
        if arr.shape != shape:
            raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
        if not bool(jnp.all(jnp.isfinite(arr))):
            raise ValueError(f"{name} contains non-finite values")
        checked[name] = arr
    if bool(jnp.any(checked["durations"] <= 0)):
        raise ValueError(f"durations must be positive, got {np.asarray(checked['durations']).tolist()}")
    if int(max_cycles) < 1:
        raise ValueError(f"max_cycles must be >= 1, got {max_cycles}")
    return _periodic_gains(problem, tuple(guards), cycle_map, bool(clock_reset), options, int(max_cycles),
                           checked["solution.x"], checked["solution.x_pre"], checked["solution.u"], params,
                           checked["durations"], tol)


def _periodic_gains_impl(problem, guards, cycle_map, clock_reset, options, max_cycles, x, x_pre, u, params,
                         durations, tol):
    d = linearize(problem, x, x_pre, u, params, durations)
    phases = problem.phases
    offsets = problem.offsets
    mats = []
    for j in range(problem.num_phases - 1):
        last, first = offsets[j] + phases[j].num_steps - 1, offsets[j + 1]
        mats.append(_event_matrix(phases[j], phases[j + 1], phases[j].transition, guards[j], x_pre[j],
                                  u[last], u[first], params, clock_reset))
    closing = _event_matrix(phases[-1], phases[0], cycle_map, guards[-1], x[-1], u[-1], u[0], params,
                            clock_reset)
    mats.append(closing)
    salt = jnp.stack(mats)
    d = d._replace(Gamma=salt[:-1])
    zeros = jnp.zeros_like(u)

    def cond(c):
        k, _, res, _ = c
        return (k == 0) | ((k < max_cycles) & (res > tol) & jnp.isfinite(res))

    def body(c):
        k, S0, _, _ = c
        # the next cycle's value, mapped through the closing event, ends this one
        bw = backward_pass(problem, d._replace(phi_xx=d.phi_xx + closing.T @ S0 @ closing), u, zeros,
                           jnp.asarray(0.0, u.dtype), options)
        S_new = bw.S0
        res = jnp.linalg.norm(S_new - S0) / jnp.maximum(jnp.linalg.norm(S_new), 1e-300)
        return k + 1, S_new, res, bw.gains

    n, m, N = problem.state_dim, problem.control_dim, problem.num_steps
    init = (jnp.asarray(0), jnp.zeros((n, n), u.dtype), jnp.asarray(jnp.inf, u.dtype),
            jnp.zeros((N, m, n), u.dtype))
    k, S0, res, gains = jax.lax.while_loop(cond, body, init)
    finite = jnp.isfinite(res) & jnp.all(jnp.isfinite(gains)) & jnp.all(jnp.isfinite(S0))
    ok = (res <= tol) & finite
    status = jnp.where(~finite, Status.NON_FINITE, jnp.where(ok, Status.CONVERGED, Status.MAX_ITER))
    return PeriodicGains(gains, S0, salt, k, res, ok, status.astype(jnp.int32))


_periodic_gains = jax.jit(_periodic_gains_impl, static_argnums=(0, 1, 2, 3, 4, 5))
