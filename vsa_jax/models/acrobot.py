"""Acrobot benchmark: the brachiator's two links with a torque-driven elbow.

A standard underactuated benchmark for comparing solvers: the links of
Table 4.1 (masses, lengths, COMs, inertias) without actuator, servo or friction, torque u
on the elbow only, state x = [q1, q2, q1', q2'] (angles from the downward vertical,
counter-clockwise positive, as in ``vsa_jax.models.brachiation``).

Task: from x0 = [0.5, -1.0, 0, 0], semi-implicit Euler with dt = 1 ms and N = 800 steps,
running cost 1e-4 u^2 (rate, integrated with dt), terminal cost
1e4 |p_tip - p*|^2 + 10 |v_tip|^2 with p* = (-0.46, 0), initial guess u = 0; unconstrained
or with |u| <= 5 N m.

Two constrained variants: :func:`box_constrained_problem`, the bounded task with
|u| <= 5 N m written as path inequalities (solved by the augmented Lagrangian instead of
the box QP), and :func:`swing_up_problem`, the swing-up to the upright x_N = [pi, 0, 0, 0]
as a terminal equality with |u| <= 5 N m on the box, N = 50 steps of dt = 0.1 s.

Assumptions: none beyond the definition above (friction d = 0).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..arraytypes import Array, ArrayLike
from ..integrators import SemiImplicitEuler
from ..problem import HybridProblem, Phase
from . import brachiation as br

X0 = np.array([0.5, -1.0, 0.0, 0.0])
TIP_TARGET = np.array([-0.46, 0.0])
DT = 1e-3
NUM_STEPS = 800
TORQUE_LIMIT = 5.0


def default_params() -> dict:
    """{"robot": BrachiationParams without friction, "target": p* (2,)}."""
    robot = br.BrachiationParams()
    robot = robot._replace(links=robot.links._replace(d=jnp.zeros(2)))
    return {"robot": robot, "target": TIP_TARGET}


def dynamics(x: ArrayLike, u: ArrayLike, prm: dict) -> Array:
    """x' = [q', q''] with elbow torque u[0] (N m)."""
    q, qd = x[:2], x[2:]
    return jnp.concatenate([qd, br.joint_acceleration(q, qd, jnp.array([0.0, u[0]]), prm["robot"])])


def _running(x, u, prm):
    return 1e-4 * u @ u


def _terminal(x, prm):
    xb = jnp.concatenate([x, jnp.zeros(4)])
    tip = br.gripper_position(xb, prm["robot"])
    v = br.gripper_velocity(xb, prm["robot"])
    return 1e4 * jnp.sum((tip - prm["target"]) ** 2) + 10.0 * v @ v


def problem(bounded: bool, num_steps: int = NUM_STEPS) -> HybridProblem:
    """The acrobot task; ``bounded`` adds |u| <= 5 N m."""
    lim = TORQUE_LIMIT if bounded else jnp.inf
    phase = Phase(dynamics, num_steps, _running, -lim, lim, name="acrobot")
    return HybridProblem((phase,), _terminal, 4, 1, integrator=SemiImplicitEuler((0, 1), (2, 3)))


#: The upright state of the swing-up: both links pointing up, at rest.
UPRIGHT = np.array([np.pi, 0.0, 0.0, 0.0])
SWING_UP_STEPS = 50
SWING_UP_DT = 0.1


def _torque_limit(x, u, prm):
    return jnp.array([u[0] - TORQUE_LIMIT, -u[0] - TORQUE_LIMIT])


def box_constrained_problem(num_steps: int = NUM_STEPS) -> HybridProblem:
    """The bounded task with |u| <= 5 N m as path inequalities g(x, u) <= 0 (no box)."""
    phase = Phase(dynamics, num_steps, _running, name="acrobot", inequality=_torque_limit)
    return HybridProblem((phase,), _terminal, 4, 1, integrator=SemiImplicitEuler((0, 1), (2, 3)))


def _at_goal(x, prm):
    return x - prm["goal"]


def _no_terminal_cost(x, prm):
    return 0.0 * x[0]


def swing_up_problem(num_steps: int = SWING_UP_STEPS) -> HybridProblem:
    """The swing-up: reach ``params["goal"]`` (e.g. :data:`UPRIGHT`) exactly at the end
    (terminal equality), running cost 1e-4 u^2, |u| <= 5 N m on the box."""
    phase = Phase(dynamics, num_steps, _running, -TORQUE_LIMIT, TORQUE_LIMIT, name="acrobot swing-up")
    return HybridProblem((phase,), _no_terminal_cost, 4, 1, integrator=SemiImplicitEuler((0, 1), (2, 3)),
                         terminal_equality=_at_goal)
