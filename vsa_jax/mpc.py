"""Receding-horizon control (model predictive control) with the hybrid iLQR.

The controller re-plans from the measured state every few control periods and applies
the plan's feedback law u = clip(u_bar + L (x - x_bar)) in between. Everything that
changes from one re-plan to the next is a traced array of a fixed shape, so one compiled
program serves every re-plan of every run (new pushes, masses or targets included).

The plan is a *window* over the task's phases
----------------------------------------------
The task is a :class:`~vsa_jax.problem.HybridProblem` with phases j = 0..K, each with its
own (static) step count N_j. A re-plan solves :func:`windowed` (problem): the same phases
and step counts, whose durations are set by :func:`phase_schedule`:

- the phase the plant is in (``current``) gets its remaining time,
  max(T_nominal - elapsed, ``min_remaining``): its N steps get shorter as the phase runs
  out (a shrinking horizon with a fixed number of steps);
- phases that are done drop out: their duration is a negligible 1e-9 s and a mask in
  the parameters (``active``) freezes their dynamics and switches off their via cost and
  their transition map, so the plan starts in the current phase from the measured state;
- later phases keep their nominal durations.

For a task that runs through its phases once (a swing, a sequence of swings) the window
is the whole remaining task and its end is the task's end. For a periodic task
(``MPCOptions.period``, e.g. a gait with a flight and a stance phase), the window holds
at least one cycle and slides: the phase the plant is in is mapped onto the window by its
type (its absolute phase number modulo the period), so after a lift-off the window starts
again at its flight phase, now for the next cycle.

Absolute phases and re-indexing
-------------------------------
The plant reports a :class:`Measurement`: the state, the *absolute* phase it is in (the
number of switches since the start: 0, 1, 2, ...) and the time since it entered it. The
controller follows the plant, not its own clock: the step of the plan it applies is
found from the plant's phase and the time since that phase began (:func:`feedback`). A
switch that comes earlier than planned moves the controller into the plan's next phase
at once (its first step at the event); a late one holds the last step of the current
phase (its end state as the reference) until the event.

Warm start
----------
Each re-plan starts from the previous plan shifted in time (:func:`shift_plan`): a step
of the new window takes the previous plan's control, gains and state at the same time in
the same absolute phase. Steps the previous plan does not cover with an active phase (a
new cycle of a periodic task, for instance) take the reference's control at the same
time in the phase (``Reference``: e.g. the nominal plan of one cycle). The shifted plan
is run as a feedback law on the model from the measured state (:func:`warm_start`), and
the controls it applies start the solve, which runs at most ``ILQROptions.max_iter``
iterations (a fixed budget, so the compute time per re-plan is bounded).

The closed loop
---------------
:func:`run` alternates re-plans with plant segments (the plant simulates the control
periods between two re-plans, its ``replan_every``) in a Python loop over the re-plans:
the re-plan and the plant segment are each one jitted call, and nothing inside a plan or
a segment loops in Python. It times every re-plan: that is the controller's compute
time, measured apart from the simulation of the plant. :func:`time_based_plant` is a
plant for tasks whose phases switch on the clock; plants with state-triggered events
(the hopper) are written against the same interface.
"""

from __future__ import annotations

import dataclasses
import functools
import time
import weakref
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import compilation, xla_tuning
from .arraytypes import Array, ArrayLike, PyTree
from .checks import ArgumentTypeError, describe, is_int, option_float, option_int
from .ilqr import ILQROptions, closed_loop_rollout, feedback_law, phase_step, solve, transition_of
from .ilqr.shooting import next_nodes
from .problem import HybridProblem, Phase

DONE_DURATION = 1e-9
"""Duration (s) given to the phases of a window that are done: positive, as the solver
requires, and too short to matter (their dynamics are frozen by the mask anyway)."""

_INDEX_SLACK = 1e-6  # in step units: a time on a grid line belongs to the step it starts


@dataclasses.dataclass(frozen=True, kw_only=True)
class MPCOptions:
    """Settings of the receding-horizon controller (static: part of the compiled program).

    Attributes:
        ilqr: options of every re-plan's solve; ``max_iter`` is the iteration budget of a
            re-plan (the solve stops earlier when it converges). The default starts with
            a small regulariser (``mu_init`` = 1e-2 instead of 1): the warm start is
            close to the optimum, and with a few iterations a large mu has no time to
            come down.
        min_remaining: the shortest time (s) the current phase is planned for when its
            nominal time is used up (a switch later than planned), finite, > 0.
        period: phases per cycle of a periodic task (None: the task runs through its
            phases once). The window must hold at least one cycle (K + 1 >= period).
        phase_offset: for a periodic task, the absolute phase number (modulo ``period``)
            of the window's first phase; the plant in absolute phase p is at window
            position (p - phase_offset) mod period.
    """

    ilqr: ILQROptions = ILQROptions(max_iter=10, mu_init=1e-2)
    min_remaining: float = 0.01
    period: int | None = None
    phase_offset: int = 0

    def __post_init__(self):
        name = "MPCOptions."
        if not isinstance(self.ilqr, ILQROptions):
            raise ArgumentTypeError(f"{name}ilqr must be an ILQROptions, got {describe(self.ilqr)}")
        object.__setattr__(self, "min_remaining",
                           option_float(name + "min_remaining", self.min_remaining, 0.0, lo_open=True))
        if self.period is not None:
            object.__setattr__(self, "period", option_int(name + "period", self.period, 1))
        if not is_int(self.phase_offset):
            raise ArgumentTypeError(f"{name}phase_offset must be an int, got {describe(self.phase_offset)}")
        object.__setattr__(self, "phase_offset", int(self.phase_offset))


class Reference(NamedTuple):
    """What a re-plan falls back on (traced).

    Attributes:
        u: (N, m) controls in the problem's layout at the nominal durations, e.g. the
            offline plan of the whole task or of one cycle; they seed the steps the
            previous plan does not cover.
        durations: (K + 1,) nominal phase durations (s), the schedule of
            :func:`phase_schedule`.
    """

    u: jax.Array
    durations: jax.Array


class Measurement(NamedTuple):
    """What the plant reports at a re-plan and at every control period (traced).

    Attributes:
        x: (n,) the state.
        phase: () int, the absolute phase the plant is in (switches since the start).
        elapsed: () time since the plant entered that phase (s).
    """

    x: jax.Array
    phase: jax.Array
    elapsed: jax.Array


class Plan(NamedTuple):
    """One re-plan: a solution of :func:`windowed` (problem) and where it sits in the task.

    Attributes:
        u, x, x_pre, gains: the solution in the problem's layout ((N, m), (N + 1, n),
            (K, n), (N, m, n)); entries of done phases are meaningless.
        durations: (K + 1,) the window's phase durations (s).
        active: (K + 1,) 1.0 for the phases still to run, 0.0 for the done ones.
        current: () int, the window position the plan starts in.
        elapsed: () time the plant had spent in that phase when the plan was made (s).
        origin: () int, the absolute phase number of window position 0.
        cost: () the window's cost (4.9). status: () the solver's ``Status`` code.
        iterations: () iterations the solve ran.
    """

    u: jax.Array
    x: jax.Array
    x_pre: jax.Array
    gains: jax.Array
    durations: jax.Array
    active: jax.Array
    current: jax.Array
    elapsed: jax.Array
    origin: jax.Array
    cost: jax.Array
    status: jax.Array
    iterations: jax.Array


class MPCRun(NamedTuple):
    """Result of :func:`run` (R re-plans were made).

    Attributes:
        logs: the plant's per-segment logs, stacked (leading axis R), as NumPy arrays.
        state: the plant state after the last segment.
        measurement: the last :class:`Measurement`.
        plan: the last :class:`Plan`.
        replan_seconds: (R,) wall time of every re-plan (the solve with its warm start,
            dispatch included; the plant's simulation is not).
        iterations, status, cost: (R,) of every re-plan's solve.
    """

    logs: object
    state: object
    measurement: Measurement
    plan: Plan
    replan_seconds: np.ndarray
    iterations: np.ndarray
    status: np.ndarray
    cost: np.ndarray


# --------------------------------------------------------------------------------------
# The window: the task with a phase mask
# --------------------------------------------------------------------------------------

_WINDOWS: weakref.WeakKeyDictionary[HybridProblem, HybridProblem] = weakref.WeakKeyDictionary()


def _masked_phase(j: int, phase: Phase) -> Phase:
    def dynamics(x, u, prm):
        return prm["active"][j] * phase.dynamics(x, u, prm["task"])

    def running(x, u, prm):
        return phase.running_cost(x, u, prm["task"])

    via = None
    if phase.via_cost is not None:
        def via(x, prm):
            return prm["active"][j] * phase.via_cost(x, prm["task"])

    transition = None
    if phase.transition is not None:
        def transition(x, prm):
            return jnp.where(prm["active"][j] > 0, phase.transition(x, prm["task"]), x)

    def masked(fn, path: bool):
        # A done phase's constraints read zero: satisfied, with zero multipliers.
        if fn is None:
            return None
        if path:
            return lambda x, u, prm: prm["active"][j] * fn(x, u, prm["task"])
        return lambda x, prm: prm["active"][j] * fn(x, prm["task"])

    return Phase(dynamics, phase.num_steps, running, phase.u_min, phase.u_max, via, transition, phase.name,
                 equality=masked(phase.equality, True), inequality=masked(phase.inequality, True),
                 via_equality=masked(phase.via_equality, False), via_inequality=masked(phase.via_inequality, False))


def windowed(problem: HybridProblem) -> HybridProblem:
    """The problem a re-plan solves: ``problem``'s phases and step counts with a phase mask.

    Its parameters are ``{"task": params, "active": (K + 1,) mask}`` (:func:`window_params`).
    A phase with active = 0 is done: its dynamics are zero (the state passes through
    unchanged), its via cost and its constraints are zero (satisfied, with zero
    multipliers) and its transition is the identity; its running cost
    is kept but, at the duration :data:`DONE_DURATION`, costs nothing (and keeps the
    control Hessian of its steps positive). With every phase active it computes exactly
    what ``problem`` computes. Built once per problem (problems compare by identity, and the
    solver compiles one program per windowed problem).
    """
    if not isinstance(problem, HybridProblem):
        raise ArgumentTypeError(f"problem must be a HybridProblem, got {type(problem).__name__}")
    win = _WINDOWS.get(problem)
    if win is None:
        duration_cost = None
        if problem.duration_cost is not None:
            def duration_cost(durations, prm):
                return problem.duration_cost(durations, prm["task"])

        def terminal(x, prm):
            return problem.terminal_cost(x, prm["task"])

        def on_task(fn):
            return None if fn is None else (lambda x, prm: fn(x, prm["task"]))

        win = HybridProblem(tuple(_masked_phase(j, ph) for j, ph in enumerate(problem.phases)), terminal,
                            problem.state_dim, problem.control_dim, duration_cost=duration_cost,
                            integrator=problem.integrator, terminal_equality=on_task(problem.terminal_equality),
                            terminal_inequality=on_task(problem.terminal_inequality))
        _WINDOWS[problem] = win
    return win


def window_params(params: PyTree, active: ArrayLike) -> dict:
    """The parameter pytree of :func:`windowed`: the task's params and the phase mask."""
    return {"task": params, "active": jnp.asarray(active, jnp.float64)}


def phase_schedule(nominal: ArrayLike, current: ArrayLike, elapsed: ArrayLike, *,
                   min_remaining: float) -> tuple[Array, Array]:
    """Durations and mask of the window for the plant in window position ``current``.

    Args:
        nominal: (K + 1,) nominal phase durations (s).
        current: () int, the window position of the phase the plant is in.
        elapsed: () time the plant has spent in it (s).
        min_remaining: floor (s) of the current phase's planned remaining time.

    Returns:
        (durations (K + 1,), active (K + 1,)): done phases get :data:`DONE_DURATION` and
        active 0; the current one max(nominal - elapsed, min_remaining); later ones their
        nominal durations.
    """
    nominal = jnp.asarray(nominal, jnp.float64)
    idx = jnp.arange(nominal.shape[0], dtype=jnp.int32)
    current = jnp.asarray(current, jnp.int32)
    remaining = jnp.maximum(nominal[current] - elapsed, min_remaining)
    durations = jnp.where(idx < current, DONE_DURATION, jnp.where(idx == current, remaining, nominal))
    return durations, (idx >= current).astype(jnp.float64)


def window_position(phase: ArrayLike, num_phases: int, options: MPCOptions) -> tuple[Array, Array]:
    """(current, origin): the window position of absolute phase ``phase`` and the
    absolute phase of window position 0. A task that runs once maps phase p to position
    p (clamped to the last phase); a periodic one by type (module docstring)."""
    phase = jnp.asarray(phase, jnp.int32)
    if options.period is None:
        current = jnp.clip(phase, 0, num_phases - 1)
        return current, jnp.zeros_like(phase)
    if options.period > num_phases:
        raise ValueError(f"MPCOptions.period ({options.period}) exceeds the number of phases of the problem "
                         f"({num_phases}): the window must hold at least one cycle")
    current = jnp.mod(phase - options.phase_offset, options.period)
    return current, phase - current


# --------------------------------------------------------------------------------------
# Warm start and feedback
# --------------------------------------------------------------------------------------


def _layout(problem: HybridProblem):
    # int32, the dtype of the phase and step indices they are compared with
    steps = np.asarray(problem.steps, np.int32)
    offsets = np.asarray(problem.offsets, np.int32)
    phase_of_step = np.asarray(problem.phase_of_step, np.int32)
    local = np.arange(problem.num_steps, dtype=np.int32) - offsets[phase_of_step]
    return steps, offsets, phase_of_step, local


def _step_in_phase(time_in_phase, duration, num_steps):
    """(index, fraction): the step of a phase of ``num_steps`` steps over ``duration`` that
    contains ``time_in_phase``, clipped to the phase, and the fraction of it done."""
    duration = jnp.asarray(duration)
    num_steps = jnp.asarray(num_steps).astype(duration.dtype)
    q = time_in_phase / (duration / num_steps)
    i = jnp.clip(jnp.floor(q + _INDEX_SLACK), 0.0, num_steps - 1.0)
    return i.astype(jnp.int32), jnp.clip(q - i, 0.0, 1.0)


def shift_plan(problem: HybridProblem, plan: Plan, reference: Reference, current: ArrayLike, elapsed: ArrayLike,
               origin: ArrayLike, durations: ArrayLike, options: MPCOptions) -> tuple[Array, Array, Array]:
    """The previous plan shifted onto the time grid of a new window: (u (N, m), x_ref (N, n),
    gains (N, m, n)) per step of the new window.

    Step k of the new window lies in position j at time s into its phase (s counted from
    the phase's start, so the current phase's steps start at ``elapsed``). It takes the
    previous plan's step that covers time s in the same absolute phase (for a periodic
    task one cycle earlier where the previous window ends before it), if that phase was
    active in the previous plan: its control, its gains and its state interpolated to
    time s. Otherwise (and at done positions, j < current) it takes the reference's
    control at time s of position j, with zero gains.
    """
    steps, offsets, phase_of_step, local = _layout(problem)
    K = problem.num_phases - 1
    j = jnp.asarray(phase_of_step)
    durations = jnp.asarray(durations)
    step_length = durations[phase_of_step] / steps[phase_of_step].astype(durations.dtype)
    s = jnp.where(j == current, elapsed, 0.0) + local.astype(durations.dtype) * step_length
    jp = origin + j - plan.origin  # the same absolute phase in the previous window
    if options.period is not None:
        over = jp > K
        jp = jnp.where(over, jp - options.period * ((jp - K + options.period - 1) // options.period), jp)
    valid = (j >= current) & (jp >= plan.current) & (jp <= K)
    jp = jnp.clip(jp, 0, K)
    steps_j, offsets_j = jnp.asarray(steps), jnp.asarray(offsets)
    s_old = s - jnp.where(jp == plan.current, plan.elapsed, 0.0)
    i_old, frac = _step_in_phase(s_old, plan.durations[jp], steps_j[jp])
    i_ref, _ = _step_in_phase(s, reference.durations[j], steps_j[j])
    k_old = offsets_j[jp] + i_old
    ends = next_nodes(problem, plan.x, plan.x_pre)  # the state at the end of every step
    x_ref = plan.x[k_old] + frac[:, None] * (ends[k_old] - plan.x[k_old])
    u = jnp.where(valid[:, None], plan.u[k_old], reference.u[offsets_j[j] + i_ref])
    gains = jnp.where(valid[:, None, None], plan.gains[k_old], 0.0)
    return u, x_ref, gains


def warm_start(problem: HybridProblem, plan: Plan, reference: Reference, x: ArrayLike, params: PyTree,
               current: ArrayLike, elapsed: ArrayLike, origin: ArrayLike, durations: ArrayLike,
               active: ArrayLike, options: MPCOptions) -> Array:
    """Initial controls (N, m) of a re-plan: the shifted previous plan (:func:`shift_plan`)
    run as a feedback law, u = clip(u + L (x - x_ref)), on the planner's model from the
    measured state ``x``. After a disturbance that is a far better start than the shifted
    controls alone, whose open-loop rollout from the new state can end far from the
    target (and then take many iterations to pull back)."""
    u, x_ref, gains = shift_plan(problem, plan, reference, current, elapsed, origin, durations, options)
    x_bar = jnp.concatenate([x_ref, x_ref[-1:]])
    _, _, u_cl, _ = closed_loop_rollout(windowed(problem), x, u, x_bar, gains, window_params(params, active),
                                        durations)
    return u_cl


def _end_of_step(problem: HybridProblem, x, x_pre, k):
    """The state at the end of step k: x[k + 1], or x_pre[j] (before the transition) if k
    is the last step of a phase j < K; row k of ``vsa_jax.ilqr.shooting.next_nodes`` without building the
    others (this runs once per control period)."""
    if problem.num_phases == 1:
        return x[k + 1]
    closes = np.full(problem.num_steps, -1, np.int32)  # the phase step k closes, else -1
    closes[problem.switch_steps] = np.arange(problem.num_phases - 1)
    j = jnp.asarray(closes)[k]
    return jnp.where(j >= 0, x_pre[jnp.maximum(j, 0)], x[k + 1])


def plan_step(problem: HybridProblem, plan: Plan, phase: ArrayLike, elapsed: ArrayLike) -> tuple[Array, Array]:
    """(k, fraction): the global step of ``plan`` for the plant in absolute phase ``phase``
    at time ``elapsed`` into it, and how far into that step it is (module docstring,
    re-indexing)."""
    steps, offsets, _, _ = _layout(problem)
    K = problem.num_phases - 1
    j = jnp.clip(jnp.asarray(phase, jnp.int32) - plan.origin, plan.current, K)
    s = elapsed - jnp.where(j == plan.current, plan.elapsed, 0.0)
    i, frac = _step_in_phase(s, plan.durations[j], jnp.asarray(steps)[j])
    return jnp.asarray(offsets, jnp.int32)[j] + i, frac


def feedback(problem: HybridProblem, plan: Plan, x: ArrayLike, phase: ArrayLike, elapsed: ArrayLike) -> Array:
    """The plan's feedback law at the plant's state, phase and time in phase:

        u = clip(u_bar[k] + L[k] (x - x_ref)),

    k the plan step of (phase, elapsed) (:func:`plan_step`), x_ref the plan's state
    interpolated linearly within that step (a plan step may span several control
    periods), clipped to the problem's bounds (``vsa_jax.ilqr.feedback_law``). Pure and
    jittable.
    """
    plan = _as_plan(plan)
    k, frac = plan_step(problem, plan, phase, elapsed)
    x_ref = plan.x[k] + frac * (_end_of_step(problem, plan.x, plan.x_pre, k) - plan.x[k])
    return feedback_law(plan.u[k], plan.gains[k], x, x_ref, jnp.asarray(problem.lower)[k],
                        jnp.asarray(problem.upper)[k])


# --------------------------------------------------------------------------------------
# Re-planning
# --------------------------------------------------------------------------------------


def _start_plan(problem: HybridProblem, options: MPCOptions, reference: Reference, phase, elapsed) -> Plan:
    n, m, N, K1 = problem.state_dim, problem.control_dim, problem.num_steps, problem.num_phases
    current, origin = window_position(phase, K1, options)
    durations, active = phase_schedule(reference.durations, current, elapsed, min_remaining=options.min_remaining)
    return _as_plan(Plan(u=reference.u, x=jnp.zeros((N + 1, n)), x_pre=jnp.zeros((K1 - 1, n)),
                         gains=jnp.zeros((N, m, n)), durations=durations, active=active, current=current,
                         elapsed=elapsed, origin=origin, cost=jnp.inf, status=0, iterations=0))


_start_plan_jit = jax.jit(_start_plan, static_argnums=(0, 1))


def start_plan(problem: HybridProblem, reference: Reference, phase: ArrayLike = 0, elapsed: ArrayLike = 0.0, *,
               options: MPCOptions = MPCOptions()) -> Plan:
    """A :class:`Plan` standing for "nothing solved yet" at (phase, elapsed): the
    reference's controls on the nominal schedule, zero gains. Hand it to the first
    :func:`replan`, whose warm start then is the reference."""
    return _start_plan_jit(problem, options, _as_reference(reference), jnp.asarray(phase, jnp.int32),
                           jnp.asarray(elapsed, jnp.float64))


def _replan(problem: HybridProblem, options: MPCOptions, plan: Plan, reference: Reference,
            measurement: Measurement, params) -> Plan:
    win = windowed(problem)
    current, origin = window_position(measurement.phase, problem.num_phases, options)
    elapsed = jnp.asarray(measurement.elapsed, jnp.float64)
    durations, active = phase_schedule(reference.durations, current, elapsed, min_remaining=options.min_remaining)
    u_init = warm_start(problem, plan, reference, measurement.x, params, current, elapsed, origin, durations,
                        active, options)
    sol = solve(win, measurement.x, u_init, window_params(params, active), durations, options=options.ilqr)
    return _as_plan(Plan(u=sol.u, x=sol.x, x_pre=sol.x_pre, gains=sol.gains, durations=durations, active=active,
                         current=current, elapsed=elapsed, origin=origin, cost=sol.cost, status=sol.status,
                         iterations=sol.iterations))


_replan_jit = jax.jit(compilation.counted("mpc.replan")(_replan), static_argnums=(0, 1), **xla_tuning.jit_kwargs())


_INT_FIELDS = ("current", "origin", "status", "iterations")


def _as_plan(plan: Plan) -> Plan:
    """``plan`` with canonical dtypes (int32 counters, float64 arrays): plans made by
    :func:`start_plan` and by the solver then share one compiled program."""
    return Plan(**{k: jnp.asarray(v, jnp.int32 if k in _INT_FIELDS else jnp.float64)
                   for k, v in plan._asdict().items()})


def _as_reference(reference: Reference) -> Reference:
    return Reference(jnp.asarray(reference.u, jnp.float64), jnp.asarray(reference.durations, jnp.float64))


def _as_measurement(m: Measurement) -> Measurement:
    return Measurement(jnp.asarray(m.x, jnp.float64), jnp.asarray(m.phase, jnp.int32),
                       jnp.asarray(m.elapsed, jnp.float64))


def replan(problem: HybridProblem, plan: Plan, reference: Reference, measurement: Measurement, params: PyTree, *,
           options: MPCOptions = MPCOptions()) -> Plan:
    """One re-plan from the measured state: schedule the window (:func:`phase_schedule`),
    warm-start it from ``plan`` shifted in time (:func:`warm_start`) and solve it
    with the iteration budget ``options.ilqr.max_iter``. Jitted with ``problem`` and
    ``options`` static; everything else is traced, so re-plans never recompile."""
    if not isinstance(options, MPCOptions):
        raise ArgumentTypeError(f"options must be an MPCOptions, got {describe(options)}")
    return _replan_jit(problem, options, _as_plan(plan), _as_reference(reference), _as_measurement(measurement),
                       params)


def replan_compile_count() -> int:
    """How many re-plan programs this process has compiled (one per problem, options
    and argument shapes)."""
    return compilation.compile_count("mpc.replan")


# --------------------------------------------------------------------------------------
# Closed loop
# --------------------------------------------------------------------------------------


def _segment(plant, plant_state, plan, plant_params):
    return plant(plant_state, plan, plant_params)


def segment(plant: Callable, plant_state: PyTree, plan: Plan,
            plant_params: PyTree) -> tuple[PyTree, Measurement, PyTree]:
    """One jitted plant segment under ``plan``: (plant_state, measurement, log)."""
    if isinstance(plant_state, TimedPlantState):  # fixed dtypes: one compiled segment
        plant_state = TimedPlantState(jnp.asarray(plant_state.x, jnp.float64),
                                      jnp.asarray(plant_state.phase, jnp.int32),
                                      jnp.asarray(plant_state.elapsed, jnp.float64))
    return _segment_jit(plant, plant_state, _as_plan(plan), plant_params)


_segment_jit = jax.jit(_segment, static_argnums=0, **xla_tuning.jit_kwargs())


def execute(plant: Callable, plan: Plan, plant_state: PyTree, plant_params: PyTree,
            segments: int) -> tuple[PyTree, Measurement, PyTree]:
    """Run the plant for ``segments`` segments under one fixed plan (no re-planning):
    open-loop or time-indexed feedback baselines on the same plant program as the MPC.
    Returns (final plant state, last measurement, stacked logs)."""
    logs = []
    meas = None
    for _ in range(int(segments)):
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
    """
    if plan is None:
        plan = start_plan(problem, reference, measurement.phase, measurement.elapsed, options=options)
    jax.block_until_ready(replan(problem, plan, reference, measurement, params, options=options))
    logs, seconds, its, status, cost = [], [], [], [], []
    meas = measurement
    for _ in range(int(num_replans)):
        t0 = time.perf_counter()
        plan = jax.block_until_ready(replan(problem, plan, reference, meas, params, options=options))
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


class TimedPlantState(NamedTuple):
    """State of :func:`time_based_plant`: the plant state, its phase and time in phase."""

    x: jax.Array
    phase: jax.Array
    elapsed: jax.Array


def _time_based_segment(problem: HybridProblem, num_steps: int, dt: float, state: TimedPlantState, plan: Plan,
                        plant_params):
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
            switch = (j < K) & (elapsed_next >= switch_at[j] - _INDEX_SLACK * dt)
            x_next = jnp.where(switch, jax.lax.switch(jnp.minimum(j, K - 1), transitions, x_next), x_next)
            phase_next = jnp.where(switch, phase + 1, phase)
            elapsed_next = jnp.where(switch, 0.0, elapsed_next)
        else:
            phase_next = phase
        return (x_next, phase_next, elapsed_next), {"x": x_next, "u": u, "phase": phase_next, "cost_rate": rate}

    init = (state.x, jnp.asarray(state.phase, jnp.int32), jnp.asarray(state.elapsed, jnp.float64))
    (x, phase, elapsed), log = jax.lax.scan(body, init, None, length=num_steps)
    return TimedPlantState(x, phase, elapsed), Measurement(x, phase, elapsed), log


@functools.cache
def time_based_plant(problem: HybridProblem, replan_every: int, dt: float) -> Callable:
    """A plant for :func:`run` whose phases switch on the clock: ``replan_every`` control
    periods of ``dt`` s per segment (one re-plan per segment), each integrating the phase's dynamics with the problem's
    integrator under :func:`feedback`, with u held over the period.

    ``plant_params`` = ``{"params": the true model's params, "durations": (K + 1,) the
    plant's switching schedule}`` (a phase ends, and its transition applies, when its
    time is up); the state is a :class:`TimedPlantState`. The log holds per period the
    state after it, the control, the phase and the running-cost rate. Built once per
    (problem, replan_every, dt), so repeated calls share one compiled segment.
    """
    replan_every = option_int("replan_every", replan_every, 1)
    dt = option_float("dt", dt, 0.0, lo_open=True)
    return functools.partial(_time_based_segment, problem, replan_every, dt)
