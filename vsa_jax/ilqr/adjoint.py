"""Reverse-mode gradients of a converged solve by the implicit function theorem.

At a converged solution the controls u* satisfy the optimality conditions of the hybrid
problem: the gradient of the composite cost J(u; theta) (4.9) with respect to every free
control vanishes, and the controls on a bound stay there. theta = (x0, params,
durations). Differentiating these conditions gives the sensitivity of the solution

    du*/dtheta = -H^-1 d(grad_u J)/dtheta     (free controls; zero for bound ones)

where H is the Hessian of J on the free controls. A vector-Jacobian product therefore
needs one linear solve with H, which is the *adjoint problem*: a time-varying LQR about
the solution whose stage costs are the second derivatives of the Lagrangian

    r_k dt + nu_{k+1}' x_{k+1}(x_k, u_k)      (nu_k = dJ/dx_k, the costates)

— the dynamics' curvature included, not the Gauss-Newton part only — whose transition
maps add nu^+' Delta_j(x^-) to the via costs, whose linear terms are minus the
cotangents of the trajectory, and whose bound controls are held at zero. It is solved by
the solver's own Riccati recursion (:func:`vsa_jax.backward_pass` with ``exact``),
phase by phase through the transitions, and one linear forward sweep (the tangent of the
solver's hybrid simulator along the adjoint feedback law) gives w = H^-1 v, v being the
gradient of the loss with respect to the controls through the rollout. The costates come
from the same recursion, as its first-order part with every control held. With w, the
whole product is the gradient with respect to theta of one scalar

    Psi(theta) = <x_bar, x(u*, theta)> + <u_bar, u*> + c_bar J(u*, theta) - D_u J(u*, theta)[w]

taken by JAX through one rollout (the c_bar term is the envelope theorem: dJ*/dtheta is
the partial derivative at fixed u*). Cost: about one solver iteration (a linearisation
with second derivatives, one backward and one forward sweep, one differentiated
rollout); memory does not depend on how many iterations the solve took.

Honest answers: the product is NaN — never a silently wrong number — unless the point is
a verified strict local minimum. Before it returns a gradient the adjoint checks, at the
solution, that the solve converged (``Solution.status`` is ``CONVERGED``), that the
solution is stationary (its own costates give the projected gradient of
:func:`vsa_jax.ilqr.stopping.stationarity`, which must be within ``ILQROptions.tol``),
that the Hessian on the free controls is positive definite, that the adjoint solve is
finite, and that the loss does not depend on ``gains``, ``feedforward``, ``mu``,
``max_gap``, ``stationarity`` or ``history``, which are not differentiated. Where a check
fails, the gradient is NaN and a ``RuntimeWarning`` names the reason
(:class:`GradientCheck`); :func:`gradient_check` gives it for a solution outside
``jax.grad``. The initial guesses u_init, x_init and x_pre_init get zero cotangents: a
converged solution does not depend on them locally.

Bounds and constraints. The held controls are those on a bound and those within ``tol``
of one that the bound's multiplier (minus the gradient of the Lagrangian) pushes outward
(:func:`active_bounds`). With path, via or terminal constraints (:mod:`.constraints`) the
optimality conditions are the KKT conditions of the active set — every equality and the
inequalities with a positive multiplier — and the adjoint problem becomes the KKT system

    [H  C'] [w ]   [v]
    [C  0 ] [nu] = [0]

with H the Hessian of the Lagrangian J + lambda*' c (the multipliers of the solution) and
C the Jacobian of the active constraints through the rollout. It is solved by multiplier
updates nu <- nu + rho C w on adjoint LQR problems whose Hessian is that of the augmented
Lagrangian H + rho C'C (the solution does not depend on rho = :data:`ADJOINT_PENALTY`),
and Psi gains the constraint terms: c_bar (J + lambda*' c) - D_u (J + lambda*' c)[w] -
nu' c, all at fixed u*, lambda* and nu — so dJ*/dtheta = dJ/dtheta + lambda*' dc/dtheta,
the envelope theorem for the Lagrangian. An inequality on its boundary with a zero
multiplier (``WEAKLY_ACTIVE``) or a KKT system the updates cannot solve
(``DEGENERATE_ACTIVE_SET``: dependent active constraints) gives NaN.

Multiple shooting needs nothing else: a converged multiple-shooting solve is dynamically
feasible (its defects are below ``ilqr.GAP_TOL``, after the last full step exactly
zero), so its states are the rollout of its controls and it satisfies the same
optimality conditions as a single-shooting solution; the adjoint about it is the one
above. (The rollout inside Psi starts from x0 and reproduces the states the solve
returned.)
"""

from __future__ import annotations

import enum
import warnings
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.core import Primitive
from jax.interpreters import ad, batching, mlir

from ..arraytypes import Array, ArrayLike, PyTree
from ..problem import HybridProblem
from .backward import backward_pass
from .constraints import Multipliers, Penalty, constraint_values, largest, node_penalty, pairing, path_penalty
from .linearize import end_lagrangian, linearize
from .options import ILQROptions
from .rollout import feedback_law, phase_dts, phase_step, rollout, simulate
from .status import Status, code_of
from .stopping import stationarity
from .types import Derivatives, Solution

__all__ = ["SECOND_ORDER_REVERSE", "GradientCheck", "active_bounds", "costates", "gradient_check",
           "lagrangian_hessians", "reverse_mode_guard", "solution_vjp", "warn_if_undefined"]


class GradientCheck(enum.IntEnum):
    """Whether the implicit gradient of a solve is defined, and if not, why (module docstring)."""

    OK = 0
    NOT_CONVERGED = 1  # the solve's status is not CONVERGED
    NOT_STATIONARY = 2  # the projected gradient at the solution exceeds ILQROptions.tol
    NOT_A_STRICT_MINIMUM = 3  # the Hessian on the free controls is not positive definite
    NON_FINITE = 4  # the adjoint solve gave non-finite values
    UNTRACKED_OUTPUT = 5  # the loss depends on gains, feedforward, mu, max_gap, stationarity or history
    WEAKLY_ACTIVE = 6  # an inequality constraint on its boundary with a zero multiplier
    DEGENERATE_ACTIVE_SET = 7  # the KKT system of the held constraints could not be solved


_REASONS = {
    GradientCheck.OK: "the implicit gradient is defined",
    GradientCheck.NOT_CONVERGED: "the solve did not converge (its status is not CONVERGED)",
    GradientCheck.NOT_STATIONARY: "the solution is not stationary to ILQROptions.tol",
    GradientCheck.NOT_A_STRICT_MINIMUM: "the Hessian of the cost on the free controls is not positive definite "
                                        "(not a strict local minimum)",
    GradientCheck.NON_FINITE: "the adjoint solve is not finite",
    GradientCheck.UNTRACKED_OUTPUT: "the loss depends on gains, feedforward, mu, max_gap, stationarity, "
                                    "history, constraint_violation or multipliers, which are not differentiated",
    GradientCheck.WEAKLY_ACTIVE: "an inequality constraint is weakly active (on its boundary with a zero "
                                 "multiplier): the solution is not differentiable there",
    GradientCheck.DEGENERATE_ACTIVE_SET: "the KKT system of the active constraints could not be solved (dependent "
                                         "or redundant active constraints)",
}

#: The penalty of the adjoint's augmented KKT system; the solution does not depend on it
#: (a larger one needs fewer multiplier updates and conditions the recursion worse).
ADJOINT_PENALTY = 1e4
#: The augmented Lagrangian's first derivatives at this penalty are the Lagrangian's.
FIRST_ORDER_PENALTY = 1e-12
#: Multiplier updates of the adjoint's KKT solve, and its tolerance (relative).
KKT_ITERATIONS = 100
KKT_TOL = 1e-10
#: An inequality multiplier at most this fraction of the largest one counts as zero, and a
#: constraint within WEAK_MARGIN * constraint_tol of its boundary counts as on it.
MULTIPLIER_FLOOR = 1e-8
WEAK_MARGIN = 10.0


def costates(problem: HybridProblem, d: Derivatives) -> tuple[Array, Array]:
    """dJ/dx along the trajectory for fixed controls: the first-order part of the backward
    recursion (:func:`~vsa_jax.ilqr.backward.backward_pass`) with every control held.

    Returns (nu_next (N, n), lam_plus (K, n)): ``nu_next[k]`` is the derivative with
    respect to the state that step k produces (the pre-transition state at the end of a
    phase) and ``lam_plus[j]`` the one with respect to the post-transition state that
    starts phase j + 1.
    """
    bw = _held(problem, d)
    return bw.costates, bw.switch_costates


def _held(problem: HybridProblem, d: Derivatives):
    """The backward recursion with every control held (no step): costates and the exact
    cost gradient dJ/du_k."""
    zeros = jnp.zeros_like(d.lu)
    return backward_pass(problem, d, zeros, zeros, jnp.zeros((), d.lu.dtype), ILQROptions(), exact=True,
                         box=(zeros, zeros), costates=True)


def lagrangian_hessians(problem: HybridProblem, x: Array, x_pre: Array, u: Array, params: PyTree, durations: Array,
                        nu_next: Array, lam_plus: Array,
                        penalty: Penalty | None = None) -> tuple[Array, Array, Array, Array]:
    """Second derivatives of the Lagrangian: per step (lxx, luu, lux), per switch the via
    cost's Hessian plus the transition's curvature weighted by lam_plus; with ``penalty``
    the augmented-Lagrangian terms of the constraints are added."""
    n = problem.state_dim
    dts = phase_dts(problem, durations)
    lxx, luu, lux, psi_xx = [], [], [], []
    for j, phase in enumerate(problem.phases):
        sl = problem.phase_slice(j)
        step = phase_step(problem, phase)

        def stage(xu, nu, lam, mu, dt=dts[j], phase=phase, step=step, j=j):
            xk, uk = xu[:n], xu[n:]
            c = phase.running_cost(xk, uk, params) * dt + nu @ step(xk, uk, dt, params)
            if penalty is not None:
                c = c + path_penalty(problem, j, xk, uk, params, lam, mu, penalty.rho)
            return c

        xu = jnp.concatenate([x[sl], u[sl]], axis=1)
        mults = (None, None) if penalty is None else (penalty.multipliers.equality[j],
                                                      penalty.multipliers.inequality[j])
        hess = jax.vmap(jax.hessian(stage))(xu, nu_next[sl], *mults)
        lxx.append(hess[:, :n, :n])
        luu.append(hess[:, n:, n:])
        lux.append(hess[:, n:, :n])
        if j < problem.num_phases - 1:
            def switch(xm, lam, phase=phase, j=j):
                c = jnp.zeros((), xm.dtype) if phase.via_cost is None else phase.via_cost(xm, params)
                if phase.transition is not None:
                    c = c + lam @ phase.transition(xm, params)
                if penalty is not None:
                    c = c + node_penalty(problem, j, xm, params, penalty)
                return c

            psi_xx.append(jax.hessian(switch)(x_pre[j], lam_plus[j]))
    stack = jnp.stack(psi_xx) if psi_xx else jnp.zeros((0, n, n), x.dtype)
    return jnp.concatenate(lxx), jnp.concatenate(luu), jnp.concatenate(lux), stack


def _linear_response(problem: HybridProblem, solution: Solution, x0: Array, params: PyTree, durations: Array,
                     l: Array, L: Array) -> tuple[Array, Array, Array]:
    """(dx, dx_pre, du) of the linearised closed loop du = l + L dx from dx_0 = 0 (the
    adjoint LQR's solution): the tangent, along alpha at 0, of the hybrid simulator under
    the feedback law u* + alpha l + L (x - x*), unclipped."""
    free = jnp.full(solution.u.shape[1:], jnp.inf, solution.u.dtype)

    def trajectory(alpha):
        def law(k, x):
            return feedback_law(solution.u[k], L[k], x, solution.x[k], -free, free, l[k], alpha)
        return simulate(problem, x0, params, durations, law)[:3]

    return jax.jvp(trajectory, (jnp.zeros((), l.dtype),), (jnp.ones((), l.dtype),))[1]


def active_bounds(problem: HybridProblem, u: ArrayLike, gradient: ArrayLike | None = None,
                  margin: float = 0.0) -> Array:
    """The controls the adjoint holds on a bound, (N, m) booleans.

    Without ``gradient``: the controls exactly on a bound (where the solver puts them).
    With ``gradient`` (dL/du at the solution) and ``margin`` (in control units) also those
    within ``margin`` of a bound that the bound's multiplier pushes outward (more than
    ``MULTIPLIER_FLOOR`` of the largest |gradient|): the stationarity measure cannot tell
    them from controls on the bound, and holding them is what the optimality conditions
    say. A control exactly on its bound with a zero multiplier stays held: the derivative
    is the one-sided one in which it stays there (for a control that cannot change the
    cost, such as a last-step command with no effect within the horizon, both sides agree).
    """
    lower, upper = jnp.asarray(problem.lower), jnp.asarray(problem.upper)
    on = (u <= lower) | (u >= upper)
    if gradient is None:
        return on
    floor = MULTIPLIER_FLOOR * jnp.max(jnp.abs(gradient), initial=0.0)
    near_lower = (u - lower <= margin) & (gradient > floor)
    near_upper = (upper - u <= margin) & (-gradient > floor)
    return on | near_lower | near_upper


def _split_inexact(tree):
    """(differentiable leaves, rebuild(diff_leaves) -> cotangent tree with float0 elsewhere)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    inexact = [jnp.issubdtype(jnp.result_type(a), jnp.inexact) for a in leaves]
    diff = [a for a, ok in zip(leaves, inexact) if ok]

    def rebuild(diff_bar):
        it = iter(diff_bar)
        out = [next(it) if ok else np.zeros(np.shape(a), jax.dtypes.float0) for a, ok in zip(leaves, inexact)]
        return jax.tree_util.tree_unflatten(treedef, out)

    def merge(diff_values):
        it = iter(diff_values)
        return jax.tree_util.tree_unflatten(treedef, [next(it) if ok else a for a, ok in zip(leaves, inexact)])

    return diff, rebuild, merge


def _untracked(cotangent: Solution) -> Array:
    """True if the cotangent is non-zero on a part of the result that is not differentiated."""
    parts = [cotangent.gains, cotangent.feedforward, cotangent.mu, cotangent.max_gap, cotangent.stationarity,
             cotangent.constraint_violation, *cotangent.history,
             *jax.tree_util.tree_leaves(cotangent.multipliers)]
    inexact = [t for t in parts if t is not None and jnp.issubdtype(jnp.result_type(t), jnp.inexact)]
    return jnp.any(jnp.array([jnp.any(t != 0) for t in inexact]))


def _check(solution: Solution, measure: Array, definite: Array, finite: Array, untracked: Array, weak: Array,
           solved: Array, options: ILQROptions) -> Array:
    """The :class:`GradientCheck` code (int32) of the checks, in the order of the enumeration."""
    stationary = measure <= options.tol * (1.0 + 1e-6)
    return jnp.select(
        [solution.status != int(Status.CONVERGED), ~stationary, ~definite, ~finite, untracked, weak, ~solved],
        [code_of(GradientCheck.NOT_CONVERGED), code_of(GradientCheck.NOT_STATIONARY),
         code_of(GradientCheck.NOT_A_STRICT_MINIMUM), code_of(GradientCheck.NON_FINITE),
         code_of(GradientCheck.UNTRACKED_OUTPUT), code_of(GradientCheck.WEAKLY_ACTIVE),
         code_of(GradientCheck.DEGENERATE_ACTIVE_SET)], code_of(GradientCheck.OK))


class _Active(NamedTuple):
    """The constraints of a converged solve that its adjoint holds: the equalities and the
    inequalities with a positive multiplier."""

    values: Callable  # (x, x_pre, u) -> the held constraint values (zero where not held), as Multipliers
    weak: Array  # an inequality on its boundary with a zero multiplier (no derivative)


def _active(problem: HybridProblem, solution: Solution, params: PyTree, options: ILQROptions) -> _Active:
    """The held constraints (the active set from the multipliers) and the weak-activity test."""
    values = constraint_values(problem, solution.x, solution.x_pre, solution.u, params)
    mults = solution.multipliers
    scale = largest(mults) + 1.0
    held = jax.tree_util.tree_map(lambda mu: mu > MULTIPLIER_FLOOR * scale, mults)
    eq_fields = ("equality", "via_equality", "terminal_equality")
    held = held._replace(**{f: jax.tree_util.tree_map(jnp.ones_like, getattr(mults, f)) for f in eq_fields})
    weak = [jnp.any((g > -WEAK_MARGIN * options.constraint_tol) & (mu <= MULTIPLIER_FLOOR * scale))
            for f in ("inequality", "via_inequality", "terminal_inequality")
            for g, mu in zip(jax.tree_util.tree_leaves(getattr(values, f)),
                             jax.tree_util.tree_leaves(getattr(mults, f)))]

    def held_values(x, x_pre, u):
        vals = constraint_values(problem, x, x_pre, u, params)
        return jax.tree_util.tree_map(lambda v, h: jnp.where(h, v, 0.0), vals, held)

    return _Active(held_values, jnp.any(jnp.array(weak)) if weak else jnp.asarray(False))


def _adjoint_lqr(problem: HybridProblem, solution: Solution, params: PyTree, durations: Array,
                 cotangent: Solution, d: Derivatives, held, active: _Active | None, margin: float) -> tuple:
    """(w, nu, definite, solved, weak): the solution of the adjoint problem (module docstring):
    w = H^-1 v, or with constraints the KKT system [H C'; C 0] [w; nu] = [v; 0] of the
    held ones, solved by multiplier updates nu += rho C w on LQR problems whose Hessian is
    that of the augmented Lagrangian (its solution does not depend on rho); whether its
    free-control Hessian is positive definite, whether the KKT iterations converged and
    whether an inequality is weakly active. The held controls come from the bound
    multipliers (:func:`active_bounds`, within ``margin`` of a bound), the held
    constraints from theirs."""
    x, x_pre, u = solution.x, solution.x_pre, solution.u
    penalty = None if active is None else Penalty(solution.multipliers, jnp.asarray(ADJOINT_PENALTY, u.dtype))
    lxx, luu, lux, psi_xx = lagrangian_hessians(problem, x, x_pre, u, params, durations, held.costates,
                                                held.switch_costates, penalty)
    base = d._replace(lx=-cotangent.x[:-1], lu=-cotangent.u, lxx=lxx, luu=luu, lux=lux, psi_x=-cotangent.x_pre,
                      psi_xx=psi_xx, phi_x=-cotangent.x[-1])
    active_u = active_bounds(problem, u, held.gradient, margin)
    box = (jnp.where(active_u, 0.0, -jnp.inf), jnp.where(active_u, 0.0, jnp.inf))
    zeros = jnp.zeros_like(u)

    def lqr(gx, gxp, gu):
        adj = base._replace(lx=base.lx + gx[:-1], lu=base.lu + gu, psi_x=base.psi_x + gxp, phi_x=base.phi_x + gx[-1])
        bw = backward_pass(problem, adj, u, zeros, jnp.zeros((), u.dtype), ILQROptions(), exact=True, box=box)
        return _linear_response(problem, solution, x[0], params, durations, bw.feedforward, bw.gains), bw.ok

    delta0, ok0 = lqr(jnp.zeros_like(x), jnp.zeros_like(x_pre), zeros)
    if active is None:
        return delta0[2], None, ok0, jnp.asarray(True), jnp.asarray(False)
    C = lambda delta: jax.jvp(active.values, (x, x_pre, u), delta)[1]  # noqa: E731
    C_T = jax.grad(lambda x_, xp_, u_, nu: pairing(nu, active.values(x_, xp_, u_)), argnums=(0, 1, 2))
    nu0 = jax.tree_util.tree_map(jnp.zeros_like, solution.multipliers)
    r0 = C(delta0)
    tol = KKT_TOL * (largest(r0) + jnp.max(jnp.abs(delta0[2])))

    def body(state):
        nu, _, _, r, i = state
        nu = jax.tree_util.tree_map(lambda a, b: a + ADJOINT_PENALTY * b, nu, r)
        delta, ok = lqr(*C_T(x, x_pre, u, nu))
        return nu, delta, ok, C(delta), i + 1

    def cond(state):
        residual = largest(state[3])
        return (residual > tol) & (state[4] < KKT_ITERATIONS) & state[2]

    nu, delta, ok, r, _ = jax.lax.while_loop(cond, body, (nu0, delta0, ok0, r0, jnp.asarray(0)))
    solved = largest(r) <= tol
    return delta[2], nu, ok, solved, active.weak


def _psi_gradient(problem: HybridProblem, solution: Solution, x0: Array, params: PyTree, durations: Array,
                  cotangent: Solution, w: Array, nu: Multipliers | None) -> tuple[Array, PyTree, Array]:
    """The gradient of Psi (module docstring) with respect to (x0, params, durations)."""
    diff_params, rebuild, merge = _split_inexact(params)

    def psi(x0_, diff_params_, durations_):
        def run(u_):
            p = merge(diff_params_)
            xs, xps, cost = rollout(problem, x0_, u_, p, durations_)
            if nu is None:
                return xs, xps, cost, jnp.zeros((), cost.dtype)
            values = constraint_values(problem, xs, xps, u_, p)
            return xs, xps, cost + pairing(solution.multipliers, values), pairing(nu, values)

        (xs, xps, lag, held), (_, _, dlag, _) = jax.jvp(run, (solution.u,), (w,))
        return jnp.vdot(cotangent.x, xs) + jnp.vdot(cotangent.x_pre, xps) + cotangent.cost * lag - dlag - held

    g_x0, g_params, g_dur = jax.grad(psi, argnums=(0, 1, 2))(x0, diff_params, durations)
    return g_x0, (g_params, rebuild), g_dur + cotangent.durations


def solution_vjp(problem: HybridProblem, solution: Solution, x0: ArrayLike, params: PyTree, durations: Array,
                 cotangent: Solution, *, options: ILQROptions = ILQROptions(),
                 with_check: bool = False) -> tuple:
    """Cotangents (x0_bar, params_bar, durations_bar) of the solution (module docstring),
    NaN unless every check holds; ``options`` are those of the solve (their ``tol`` is the
    stationarity the solution must have). With ``with_check`` the :class:`GradientCheck`
    code (an int32 array) is returned as a fourth entry."""
    active = _active(problem, solution, params, options) if problem.constrained else None
    # With constraints the first-order parts are the Lagrangian's at the solution's
    # multipliers: the augmented Lagrangian at a vanishing penalty.
    first = None if active is None else Penalty(solution.multipliers, jnp.asarray(FIRST_ORDER_PENALTY))
    d = linearize(problem, solution.x, solution.x_pre, solution.u, params, durations, first)
    held = _held(problem, d)
    measure = stationarity(problem, solution.u, held.gradient, solution.cost)
    if active is not None:  # the terminal Hessian of the adjoint's augmented Lagrangian
        adjoint_penalty = Penalty(solution.multipliers, jnp.asarray(ADJOINT_PENALTY))
        d = d._replace(phi_xx=jax.hessian(lambda xf: end_lagrangian(problem, xf, params, adjoint_penalty))(
            solution.x[-1]))
    # A control within tol of a bound passes the stationarity test as if on it.
    w, nu, definite, solved, weak = _adjoint_lqr(problem, solution, params, durations, cotangent, d, held, active,
                                                 options.tol)
    g_x0, (g_params, rebuild), g_dur = _psi_gradient(problem, solution, x0, params, durations, cotangent, w, nu)
    code = _check(solution, measure, definite, jnp.all(jnp.isfinite(w)), _untracked(cotangent), weak, solved,
                  options)
    nan_unless = lambda a: jnp.where(code == code_of(GradientCheck.OK), a, jnp.nan)  # noqa: E731
    out = (nan_unless(g_x0), rebuild([nan_unless(g) for g in g_params]), nan_unless(g_dur))
    return (*out, code) if with_check else out


def gradient_check(problem: HybridProblem, solution: Solution, x0: ArrayLike, params: PyTree, durations: ArrayLike,
                   *, options: ILQROptions = ILQROptions()) -> tuple[GradientCheck, str]:
    """Whether the implicit gradient of ``solution`` (a single solve of ``problem`` with
    ``options``) is defined, and if not, why: (:class:`GradientCheck`, a sentence). The
    checks are those the gradient itself makes (module docstring), for a loss on x, x_pre,
    u and cost."""
    durations = jnp.atleast_1d(jnp.asarray(durations, jnp.float64))
    zero = jax.tree_util.tree_map(jnp.zeros_like, solution)
    code = GradientCheck(int(solution_vjp(problem, solution, jnp.asarray(x0, jnp.float64), params, durations, zero,
                                          options=options, with_check=True)[3]))
    return code, _REASONS[code]


def warn_if_undefined(code: Array) -> None:
    """Host side of the gradient's report: a ``RuntimeWarning`` naming every reason in
    ``code`` (an array of :class:`GradientCheck` codes) that is not ``OK``."""
    bad = sorted({int(c) for c in np.ravel(np.asarray(code)) if int(c) != GradientCheck.OK})
    if bad:
        reasons = "; ".join(_REASONS[GradientCheck(c)] for c in bad)
        warnings.warn(f"vsa_jax: the implicit gradient of a solve is NaN: {reasons} (vsa_jax.adjoint.gradient_check "
                      "says why for a given solution)", RuntimeWarning, stacklevel=2)


SECOND_ORDER_REVERSE = (
    "solve has no second-order reverse-mode derivative (reverse over reverse: jax.grad of jax.grad, jax.jacrev "
    "of jax.jacrev or of jax.grad): its gradient is the implicit one, and the solution's derivative inside "
    "it would have to be transposed through the solver's while loop. Take second derivatives forward over "
    "reverse instead: jax.hessian(f) or jax.jacfwd(jax.grad(f)) (docs/differentiating.md, Second-order "
    "derivatives)")


def _refuse_transpose(cotangent, x):
    raise NotImplementedError(SECOND_ORDER_REVERSE)


# The identity on an array, linear, whose transpose raises. Applied to the solution the
# iterations return, it passes their tangent on in forward mode (jax.hessian runs forward
# through the loop) and stops reverse mode before it reaches the loop (JAX's own error
# there does not say that solve is the cause).
_guard_p = Primitive("vsa_jax_reverse_mode_guard")
_guard_p.def_impl(lambda x: x)
_guard_p.def_abstract_eval(lambda x: x)
mlir.register_lowering(_guard_p, mlir.lower_fun(lambda x: x, multiple_results=False))
batching.primitive_batchers[_guard_p] = lambda args, dims: (_guard_p.bind(*args), dims[0])
ad.deflinear2(_guard_p, _refuse_transpose)


def reverse_mode_guard(tree: PyTree) -> PyTree:
    """``tree`` unchanged (its inexact leaves marked): differentiated in forward mode the
    marks pass the tangents on; reverse mode through them raises ``NotImplementedError``
    (:data:`SECOND_ORDER_REVERSE`)."""
    def mark(leaf):
        inexact = hasattr(leaf, "dtype") and jnp.issubdtype(leaf.dtype, jnp.inexact)
        return _guard_p.bind(leaf) if inexact else leaf

    return jax.tree_util.tree_map(mark, tree)
