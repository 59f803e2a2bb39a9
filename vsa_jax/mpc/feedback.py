"""The plan's feedback law at the plant's phase and time: which step of the plan applies
(re-indexing by the plant's absolute phase) and the reference state within it."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..arraytypes import Array, ArrayLike
from ..ilqr import feedback_law
from ..problem import HybridProblem
from .types import INDEX_SLACK, Plan, as_plan

__all__ = ["end_of_step", "feedback", "plan_step", "step_in_phase", "step_layout"]


def step_layout(problem: HybridProblem) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(steps per phase, first step of each phase, phase of each step, step within its
    phase), int32: the dtype of the phase and step indices they are compared with."""
    steps = np.asarray(problem.steps, np.int32)
    offsets = np.asarray(problem.offsets, np.int32)
    phase_of_step = np.asarray(problem.phase_of_step, np.int32)
    local = np.arange(problem.num_steps, dtype=np.int32) - offsets[phase_of_step]
    return steps, offsets, phase_of_step, local


def step_in_phase(time_in_phase: ArrayLike, duration: ArrayLike, num_steps: ArrayLike) -> tuple[Array, Array]:
    """(index, fraction): the step of a phase of ``num_steps`` steps over ``duration`` that
    contains ``time_in_phase``, clipped to the phase, and the fraction of it done."""
    duration = jnp.asarray(duration)
    num_steps = jnp.asarray(num_steps).astype(duration.dtype)
    q = time_in_phase / (duration / num_steps)
    i = jnp.clip(jnp.floor(q + INDEX_SLACK), 0.0, num_steps - 1.0)
    return i.astype(jnp.int32), jnp.clip(q - i, 0.0, 1.0)


def end_of_step(problem: HybridProblem, x: Array, x_pre: Array, k: ArrayLike) -> Array:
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
    steps, offsets, _, _ = step_layout(problem)
    K = problem.num_phases - 1
    j = jnp.clip(jnp.asarray(phase, jnp.int32) - plan.origin, plan.current, K)
    s = elapsed - jnp.where(j == plan.current, plan.elapsed, 0.0)
    i, frac = step_in_phase(s, plan.durations[j], jnp.asarray(steps)[j])
    return jnp.asarray(offsets, jnp.int32)[j] + i, frac


def feedback(problem: HybridProblem, plan: Plan, x: ArrayLike, phase: ArrayLike, elapsed: ArrayLike) -> Array:
    """The plan's feedback law at the plant's state, phase and time in phase:

        u = clip(u_bar[k] + L[k] (x - x_ref)),

    k the plan step of (phase, elapsed) (:func:`plan_step`), x_ref the plan's state
    interpolated linearly within that step (a plan step may span several control
    periods), clipped to the problem's bounds (``vsa_jax.ilqr.feedback_law``). Pure and
    jittable.
    """
    plan = as_plan(plan)
    k, frac = plan_step(problem, plan, phase, elapsed)
    x_ref = plan.x[k] + frac * (end_of_step(problem, plan.x, plan.x_pre, k) - plan.x[k])
    return feedback_law(plan.u[k], plan.gains[k], x, x_ref, jnp.asarray(problem.lower)[k],
                        jnp.asarray(problem.upper)[k])
