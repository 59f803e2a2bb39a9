"""Temporal optimisation of the phase durations (SPEC 1.4; thesis (4.26)-(4.32), Algorithm 2).

Each phase j gets a time scale beta_j with dt_j' = dt_j / beta_j, so its duration becomes
T_j' = T_j / beta_j and the switching times T_0 < T_1 < ... < T_f follow by summation
(4.31)-(4.32). The derivatives dJ/dbeta and d2J/dbeta2 come from differentiating the
whole closed-loop rollout of the current feedback policy (u_bar, L, x_bar held fixed)
with JAX, through every ``lax.scan`` step and transition: by the envelope argument, at
an iLQR fixed point this is the gradient of the optimal cost with respect to the scales.

The outer loop (Algorithm 2) alternates iLQR to convergence with an update of beta —
a safeguarded Newton step (default; curvature from d2J/dbeta2 at the first step, then
secant-corrected), a plain gradient step, or any optax optimiser on the log-durations —
with a backtracking check that the re-optimised cost went down, and keeps the durations
inside user bounds.
"""

from __future__ import annotations

import dataclasses
import enum
import time
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .ilqr import ILQROptions, Solution, Status, closed_loop_rollout, solve
from .problem import HybridProblem


class TimingMethod(enum.Enum):
    NEWTON = "newton"
    GRADIENT = "gradient"
    OPTAX = "optax"


@dataclasses.dataclass(frozen=True)
class TimingOptions:
    """Settings of the outer (duration) loop.

    Attributes:
        max_outer: outer iterations (each one a full iLQR solve).
        method: :class:`TimingMethod`.
        eta: gradient step size on beta (``GRADIENT``), per unit of dJ/dbeta.
        optimizer: an ``optax.GradientTransformation`` on log T (``OPTAX``).
        max_step: largest change of any beta_j in one update (a trust region: the
            expansion in beta is only local).
        tol: stop when every duration changes by less than ``tol`` relative.
        backtracks: halvings of a step whose re-optimised cost is higher.
        ilqr: options of the inner solves.
    """

    max_outer: int = 30
    method: TimingMethod = TimingMethod.NEWTON
    eta: float = 0.1
    optimizer: Optional[object] = None
    max_step: float = 0.2
    tol: float = 1e-4
    backtracks: int = 4
    ilqr: ILQROptions = ILQROptions()

    def __post_init__(self):
        if self.method is TimingMethod.OPTAX and self.optimizer is None:
            raise ValueError("method OPTAX needs an optax optimizer")
        if not 0 < self.max_step < 1:
            raise ValueError("max_step must lie in (0, 1)")


class TimingResult(NamedTuple):
    """Result of :func:`optimise_durations`.

    solution: the iLQR solution at the final durations. durations: (K+1,) T_j.
    switching_times: (K+1,) cumulative T_0..T_f. cost: J. outer_iterations: count.
    converged: durations settled within tol. history: dict of per-outer-iteration lists
    (durations, cost, grad, inner iterations, seconds) and why it stopped.
    """

    solution: Solution
    durations: np.ndarray
    switching_times: np.ndarray
    cost: float
    outer_iterations: int
    converged: bool
    history: dict


def policy_cost(problem: HybridProblem, beta, solution: Solution, x0, params, durations):
    """J(beta): cost of running the feedback policy of ``solution`` with dt_j / beta_j.

    The policy is time-indexed by step k, so scaling dt stretches it in time, which is
    exactly the thesis' reparametrisation (4.26).
    """
    scaled = durations / beta
    _, _, _, cost = closed_loop_rollout(problem, x0, solution.u, solution.x, solution.gains,
                                        params, scaled)
    return cost


def _value_grad(problem, solution, x0, params, durations):
    f = lambda b: policy_cost(problem, b, solution, x0, params, durations)  # noqa: E731
    return jax.value_and_grad(f)(jnp.ones_like(durations))


def _hessian(problem, solution, x0, params, durations):
    f = lambda b: policy_cost(problem, b, solution, x0, params, durations)  # noqa: E731
    return jax.hessian(f)(jnp.ones_like(durations))


_value_grad_jit = jax.jit(_value_grad, static_argnums=0)
_hessian_jit = jax.jit(_hessian, static_argnums=0)


def duration_derivatives(problem: HybridProblem, solution: Solution, x0, params, durations,
                         hessian: bool = True):
    """(J, dJ/dbeta, d2J/dbeta2) at beta = 1 for the policy of ``solution`` (4.27)-(4.30).

    With ``hessian=False`` the third entry is None (the Hessian through the whole rollout
    is the expensive part to compile and run).
    """
    args = (problem, solution, jnp.asarray(x0, jnp.float64), params, jnp.asarray(durations, jnp.float64))
    J, g = _value_grad_jit(*args)
    return J, g, (_hessian_jit(*args) if hessian else None)


def _positive_definite(H):
    """H with its eigenvalues raised to at least a small fraction of the largest one."""
    w, v = np.linalg.eigh(0.5 * (H + H.T))
    scale = np.max(np.abs(w)) if np.any(w != 0) else 1.0
    return (v * np.maximum(np.abs(w), 1e-6 * scale)) @ v.T


def _bfgs_update(Bm, s, y):
    """Secant update of the curvature model; skipped where it would lose definiteness."""
    sy = float(s @ y)
    if sy <= 1e-12 * np.linalg.norm(s) * np.linalg.norm(y):
        return Bm
    Bs = Bm @ s
    return Bm - np.outer(Bs, Bs) / float(s @ Bs) + np.outer(y, y) / sy


def _limit(step, max_step):
    size = np.max(np.abs(step)) if step.size else 0.0
    return step * (max_step / size) if size > max_step else step


def optimise_durations(problem: HybridProblem, x0, u_init, params, durations,
                       duration_min=None, duration_max=None, options: TimingOptions = TimingOptions(),
                       fixed=None, progress=None) -> TimingResult:
    """Algorithm 2: alternate iLQR and duration updates until the durations settle.

    Args:
        problem, x0, u_init, params: as for :func:`vsa_jax.solve`.
        durations: (K+1,) initial phase durations.
        duration_min, duration_max: (K+1,) bounds (defaults 1e-3 s and +inf).
        options: :class:`TimingOptions`.
        fixed: optional (K+1,) booleans; True keeps that phase's duration constant.
        progress: optional callable ``progress(outer_iteration, durations, cost)``.
    """
    durations = np.atleast_1d(np.asarray(durations, dtype=np.float64))
    K1 = problem.num_phases
    if durations.shape != (K1,):
        raise ValueError(f"durations must have shape ({K1},), got {durations.shape}")
    if np.any(~np.isfinite(durations)) or np.any(durations <= 0):
        raise ValueError(f"durations must be positive and finite, got {durations.tolist()}")
    lo = np.broadcast_to(1e-3 if duration_min is None else np.asarray(duration_min, float), (K1,))
    hi = np.broadcast_to(np.inf if duration_max is None else np.asarray(duration_max, float), (K1,))
    if np.any(lo <= 0):
        raise ValueError("duration_min must be positive")
    if np.any(lo > hi):
        raise ValueError(f"duration_min > duration_max: {lo.tolist()} > {hi.tolist()}")
    free = np.ones(K1, bool) if fixed is None else ~np.broadcast_to(np.asarray(fixed, bool), (K1,))
    durations = np.clip(durations, lo, hi)

    opt_state = None
    if options.method is TimingMethod.OPTAX:
        opt_state = options.optimizer.init(jnp.log(jnp.asarray(durations)))
    hist = {"durations": [], "cost": [], "grad": [], "inner_iterations": [], "seconds": [],
            "stopped": "max_outer"}
    t0 = time.perf_counter()
    sol = solve(problem, x0, u_init, params, durations, options.ilqr)
    if int(sol.status) == Status.NON_FINITE:
        raise ValueError("the initial rollout is not finite; cannot optimise durations")
    converged = False
    curvature, prev = None, None
    k = 0
    for k in range(1, options.max_outer + 1):
        # The policy Hessian is only needed where there is no curvature model yet.
        need_hessian = options.method is TimingMethod.NEWTON and curvature is None
        J, g, H = duration_derivatives(problem, sol, x0, params, durations, hessian=need_hessian)
        g = np.where(free, np.asarray(g), 0.0)
        if H is not None:
            H = np.where(np.outer(free, free), np.asarray(H), 0.0) + np.diag(~free)
        hist["durations"].append(durations.copy())
        hist["cost"].append(float(sol.cost))
        hist["grad"].append(g.copy())
        hist["inner_iterations"].append(int(sol.iterations))
        hist["seconds"].append(time.perf_counter() - t0)
        if progress is not None:
            progress(k, durations, float(sol.cost))
        if options.method is TimingMethod.NEWTON:
            # Newton on theta = log T: dJ/dtheta = -g and d2J/dtheta2 = H + diag(g) at beta = 1.
            # The policy Hessian H over-estimates the curvature of the *optimal* cost (the
            # policy is held fixed), so after the first step the curvature model is
            # corrected by secant (BFGS) updates from successive envelope gradients.
            grad_theta = -g
            theta = np.log(durations)
            if curvature is None:
                curvature = _positive_definite(H + np.diag(g))
            else:
                curvature = _bfgs_update(curvature, theta - prev[0], grad_theta - prev[1])
            prev = (theta, grad_theta)
            step = _limit(-np.linalg.solve(curvature, grad_theta) * free, options.max_step)
            proposal = np.exp(theta + step)
        elif options.method is TimingMethod.GRADIENT:
            step = _limit(-options.eta * g, options.max_step)
            proposal = durations / (1.0 + step)
        else:
            # d J / d log T = -d J / d beta at beta = 1.
            updates, opt_state = options.optimizer.update(jnp.asarray(-g), opt_state)
            proposal = np.exp(np.log(durations) + np.asarray(updates))
        proposal = np.where(free, np.clip(proposal, lo, hi), durations)
        accepted = False
        for _ in range(options.backtracks + 1):
            # Warm start: the current policy executed at the proposed time scale.
            _, _, u_warm, _ = closed_loop_rollout(problem, jnp.asarray(x0, jnp.float64), sol.u, sol.x,
                                                  sol.gains, params, jnp.asarray(proposal))
            cand = solve(problem, x0, u_warm, params, proposal, options.ilqr)
            if np.isfinite(float(cand.cost)) and float(cand.cost) <= float(sol.cost):
                accepted = True
                break
            proposal = np.where(free, 0.5 * (proposal + durations), durations)
        change = np.max(np.abs(proposal - durations) / durations)
        if not accepted:
            # No step along the update direction lowers the re-optimised cost: a local
            # optimum of the durations to the resolution of the inner solver.
            converged, hist["stopped"] = True, "no_improvement"
            break
        durations, sol = proposal, cand
        if change < options.tol:
            converged, hist["stopped"] = True, "tol"
            break
    else:
        hist["stopped"] = "max_outer"
    return TimingResult(sol, durations, problem.switching_times(durations), float(sol.cost), k,
                        converged, hist)
