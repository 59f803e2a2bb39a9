"""Solver settings: :class:`ILQROptions` and the enumerations of its choices."""

from __future__ import annotations

import dataclasses
import enum

import numpy as np

from ..checks import ArgumentTypeError, describe, option_bool, option_enum, option_float, option_int

__all__ = ["GAP_TOL", "MAX_ITER_LIMIT", "MAX_QP_ITERATIONS", "BoundsMode", "ILQROptions", "Shooting"]

MAX_ITER_LIMIT = 1_000_000  # History holds max_iter entries per field
MAX_QP_ITERATIONS = 1000


class BoundsMode(enum.Enum):
    """How control bounds enter the backward pass."""

    BOX_QP = "box_qp"  # box QP per step (active-set Newton), gains on the free subspace
    CLAMP = "clamp"  # the thesis: unconstrained step, clamp u, zero gains of clamped u


class Shooting(enum.Enum):
    """What the decision variables are.

    ``SINGLE``: the controls; the states are always the rollout of the controls from x0.
    ``MULTIPLE``: the controls and the states of every node (feasibility-driven DDP, as
    Crocoddyl's FDDP): the states may start as any guess, with defects between a node's
    step and the next node (and across every transition map) that the iterations close.
    """

    SINGLE = "single"
    MULTIPLE = "multiple"


# Largest defect (absolute, any component) at which a multiple-shooting trajectory counts
# as dynamically feasible; after a full step (alpha = 1) the defects are exactly zero.
GAP_TOL = 1e-10


@dataclasses.dataclass(frozen=True, kw_only=True)
class ILQROptions:
    """Solver settings (static: a new value compiles a new program).

    Every field is checked at construction; an error names the field and the values it
    accepts. Numbers are converted to Python ``int``/``float``/``bool`` (so that equal
    settings hash equally), ``bounds`` may be given as its string value.

    Attributes:
        max_iter: iteration limit, an int in [1, 1e6].
        tol: the stationarity tolerance: the solve is ``CONVERGED`` when the projected
            gradient of the cost with respect to the controls, in the relative units of
            :func:`~vsa_jax.ilqr.stopping.stationarity`, is at most ``tol`` everywhere (and,
            in multiple shooting, the defects are closed); in [0, 1) (0: never, run until
            another stop). That measure is first order: it says how much the cost could
            still fall, relative to |J|, if every control moved by one unit.
        stall_tol, stall_iterations: ``STALLED`` after ``stall_iterations`` (an int in
            [1, 1000]) accepted steps that each lowered the cost by less than
            ``stall_tol`` relative (in [0, 1)) and did not lower the stationarity measure
            below its lowest value so far, with no progress in between (rejected steps
            do not count), while the trajectory is not stationary: by default, no
            progress above the rounding of the cost. Where the model promises less than
            ``stall_tol`` relative no decrease can be measured, and the line search takes
            a step that does not raise the cost by more than that (the model is trusted
            below the rounding). (``stall_tol=1e-7, stall_iterations=1`` stops after the first
            step below 1e-7 relative: a cheap early stop for a rough solution, reported
            as ``STALLED``.)
        bounds: :class:`BoundsMode`, or its value ``"box_qp"`` / ``"clamp"``.
        mu_init, mu_min, mu_max, mu_factor: Levenberg-Marquardt regularisation
            mu of (2.30) and its schedule (decrease on success, increase on failure;
            below mu_min it is set to 0; above mu_max the solver stops with
            ``REGULARISATION_LIMIT``). All finite: mu_init, mu_min >= 0,
            mu_max > 0 with mu_min <= mu_max and mu_init <= mu_max (a large
            mu_max such as 1e30 practically disables the limit; inf is refused: the
            solver could then never stop for regularisation while mu overflows to inf),
            mu_factor > 1.
        alphas: step sizes tried by the line search (the forward pass), in the order
            given (largest first by convention; duplicates are harmless); a non-empty
            tuple of numbers in (0, 1] whose largest is at least ``alpha_decrease``
            (otherwise no step could ever lower the regularisation).
        parallel_line_search: evaluate all alphas at once with ``vmap`` and keep the
            lowest acceptable cost (one program for all step sizes, for where a rollout is
            latency-bound, e.g. on a GPU); otherwise (the default) backtrack from the
            first alpha and take the first acceptable one (Tassa et al., Crocoddyl),
            which on CPU is usually a single rollout per iteration and, on the acrobot and
            swing benchmarks, also needs fewer iterations.
        accept_ratio: minimum ratio of actual to expected cost reduction (sufficient
            decrease condition), in [0, 1).
        alpha_decrease, alpha_increase: an accepted step of at least ``alpha_decrease``
            lowers mu; one of at most ``alpha_increase`` raises it (between:
            unchanged). alpha_decrease in (0, 1], alpha_increase in [0, alpha_decrease).
        qp_iterations: active-set Newton iterations of the box QP (3+ controls), an int in [1, 1000].
        final_gains: when the solve stops right after an accepted step (at ``MAX_ITER``
            or ``STALLED``) recompute the gains at the final trajectory, so that the
            feedback law u_opt + L (x - x_opt) is expanded about x_opt itself. (A
            converged solve always has them: convergence is tested at the trajectory it
            returns.)
        shooting: :class:`Shooting`, or its value ``"single"`` (default) / ``"multiple"``.
            Multiple shooting takes the node states as decision variables too, so that
            :func:`solve` can start from a state guess ``x_init`` (docs/concepts.md,
            "Multiple shooting"); it converges only to a dynamically feasible trajectory.
        gap_accept_ratio: multiple shooting, while the defects are not closed: a step
            whose model predicts a cost *increase* (closing defects can cost) is accepted
            when the actual increase is at most ``gap_accept_ratio`` times the predicted
            one (Crocoddyl's ``th_acceptNegStep``); finite, >= 1. Unused in single
            shooting and once the trajectory is feasible.
        constraint_tol: problems with path, via or terminal constraints: the solve is
            ``CONVERGED`` when, besides stationarity of the Lagrangian to ``tol``, every
            constraint holds to ``constraint_tol`` (|h| and max(g, 0)) and complementarity
            |min(mu, -g)| is at most ``constraint_tol`` too; in (0, 1).
        penalty_init, penalty_factor, penalty_max: the augmented-Lagrangian penalty rho:
            its first value (> 0), the factor (> 1) it grows by after a subproblem that
            did not reduce the violation to a quarter, and its limit (>= penalty_init):
            when rho would exceed it while the constraints are still violated the solve
            ends ``INFEASIBLE`` with the least-violating trajectory it met. ``max_iter``
            counts the iterations of all subproblems together.
    """

    max_iter: int = 100
    tol: float = 1e-5
    stall_tol: float = 1e-13
    stall_iterations: int = 10
    bounds: BoundsMode = BoundsMode.BOX_QP
    mu_init: float = 1.0
    mu_min: float = 1e-6
    mu_max: float = 1e10
    mu_factor: float = 1.6
    alphas: tuple = (1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125, 0.01, 0.001)
    parallel_line_search: bool = False
    accept_ratio: float = 1e-4
    alpha_decrease: float = 0.5
    alpha_increase: float = 0.01
    qp_iterations: int = 8
    final_gains: bool = True
    shooting: Shooting = Shooting.SINGLE
    gap_accept_ratio: float = 2.0
    constraint_tol: float = 1e-8
    penalty_init: float = 1.0
    penalty_factor: float = 10.0
    penalty_max: float = 1e10

    def __post_init__(self):
        def put(field, value):
            object.__setattr__(self, field, value)

        name = "ILQROptions."
        put("max_iter", option_int(name + "max_iter", self.max_iter, 1, MAX_ITER_LIMIT))
        put("tol", option_float(name + "tol", self.tol, 0.0, 1.0, hi_open=True))
        put("stall_tol", option_float(name + "stall_tol", self.stall_tol, 0.0, 1.0, hi_open=True))
        put("stall_iterations", option_int(name + "stall_iterations", self.stall_iterations, 1, 1000))
        put("bounds", option_enum(name + "bounds", self.bounds, BoundsMode))
        put("mu_init", option_float(name + "mu_init", self.mu_init, 0.0))
        put("mu_min", option_float(name + "mu_min", self.mu_min, 0.0))
        put("mu_max", option_float(name + "mu_max", self.mu_max, 0.0, lo_open=True))
        put("mu_factor", option_float(name + "mu_factor", self.mu_factor, 1.0, lo_open=True))
        if self.mu_min > self.mu_max:
            raise ValueError(f"ILQROptions.mu_min ({self.mu_min:g}) must not exceed "
                             f"ILQROptions.mu_max ({self.mu_max:g})")
        if self.mu_init > self.mu_max:
            raise ValueError(f"ILQROptions.mu_init ({self.mu_init:g}) must not exceed "
                             f"ILQROptions.mu_max ({self.mu_max:g})")
        put("parallel_line_search", option_bool(name + "parallel_line_search", self.parallel_line_search))
        put("accept_ratio", option_float(name + "accept_ratio", self.accept_ratio, 0.0, 1.0, hi_open=True))
        put("alpha_decrease", option_float(name + "alpha_decrease", self.alpha_decrease, 0.0, 1.0,
                                           lo_open=True))
        put("alpha_increase", option_float(name + "alpha_increase", self.alpha_increase, 0.0, 1.0,
                                           hi_open=True))
        if not self.alpha_increase < self.alpha_decrease:
            raise ValueError(f"ILQROptions.alpha_increase ({self.alpha_increase:g}) must be smaller than "
                             f"ILQROptions.alpha_decrease ({self.alpha_decrease:g})")
        put("qp_iterations", option_int(name + "qp_iterations", self.qp_iterations, 1, MAX_QP_ITERATIONS))
        put("final_gains", option_bool(name + "final_gains", self.final_gains))
        put("shooting", option_enum(name + "shooting", self.shooting, Shooting))
        put("gap_accept_ratio", option_float(name + "gap_accept_ratio", self.gap_accept_ratio, 1.0))
        put("alphas", self._checked_alphas(self.alphas))
        put("constraint_tol", option_float(name + "constraint_tol", self.constraint_tol, 0.0, 1.0, lo_open=True,
                                           hi_open=True))
        put("penalty_init", option_float(name + "penalty_init", self.penalty_init, 0.0, lo_open=True))
        put("penalty_factor", option_float(name + "penalty_factor", self.penalty_factor, 1.0, lo_open=True))
        put("penalty_max", option_float(name + "penalty_max", self.penalty_max, 0.0, lo_open=True))
        if self.penalty_max < self.penalty_init:
            raise ValueError(f"ILQROptions.penalty_max ({self.penalty_max:g}) must not be smaller than "
                             f"ILQROptions.penalty_init ({self.penalty_init:g})")

    def _checked_alphas(self, alphas) -> tuple:
        name = "ILQROptions.alphas"
        if isinstance(alphas, np.ndarray) and alphas.ndim == 1:
            alphas = alphas.tolist()
        if not isinstance(alphas, (tuple, list)):
            raise ArgumentTypeError(f"{name} must be a non-empty tuple of step sizes in (0, 1], "
                                    f"got {describe(alphas)}")
        if not alphas:
            raise ValueError(f"{name} must be a non-empty tuple of step sizes in (0, 1], got ()")
        out = tuple(option_float(f"{name}[{i}]", a, 0.0, 1.0, lo_open=True) for i, a in enumerate(alphas))
        if max(out) < self.alpha_decrease:
            raise ValueError(f"the largest of ILQROptions.alphas ({max(out):g}) must be at least "
                             f"ILQROptions.alpha_decrease ({self.alpha_decrease:g}): with shorter steps "
                             "only, the regularisation could never decrease")
        return out
