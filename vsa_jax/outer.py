"""One outer loop over an optimal cost: minimise J*(theta) = min_u J(u; theta).

theta holds outer variables of an optimal-control problem: phase durations (as
theta = log T), a design, a held command. J*(theta) is the cost the inner solver (iLQR)
reaches at theta. The caller's ``evaluate(theta, warm_start)`` runs the inner solve at
theta, warm started from the :class:`Evaluation` of the current iterate (None: from
scratch), and returns an :class:`Evaluation`: J*, its gradient g = dJ*/dtheta (by the
envelope theorem the partial derivative of the cost at the fixed optimal policy,
:mod:`vsa_jax.envelope`), optionally a curvature estimate d2J/dtheta2, the inner
Solution and its :class:`~vsa_jax.ilqr.Status`. theta and g are in the caller's units
(g in cost units per unit of theta).

Methods (:class:`OuterMethod`):

- ``NEWTON``: theta+ = theta - B^-1 g over the components that may move (free, and not
  on a bound the gradient pushes them against: projected Newton). The first B is the
  envelope Hessian (the ``hessian`` callback of :func:`minimise`, else the Evaluation's
  ``curvature``) or the guess ``OuterOptions.curvature`` times the identity, made
  positive definite by :func:`vsa_jax.smallmat.clamp_eigenvalues` (eigenvalues at least
  :data:`CURVATURE_FLOOR` times the largest). Later ones are BFGS secant updates
  B+ = B - B s s' B / (s' B s) + y y' / (y' s) with s the step of theta and y the change
  of g between accepted iterates, skipped where y' s <= 0 would lose definiteness. The
  policy Hessian over-estimates the curvature of J* (the policy cost is at least J*,
  with equality at the expansion point), which the secant updates correct.
- ``GRADIENT``: theta+ = theta - eta g.
- ``OPTAX``: theta+ = theta + u, where (u, state) = optimizer.update(g, state).
- ``GOLDEN`` and ``SECANT``, 1-D: a grid over theta first (optional), then a refinement
  inside the bracket of the best grid point (its neighbours, or the bounds at the ends):
  golden-section search on the costs (derivative-free), or a safeguarded secant on g
  (curvature h from the secant of the two latest gradients where positive, else the
  Evaluation's curvature, else the guess; steps limited to ``max_step``, bisection
  towards the bracket's far end where a step leaves it, and the bracket shrunk to a
  sign change of g). These suit multi-modal or non-smooth 1-D costs.

Safeguards of NEWTON, GRADIENT and OPTAX: the step is scaled so that no component moves
by more than ``max_step`` (a trust region: the envelope expansion is local), projected
onto the box [lower, upper] (a component with lower == upper is fixed), and the
re-optimised candidate is accepted by :func:`acceptable`; otherwise the step is halved,
``backtracks`` times.

The acceptance rule: a candidate's cost must be finite and not higher than the current
one, and its inner solve must have converged, unless the current one has not converged
either; then a candidate that stopped at the iteration limit, the regularisation limit
or stalled is accepted too (a lower cost is progress, but a converged inner solve is
never traded for an unconverged one). Best-of choices (the best grid point, the best
golden-section point) follow :mod:`vsa_jax.ilqr.selection`.

The result's status (:class:`OuterResult`): ``CONVERGED`` when theta settled and the
final inner solve converged (settled with an unconverged inner solve: that solve's
status). Settled: an accepted step below ``tol`` in every component (NEWTON, GRADIENT,
OPTAX; a step the projection onto the box reduces to zero settles without a solve), a
proposed step below ``tol`` (SECANT), a bracket narrower than ``tol`` (GOLDEN, SECANT),
or every component fixed. ``STALLED`` when no step along the update gave an acceptable,
not higher cost; ``MAX_ITER`` when ``max_iter`` ran out; ``NON_FINITE`` for a
non-finite gradient, curvature or step, or when no candidate had a finite cost.
``reason`` says which (a key of :data:`REASONS`).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .arraytypes import ArrayLike
from .checks import (
    ArgumentTypeError,
    concrete_real,
    is_traced,
    option_bool,
    option_enum,
    option_float,
    option_int,
    real_array,
)
from .ilqr import Solution, Status
from .ilqr.selection import best_index
from .smallmat import clamp_eigenvalues

__all__ = [
    "CURVATURE_FLOOR", "REASONS", "Evaluation", "OuterMethod", "OuterOptions", "OuterResult", "acceptable",
    "minimise", "usable",
]

#: Smallest eigenvalue of NEWTON's curvature model, relative to the largest.
CURVATURE_FLOOR = 1e-6
_GOLDEN_RATIO = (math.sqrt(5.0) - 1.0) / 2.0
_FALLBACK_STATUSES = (Status.MAX_ITER, Status.REGULARISATION_LIMIT, Status.STALLED)

REASONS = {
    "settled": "an accepted step (SECANT: a proposed step; GOLDEN: the bracket) was below tol in every "
               "component of theta, or the projected step was zero",
    "no_improvement": "no step along the update (with its halvings) gave an acceptable, not higher cost: a "
                      "local optimum to the resolution of the inner solver",
    "candidates_failed": "no candidate of the last update could be compared (non-finite cost, or not "
                         "converged where the current inner solve converged): nothing is known",
    "fixed": "every component of theta is fixed (lower == upper)",
    "non_finite_derivatives": "the gradient (or the curvature) at the current theta is not finite",
    "non_finite_step": "the update proposed a non-finite theta",
    "max_iter": "max_iter iterations (GOLDEN, SECANT: refinement steps) ran",
}


class OuterMethod(enum.Enum):
    """How the outer loop updates theta (module docstring)."""

    NEWTON = "newton"
    GRADIENT = "gradient"
    OPTAX = "optax"
    GOLDEN = "golden"
    SECANT = "secant"


_ONE_D = (OuterMethod.GOLDEN, OuterMethod.SECANT)


class Evaluation(NamedTuple):
    """J*(theta) and what the loop needs of it, as returned by ``evaluate``.

    cost: J*(theta), float. gradient: dJ*/dtheta with theta's shape (None for GOLDEN,
    which needs none). curvature: an optional estimate of d2J*/dtheta2 (p, p) (a scalar
    for 1-D theta). Either may be a function of no arguments returning it, called only
    where the loop needs it (the envelope derivatives cost a compiled program and a
    rollout; a rejected candidate or a grid point needs none). solution: the inner
    Solution (the warm start of the next solves). status: the inner solve's
    :class:`~vsa_jax.ilqr.Status` (default ``CONVERGED``: an exact evaluation). data:
    anything else the caller wants back (the inner result, the durations, ...). theta:
    filled in by the loop.
    """

    cost: float
    gradient: np.ndarray | float | Callable[[], ArrayLike] | None = None
    curvature: np.ndarray | float | Callable[[], ArrayLike] | None = None
    solution: Solution | None = None
    status: Status = Status.CONVERGED
    data: object = None
    theta: np.ndarray | None = None


@dataclasses.dataclass(frozen=True, kw_only=True)
class OuterOptions:
    """Settings of :func:`minimise`. Every field is checked at construction; an error
    names the field and the values it accepts.

    Attributes:
        method: :class:`OuterMethod` or its string value.
        max_iter: outer iterations (GOLDEN, SECANT: refinement steps after the grid), an
            int in [0, 100000] (0: only the start or the grid).
        tol: theta has settled when an accepted step (SECANT: a proposed one) changes
            every component by less than tol (theta's units; GOLDEN: the bracket width),
            in [0, inf).
        max_step: largest change of any component of theta in one step (a trust region),
            > 0, or None (no limit).
        backtracks: halvings of a step whose candidate is not accepted (NEWTON, GRADIENT,
            OPTAX), an int in [0, 60].
        eta: GRADIENT's step size per unit of g, > 0.
        optimizer: an ``optax.GradientTransformation`` on theta (anything with callable
            ``init`` and ``update``), needed by OPTAX.
        curvature: a guess of d2J*/dtheta2 (> 0) for the first NEWTON step (times the
            identity) and SECANT's steps without a positive curvature, or None.
        sweep_back: after the grid's forward sweep (each point warm started from its left
            neighbour), re-evaluate every point warm started from its right neighbour and
            keep the better of the two.
    """

    method: OuterMethod = OuterMethod.NEWTON
    max_iter: int = 30
    tol: float = 1e-4
    max_step: float | None = 0.2
    backtracks: int = 4
    eta: float = 0.1
    optimizer: object | None = None
    curvature: float | None = None
    sweep_back: bool = False

    def __post_init__(self):
        def put(field, value):
            object.__setattr__(self, field, value)

        name = "OuterOptions."
        put("method", option_enum(name + "method", self.method, OuterMethod))
        put("max_iter", option_int(name + "max_iter", self.max_iter, 0, 100_000))
        put("tol", option_float(name + "tol", self.tol, 0.0))
        if self.max_step is not None:
            put("max_step", option_float(name + "max_step", self.max_step, 0.0, lo_open=True))
        put("backtracks", option_int(name + "backtracks", self.backtracks, 0, 60))
        put("eta", option_float(name + "eta", self.eta, 0.0, lo_open=True))
        if self.curvature is not None:
            put("curvature", option_float(name + "curvature", self.curvature, 0.0, lo_open=True))
        put("sweep_back", option_bool(name + "sweep_back", self.sweep_back))
        if self.optimizer is not None and not (callable(getattr(self.optimizer, "init", None))
                                               and callable(getattr(self.optimizer, "update", None))):
            raise ArgumentTypeError("OuterOptions.optimizer must be an optax.GradientTransformation "
                                    f"(callable init and update), got {type(self.optimizer).__name__}")
        if self.method is OuterMethod.OPTAX and self.optimizer is None:
            raise ValueError("OuterOptions.method OPTAX needs OuterOptions.optimizer (an optax.GradientTransformation)")


class OuterResult(NamedTuple):
    """Result of :func:`minimise`.

    theta: the final theta (theta0's shape; a float for GOLDEN and SECANT). evaluation:
    its :class:`Evaluation` (the best one found). iterations: outer iterations run (for
    GOLDEN and SECANT the refinement's). status: :class:`~vsa_jax.ilqr.Status` (module
    docstring). reason: a key of :data:`REASONS`. history: per-iteration lists "theta",
    "cost", "gradient" (zero on fixed components), "status" (inner), "seconds" (since the
    loop started) and "candidates" (per iteration, a list of dicts with "theta", "cost",
    "status" and "accepted"), "iterates" (the current Evaluation of each iteration);
    GOLDEN and SECANT add "grid" (the grid's Evaluations after
    its sweeps) and "bracket" (lo, hi); "evaluations" counts the calls of ``evaluate``.
    """

    theta: np.ndarray | float
    evaluation: Evaluation
    iterations: int
    status: Status
    reason: str
    history: dict


def usable(candidate: Evaluation, current: Evaluation) -> bool:
    """A candidate can be compared with the current iterate: its cost is finite and its
    inner solve converged, or the current one has not converged either and the candidate
    stopped at the iteration limit, the regularisation limit or stalled."""
    if not np.isfinite(candidate.cost):
        return False
    if candidate.status == Status.CONVERGED:
        return True
    return current.status != Status.CONVERGED and candidate.status in _FALLBACK_STATUSES


def acceptable(candidate: Evaluation, current: Evaluation) -> bool:
    """The acceptance rule: :func:`usable` and a cost not higher than the current one."""
    return usable(candidate, current) and candidate.cost <= current.cost


def _lazy(value):
    """A derivative an Evaluation holds, evaluated if it is a callable."""
    return value() if callable(value) else value


def _scalar(value) -> float:
    """A 1-D theta's derivative as a float (NaN for None)."""
    return math.nan if value is None else float(np.reshape(np.asarray(value, np.float64), ()))


def _best(evaluations: Sequence[Evaluation]) -> int:
    """Index of the best Evaluation by :func:`vsa_jax.ilqr.selection.best_index` (-1: none)."""
    if not evaluations:
        return -1
    return int(best_index(np.array([e.cost for e in evaluations], np.float64),
                          np.array([int(e.status) for e in evaluations], np.int32)))


def _limit(step: np.ndarray, max_step: float | None) -> np.ndarray:
    """The step scaled so that its largest component is at most ``max_step``."""
    size = float(np.max(np.abs(step))) if step.size else 0.0
    return step * (max_step / size) if max_step is not None and size > max_step else step


def _bfgs_update(B: np.ndarray, s: np.ndarray, y: np.ndarray) -> np.ndarray:
    """B - B s s' B / (s' B s) + y y' / (y' s); B unchanged where y' s <= 0 (relative)."""
    sy = float(s @ y)
    if sy <= 1e-12 * np.linalg.norm(s) * np.linalg.norm(y):
        return B
    Bs = B @ s
    return B - np.outer(Bs, Bs) / float(s @ Bs) + np.outer(y, y) / sy


class _Run:
    """The bookkeeping of one call of :func:`minimise`: evaluations and the history."""

    def __init__(self, evaluate: Callable, progress: Callable | None):
        self.evaluate, self.progress, self.t0 = evaluate, progress, time.perf_counter()
        self.history = {"theta": [], "cost": [], "gradient": [], "status": [], "seconds": [], "candidates": [],
                        "iterates": [], "evaluations": 0}

    def __call__(self, theta, warm: Evaluation | None) -> Evaluation:
        ev = self.evaluate(theta, warm)
        if not isinstance(ev, Evaluation):
            raise ArgumentTypeError(f"evaluate must return an Evaluation, got {type(ev).__name__}")
        self.history["evaluations"] += 1
        return ev._replace(cost=float(ev.cost), status=Status(int(ev.status)), theta=theta)

    def record(self, k: int, cur: Evaluation, gradient) -> None:
        h = self.history
        h["theta"].append(np.copy(cur.theta))
        h["cost"].append(cur.cost)
        h["gradient"].append(None if gradient is None else np.copy(gradient))
        h["status"].append(cur.status)
        h["seconds"].append(time.perf_counter() - self.t0)
        h["candidates"].append([])
        h["iterates"].append(cur)
        if self.progress is not None:
            self.progress(k, np.copy(cur.theta), cur.cost)

    def report(self, ev: Evaluation) -> Evaluation:
        """A grid evaluation reported to ``progress`` as iteration 0."""
        if self.progress is not None:
            self.progress(0, np.copy(ev.theta), ev.cost)
        return ev

    def candidate(self, cand: Evaluation, accepted: bool) -> None:
        self.history["candidates"][-1].append({"theta": np.copy(cand.theta), "cost": cand.cost,
                                               "status": cand.status, "accepted": accepted})

    def result(self, cur: Evaluation, k: int, reason: str) -> OuterResult:
        if reason in ("settled", "fixed"):
            status = cur.status
        elif reason == "no_improvement":
            status = Status.STALLED
        elif reason == "candidates_failed":
            tried = self.history["candidates"][-1] if self.history["candidates"] else []
            status = Status.STALLED if any(np.isfinite(c["cost"]) for c in tried) else Status.NON_FINITE
        elif reason == "max_iter":
            status = Status.MAX_ITER
        else:
            status = Status.NON_FINITE
        return OuterResult(cur.theta, cur, k, status, reason, self.history)


class _Stepper:
    """The proposals of NEWTON, GRADIENT and OPTAX: theta+ - theta from the gradient g."""

    def __init__(self, options: OuterOptions, free: np.ndarray, theta0: np.ndarray, hessian: Callable | None):
        self.options, self.free, self.hessian = options, free, hessian
        self.model, self.previous, self.state = None, None, None
        if options.method is OuterMethod.OPTAX:
            self.state = options.optimizer.init(jnp.asarray(theta0))

    def first_curvature(self, cur: Evaluation) -> np.ndarray | None:
        """The first curvature model: the envelope Hessian or the guess, positive definite."""
        p = self.free.size
        H = self.hessian(cur) if self.hessian is not None else _lazy(cur.curvature)
        if H is None:
            if self.options.curvature is None:
                raise ValueError("NEWTON needs a first curvature: a hessian callback, Evaluation.curvature "
                                 "or OuterOptions.curvature")
            H = self.options.curvature * np.eye(p)
        H = np.reshape(np.asarray(H, np.float64), (p, p))
        if not np.all(np.isfinite(H)):
            return None
        H = np.where(np.outer(self.free, self.free), H, 0.0) + np.diag(~self.free)
        return np.asarray(clamp_eigenvalues(H, CURVATURE_FLOOR))

    def step(self, theta: np.ndarray, g: np.ndarray, cur: Evaluation, lower: np.ndarray,
             upper: np.ndarray) -> np.ndarray | None:
        """The step of theta (trust-region limited; fixed components 0), None when the
        curvature is not finite. NEWTON solves for the components that may move: free
        and not on a bound that the gradient pushes them against (projected Newton)."""
        o = self.options
        if o.method is OuterMethod.NEWTON:
            if self.model is None:
                self.model = self.first_curvature(cur)
                if self.model is None:
                    return None
            else:
                self.model = _bfgs_update(self.model, theta - self.previous[0], g - self.previous[1])
            self.previous = (theta, g)
            moving = self.free & ~((theta <= lower) & (g > 0)) & ~((theta >= upper) & (g < 0))
            reduced = np.where(np.outer(moving, moving), self.model, 0.0) + np.diag(~moving)
            return _limit(-np.linalg.solve(reduced, g * moving), o.max_step)
        if o.method is OuterMethod.GRADIENT:
            return _limit(-o.eta * g, o.max_step)
        # optax mixes its int32 step count with floats: give it the default promotion rules
        # even where the caller asked JAX for strict ones.
        with jax.numpy_dtype_promotion("standard"):
            updates, self.state = o.optimizer.update(jnp.asarray(g), self.state)
        return _limit(np.asarray(updates, np.float64).reshape(theta.shape) * self.free, o.max_step)


def _backtrack(run: _Run, cur: Evaluation, proposal: np.ndarray, free: np.ndarray,
               backtracks: int) -> tuple[Evaluation | None, bool]:
    """Candidates from ``proposal`` halfway back towards the current theta, ``backtracks``
    times, until one is :func:`acceptable`. Returns (the accepted one or None, whether any
    candidate was :func:`usable`)."""
    usable_seen = False
    for _ in range(backtracks + 1):
        cand = run(proposal, cur)
        ok = acceptable(cand, cur)
        run.candidate(cand, ok)
        if ok:
            return cand, True
        usable_seen |= usable(cand, cur)
        proposal = np.where(free, 0.5 * (proposal + cur.theta), cur.theta)
    return None, usable_seen


def _descend(run: _Run, cur: Evaluation, options: OuterOptions, lower: np.ndarray, upper: np.ndarray,
             hessian: Callable | None) -> OuterResult:
    """NEWTON, GRADIENT, OPTAX from ``cur`` (module docstring)."""
    free = lower < upper
    stepper = _Stepper(options, free, cur.theta, hessian)
    k = 0
    for k in range(1, options.max_iter + 1):
        if not np.any(free):
            run.record(k, cur, np.zeros_like(cur.theta))
            return run.result(cur, k, "fixed")
        cur = cur._replace(gradient=_lazy(cur.gradient))
        g = None if cur.gradient is None else np.where(free, np.reshape(np.asarray(cur.gradient, np.float64),
                                                                        cur.theta.shape), 0.0)
        run.record(k, cur, g)
        if g is None or not np.all(np.isfinite(g)):
            return run.result(cur, k, "non_finite_derivatives")
        step = stepper.step(cur.theta, g, cur, lower, upper)
        if step is None:
            return run.result(cur, k, "non_finite_derivatives")
        proposal = cur.theta + step
        if not np.all(np.isfinite(proposal)):
            return run.result(cur, k, "non_finite_step")
        proposal = np.where(free, np.clip(proposal, lower, upper), cur.theta)
        if np.all(proposal == cur.theta):  # pushed against the bounds: nothing to try
            return run.result(cur, k, "settled")
        cand, usable_seen = _backtrack(run, cur, proposal, free, options.backtracks)
        if cand is None:
            return run.result(cur, k, "no_improvement" if usable_seen else "candidates_failed")
        change = np.max(np.abs(cand.theta - cur.theta))
        cur = cand
        if change < options.tol:
            return run.result(cur, k, "settled")
    return run.result(cur, k, "max_iter")


def _grid(run: _Run, grid: np.ndarray, sweep_back: bool) -> list[Evaluation]:
    """Every grid point, each warm started from its left neighbour; with ``sweep_back``
    again from its right neighbour, the better of the two kept (ties: the first)."""
    points: list[Evaluation] = []
    for x in grid:
        points.append(run.report(run(float(x), points[-1] if points else None)))
    if sweep_back:
        for i in range(len(points) - 2, -1, -1):
            cand = run.report(run(float(grid[i]), points[i + 1]))
            if _best([points[i], cand]) == 1:
                points[i] = cand
    return points


def _golden(run: _Run, cur: Evaluation, lo: float, hi: float, options: OuterOptions) -> OuterResult:
    """Golden-section search on [lo, hi] (``max_iter`` reductions of the bracket by the
    ratio (sqrt 5 - 1) / 2 after its two interior points); the best point seen wins.
    Comparisons follow the selection rule (ties: the left point)."""
    a, c, r = lo, hi, _GOLDEN_RATIO
    e1 = run(c - r * (c - a), cur)
    e2 = run(a + r * (c - a), cur)
    best = cur
    for e in (e1, e2):
        best = e if _best([best, e]) == 1 else best
    reason, k = "max_iter", 0
    for k in range(1, options.max_iter + 1):
        run.record(k, best, None)
        if c - a < options.tol:
            reason = "settled"
            break
        if _best([e1, e2]) == 0:  # the minimum lies in [a, x2]
            c, e2 = e2.theta, e1
            e1 = new = run(c - r * (c - a), best)
        else:  # in [x1, c]
            a, e1 = e1.theta, e2
            e2 = new = run(a + r * (c - a), best)
        better = _best([best, new]) == 1
        run.candidate(new, better)
        best = new if better else best
    if reason == "max_iter" and c - a < options.tol:
        reason = "settled"
    return run.result(best, k, reason)


def _secant_curvature(cur: Evaluation, prev: Evaluation | None, guess: float | None) -> float | None:
    """h for the secant step: the secant of the two latest gradients where positive,
    else the Evaluation's curvature where positive, else the guess (None: no curvature)."""
    if prev is not None and prev.theta != cur.theta and np.isfinite(prev.gradient):
        h = (cur.gradient - prev.gradient) / (cur.theta - prev.theta)
        if h > 0:
            return float(h)
    curvature = _lazy(cur.curvature)
    if curvature is not None:
        h = float(np.reshape(np.asarray(curvature, np.float64), ()))
        if np.isfinite(h) and h > 0:
            return h
    return guess


def _secant(run: _Run, cur: Evaluation, lo: float, hi: float, options: OuterOptions) -> OuterResult:
    """Safeguarded secant on g = dJ*/dtheta in the bracket (lo, hi): a step -g / h limited
    to ``max_step``, bisection towards the bracket's far end where the step leaves it, the
    bracket shrunk to a sign change of g, a failed candidate halving the next step; a
    candidate replaces the current point by the acceptance rule."""
    max_step = math.inf if options.max_step is None else options.max_step
    prev, k = None, 0
    for k in range(1, options.max_iter + 1):
        g = _scalar(_lazy(cur.gradient))
        cur = cur._replace(gradient=g)
        run.record(k, cur, g)
        if not np.isfinite(g):
            return run.result(cur, k, "non_finite_derivatives")
        if g == 0.0 or hi - lo < options.tol:
            return run.result(cur, k, "settled")
        h = _secant_curvature(cur, prev, options.curvature)
        step = float(np.clip(-g / h, -max_step, max_step)) if h is not None else -math.copysign(max_step, g)
        x = cur.theta + step
        if not lo < x < hi:  # outside the bracket: bisect towards its far end
            x = 0.5 * (cur.theta + (hi if step > 0 else lo))
        if abs(x - cur.theta) < options.tol:
            return run.result(cur, k, "settled")
        new = run(x, cur)
        compared = usable(new, cur)
        if compared:
            new = new._replace(gradient=_scalar(_lazy(new.gradient)))
            compared = bool(np.isfinite(new.gradient))
        if not compared:
            run.candidate(new, False)
            max_step = 0.5 * abs(x - cur.theta)
            continue
        if np.sign(new.gradient) != np.sign(g):  # the minimum lies between them
            lo, hi = min(x, cur.theta), max(x, cur.theta)
        elif step > 0:
            lo = max(lo, cur.theta)
        else:
            hi = min(hi, cur.theta)
        ok = acceptable(new, cur)
        run.candidate(new, ok)
        prev, cur = (cur, new) if ok else (new, cur)
    return run.result(cur, k, "max_iter")


def _bounds(value, default: float, shape: tuple, name: str) -> np.ndarray:
    """A real array of theta's shape (a scalar is broadcast) without NaN, naming it."""
    _, arr = real_array(default if value is None else value, name)
    if arr is None:
        raise ArgumentTypeError(f"{name} must be concrete (minimise runs outside jit)")
    if arr.shape not in ((), shape):
        raise ValueError(f"{name} must have theta's shape {shape} (or be a scalar), got {arr.shape}")
    if np.any(np.isnan(arr)):
        raise ValueError(f"{name} must not be NaN, got {arr.tolist()}")
    return np.broadcast_to(arr, shape).astype(np.float64)


def _check_arguments(evaluate, theta0, options, grid, start, hessian, progress) -> None:
    if not callable(evaluate):
        raise ArgumentTypeError(f"evaluate must be callable, got {type(evaluate).__name__}")
    if not isinstance(options, OuterOptions):
        raise ArgumentTypeError(f"options must be an OuterOptions, got {type(options).__name__}")
    for name, fn in (("hessian", hessian), ("progress", progress)):
        if fn is not None and not callable(fn):
            raise ArgumentTypeError(f"{name} must be callable or None, got {type(fn).__name__}")
    if start is not None and not isinstance(start, Evaluation):
        raise ArgumentTypeError(f"start must be an Evaluation or None, got {type(start).__name__}")
    if is_traced(theta0):
        raise ArgumentTypeError("theta0 is traced: minimise is a Python loop that needs concrete values")
    if theta0 is None and (options.method not in _ONE_D or (grid is None and start is None)):
        raise ValueError("theta0 is needed (GOLDEN and SECANT may start from a grid instead)")
    if grid is not None and options.method not in _ONE_D:
        raise ValueError(f"grid is for GOLDEN and SECANT, not {options.method.name}")


def minimise(evaluate: Callable[[np.ndarray | float, Evaluation | None], Evaluation],
             theta0: ArrayLike | None = None, options: OuterOptions = OuterOptions(), *,
             lower: ArrayLike | None = None, upper: ArrayLike | None = None, grid: ArrayLike | None = None,
             start: Evaluation | None = None, hessian: Callable[[Evaluation], ArrayLike] | None = None,
             progress: Callable[[int, np.ndarray, float], object] | None = None) -> OuterResult:
    """Minimise the optimal cost J*(theta) by the method of ``options`` (module docstring).

    Args:
        evaluate: ``evaluate(theta, warm_start) -> Evaluation``; theta a NumPy array of
            theta0's shape (a float for GOLDEN and SECANT), warm_start the Evaluation of
            the current iterate (the grid's neighbour) or None.
        theta0: the start, clipped into the bounds (GOLDEN and SECANT with a grid: not
            needed).
        options: :class:`OuterOptions`.
        lower, upper: the box of theta (arrays of theta's shape or scalars; defaults -inf
            and +inf); a component with lower == upper is held fixed.
        grid: GOLDEN and SECANT: increasing points in [lower, upper] evaluated first; the
            refinement runs in the bracket of the best one. Without a grid it starts at
            theta0 in [lower, upper].
        start: the Evaluation at theta0 if the caller has it (not evaluated again).
        hessian: NEWTON's first curvature, ``hessian(evaluation) -> (p, p)`` d2J/dtheta2
            at the start (else the Evaluation's ``curvature``, else the guess
            ``OuterOptions.curvature``).
        progress: called once per iteration as ``progress(iteration, theta, cost)``
            (GOLDEN, SECANT: also after each grid evaluation, as iteration 0).

    Returns an :class:`OuterResult`.
    """
    _check_arguments(evaluate, theta0, options, grid, start, hessian, progress)
    run = _Run(evaluate, progress)
    one_d = options.method in _ONE_D
    shape = () if one_d else np.shape(np.asarray(theta0))
    lower = _bounds(lower, -np.inf, shape, "lower")
    upper = _bounds(upper, np.inf, shape, "upper")
    if np.any(lower > upper):
        raise ValueError(f"lower > upper: {lower.tolist()} > {upper.tolist()}")
    if one_d:
        return _search(run, theta0, options, float(lower), float(upper), grid, start)
    _, theta = real_array(theta0, "theta0")
    if not np.all(np.isfinite(theta)):
        raise ValueError(f"theta0 must be finite, got {theta.tolist()}")
    theta = np.clip(theta, lower, upper)
    cur = run(theta, None) if start is None else start._replace(cost=float(start.cost), theta=theta,
                                                                status=Status(int(start.status)))
    return _descend(run, cur, options, lower, upper, hessian)


def _search(run: _Run, theta0, options: OuterOptions, lower: float, upper: float, grid, start) -> OuterResult:
    """GOLDEN and SECANT: the grid (if any), its bracket, then the refinement."""
    if grid is not None:
        _, xs = real_array(grid, "grid")
        xs = np.atleast_1d(xs)
        if xs.ndim != 1 or xs.size == 0 or not np.all(np.isfinite(xs)) or np.any(np.diff(xs) <= 0):
            raise ValueError(f"grid must be a non-empty, finite, increasing 1-D sequence, got {xs.tolist()}")
        if xs[0] < lower or xs[-1] > upper:
            raise ValueError(f"grid must lie in [lower, upper] = [{lower:g}, {upper:g}], got {xs.tolist()}")
        points = _grid(run, xs, options.sweep_back)
        run.history["grid"] = points
        i = _best(points)
        if i < 0:
            run.history["bracket"] = (lower, upper)
            return run.result(points[0], 0, "candidates_failed")
        lo = float(xs[i - 1]) if i > 0 else lower
        hi = float(xs[i + 1]) if i + 1 < xs.size else upper
        cur = points[i]
    else:
        x = float(np.clip(concrete_real(np.reshape(np.asarray(theta0), ()), "theta0"), lower, upper))
        cur = run(x, None) if start is None else start._replace(cost=float(start.cost), theta=x,
                                                                status=Status(int(start.status)))
        lo, hi = lower, upper
    run.history["bracket"] = (lo, hi)
    refine = _golden if options.method is OuterMethod.GOLDEN else _secant
    return refine(run, cur, lo, hi, options)
