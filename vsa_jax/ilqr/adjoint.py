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

import jax
import jax.numpy as jnp
import numpy as np

from ..arraytypes import Array, ArrayLike, PyTree
from ..problem import HybridProblem
from .backward import backward_pass
from .linearize import linearize
from .options import ILQROptions
from .rollout import feedback_law, phase_dts, phase_step, rollout, simulate
from .status import Status
from .stopping import stationarity
from .types import Derivatives, Solution

__all__ = ["GradientCheck", "active_bounds", "costates", "gradient_check", "lagrangian_hessians", "solution_vjp",
           "warn_if_undefined"]


class GradientCheck(enum.IntEnum):
    """Whether the implicit gradient of a solve is defined, and if not, why (module docstring)."""

    OK = 0
    NOT_CONVERGED = 1  # the solve's status is not CONVERGED
    NOT_STATIONARY = 2  # the projected gradient at the solution exceeds ILQROptions.tol
    NOT_A_STRICT_MINIMUM = 3  # the Hessian on the free controls is not positive definite
    NON_FINITE = 4  # the adjoint solve gave non-finite values
    UNTRACKED_OUTPUT = 5  # the loss depends on gains, feedforward, mu, max_gap, stationarity or history


_REASONS = {
    GradientCheck.OK: "the implicit gradient is defined",
    GradientCheck.NOT_CONVERGED: "the solve did not converge (its status is not CONVERGED)",
    GradientCheck.NOT_STATIONARY: "the solution is not stationary to ILQROptions.tol",
    GradientCheck.NOT_A_STRICT_MINIMUM: "the Hessian of the cost on the free controls is not positive definite "
                                        "(not a strict local minimum)",
    GradientCheck.NON_FINITE: "the adjoint solve is not finite",
    GradientCheck.UNTRACKED_OUTPUT: "the loss depends on gains, feedforward, mu, max_gap, stationarity or "
                                    "history, which are not differentiated",
}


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
                        nu_next: Array, lam_plus: Array) -> tuple[Array, Array, Array, Array]:
    """Second derivatives of the Lagrangian: per step (lxx, luu, lux), per switch the via
    cost's Hessian plus the transition's curvature weighted by lam_plus."""
    n = problem.state_dim
    dts = phase_dts(problem, durations)
    lxx, luu, lux, psi_xx = [], [], [], []
    for j, phase in enumerate(problem.phases):
        sl = problem.phase_slice(j)
        step = phase_step(problem, phase)

        def stage(xu, nu, dt=dts[j], phase=phase, step=step):
            xk, uk = xu[:n], xu[n:]
            return phase.running_cost(xk, uk, params) * dt + nu @ step(xk, uk, dt, params)

        xu = jnp.concatenate([x[sl], u[sl]], axis=1)
        hess = jax.vmap(jax.hessian(stage))(xu, nu_next[sl])
        lxx.append(hess[:, :n, :n])
        luu.append(hess[:, n:, n:])
        lux.append(hess[:, n:, :n])
        if j < problem.num_phases - 1:
            def switch(xm, lam, phase=phase):
                c = jnp.zeros((), xm.dtype) if phase.via_cost is None else phase.via_cost(xm, params)
                if phase.transition is not None:
                    c = c + lam @ phase.transition(xm, params)
                return c

            psi_xx.append(jax.hessian(switch)(x_pre[j], lam_plus[j]))
    stack = jnp.stack(psi_xx) if psi_xx else jnp.zeros((0, n, n), x.dtype)
    return jnp.concatenate(lxx), jnp.concatenate(luu), jnp.concatenate(lux), stack


def _linear_response(problem: HybridProblem, solution: Solution, x0: Array, params: PyTree, durations: Array,
                     l: Array, L: Array) -> Array:
    """The controls of the linearised closed loop du = l + L dx from dx_0 = 0 (the adjoint
    LQR's solution): the tangent, along alpha at 0, of the hybrid simulator under the
    feedback law u* + alpha l + L (x - x*), unclipped."""
    free = jnp.full(solution.u.shape[1:], jnp.inf, solution.u.dtype)

    def controls(alpha):
        def law(k, x):
            return feedback_law(solution.u[k], L[k], x, solution.x[k], -free, free, l[k], alpha)
        return simulate(problem, x0, params, durations, law)[2]

    return jax.jvp(controls, (jnp.zeros((), l.dtype),), (jnp.ones((), l.dtype),))[1]


def active_bounds(problem: HybridProblem, u: ArrayLike) -> Array:
    """Controls on a bound, (N, m) booleans (the solver puts them exactly on it)."""
    return (u <= jnp.asarray(problem.lower)) | (u >= jnp.asarray(problem.upper))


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
             *cotangent.history]
    inexact = [t for t in parts if t is not None and jnp.issubdtype(jnp.result_type(t), jnp.inexact)]
    return jnp.any(jnp.array([jnp.any(t != 0) for t in inexact]))


def _check(solution: Solution, measure: Array, definite: Array, finite: Array, untracked: Array,
           options: ILQROptions) -> Array:
    """The :class:`GradientCheck` code (int32) of the checks, in the order of the enumeration."""
    stationary = measure <= options.tol * (1.0 + 1e-6)
    # Plain int32 codes: an IntEnum is not a weakly typed scalar to every JAX version.
    code = lambda c: jnp.int32(int(c))  # noqa: E731
    return jnp.select(
        [solution.status != int(Status.CONVERGED), ~stationary, ~definite, ~finite, untracked],
        [code(GradientCheck.NOT_CONVERGED), code(GradientCheck.NOT_STATIONARY),
         code(GradientCheck.NOT_A_STRICT_MINIMUM), code(GradientCheck.NON_FINITE),
         code(GradientCheck.UNTRACKED_OUTPUT)], code(GradientCheck.OK))


def _adjoint_lqr(problem: HybridProblem, solution: Solution, params: PyTree, durations: Array,
                 cotangent: Solution, d: Derivatives, held) -> tuple[Array, Array]:
    """(w, definite): the solution w = H^-1 v of the adjoint problem (module docstring) and
    whether its free-control Hessian is positive definite."""
    x, x_pre, u = solution.x, solution.x_pre, solution.u
    lxx, luu, lux, psi_xx = lagrangian_hessians(problem, x, x_pre, u, params, durations, held.costates,
                                                held.switch_costates)
    adj = d._replace(lx=-cotangent.x[:-1], lu=-cotangent.u, lxx=lxx, luu=luu, lux=lux, psi_x=-cotangent.x_pre,
                     psi_xx=psi_xx, phi_x=-cotangent.x[-1])
    active = active_bounds(problem, u)
    box = (jnp.where(active, 0.0, -jnp.inf), jnp.where(active, 0.0, jnp.inf))
    zeros = jnp.zeros_like(u)
    bw = backward_pass(problem, adj, u, zeros, jnp.zeros((), u.dtype), ILQROptions(), exact=True, box=box)
    w = _linear_response(problem, solution, x[0], params, durations, bw.feedforward, bw.gains)
    return w, bw.ok


def _psi_gradient(problem: HybridProblem, solution: Solution, x0: Array, params: PyTree, durations: Array,
                  cotangent: Solution, w: Array) -> tuple[Array, PyTree, Array]:
    """The gradient of Psi (module docstring) with respect to (x0, params, durations)."""
    diff_params, rebuild, merge = _split_inexact(params)

    def psi(x0_, diff_params_, durations_):
        def run(u_):
            return rollout(problem, x0_, u_, merge(diff_params_), durations_)

        (xs, xps, cost), (_, _, dcost) = jax.jvp(run, (solution.u,), (w,))
        return jnp.vdot(cotangent.x, xs) + jnp.vdot(cotangent.x_pre, xps) + cotangent.cost * cost - dcost

    g_x0, g_params, g_dur = jax.grad(psi, argnums=(0, 1, 2))(x0, diff_params, durations)
    return g_x0, (g_params, rebuild), g_dur + cotangent.durations


def solution_vjp(problem: HybridProblem, solution: Solution, x0: ArrayLike, params: PyTree, durations: Array,
                 cotangent: Solution, *, options: ILQROptions = ILQROptions(),
                 with_check: bool = False) -> tuple:
    """Cotangents (x0_bar, params_bar, durations_bar) of the solution (module docstring),
    NaN unless every check holds; ``options`` are those of the solve (their ``tol`` is the
    stationarity the solution must have). With ``with_check`` the :class:`GradientCheck`
    code (an int32 array) is returned as a fourth entry."""
    d = linearize(problem, solution.x, solution.x_pre, solution.u, params, durations)
    held = _held(problem, d)
    measure = stationarity(problem, solution.u, held.gradient, solution.cost)
    w, definite = _adjoint_lqr(problem, solution, params, durations, cotangent, d, held)
    g_x0, (g_params, rebuild), g_dur = _psi_gradient(problem, solution, x0, params, durations, cotangent, w)
    code = _check(solution, measure, definite, jnp.all(jnp.isfinite(w)), _untracked(cotangent), options)
    nan_unless = lambda a: jnp.where(code == jnp.int32(int(GradientCheck.OK)), a, jnp.nan)  # noqa: E731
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
