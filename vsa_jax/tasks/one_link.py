"""One-link MACCEPA-VD reaching tasks (thesis ch. 3): the task (3.18) as a hybrid problem.

Move the link of :mod:`vsa_jax.models.one_link` from rest at q = 0 to q* and hold it there,

    J = int_0^T (q - q*)^2 + eps u'u dt,   eps = 1e-8,  T = 2 s,

with u = (u1, u2, u3): equilibrium-position motor, pre-tension motor, damping duty cycle.

One problem per state layout (ideal servos, n = 2; second-order servos, n = 6) serves every
damping scheme of R1 and R2: which commands are held, their values and whether u3 is
coupled to the stiffness are *traced* parameters (:func:`reaching_params`), so switching
scheme, target or damping value never recompiles. A held command replaces the decision
inside the dynamics and the cost; its dead decision variable gets a tiny quadratic pull to
the held value (weight eps) so that the control Hessian of the backward pass stays positive
definite; the pull is exactly zero along a solution.

Parameters pytree (all traced):

    {"robot":    OneLinkParams (kappa_s, M, damping range, servo bandwidth a),
     "q_target": q* (rad),
     "fixed":    (3,) 1 where the command is held at "u_fixed" instead of optimised,
     "u_fixed":  (3,) the held command values,
     "coupled":  1 to replace u3 by the command of b = 2 xi sqrt(k M) (R1 scheme (i)),
     "xi":       that scheme's damping ratio,
     "eps":      the control-cost weight of (3.18)}

A reach has settled when the link stays near q* at rest for good (:func:`settling_time`,
within :data:`SETTLING_POS_TOL` and :data:`SETTLING_VEL_TOL`).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from .. import io
from ..actuators import DampingParams, MaccepaParams
from ..arraytypes import Array, ArrayLike
from ..integrators import euler, rk4
from ..models import one_link as ol
from ..problem import HybridProblem, Phase
from . import Task

Q_TARGET = math.pi / 6
U1_FIXED = math.pi / 6
U2_FIXED = math.pi / 8
HORIZON = 2.0
EPS = 1e-8
SLOW_SERVO_A = 20.0
# R2's bounds; R1's held commands lie inside them, so one problem serves both.
U_LOWER = (-math.pi / 3, 0.0, 0.0)
U_UPPER = (math.pi / 3, math.pi / 4, 1.0)
INTEGRATORS = {"euler": euler, "rk4": rk4}
R1_SCHEMES = ("fixed_xi", "fixed_b", "variable_b")
#: The settling band: |q - q*| below this (rad) ...
SETTLING_POS_TOL = 0.01
#: ... and |q'| below this (rad/s).
SETTLING_VEL_TOL = 0.02

# The robot's parameter types sit in saved solutions' params: make them loadable.
for _cls in (ol.OneLinkParams, MaccepaParams, DampingParams):
    io.register(_cls)


def reaching_params(robot: ol.OneLinkParams = ol.OneLinkParams(), *, q_target: ArrayLike = Q_TARGET,
                    fixed: ArrayLike = (0.0, 0.0, 0.0), u_fixed: ArrayLike = (U1_FIXED, U2_FIXED, 0.0),
                    coupled: ArrayLike = 0.0, xi: ArrayLike = 1.0, eps: ArrayLike = EPS) -> dict:
    """The traced parameters of the reaching problem (see the module docstring).

    Args:
        robot: :class:`vsa_jax.models.one_link.OneLinkParams`.
        q_target: q* (rad).
        fixed: (3,) 1 where the command is held at ``u_fixed`` instead of optimised.
        u_fixed: (3,) the held command values (rad, rad, duty cycle).
        coupled: 1 to replace u3 by the xi-coupled command b = 2 xi sqrt(k M) (scheme (i));
            set ``fixed[2] = 1`` with it (the decision u3 is then dead).
        xi: damping ratio of the coupled scheme.
        eps: control-cost weight of (3.18).
    """
    f64 = lambda v: jnp.asarray(v, jnp.float64)  # noqa: E731
    return {"robot": jax.tree_util.tree_map(f64, robot), "q_target": f64(q_target),
            "fixed": f64(fixed), "u_fixed": f64(u_fixed), "coupled": f64(coupled), "xi": f64(xi),
            "eps": f64(eps)}


def r1_params(scheme: str, robot: ol.OneLinkParams = ol.OneLinkParams(), u3: float = 0.0) -> dict:
    """R1 (Table 3.1): u1 = pi/6 and u2 = pi/8 held, and the damping of ``scheme``:
    "fixed_xi" (u3 coupled to the stiffness, xi = 1), "fixed_b" (u3 held at ``u3``) or
    "variable_b" (u3(t) optimised)."""
    if scheme not in R1_SCHEMES:
        raise ValueError(f"scheme must be one of {R1_SCHEMES}, got {scheme!r}")
    held_u3 = 0.0 if scheme == "variable_b" else 1.0
    return reaching_params(robot, fixed=(1.0, 1.0, held_u3), u_fixed=(U1_FIXED, U2_FIXED, u3),
                           coupled=float(scheme == "fixed_xi"))


def r2_params(robot: ol.OneLinkParams = ol.OneLinkParams(), u3: float | None = None) -> dict:
    """R2: u1(t), u2(t) optimised; the damping command held at ``u3`` (the constant
    scheme) or optimised as well (``u3=None``, the variable scheme)."""
    if u3 is None:
        return reaching_params(robot)
    return reaching_params(robot, fixed=(0.0, 0.0, 1.0), u_fixed=(0.0, 0.0, u3))


def held_controls(num_steps: int, u1: float, u2: float, u3: float) -> np.ndarray:
    """(num_steps, 3) constant commands (u1, u2, u3): the decisions of a held scheme, or
    an initial guess."""
    return np.broadcast_to(np.array([u1, u2, u3]), (num_steps, 3)).copy()


def applied_controls(x: ArrayLike, u: ArrayLike, prm: dict) -> Array:
    """The commands the plant sees: held ones replaced, u3 coupled where asked. (3,)."""
    ue = prm["fixed"] * prm["u_fixed"] + (1.0 - prm["fixed"]) * u
    u3c = ol.coupled_damping_command(x, ue, prm["robot"], prm["xi"])
    return ue.at[2].set(prm["coupled"] * u3c + (1.0 - prm["coupled"]) * ue[2])


def _running_cost(x, u, prm):
    ue = applied_controls(x, u, prm)
    dead = prm["fixed"] * (u - prm["u_fixed"]) ** 2
    return (x[0] - prm["q_target"]) ** 2 + prm["eps"] * (ue @ ue + jnp.sum(dead))


def _terminal_cost(x, prm):
    return jnp.zeros((), x.dtype)


def _ideal_dynamics(x, u, prm):
    return ol.dynamics(x, applied_controls(x, u, prm), prm["robot"])


def _servo_dynamics(x, u, prm):
    return ol.dynamics_servo(x, applied_controls(x, u, prm), prm["robot"])


def reaching_problem(num_steps: int, servo: bool = False, integrator: str = "euler") -> HybridProblem:
    """The reaching problem, built once per structure (the solver compiles per problem).

    servo=False: x = (q, q') (2,); servo=True: x = (q, q', qm1, qm2, qm1', qm2') (6,).
    u = (u1, u2, u3) raw decisions in [U_LOWER, U_UPPER]; see :func:`applied_controls`.
    integrator: "euler" (2.17) or "rk4" (:data:`INTEGRATORS`).
    """
    return _problem(int(num_steps), bool(servo), str(integrator))


def reaching_task(num_steps: int, servo: bool = False, integrator: str = "euler") -> Task:
    """The reaching task (3.18): problem, start at rest, nothing held, T = 2 s."""
    return _task(int(num_steps), bool(servo), str(integrator))


# Cached on the canonical positional arguments: the same structure, however it is asked
# for, is one problem object and so one compiled solver.
@functools.cache
def _problem(num_steps: int, servo: bool, integrator: str) -> HybridProblem:
    f = _servo_dynamics if servo else _ideal_dynamics
    phase = Phase(f, num_steps, _running_cost, np.array(U_LOWER), np.array(U_UPPER), name="reach")
    return HybridProblem((phase,), _terminal_cost, 6 if servo else 2, 3, integrator=INTEGRATORS[integrator])


def initial_state(servo: bool = False) -> jnp.ndarray:
    """At rest at q = 0; motors (servo model) at rest at qm = (0, 0), the zero-torque state
    for q = 0 with the least pre-tension."""
    return jnp.zeros(6 if servo else 2)


@functools.cache
def _task(num_steps: int, servo: bool, integrator: str) -> Task:
    return Task(_problem(num_steps, servo, integrator), initial_state(servo), reaching_params(), jnp.array([HORIZON]))


@jax.jit
def actuator_profiles(x: ArrayLike, u: ArrayLike, prm: dict) -> tuple[Array, Array, Array, Array]:
    """Applied commands (N, 3), damping b (N,) in N m s/rad, stiffness k (N,) in N m/rad
    and damping ratio xi (N,) along states x (N+1, n) and decisions u (N, 3)."""
    ue = jax.vmap(applied_controls, in_axes=(0, 0, None))(x[:-1], u, prm)
    robot = prm["robot"]
    b = jax.vmap(lambda v: ol.damping_coefficient(v, robot.damping))(ue[:, 2])
    k = jax.vmap(ol.joint_stiffness, in_axes=(0, 0, None))(x[:-1], ue, robot)
    xi = jax.vmap(ol.damping_ratio, in_axes=(0, 0, None))(x[:-1], ue, robot)
    return ue, b, k, xi


def settling_time(t: ArrayLike, q: ArrayLike, qd: ArrayLike, q_target: float, pos_tol: float = SETTLING_POS_TOL,
                  vel_tol: float = SETTLING_VEL_TOL) -> float:
    """First time after which |q - q*| < pos_tol and |q'| < vel_tol for good.

    The violation measure g = max(|q - q*| / pos_tol, |q'| / vel_tol) - 1 is sampled at
    the times ``t``; the answer is where g crosses zero for the last time, linearly
    interpolated between the last violating sample and the next one.

    Args:
        t: (N,) increasing times (s).
        q: (N,) joint angle (rad).
        qd: (N,) joint velocity (rad/s).
        q_target: q* (rad).
        pos_tol: the band's half-width in angle (rad).
        vel_tol: the band's half-width in velocity (rad/s).

    Returns:
        The settling time in s; ``t[0]`` if the band is never left; ``inf`` if the last
        sample still violates it (not settled within the record).
    """
    t, q, qd = (np.asarray(a, dtype=np.float64) for a in (t, q, qd))
    g = np.maximum(np.abs(q - q_target) / pos_tol, np.abs(qd) / vel_tol) - 1.0
    bad = np.flatnonzero(g >= 0.0)
    if bad.size == 0:
        return float(t[0])
    i = bad[-1]
    if i == t.size - 1:
        return math.inf
    frac = g[i] / (g[i] - g[i + 1])
    return float(t[i] + frac * (t[i + 1] - t[i]))
