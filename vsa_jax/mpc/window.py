"""The window a re-plan solves: the task's phases with a mask that freezes the done ones,
their durations (:func:`phase_schedule`) and the plant's position in it
(:func:`window_position`)."""

from __future__ import annotations

import weakref

import jax.numpy as jnp

from ..arraytypes import Array, ArrayLike, PyTree
from ..problem import HybridProblem, Phase, require_problem
from .types import MPCOptions

__all__ = ["DONE_DURATION", "phase_schedule", "window_params", "window_position", "windowed"]

DONE_DURATION = 1e-9
"""Duration (s) given to the phases of a window that are done: positive, as the solver
requires, and too short to matter (their dynamics are frozen by the mask anyway)."""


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
    win = _WINDOWS.get(require_problem(problem))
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
