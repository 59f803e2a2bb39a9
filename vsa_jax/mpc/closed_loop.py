"""The closed loop: plant segments under a plan, re-plans between them (:func:`run`), and a
plant whose phases switch on the clock (:func:`time_based_plant`)."""

from __future__ import annotations

import functools
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .. import xla_tuning
from ..arraytypes import PyTree
from ..checks import ArgumentTypeError, describe, option_float, option_int
from ..ilqr import phase_step, transition_of
from ..problem import HybridProblem, require_problem
from .feedback import feedback
from .replan import checked_replan, replan, start_plan
from .types import INDEX_SLACK, Measurement, MPCOptions, MPCRun, Plan, Reference, TimedPlantState, as_plan
from .validation import check_options, check_plant_state

__all__ = ["execute", "run", "segment", "time_based_plant"]


def _segment(plant, plant_state, plan, plant_params):
    return plant(plant_state, plan, plant_params)


def segment(plant: Callable, plant_state: PyTree, plan: Plan,
            plant_params: PyTree) -> tuple[PyTree, Measurement, PyTree]:
    """One jitted plant segment under ``plan``: (plant_state, measurement, log)."""
    if isinstance(plant_state, TimedPlantState):  # fixed dtypes: one compiled segment
        plant_state = TimedPlantState(jnp.asarray(plant_state.x, jnp.float64),
                                      jnp.asarray(plant_state.phase, jnp.int32),
                                      jnp.asarray(plant_state.elapsed, jnp.float64))
    return _segment_jit(plant, plant_state, as_plan(plan), plant_params)


_segment_jit = jax.jit(_segment, static_argnums=0, **xla_tuning.jit_kwargs())


def execute(plant: Callable, plan: Plan, plant_state: PyTree, plant_params: PyTree,
            segments: int) -> tuple[PyTree, Measurement, PyTree]:
    """Run the plant for ``segments`` segments under one fixed plan (no re-planning):
    open-loop or time-indexed feedback baselines on the same plant program as the MPC.
    Returns (final plant state, last measurement, stacked logs)."""
    logs = []
    meas = None
    for _ in range(option_int("segments", segments, 1)):
        plant_state, meas, log = segment(plant, plant_state, plan, plant_params)
        logs.append(log)
    return plant_state, meas, _stack(logs)


def _stack(logs):
    logs = jax.device_get(logs)
    return jax.tree_util.tree_map(lambda *a: np.stack(a), *logs)


def run(problem: HybridProblem, reference: Reference, measurement: Measurement, params: PyTree, *,
        plant: Callable, plant_state: PyTree, plant_params: PyTree, num_replans: int,
        options: MPCOptions = MPCOptions(), plan: Plan | None = None, stop: Callable | None = None) -> MPCRun:
    """Receding-horizon control of ``plant``: re-plan, run a segment, repeat.

    Args:
        problem: the task (the planner's model; its params are ``params``).
        reference: :class:`Reference` (fallback controls and the nominal schedule).
        measurement: the plant's first :class:`Measurement`.
        params: the planner's parameter pytree.
        plant: ``plant(plant_state, plan, plant_params) -> (plant_state, measurement, log)``
            simulates the control periods up to the next re-plan under :func:`feedback` of
            ``plan`` (static: pass the same function object every time).
        plant_state, plant_params: the plant's state and (traced) parameters (the true
            model, the pushes, ...).
        num_replans: re-plans (segments) to run.
        options: :class:`MPCOptions`.
        plan: the plan the first re-plan warm-starts from (default :func:`start_plan`).
        stop: ``stop(plant_state) -> bool``, checked after every segment (e.g. a fall).

    Both the re-plan and the segment are compiled before the timed loop starts (a
    re-plan of the first measurement, discarded), so ``replan_seconds`` holds no compile
    time.

    Raises:
        ValueError: naming the argument (:mod:`.validation`), before anything is compiled:
            ``num_replans`` not a positive int, a ``plant`` or ``stop`` that is not
            callable, ``options`` not an :class:`MPCOptions`, and every check of
            :func:`replan` (the reference, the measurement, the plan).
    """
    problem, options = require_problem(problem), check_options(options)
    num_replans = option_int("num_replans", num_replans, 1)
    if not callable(plant):
        raise ArgumentTypeError(f"plant must be a function (plant_state, plan, plant_params) -> (plant_state, "
                                f"measurement, log), got {describe(plant)}")
    if stop is not None and not callable(stop):
        raise ArgumentTypeError(f"stop must be a function of the plant state (or None), got {describe(stop)}")
    check_plant_state(problem, plant_state)
    if plan is None:
        plan = start_plan(problem, reference, measurement.phase, measurement.elapsed, options=options)
    # The first re-plan checks every argument; the timed ones re-plan from its outputs.
    jax.block_until_ready(replan(problem, plan, reference, measurement, params, options=options))
    logs, seconds, its, status, cost = [], [], [], [], []
    meas = measurement
    for _ in range(num_replans):
        t0 = time.perf_counter()
        plan = jax.block_until_ready(checked_replan(problem, options, plan, reference, meas, params))
        seconds.append(time.perf_counter() - t0)
        its.append(plan.iterations)
        status.append(plan.status)
        cost.append(plan.cost)
        plant_state, meas, log = segment(plant, plant_state, plan, plant_params)
        logs.append(log)
        if stop is not None and bool(stop(plant_state)):
            break
    return MPCRun(logs=_stack(logs), state=plant_state, measurement=meas, plan=plan,
                  replan_seconds=np.asarray(seconds), iterations=np.asarray(jax.device_get(its)),
                  status=np.asarray(jax.device_get(status)), cost=np.asarray(jax.device_get(cost)))


def _time_based_segment(problem: HybridProblem, num_steps: int, dt: float, state: TimedPlantState, plan: Plan,
                        plant_params):
    check_plant_state(problem, state)
    K = problem.num_phases - 1
    prm, switch_at = plant_params["params"], plant_params["durations"]

    def stepper(phase):
        step = phase_step(problem, phase)

        def plant_step(x, u):
            return step(x, u, dt, prm), phase.running_cost(x, u, prm)
        return plant_step

    def mapper(phase):
        transition = transition_of(phase)
        return lambda x: transition(x, prm)

    steppers = [stepper(ph) for ph in problem.phases]
    transitions = [mapper(ph) for ph in problem.phases[:-1]]

    def body(carry, _):
        x, phase, elapsed = carry
        u = feedback(problem, plan, x, phase, elapsed)
        j = jnp.clip(phase, 0, K)
        x_next, rate = jax.lax.switch(j, steppers, x, u)
        elapsed_next = elapsed + dt
        if K > 0:
            switch = (j < K) & (elapsed_next >= switch_at[j] - INDEX_SLACK * dt)
            x_next = jnp.where(switch, jax.lax.switch(jnp.minimum(j, K - 1), transitions, x_next), x_next)
            phase_next = jnp.where(switch, phase + 1, phase)
            elapsed_next = jnp.where(switch, 0.0, elapsed_next)
        else:
            phase_next = phase
        return (x_next, phase_next, elapsed_next), {"x": x_next, "u": u, "phase": phase_next, "cost_rate": rate}

    init = (state.x, jnp.asarray(state.phase, jnp.int32), jnp.asarray(state.elapsed, jnp.float64))
    (x, phase, elapsed), log = jax.lax.scan(body, init, None, length=num_steps)
    return TimedPlantState(x, phase, elapsed), Measurement(x, phase, elapsed), log


def time_based_plant(problem: HybridProblem, replan_every: int, dt: float) -> Callable:
    """A plant for :func:`run` whose phases switch on the clock: ``replan_every`` control
    periods of ``dt`` s per segment (one re-plan per segment), each integrating the phase's dynamics with the problem's
    integrator under :func:`feedback`, with u held over the period.

    ``plant_params`` = ``{"params": the true model's params, "durations": (K + 1,) the
    plant's switching schedule}`` (a phase ends, and its transition applies, when its
    time is up); the state is a :class:`TimedPlantState`. The log holds per period the
    state after it, the control, the phase and the running-cost rate. Built once per
    (problem, replan_every, dt), so repeated calls share one compiled segment.

    Raises:
        ValueError: naming the argument: ``replan_every`` not a positive int, ``dt`` not a
            concrete positive number (it is static: part of the compiled segment); the
            plant, when called, for a state of the wrong size (``plant_state.x``).
    """
    require_problem(problem)
    return _time_based_plant(problem, option_int("replan_every", replan_every, 1),
                             option_float("dt", dt, 0.0, lo_open=True))


@functools.cache
def _time_based_plant(problem: HybridProblem, replan_every: int, dt: float) -> Callable:
    return functools.partial(_time_based_segment, problem, replan_every, dt)
