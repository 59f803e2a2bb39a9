"""The local model of the problem about a trajectory (4.12)-(4.13), by autodiff.

A_k = d x_{k+1}/d x_k and B_k = d x_{k+1}/d u_k of the discrete steps (``jax.jacfwd``
vmapped over the horizon), the transition Jacobians Gamma_j at every switch, and the
first and second derivatives of the running (times dt), via and terminal costs.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from ..arraytypes import Array, ArrayLike, PyTree
from ..problem import HybridProblem
from .constraints import Penalty, node_penalty, path_penalty
from .rollout import phase_dts, phase_step
from .types import Derivatives
from .validation import check_trajectory_args

__all__ = ["end_lagrangian", "linearize"]


def end_lagrangian(problem: HybridProblem, xf: Array, params: PyTree, penalty: Penalty | None = None) -> Array:
    """The cost on the final state: the terminal cost phi plus the last phase's via cost,
    with ``penalty`` the augmented-Lagrangian terms of the last phase's via and the
    terminal constraints."""
    last, K = problem.phases[-1], problem.num_phases - 1
    c = problem.terminal_cost(xf, params)
    if last.via_cost is not None:
        c = c + last.via_cost(xf, params)
    return c if penalty is None else c + node_penalty(problem, K, xf, params, penalty, terminal=True)


@functools.partial(jax.jit, static_argnums=0)
def linearize(problem: HybridProblem, x: ArrayLike, x_pre: ArrayLike, u: ArrayLike, params: PyTree,
              durations: ArrayLike, penalty: Penalty | None = None) -> Derivatives:
    """Jacobians of the discrete dynamics and derivatives of the costs along (x, u); shapes
    are checked while tracing, as for :func:`rollout`. With ``penalty`` the costs include
    the augmented-Lagrangian terms of the constraints (:mod:`.constraints`)."""
    check_trajectory_args(problem, params, x=x, x_pre=x_pre, u=u, durations=durations)
    n = problem.state_dim
    dts = phase_dts(problem, durations)
    parts = {k: [] for k in ("A", "B", "lx", "lu", "lxx", "luu", "lux")}
    gammas, psi_x, psi_xx = [], [], []
    zero_cost = lambda x_, p_: jnp.zeros((), x_.dtype)  # noqa: E731
    for j, phase in enumerate(problem.phases):
        sl = problem.phase_slice(j)
        step = phase_step(problem, phase)
        jac = jax.jacfwd(step, argnums=(0, 1))
        A, B = jax.vmap(jac, in_axes=(0, 0, None, None))(x[sl], u[sl], dts[j], params)

        def stage(xu, lam, mu, phase=phase, dt=dts[j], j=j):
            c = phase.running_cost(xu[:n], xu[n:], params) * dt
            if penalty is not None:
                c = c + path_penalty(problem, j, xu[:n], xu[n:], params, lam, mu, penalty.rho)
            return c

        xu = jnp.concatenate([x[sl], u[sl]], axis=1)
        mults = (None, None) if penalty is None else (penalty.multipliers.equality[j],
                                                      penalty.multipliers.inequality[j])
        grad = jax.vmap(jax.grad(stage))(xu, *mults)
        hess = jax.vmap(jax.hessian(stage))(xu, *mults)
        parts["A"].append(A)
        parts["B"].append(B)
        parts["lx"].append(grad[:, :n])
        parts["lu"].append(grad[:, n:])
        parts["lxx"].append(hess[:, :n, :n])
        parts["luu"].append(hess[:, n:, n:])
        parts["lux"].append(hess[:, n:, :n])
        if j < problem.num_phases - 1:
            xm = x_pre[j]
            if phase.transition is None:
                gammas.append(jnp.eye(n, dtype=x.dtype))
            else:
                gammas.append(jax.jacfwd(phase.transition)(xm, params))
            def via(xm_, j=j, phase=phase):
                c = (phase.via_cost or zero_cost)(xm_, params)
                return c if penalty is None else c + node_penalty(problem, j, xm_, params, penalty)

            psi_x.append(jax.grad(via)(xm))
            psi_xx.append(jax.hessian(via)(xm))
    def end_cost(xf):
        return end_lagrangian(problem, xf, params, penalty)

    stack = lambda seq, shape: jnp.stack(seq) if seq else jnp.zeros((0,) + shape, x.dtype)  # noqa: E731
    return Derivatives(
        **{k: jnp.concatenate(v) for k, v in parts.items()},
        Gamma=stack(gammas, (n, n)),
        psi_x=stack(psi_x, (n,)),
        psi_xx=stack(psi_xx, (n, n)),
        phi_x=jax.grad(end_cost)(x[-1]),
        phi_xx=jax.hessian(end_cost)(x[-1]),
    )
