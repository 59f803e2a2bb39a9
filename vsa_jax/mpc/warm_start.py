"""The warm start of a re-plan: the previous plan (controls, gains, states and constraint
multipliers) shifted onto the new window's time grid and run as a feedback law from the
measured state."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ..arraytypes import Array, ArrayLike, PyTree
from ..ilqr import Multipliers, closed_loop_rollout
from ..ilqr.shooting import next_nodes
from ..problem import HybridProblem
from .feedback import step_in_phase, step_layout
from .types import MPCOptions, Plan, Reference
from .window import window_params, windowed

__all__ = ["shift_multipliers", "shift_plan", "warm_start"]


class _StepMap(NamedTuple):
    """Where every step k of a new window comes from (:func:`shift_plan`)."""

    valid: Array  # (N,) bool: the previous plan covers step k with an active phase
    source_phase: Array  # (N,) int: the previous window's position of k's absolute phase
    source_step: Array  # (N,) int: the previous plan's step that covers k's time
    fraction: Array  # (N,) how far into that step k starts
    reference_step: Array  # (N,) int: the reference's step at k's time


def _source_phase(problem: HybridProblem, plan: Plan, j: Array, origin: Array, options: MPCOptions) -> Array:
    """The previous window's position of the absolute phase at new position ``j`` (for a
    periodic task one cycle earlier where the previous window ends before it)."""
    K = problem.num_phases - 1
    jp = origin + j - plan.origin
    if options.period is not None:
        over = jp > K
        jp = jnp.where(over, jp - options.period * ((jp - K + options.period - 1) // options.period), jp)
    return jp


def _step_map(problem: HybridProblem, plan: Plan, reference: Reference, current, elapsed, origin, durations,
              options: MPCOptions) -> _StepMap:
    steps, offsets, phase_of_step, local = step_layout(problem)
    K = problem.num_phases - 1
    j = jnp.asarray(phase_of_step)
    durations = jnp.asarray(durations)
    step_length = durations[phase_of_step] / steps[phase_of_step].astype(durations.dtype)
    s = jnp.where(j == current, elapsed, 0.0) + local.astype(durations.dtype) * step_length
    jp = _source_phase(problem, plan, j, origin, options)
    valid = (j >= current) & (jp >= plan.current) & (jp <= K)
    jp = jnp.clip(jp, 0, K)
    steps_j, offsets_j = jnp.asarray(steps), jnp.asarray(offsets)
    s_old = s - jnp.where(jp == plan.current, plan.elapsed, 0.0)
    i_old, frac = step_in_phase(s_old, plan.durations[jp], steps_j[jp])
    i_ref, _ = step_in_phase(s, reference.durations[j], steps_j[j])
    return _StepMap(valid, jp, offsets_j[jp] + i_old, frac, offsets_j[j] + i_ref)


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
    mp = _step_map(problem, plan, reference, current, elapsed, origin, durations, options)
    k_old = mp.source_step
    ends = next_nodes(problem, plan.x, plan.x_pre)  # the state at the end of every step
    x_ref = plan.x[k_old] + mp.fraction[:, None] * (ends[k_old] - plan.x[k_old])
    u = jnp.where(mp.valid[:, None], plan.u[k_old], reference.u[mp.reference_step])
    gains = jnp.where(mp.valid[:, None, None], plan.gains[k_old], 0.0)
    return u, x_ref, gains


def shift_multipliers(problem: HybridProblem, plan: Plan, reference: Reference, current: ArrayLike,
                      elapsed: ArrayLike, origin: ArrayLike, durations: ArrayLike,
                      options: MPCOptions) -> Multipliers:
    """The previous plan's constraint multipliers shifted with it (:func:`shift_plan`):
    the estimates a re-plan's augmented Lagrangian starts from.

    A path-constraint row of step k takes the previous plan's row of the step that covers
    k's time in the same absolute phase (a phase of the same constraint layout), a via
    multiplier of position j that of the same absolute phase's via constraint, where the
    previous plan covers them with an active phase; the rest (done phases, a new cycle)
    start at zero. The terminal multipliers are kept: the window's end is the same
    constraint. Without constraints the result has no leaves.
    """
    mp = _step_map(problem, plan, reference, current, elapsed, origin, durations, options)
    old = plan.multipliers
    K1 = problem.num_phases
    jv = _source_phase(problem, plan, jnp.arange(K1, dtype=jnp.int32), origin, options)
    via_valid = (jnp.arange(K1, dtype=jnp.int32) >= current) & (jv >= plan.current) & (jv <= K1 - 1)
    equality, inequality, via_equality, via_inequality = [], [], [], []
    for j in range(K1):
        sl = problem.phase_slice(j)
        equality.append(_shifted_rows(problem, old.equality, j, mp, sl))
        inequality.append(_shifted_rows(problem, old.inequality, j, mp, sl))
        via_equality.append(_shifted_via(old.via_equality, j, jv[j], via_valid[j]))
        via_inequality.append(_shifted_via(old.via_inequality, j, jv[j], via_valid[j]))
    return Multipliers(tuple(equality), tuple(inequality), tuple(via_equality), tuple(via_inequality),
                       old.terminal_equality, old.terminal_inequality)


def _samestep_layout(arrays: tuple, j: int, skip: int) -> list[int]:
    """The phases whose multipliers have phase j's layout (their shapes past the first
    ``skip`` axes agree): the candidates to shift phase j's multipliers from."""
    return [i for i, a in enumerate(arrays) if a is not None and a.shape[skip:] == arrays[j].shape[skip:]]


def _shifted_rows(problem: HybridProblem, rows: tuple, j: int, mp: _StepMap, sl: slice):
    if rows[j] is None:
        return None
    offsets = problem.offsets
    out = jnp.zeros_like(rows[j])
    for i in _samestep_layout(rows, j, 1):
        local = jnp.clip(mp.source_step[sl] - offsets[i], 0, rows[i].shape[0] - 1)
        take = mp.valid[sl] & (mp.source_phase[sl] == i)
        out = jnp.where(take[:, None], rows[i][local], out)
    return out


def _shifted_via(vias: tuple, j: int, source, valid):
    if vias[j] is None:
        return None
    out = jnp.zeros_like(vias[j])
    for i in _samestep_layout(vias, j, 0):
        out = jnp.where(valid & (source == i), vias[i], out)
    return out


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
