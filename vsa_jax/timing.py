"""Temporal optimisation of the phase durations (thesis (4.26)-(4.32), Algorithm 2).

Each phase j gets a time scale beta_j with dt_j' = dt_j / beta_j, so its duration becomes
T_j' = T_j / beta_j and the switching times T_0 < T_1 < ... < T_f follow by summation
(4.31)-(4.32). The derivatives dJ/dbeta and d2J/dbeta2 come from differentiating the
whole closed-loop rollout of the current feedback policy (u_bar, L, x_bar held fixed)
with JAX, through every ``lax.scan`` step and transition: by the envelope argument, at
an iLQR fixed point this is the gradient of the optimal cost with respect to the scales.

The outer loop (Algorithm 2) is :func:`vsa_jax.outer.minimise` on theta = log T, with
dJ*/dtheta = -dJ/dbeta and d2J/dtheta2 = d2J/dbeta2 + diag(dJ/dbeta) at beta = 1. It
alternates iLQR to convergence with an update of theta — a safeguarded Newton step
(default; curvature from the policy Hessian at the first step, then secant-corrected),
a plain gradient step, or any optax optimiser — with a backtracking check that the
re-optimised cost went down, and keeps the durations inside user bounds.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import envelope
from .arraytypes import Array, ArrayLike, PyTree
from .checks import ArgumentTypeError, is_traced, option_enum, option_float, option_int, real_array
from .ilqr import ILQROptions, Solution, Status, closed_loop_rollout, solve, status_name
from .outer import Evaluation, OuterMethod, OuterOptions, OuterResult, minimise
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
        eta: gradient step size on log T (``GRADIENT``), per unit of dJ/dlog T
            (= -dJ/dbeta at beta = 1); finite, > 0.
        optimizer: an ``optax.GradientTransformation`` on log T (needed by ``OPTAX``;
            anything with callable ``init`` and ``update``), or None.
        max_step: largest change of any log T_j in one update (a trust region: the
            expansion in beta is only local), in (0, 1) and larger than ``tol`` (a
            smaller one would make every step look settled).
        tol: stop when a step changes every log T_j by less than ``tol`` (every
            duration by about ``tol`` relative), in [0, 1) (0: stop only when no step
            lowers the cost, or at ``max_outer``).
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
    "tol": "an accepted step changed every log-duration by less than tol (every duration by about tol "
           "relative), or the bounds left no step",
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
    ``CONVERGED``. history: dict of per-outer-iteration lists (durations, cost, grad
    dJ/dbeta, inner iterations, inner status names, seconds, and the candidates tried: a
    list per iteration of dicts with durations, cost, status and whether it was
    accepted), the final inner ``"final_status"`` and ``"stopped"``, the reason it
    stopped (a key of :data:`STOP_REASONS`, whose values explain them). status: the outer
    loop's :class:`~vsa_jax.ilqr.Status` code (a plain int, as saved files hold it):
    ``CONVERGED`` for ``"tol"`` or ``"all_fixed"`` with a converged inner solve (the
    inner solve's status where it did not converge), ``STALLED`` for
    ``"no_improvement"`` (a settled local optimum to the resolution of the steps, so
    ``converged`` may still be True), ``"candidates_failed"`` ``STALLED`` where a
    candidate had a finite cost and ``NON_FINITE`` where none had, ``MAX_ITER`` for
    ``"max_outer"``, ``NON_FINITE`` for ``"non_finite_derivatives"`` and
    ``"non_finite_step"``; None in results saved before the field existed.
    """

    solution: Solution
    durations: np.ndarray
    switching_times: np.ndarray
    cost: float
    outer_iterations: int
    converged: bool
    history: dict
    status: int | None = None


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


def _fixed_arg(fixed, K1: int) -> np.ndarray:
    """The (K+1,) booleans of ``fixed`` (None: none fixed), naming the argument."""
    if fixed is None:
        return np.zeros(K1, bool)
    try:
        arr = np.asarray(fixed)
    except (TypeError, ValueError) as err:
        raise ArgumentTypeError(f"fixed must be booleans, one per phase: {err}") from None
    if arr.dtype.kind in "iu" and np.all((arr == 0) | (arr == 1)):
        arr = arr.astype(bool)
    elif arr.dtype.kind != "b":
        raise ArgumentTypeError(f"fixed must be booleans (or 0/1), one per phase, got {fixed!r}")
    if arr.shape not in ((), (K1,)):
        raise ValueError(f"fixed must have shape ({K1},), one per phase (or be a scalar), got {arr.shape}")
    return np.broadcast_to(arr, (K1,)).copy()


def _check_arguments(problem, x0, u_init, params, durations, duration_min, duration_max, options, fixed,
                     progress) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(durations clipped into the bounds, duration_min, duration_max, fixed), checked."""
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
    return np.clip(durations, lo, hi), lo, hi, _fixed_arg(fixed, K1)


#: The outer loop's reasons (:data:`vsa_jax.outer.REASONS`) as :data:`STOP_REASONS` keys.
_STOPPED = {"settled": "tol", "fixed": "all_fixed", "max_iter": "max_outer"}
_OUTER_METHOD = {TimingMethod.NEWTON: OuterMethod.NEWTON, TimingMethod.GRADIENT: OuterMethod.GRADIENT,
                 TimingMethod.OPTAX: OuterMethod.OPTAX}


class _Durations:
    """J*(theta) of temporal optimisation, theta = log T: ``evaluate`` for
    :func:`vsa_jax.outer.minimise`, and the first curvature of NEWTON."""

    def __init__(self, problem, x0, params, durations, lo, hi, fixed, options: TimingOptions):
        self.problem, self.x0, self.params, self.options = problem, x0, params, options
        self.T0, self.lo, self.hi, self.fixed = durations, lo, hi, fixed

    def durations(self, theta: np.ndarray) -> np.ndarray:
        """T = exp(theta) inside the bounds; fixed phases keep their durations exactly."""
        return np.where(self.fixed, self.T0, np.clip(np.exp(theta), self.lo, self.hi))

    def evaluation(self, sol: Solution, durations: np.ndarray) -> Evaluation:
        """J* of the inner solve ``sol`` and (when the loop asks for it) dJ*/dlog T =
        -dJ/dbeta at beta = 1 (4.27)."""
        def gradient():
            _, g, _ = duration_derivatives(self.problem, sol, self.x0, self.params, durations, hessian=False)
            return -np.asarray(g)

        return Evaluation(float(sol.cost), gradient, None, sol, Status(int(sol.status)), durations)

    def __call__(self, theta: np.ndarray, warm: Evaluation | None) -> Evaluation:
        """The inner solve at T = exp(theta), warm started from the current policy executed
        at the new time scale (its controls where that rollout leaves the finite numbers)."""
        T = self.durations(theta)
        u = warm.solution.u
        _, _, u_warm, _ = closed_loop_rollout(self.problem, self.x0, u, warm.solution.x, warm.solution.gains,
                                              self.params, jnp.asarray(T))
        if not np.all(np.isfinite(np.asarray(u_warm))):
            u_warm = u
        sol = solve(self.problem, self.x0, u_warm, self.params, T, options=self.options.ilqr)
        return self.evaluation(sol, T)

    def hessian(self, ev: Evaluation) -> np.ndarray:
        """d2J/dtheta2 = d2J/dbeta2 + diag(dJ/dbeta) at beta = 1, the policy's (4.28)."""
        hessian = True if self.options.hessian == "autodiff" else "differences"
        _, g, H = duration_derivatives(self.problem, ev.solution, self.x0, self.params, ev.data, hessian=hessian)
        return np.asarray(H) + np.diag(np.asarray(g))


def _outer_options(options: TimingOptions) -> OuterOptions:
    return OuterOptions(method=_OUTER_METHOD[options.method], max_iter=options.max_outer, tol=options.tol,
                        max_step=options.max_step, backtracks=options.backtracks, eta=options.eta,
                        optimizer=options.optimizer)


def _history(res: OuterResult, durations: Callable[[np.ndarray], np.ndarray]) -> dict:
    """The outer loop's history in the units of the durations (dJ/dbeta = -dJ/dlog T)."""
    h = res.history
    return {"durations": [durations(t) for t in h["theta"]], "cost": list(h["cost"]),
            "grad": [-g for g in h["gradient"]],
            "inner_iterations": [int(e.solution.iterations) for e in h["iterates"]],
            "inner_status": [status_name(s) for s in h["status"]], "seconds": list(h["seconds"]),
            "candidates": [[{"durations": durations(c["theta"]), "cost": c["cost"], "status": status_name(c["status"]),
                             "accepted": c["accepted"]} for c in tried] for tried in h["candidates"]],
            "stopped": _STOPPED.get(res.reason, res.reason), "final_status": status_name(res.evaluation.status)}


def optimise_durations(problem: HybridProblem, x0: ArrayLike, u_init: ArrayLike, params: PyTree,
                       durations: ArrayLike, *, duration_min: ArrayLike | None = None,
                       duration_max: ArrayLike | None = None, options: TimingOptions = TimingOptions(),
                       fixed: ArrayLike | None = None,
                       progress: Callable[..., object] | None = None) -> TimingResult:
    """Algorithm 2: alternate iLQR and duration updates until the durations settle.

    The loop is :func:`vsa_jax.outer.minimise` on theta = log T with the envelope
    gradient dJ*/dlog T = -dJ/dbeta of :func:`duration_derivatives`.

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

    Which candidate durations are accepted (:func:`vsa_jax.outer.acceptable`): the
    re-optimised (inner iLQR) cost must be finite and not higher than the current one,
    and the inner solve must have converged — unless the current inner solve has not
    converged either, then one that stopped at ``max_iter``, the regularisation limit or
    stalled is accepted too (a lower cost is progress, but never trades a converged solve
    for an unconverged one). Each candidate's solve is warm started from the current
    policy executed at the proposed time scale (from the current controls where that
    rollout is not finite).

    ``converged`` in the result means the durations settled and the final inner solve
    converged; ``status`` is the outer loop's :class:`~vsa_jax.ilqr.Status`;
    ``history["stopped"]`` says why the loop ended (:data:`STOP_REASONS`).
    """
    durations, lo, hi, fixed = _check_arguments(problem, x0, u_init, params, durations, duration_min, duration_max,
                                                options, fixed, progress)
    x0_arr = jnp.asarray(real_array(x0, "x0")[0])
    sol = solve(problem, x0, u_init, params, durations, options=options.ilqr)
    if int(sol.status) == Status.NON_FINITE:
        raise ValueError("the initial rollout (x0, u_init, params, durations) is not finite; "
                         "cannot optimise durations")
    J = _Durations(problem, x0_arr, params, durations, lo, hi, fixed, options)
    theta = np.log(durations)
    lower, upper = np.where(fixed, theta, np.log(lo)), np.where(fixed, theta, np.log(hi))
    report = None if progress is None else (lambda k, t, cost: progress(k, J.durations(t), cost))
    res = minimise(J, theta, _outer_options(options), lower=lower, upper=upper, start=J.evaluation(sol, durations),
                   hessian=J.hessian if options.method is TimingMethod.NEWTON else None, progress=report)
    final = res.evaluation
    hist = _history(res, J.durations)
    settled = hist["stopped"] in ("tol", "no_improvement", "all_fixed")
    converged = settled and final.status == Status.CONVERGED
    return TimingResult(final.solution, final.data, problem.switching_times(final.data), float(final.cost),
                        res.iterations, converged, hist, int(res.status))
