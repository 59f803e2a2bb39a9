"""Temporal optimisation of the phase durations (thesis (4.26)-(4.32), Algorithm 2).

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
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import envelope
from .arraytypes import Array, ArrayLike, PyTree
from .checks import ArgumentTypeError, is_traced, option_enum, option_float, option_int, real_array
from .ilqr import ILQROptions, Solution, Status, closed_loop_rollout, solve, status_name
from .problem import HybridProblem, require_problem


class TimingMethod(enum.Enum):
    NEWTON = "newton"
    GRADIENT = "gradient"
    OPTAX = "optax"


@dataclasses.dataclass(frozen=True, kw_only=True)
class TimingOptions:
    """Settings of the outer (duration) loop.

    Every field is checked at construction; an error names the field and the values it
    accepts. ``method`` may be given as its string value.

    Attributes:
        max_outer: outer iterations (each one a full iLQR solve), an int in [1, 10000].
        method: :class:`TimingMethod`, or ``"newton"`` / ``"gradient"`` / ``"optax"``.
        eta: gradient step size on beta (``GRADIENT``), per unit of dJ/dbeta; finite,
            > 0.
        optimizer: an ``optax.GradientTransformation`` on log T (needed by ``OPTAX``;
            anything with callable ``init`` and ``update``), or None.
        max_step: largest change of any beta_j in one update (a trust region: the
            expansion in beta is only local), in (0, 1) and larger than ``tol`` (a
            smaller one would make every step look settled).
        tol: stop when every duration changes by less than ``tol`` relative, in [0, 1)
            (0: stop only when no step lowers the cost, or at ``max_outer``).
        backtracks: halvings of a step whose re-optimised cost is higher, an int in
            [0, 60].
        ilqr: :class:`~vsa_jax.ilqr.ILQROptions` of the inner solves.
        hessian: how ``NEWTON`` gets its first curvature d2J/dbeta2: ``"autodiff"``
            (a Hessian program through the whole rollout) or ``"differences"`` (central
            differences of the gradient program: no second program to compile, which
            on a three-phase task saves most of the compile time; agrees with autodiff
            to about 1e-7 relative).
    """

    max_outer: int = 30
    method: TimingMethod = TimingMethod.NEWTON
    eta: float = 0.1
    optimizer: object | None = None
    max_step: float = 0.2
    tol: float = 1e-4
    backtracks: int = 4
    ilqr: ILQROptions = ILQROptions()
    hessian: str = "autodiff"

    def __post_init__(self):
        def put(field, value):
            object.__setattr__(self, field, value)

        name = "TimingOptions."
        put("max_outer", option_int(name + "max_outer", self.max_outer, 1, 10_000))
        put("method", option_enum(name + "method", self.method, TimingMethod))
        put("eta", option_float(name + "eta", self.eta, 0.0, lo_open=True))
        put("max_step", option_float(name + "max_step", self.max_step, 0.0, 1.0, lo_open=True, hi_open=True))
        put("tol", option_float(name + "tol", self.tol, 0.0, 1.0, hi_open=True))
        if not self.max_step > self.tol:
            raise ValueError(f"TimingOptions.max_step ({self.max_step:g}) must be larger than "
                             f"TimingOptions.tol ({self.tol:g}): otherwise every step counts as settled")
        put("backtracks", option_int(name + "backtracks", self.backtracks, 0, 60))
        if self.hessian not in ("autodiff", "differences"):
            raise ValueError(f"TimingOptions.hessian must be 'autodiff' or 'differences', got {self.hessian!r}")
        if not isinstance(self.ilqr, ILQROptions):
            raise ArgumentTypeError(f"TimingOptions.ilqr must be an ILQROptions, got {type(self.ilqr).__name__}")
        if self.optimizer is not None and not (callable(getattr(self.optimizer, "init", None))
                                               and callable(getattr(self.optimizer, "update", None))):
            raise ArgumentTypeError("TimingOptions.optimizer must be an optax.GradientTransformation "
                                    f"(callable init and update), got {type(self.optimizer).__name__}")
        if self.method is TimingMethod.OPTAX and self.optimizer is None:
            raise ValueError("TimingOptions.method OPTAX needs TimingOptions.optimizer "
                             "(an optax.GradientTransformation)")


STOP_REASONS = {
    "tol": "an accepted step changed every duration by less than tol (relative)",
    "no_improvement": "no step along the update direction (with backtracking) lowered the "
                      "re-optimised cost: a local optimum to the resolution of the inner solver",
    "candidates_failed": "no candidate of the last update gave a usable inner solve (non-finite "
                         "cost, or not converged where the current solve has): nothing is known",
    "all_fixed": "every phase duration is fixed",
    "non_finite_derivatives": "dJ/dbeta (or the curvature) at the current durations is not finite",
    "non_finite_step": "the update proposed non-finite durations",
    "max_outer": "max_outer outer iterations ran",
}


class TimingResult(NamedTuple):
    """Result of :func:`optimise_durations`.

    solution: the iLQR solution at the final durations. durations: (K+1,) T_j.
    switching_times: (K+1,) cumulative T_0..T_f. cost: J. outer_iterations: count.
    converged: the durations settled (``history["stopped"]`` is ``"tol"``,
    ``"no_improvement"`` or ``"all_fixed"``) *and* the final inner solve's status is
    ``CONVERGED``. history: dict of per-outer-iteration lists (durations, cost, grad,
    inner iterations, inner status names, seconds, and the candidates tried: a list per
    iteration of dicts with durations, cost, status and whether it was accepted), the
    final inner ``"final_status"`` and ``"stopped"``, the reason it stopped (a key of
    :data:`STOP_REASONS`, whose values explain them).
    """

    solution: Solution
    durations: np.ndarray
    switching_times: np.ndarray
    cost: float
    outer_iterations: int
    converged: bool
    history: dict


def _time_scaled(time_scale, params, durations):
    return params, durations / time_scale


def policy_cost(problem: HybridProblem, time_scale: ArrayLike, solution: Solution, x0: ArrayLike, params: PyTree,
                durations: ArrayLike) -> Array:
    """J(beta): cost of running the feedback policy of ``solution`` with dt_j / beta_j,
    where beta = ``time_scale`` (K+1,).

    The policy is time-indexed by step k, so scaling dt stretches it in time, which is
    exactly the thesis' reparametrisation (4.26).
    """
    return envelope.policy_cost(problem, solution, x0, *_time_scaled(time_scale, params, durations))


def duration_derivatives(problem: HybridProblem, solution: Solution, x0: ArrayLike, params: PyTree,
                         durations: ArrayLike, hessian: bool | str = True) -> tuple[Array, Array, Array | None]:
    """(J, dJ/dbeta, d2J/dbeta2) at beta = 1 for the policy of ``solution`` (4.27)-(4.30).

    With ``hessian=False`` the third entry is None (the Hessian through the whole rollout
    is the expensive part to compile and run); ``"differences"`` takes it from central
    differences of the gradient (see :func:`vsa_jax.envelope.envelope_derivatives`).
    Shapes and dtypes are checked (named
    ``ValueError``): x0 (n,), durations (K+1,), the solution's arrays those of ``problem``.
    """
    require_problem(problem)
    x0 = real_array(x0, "x0")[0]
    durations = real_array(durations, "durations")[0]
    if durations.ndim == 0 and problem.num_phases == 1:
        durations = durations[None]
    if durations.shape != (problem.num_phases,):
        raise ValueError(f"durations must have shape ({problem.num_phases},), one per phase, "
                         f"got {durations.shape}")
    return envelope.envelope_derivatives(problem, solution, x0, params, durations, vary=_time_scaled,
                                         theta=jnp.ones_like(durations), hessian=hessian)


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


def _durations_arg(value, K1: int, name: str, *, default=None, allow_inf: bool = False) -> np.ndarray:
    """A real (K+1,) array (a scalar is broadcast) without NaN, naming the argument."""
    if value is None:
        value = default
    _, arr = real_array(value, name)
    if arr is None:
        raise ArgumentTypeError(f"{name} must be concrete (optimise_durations runs outside jit)")
    if arr.shape not in ((), (K1,)):
        raise ValueError(f"{name} must have shape ({K1},), one per phase (or be a scalar), got {arr.shape}")
    arr = np.broadcast_to(arr, (K1,)).copy()
    if np.any(np.isnan(arr)) or (not allow_inf and not np.all(np.isfinite(arr))):
        raise ValueError(f"{name} must {'not be NaN' if allow_inf else 'be finite'}, got {arr.tolist()}")
    return arr


def _usable(cand: Solution, current_converged: bool) -> bool:
    """A candidate inner solve can be compared: its cost is finite and it converged, or
    the current solve did not converge either and the candidate stopped for a reason other
    than a non-finite rollout or invalid input."""
    status = int(cand.status)
    if not np.isfinite(float(cand.cost)):
        return False
    if status == Status.CONVERGED:
        return True
    return not current_converged and status in (Status.MAX_ITER, Status.REGULARISATION_LIMIT)


def optimise_durations(problem: HybridProblem, x0: ArrayLike, u_init: ArrayLike, params: PyTree,
                       durations: ArrayLike, *, duration_min: ArrayLike | None = None,
                       duration_max: ArrayLike | None = None, options: TimingOptions = TimingOptions(),
                       fixed: ArrayLike | None = None,
                       progress: Callable[..., object] | None = None) -> TimingResult:
    """Algorithm 2: alternate iLQR and duration updates until the durations settle.

    Args:
        problem, x0, u_init, params: as for :func:`vsa_jax.solve`.
        durations: (K+1,) initial phase durations (positive, finite; clipped into the
            bounds).
        duration_min, duration_max: (K+1,) bounds or scalars (defaults 1e-3 s and +inf);
            duration_min positive and finite, duration_max may be +inf.
        options: :class:`TimingOptions`.
        fixed: optional (K+1,) booleans (or a single one); True keeps that phase's
            duration constant.
        progress: optional callable ``progress(outer_iteration, durations, cost)``.

    Which candidate durations are accepted: the re-optimised (inner iLQR) cost must be
    finite and not higher than the current one, and the inner solve must have
    converged — unless the current inner solve has not converged either, then one that
    stopped at ``max_iter`` or the regularisation limit is accepted too (a lower cost is
    progress, but never trades a converged solve for an unconverged one). A candidate
    whose rollout the warm start cannot follow (non-finite) is warm-started from the
    current controls instead.

    ``converged`` in the result means the durations settled and the final inner solve
    converged; ``history["stopped"]`` says why the loop ended (:data:`STOP_REASONS`).
    """
    require_problem(problem)
    if not isinstance(options, TimingOptions):
        raise ArgumentTypeError(f"options must be a TimingOptions, got {type(options).__name__}")
    if progress is not None and not callable(progress):
        raise ArgumentTypeError(f"progress must be callable or None, got {type(progress).__name__}")
    for name, tree in (("x0", x0), ("u_init", u_init), ("params", params), ("durations", durations),
                       ("duration_min", duration_min), ("duration_max", duration_max)):
        if any(is_traced(leaf) for leaf in jax.tree_util.tree_leaves(tree)):
            raise ArgumentTypeError(f"{name} is traced: optimise_durations is a Python loop that needs "
                                    "concrete values, call it outside jit/vmap/grad")
    K1 = problem.num_phases
    durations = _durations_arg(durations, K1, "durations")
    if np.any(durations <= 0):
        raise ValueError(f"durations must be positive and finite, got {durations.tolist()}")
    lo = _durations_arg(duration_min, K1, "duration_min", default=1e-3)
    hi = _durations_arg(duration_max, K1, "duration_max", default=np.inf, allow_inf=True)
    if np.any(lo <= 0):
        raise ValueError(f"duration_min must be positive, got {lo.tolist()}")
    if np.any(lo > hi):
        raise ValueError(f"duration_min > duration_max: {lo.tolist()} > {hi.tolist()}")
    if fixed is None:
        free = np.ones(K1, bool)
    else:
        try:
            fixed_arr = np.asarray(fixed)
        except (TypeError, ValueError) as err:
            raise ArgumentTypeError(f"fixed must be booleans, one per phase: {err}") from None
        if fixed_arr.dtype.kind == "b":
            pass
        elif fixed_arr.dtype.kind in "iu" and np.all((fixed_arr == 0) | (fixed_arr == 1)):
            fixed_arr = fixed_arr.astype(bool)
        else:
            raise ArgumentTypeError(f"fixed must be booleans (or 0/1), one per phase, got {fixed!r}")
        if fixed_arr.shape not in ((), (K1,)):
            raise ValueError(f"fixed must have shape ({K1},), one per phase (or be a scalar), "
                             f"got {fixed_arr.shape}")
        free = ~np.broadcast_to(fixed_arr, (K1,))
    durations = np.clip(durations, lo, hi)
    x0_arr = jnp.asarray(real_array(x0, "x0")[0])

    opt_state = None
    if options.method is TimingMethod.OPTAX:
        opt_state = options.optimizer.init(jnp.log(jnp.asarray(durations)))
    hist = {"durations": [], "cost": [], "grad": [], "inner_iterations": [], "inner_status": [],
            "seconds": [], "candidates": [], "stopped": "max_outer", "final_status": None}
    t0 = time.perf_counter()
    sol = solve(problem, x0, u_init, params, durations, options=options.ilqr)
    if int(sol.status) == Status.NON_FINITE:
        raise ValueError("the initial rollout (x0, u_init, params, durations) is not finite; "
                         "cannot optimise durations")
    settled = False
    curvature, prev = None, None
    k = 0
    for k in range(1, options.max_outer + 1):
        hist["durations"].append(durations.copy())
        hist["cost"].append(float(sol.cost))
        hist["inner_iterations"].append(int(sol.iterations))
        hist["inner_status"].append(status_name(sol.status))
        if not np.any(free):
            hist["grad"].append(np.zeros(K1))
            hist["seconds"].append(time.perf_counter() - t0)
            hist["candidates"].append([])
            settled, hist["stopped"] = True, "all_fixed"
            break
        # The policy Hessian is only needed where there is no curvature model yet.
        need_hessian = options.method is TimingMethod.NEWTON and curvature is None
        hessian = need_hessian and (True if options.hessian == "autodiff" else "differences")
        J, g, H = duration_derivatives(problem, sol, x0_arr, params, durations, hessian=hessian)
        g = np.where(free, np.asarray(g), 0.0)
        if H is not None:
            H = np.where(np.outer(free, free), np.asarray(H), 0.0) + np.diag(~free)
        hist["grad"].append(g.copy())
        hist["seconds"].append(time.perf_counter() - t0)
        hist["candidates"].append([])
        if progress is not None:
            progress(k, durations, float(sol.cost))
        if not np.all(np.isfinite(g)) or (H is not None and not np.all(np.isfinite(H))):
            hist["stopped"] = "non_finite_derivatives"
            break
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
            # optax mixes its int32 step count with floats: give it the default promotion
            # rules even where the caller asked JAX for strict ones.
            with jax.numpy_dtype_promotion("standard"):
                updates, opt_state = options.optimizer.update(jnp.asarray(-g), opt_state)
            proposal = np.exp(np.log(durations) + np.asarray(updates))
        if not np.all(np.isfinite(proposal)):
            hist["stopped"] = "non_finite_step"
            break
        proposal = np.where(free, np.clip(proposal, lo, hi), durations)
        current_converged = int(sol.status) == Status.CONVERGED
        accepted = usable_seen = False
        for _ in range(options.backtracks + 1):
            # Warm start: the current policy executed at the proposed time scale (the
            # current controls where that rollout leaves the finite numbers).
            _, _, u_warm, _ = closed_loop_rollout(problem, x0_arr, sol.u, sol.x, sol.gains, params,
                                                  jnp.asarray(proposal))
            if not np.all(np.isfinite(np.asarray(u_warm))):
                u_warm = sol.u
            cand = solve(problem, x0, u_warm, params, proposal, options=options.ilqr)
            usable = _usable(cand, current_converged)
            usable_seen |= usable
            ok = usable and float(cand.cost) <= float(sol.cost)
            hist["candidates"][-1].append({"durations": proposal.copy(), "cost": float(cand.cost),
                                           "status": status_name(cand.status), "accepted": ok})
            if ok:
                accepted = True
                break
            proposal = np.where(free, 0.5 * (proposal + durations), durations)
        change = np.max(np.abs(proposal - durations) / durations)
        if not accepted:
            # No step along the update direction lowers the re-optimised cost: a local
            # optimum of the durations to the resolution of the inner solver — if any
            # candidate could be compared at all.
            if usable_seen:
                settled, hist["stopped"] = True, "no_improvement"
            else:
                hist["stopped"] = "candidates_failed"
            break
        durations, sol = proposal, cand
        if change < options.tol:
            settled, hist["stopped"] = True, "tol"
            break
    else:
        hist["stopped"] = "max_outer"
    hist["final_status"] = status_name(sol.status)
    converged = settled and int(sol.status) == Status.CONVERGED
    return TimingResult(sol, durations, problem.switching_times(durations), float(sol.cost), k,
                        converged, hist)
