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
phase by phase through the transitions, and one linear forward sweep gives
w = H^-1 v, v being the gradient of the loss with respect to the controls through the
rollout. With w, the whole product is the gradient with respect to theta of one scalar

    Psi(theta) = <x_bar, x(u*, theta)> + <u_bar, u*> + c_bar J(u*, theta) - D_u J(u*, theta)[w]

taken by JAX through one rollout (the c_bar term is the envelope theorem: dJ*/dtheta is
the partial derivative at fixed u*). Cost: about one solver iteration (a linearisation
with second derivatives, one backward and one forward sweep, one differentiated
rollout); memory does not depend on how many iterations the solve took.

Honest answers: the product is NaN — never a silently wrong number — when the solve did
not converge (``Solution.status`` is not ``CONVERGED``), when the Hessian on the free
controls is not positive definite (not a strict local minimum), or when the loss depends
on ``gains``, ``feedforward``, ``mu``, ``max_gap`` or ``history``, which are not
differentiated. The initial guesses u_init, x_init and x_pre_init get zero cotangents: a
converged solution does not depend on them locally.

Multiple shooting needs nothing else: a converged multiple-shooting solve is dynamically
feasible (its defects are below ``ilqr.GAP_TOL``, after the last full step exactly
zero), so its states are the rollout of its controls and it satisfies the same
optimality conditions as a single-shooting solution; the adjoint about it is the one
above. (The rollout inside Psi starts from x0 and reproduces the states the solve
returned.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..arraytypes import Array, ArrayLike, PyTree
from ..problem import HybridProblem
from .backward import backward_pass
from .linearize import linearize
from .options import ILQROptions
from .rollout import phase_dts, phase_step, rollout
from .status import Status
from .types import Derivatives, Solution

__all__ = ["active_bounds", "costates", "lagrangian_hessians", "solution_vjp"]


def costates(problem: HybridProblem, d: Derivatives) -> tuple[Array, Array]:
    """dJ/dx along the trajectory for fixed controls.

    Returns (nu_next (N, n), lam_plus (K, n)): ``nu_next[k]`` is the derivative with
    respect to the state that step k produces (the pre-transition state at the end of a
    phase) and ``lam_plus[j]`` the one with respect to the post-transition state that
    starts phase j + 1.
    """
    n = problem.state_dim
    lam = d.phi_x
    nus, lam_plus = [], []
    for j in reversed(range(problem.num_phases)):
        if j < problem.num_phases - 1:
            lam_plus.insert(0, lam)
            lam = d.psi_x[j] + d.Gamma[j].T @ lam
        sl = problem.phase_slice(j)

        def body(lam_next, step):
            A, lx = step
            return lx + A.T @ lam_next, lam_next

        lam, nu = jax.lax.scan(body, lam, (d.A[sl], d.lx[sl]), reverse=True)
        nus.insert(0, nu)
    stack = jnp.stack(lam_plus) if lam_plus else jnp.zeros((0, n), d.phi_x.dtype)
    return jnp.concatenate(nus), stack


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


def _linear_sweep(problem: HybridProblem, d: Derivatives, l, L):
    """Controls of the linear closed loop du = l + L dx from dx_0 = 0 (the LQR's solution)."""
    dx = jnp.zeros((problem.state_dim,), d.A.dtype)
    dus = []
    for j in range(problem.num_phases):
        sl = problem.phase_slice(j)

        def body(dx, step):
            A, B, lk, Lk = step
            du = lk + Lk @ dx
            return A @ dx + B @ du, du

        dx, du = jax.lax.scan(body, dx, (d.A[sl], d.B[sl], l[sl], L[sl]))
        dus.append(du)
        if j < problem.num_phases - 1:
            dx = d.Gamma[j] @ dx
    return jnp.concatenate(dus)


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


def solution_vjp(problem: HybridProblem, solution: Solution, x0: ArrayLike, params: PyTree, durations: Array,
                 cotangent: Solution) -> tuple[Array, PyTree, Array]:
    """Cotangents (x0_bar, params_bar, durations_bar) of the solution (module docstring)."""
    x, x_pre, u = solution.x, solution.x_pre, solution.u
    x_bar, x_pre_bar, u_bar, c_bar = cotangent.x, cotangent.x_pre, cotangent.u, cotangent.cost

    # The adjoint LQR about the solution.
    d = linearize(problem, x, x_pre, u, params, durations)
    nu_next, lam_plus = costates(problem, d)
    lxx, luu, lux, psi_xx = lagrangian_hessians(problem, x, x_pre, u, params, durations, nu_next, lam_plus)
    last = x_bar[-1]
    adj = d._replace(lx=-x_bar[:-1], lu=-u_bar, lxx=lxx, luu=luu, lux=lux, psi_x=-x_pre_bar,
                     psi_xx=psi_xx, phi_x=-last)
    active = active_bounds(problem, u)
    box = (jnp.where(active, 0.0, -jnp.inf), jnp.where(active, 0.0, jnp.inf))
    zeros = jnp.zeros_like(u)
    bw = backward_pass(problem, adj, u, zeros, jnp.zeros((), u.dtype), ILQROptions(),
                            exact=True, box=box)
    w = _linear_sweep(problem, d, bw.feedforward, bw.gains)

    diff_params, rebuild, merge = _split_inexact(params)

    def psi(x0_, diff_params_, durations_):
        p = merge(diff_params_)

        def run(u_):
            return rollout(problem, x0_, u_, p, durations_)

        (xs, xps, cost), (_, _, dcost) = jax.jvp(run, (u,), (w,))
        return (jnp.vdot(x_bar, xs) + jnp.vdot(x_pre_bar, xps) + c_bar * cost - dcost)

    g_x0, g_params, g_dur = jax.grad(psi, argnums=(0, 1, 2))(x0, diff_params, durations)
    g_dur = g_dur + cotangent.durations

    # Only a converged, strict local minimum has these gradients; a loss that looks at
    # the parts of the result that are not differentiated gets no number either.
    untracked = [cotangent.gains, cotangent.feedforward, cotangent.mu, cotangent.max_gap, *cotangent.history]
    clean = jnp.all(jnp.array([jnp.all(t == 0) for t in untracked
                               if t is not None and jnp.issubdtype(jnp.result_type(t), jnp.inexact)]))
    valid = (solution.status == Status.CONVERGED) & bw.ok & jnp.all(jnp.isfinite(w)) & clean
    nan_unless = lambda a: jnp.where(valid, a, jnp.nan)  # noqa: E731
    return (nan_unless(g_x0), rebuild([nan_unless(g) for g in g_params]), nan_unless(g_dur))
