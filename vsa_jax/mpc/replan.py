"""Re-planning: the plan that stands for "nothing solved yet" and one re-plan from a
measurement (schedule, warm start, solve), one compiled program per problem and options."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import compilation, xla_tuning
from ..arraytypes import ArrayLike, PyTree
from ..ilqr import Status, solve
from ..ilqr.constraints import zero_multipliers
from ..ilqr.program import under_transformation
from ..ilqr.status import code_of
from ..problem import HybridProblem, require_problem
from .types import Measurement, MPCOptions, Plan, Reference, as_measurement, as_plan, as_reference
from .validation import (
    check_measurement,
    check_options,
    check_phase_time,
    check_plan,
    check_reference,
    measurement_valid,
)
from .warm_start import shift_multipliers, warm_start
from .window import phase_schedule, window_params, window_position, windowed

__all__ = ["checked_replan", "replan", "replan_compile_count", "start_plan", "with_multipliers"]


def _start_plan(problem: HybridProblem, options: MPCOptions, reference: Reference, phase, elapsed) -> Plan:
    n, m, N, K1 = problem.state_dim, problem.control_dim, problem.num_steps, problem.num_phases
    current, origin = window_position(phase, K1, options)
    durations, active = phase_schedule(reference.durations, current, elapsed, min_remaining=options.min_remaining)
    return as_plan(Plan(u=reference.u, x=jnp.zeros((N + 1, n)), x_pre=jnp.zeros((K1 - 1, n)),
                         gains=jnp.zeros((N, m, n)), durations=durations, active=active, current=current,
                         elapsed=elapsed, origin=origin, cost=jnp.inf, status=0, iterations=0))


_start_plan_jit = jax.jit(_start_plan, static_argnums=(0, 1))


def start_plan(problem: HybridProblem, reference: Reference, phase: ArrayLike = 0, elapsed: ArrayLike = 0.0, *,
               options: MPCOptions = MPCOptions()) -> Plan:
    """A :class:`Plan` standing for "nothing solved yet" at (phase, elapsed): the
    reference's controls on the nominal schedule, zero gains. Hand it to the first
    :func:`replan`, whose warm start then is the reference.

    Raises:
        ValueError: naming the argument (:mod:`.validation`): a reference that does not
            cover the window or has non-positive durations, a phase out of range, a
            negative time, wrong options.
    """
    problem, options = require_problem(problem), check_options(options)
    check_reference(problem, reference)
    check_phase_time(problem, options, phase, elapsed, "")
    return _start_plan_jit(problem, options, as_reference(reference), jnp.asarray(phase, jnp.int32),
                           jnp.asarray(elapsed, jnp.float64))


def _replan(problem: HybridProblem, options: MPCOptions, plan: Plan, reference: Reference,
            measurement: Measurement, params) -> Plan:
    win = windowed(problem)
    current, origin = window_position(measurement.phase, problem.num_phases, options)
    elapsed = jnp.asarray(measurement.elapsed, jnp.float64)
    durations, active = phase_schedule(reference.durations, current, elapsed, min_remaining=options.min_remaining)
    u_init = warm_start(problem, plan, reference, measurement.x, params, current, elapsed, origin, durations,
                        active, options)
    multipliers = None
    if problem.constrained:
        multipliers = shift_multipliers(problem, plan, reference, current, elapsed, origin, durations, options)
    sol = solve(win, measurement.x, u_init, window_params(params, active), durations, options=options.ilqr,
                multipliers=multipliers)
    # Inputs known only at run time (inside a caller's jit) that fail the checks of
    # .validation: the plan says so instead of standing as a plan of clamped inputs.
    status = jnp.where(measurement_valid(problem, options, measurement, reference), sol.status,
                       code_of(Status.INVALID_INPUT, sol.status))
    return as_plan(Plan(u=sol.u, x=sol.x, x_pre=sol.x_pre, gains=sol.gains, durations=durations, active=active,
                         current=current, elapsed=elapsed, origin=origin, cost=sol.cost, status=status,
                         iterations=sol.iterations, multipliers=sol.multipliers))


_replan_jit = jax.jit(compilation.counted("mpc.replan")(_replan), static_argnums=(0, 1), **xla_tuning.jit_kwargs())
# Inside a caller's transformation: compiler options are for top-level programs only.
_replan_traced = jax.jit(compilation.counted("mpc.replan")(_replan), static_argnums=(0, 1))


def with_multipliers(problem: HybridProblem, plan: Plan, params: PyTree) -> Plan:
    """``plan`` with zero multipliers where it has none (a plan of :func:`start_plan`, or
    made by hand) and the problem has constraints: every plan of a problem then has the
    same structure, so re-plans share one compiled program."""
    if not problem.constrained or plan.multipliers is not None:
        return plan
    return plan._replace(multipliers=zero_multipliers(windowed(problem), window_params(params, plan.active)))


def replan(problem: HybridProblem, plan: Plan, reference: Reference, measurement: Measurement, params: PyTree, *,
           options: MPCOptions = MPCOptions()) -> Plan:
    """One re-plan from the measured state: schedule the window (:func:`phase_schedule`),
    warm-start it from ``plan`` shifted in time (:func:`warm_start`) and solve it
    with the iteration budget ``options.ilqr.max_iter``. Jitted with ``problem`` and
    ``options`` static; everything else is traced, so re-plans never recompile.

    Raises:
        ValueError: naming the argument and its field (:mod:`.validation`), before
            anything is compiled: a plan of another problem (its shapes), a reference that
            does not cover the window, a measurement with a phase out of range, a negative
            or non-finite time, a state of the wrong size, wrong options. Values traced by
            a caller's ``jit`` that fail these checks give ``Status.INVALID_INPUT``.
    """
    problem, options = require_problem(problem), check_options(options)
    check_plan(problem, plan)
    check_reference(problem, reference)
    check_measurement(problem, options, measurement)
    return checked_replan(problem, options, plan, reference, measurement, params)


def checked_replan(problem: HybridProblem, options: MPCOptions, plan: Plan, reference: Reference,
                   measurement: Measurement, params: PyTree) -> Plan:
    """The re-plan program of :func:`replan` on arguments it has checked (or that come
    from checked ones: the closed loop checks its inputs once and then re-plans from its
    own plans and the plant's measurements, whose values the program checks itself)."""
    plan = with_multipliers(problem, as_plan(plan), params)
    args = (plan, as_reference(reference), as_measurement(measurement), params)
    program = _replan_traced if under_transformation(args) else _replan_jit
    return program(problem, options, *args)


def replan_compile_count() -> int:
    """How many re-plan programs this process has compiled (one per problem, options
    and argument shapes)."""
    return compilation.compile_count("mpc.replan")
