"""The brachiation tasks with the bar grasp as a constraint instead of a penalty weight.

The swing cost (4.42) asks the gripper to arrive at the bar through the weight
Q_T = diag(1e4, 1e4, 10, 10) on y - y* = [r - bar, r'] at the end of each phase. These
tasks drop the position weight (the 1e4 entries) from every via and terminal cost and
impose r(x^-_j) - bar_j = 0 (2 equations, metres) instead: a via equality at each
handhold change, a terminal equality at the last bar. The velocity weight, the running
cost, the elbow-limit penalty and the time cost stay as in :mod:`vsa_jax.tasks.brachiation`.
Optionally the servo motor angles are limited as path inequalities
(qm1 = x[4] <= qm1_max, qm2 = x[5] <= qm2_max, rad).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from ..models import brachiation as br
from ..problem import HybridProblem
from . import Task
from . import brachiation as bt

__all__ = ["DEFAULT_LIMITS", "Q_VELOCITY", "grasp_error", "grasp_multiphase_task", "grasp_swing_task",
           "gripper_velocity_cost", "interpolated_states", "motor_limits"]

#: The part of Q_T the constrained tasks keep: the weight on the gripper velocity r'.
Q_VELOCITY = bt.Q_T[2:, 2:]
#: The default motor limits of :func:`grasp_swing_task` (rad): qm1_max, qm2_max.
DEFAULT_LIMITS = (1.5, 1.3)

def grasp_error(x, prm: dict, j: int):
    """Gripper position minus the bar of phase j, (2,) m: the grasp equality r - bar = 0
    (``models.brachiation.gripper_position``, as in ``tasks.brachiation.miss_distance``)."""
    return br.gripper_position(x, prm["robot"][j]) - prm["target"][j, :2]


def gripper_velocity_cost(x, prm: dict, j: int):
    """The rest of ``tasks.brachiation.gripper_cost`` without its position weight:
    (r' - 0)' Q_v (r' - 0) with Q_v = Q_T[2:, 2:]."""
    e = br.gripper_state(x, prm["robot"][j]) - prm["target"][j]
    return e[2:] @ Q_VELOCITY @ e[2:]


def motor_limits(x, u, prm: dict):
    """Path inequalities (rad) qm1 - qm1_max <= 0, qm2 - qm2_max <= 0 on the MACCEPA's
    equilibrium and pre-tension motor angles x[4], x[5]."""
    del u
    return jnp.stack([x[4] - prm["qm1_max"], x[5] - prm["qm2_max"]])


@functools.cache
def _grasp_problem(steps: tuple, swing_up_first: bool, limits: bool) -> HybridProblem:
    """The penalty task's problem with the grasp as via / terminal equalities (one
    problem object per structure, so every solve of it shares one compiled program)."""
    base = bt.task_problem(steps, swing_up_first=swing_up_first, time_cost=swing_up_first)
    last = len(steps) - 1
    phases = []
    for j, phase in enumerate(base.phases):
        via = {} if j == last else {"via_cost": functools.partial(gripper_velocity_cost, j=j),
                                    "via_equality": functools.partial(grasp_error, j=j)}
        phases.append(dataclasses.replace(phase, **via, inequality=motor_limits if limits else None))
    return HybridProblem(tuple(phases), functools.partial(gripper_velocity_cost, j=last), base.state_dim,
                         base.control_dim, duration_cost=base.duration_cost,
                         terminal_equality=functools.partial(grasp_error, j=last))


def grasp_swing_task(num_steps: int = 400, limits: bool = False, qm1_max: float = DEFAULT_LIMITS[0],
                     qm2_max: float = DEFAULT_LIMITS[1]) -> Task:
    """The single swing of ``tasks.brachiation.swing_task`` with the grasp as a terminal
    equality (the position weight dropped from the terminal cost); with ``limits`` the
    motor angles limited to qm1 <= params["qm1_max"], qm2 <= params["qm2_max"] (rad) at
    every step."""
    task = bt.swing_task(num_steps)
    params = dict(task.params)
    if limits:
        params.update(qm1_max=jnp.asarray(qm1_max, jnp.float64), qm2_max=jnp.asarray(qm2_max, jnp.float64))
    return Task(_grasp_problem((int(num_steps),), False, bool(limits)), task.x0, params, task.durations)


def grasp_multiphase_task(steps=(2000, 300, 300)) -> Task:
    """The swing-up and two swings of ``tasks.brachiation.multiphase_swing_task`` with the
    grasp of bars 1 and 2 as via equalities and of bar 3 as a terminal equality."""
    task = bt.multiphase_swing_task(steps)
    return Task(_grasp_problem(tuple(int(n) for n in steps), True, False), task.x0, task.params, task.durations)


def interpolated_states(x0, robot: br.BrachiationParams, d_R: float, num_steps: int) -> jax.Array:
    """A state guess for multiple shooting, (N+1, 8): the straight line from x0 to the
    posture mirrored from ``models.brachiation.start_state`` at the target bar (gripper at
    (d_R, 0), elbow below the bars, at rest, qm1 at the elbow angle, qm2 = 0). Not a
    trajectory: its defects are what multiple shooting closes."""
    mirror = br.start_state(d_R, robot)
    goal = jnp.zeros(8).at[0].set(-mirror[0]).at[1].set(-mirror[1])
    goal = goal.at[4].set(jnp.clip(-mirror[1], br.U_MIN[0], br.U_MAX[0]))
    lam = jnp.linspace(0.0, 1.0, num_steps + 1)[:, None]
    return (1.0 - lam) * jnp.asarray(x0) + lam * goal
