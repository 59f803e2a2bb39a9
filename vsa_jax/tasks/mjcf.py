"""Tasks on the robots shipped as MJCF files (:mod:`vsa_jax.models.mjcf`).

The two-link arm (``arm2.xml``, :func:`arm_model`) reaches a joint-space target at rest
(:func:`reach_task`), through MuJoCo MJX or through the same arm written by hand
(:func:`hand_dynamics`), so the two can be compared. The planar leg (``leg2.xml``,
:func:`leg_model`) pushes off its ground plane, its foot in MuJoCo's soft contact inside
the phase (:func:`push_off_task`); a jump is posed twice: in that single phase
(:func:`jump_task` with ``phases=1``) and as the library's hybrid problem, a stance phase
in contact followed by a flight phase without contact, the foot off the ground at the
switch (``phases=2``).

The arm's reach, over N steps of T seconds:

    J = int_0^T 1e-2 |u|^2 dt + 100 (|q(T) - q*|^2 + 0.1 |q'(T)|^2),

from rest hanging down (every motor at rest at zero). The leg's tasks (x = (hip_z, hip,
knee, hip_z', hip', knee'), u = the hip and knee torques in N m):

    J = int_0^T 1e-3 |u|^2 dt + 1000 (z(T) - z*)^2 + 10 (z'(T) - v*)^2
        + w_p (|q_j(T) - q_j(0)|^2 + 0.01 |q_j'(T)|^2),

with q_j = (hip, knee), from standing with the knee bent (:data:`LEG_START`), the foot
6 mm in the plane, where the contact about carries the leg's weight. The push-off has
w_p = 0; a jump (w_p = 10 by default) ends in its start posture, ready to land.

Parameters pytrees (all traced): the arm's ``{"robot": MJCFParams or BrachiationParams,
"target": (2,)}``; the leg's ``{"robot": MJCFParams, "height": z*, "speed": v*,
"posture": q_j(0), "w_posture": w_p}`` (the flight phase's leg without contacts takes
the same MJCFParams).
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

from .. import io
from ..actuators import DampingParams, MaccepaParams, maccepa_torque, servo_acceleration
from ..arraytypes import Array, ArrayLike
from ..models import brachiation as br
from ..models import mjcf
from ..problem import HybridProblem, Phase, single_phase_problem
from . import Task

#: The MACCEPA of both arm joints and the servo bandwidths (rad/s) of shoulder and elbow.
SPRING = MaccepaParams(kappa_s=771.0, B=0.03, C=0.125, r_d=0.01)
SERVO_A = (20.0, 25.0)
#: arm2.xml's links and joint damping as the hand-written model's parameters.
HAND = br.BrachiationParams(
    links=br.LinkParams(m=np.array([0.6, 0.3]), I=np.array([0.006, 0.002]), l=np.array([0.3, 0.25]),
                        lc=np.array([0.15, 0.12]), d=np.array([0.02, 0.01])),
    maccepa=SPRING, servo_a=np.array(SERVO_A))
ARM_BACKENDS = ("mjx", "hand")
#: The arm's initial controls: equilibrium commands at zero, the pre-tension held at 0.8
#: rad (at zero pre-tension the MACCEPA has no stiffness and iLQR has no descent direction).
ARM_U_INIT = (0.0, 0.8, 0.0, 0.8)

#: The leg's torque limit (N m) at hip and knee.
LEG_TORQUE = 8.0
#: The leg's start (hip_z in m, hip and knee in rad): standing, the foot 6 mm in the plane.
LEG_START = (-0.0995, 0.5, -1.0)
#: leg2.xml's geometry: the hip's height at hip_z = 0, the thigh and shank lengths, the
#: foot's radius (m).
LEG_HIP_HEIGHT, LEG_THIGH, LEG_SHANK, LEG_FOOT_RADIUS = 0.65, 0.3, 0.3, 0.03

# The robots' parameter types sit in the tasks' params, so saved solutions hold them.
for _cls in (mjcf.MJCFParams, mjcf.MaccepaServo, mjcf.VariableDamping, mjcf.Torque, MaccepaParams, DampingParams,
             br.BrachiationParams, br.LinkParams):
    io.register(_cls)


# --------------------------------------------------------------------------------------
# The two-link arm
# --------------------------------------------------------------------------------------


@functools.cache
def arm_model() -> mjcf.MJCFModel:
    """arm2.xml with a MACCEPA and servos on both joints (built once per process)."""
    return mjcf.from_mjcf(mjcf.ARM2_XML, {"shoulder": mjcf.MaccepaServo(SPRING, SERVO_A[0]),
                                          "elbow": mjcf.MaccepaServo(SPRING, SERVO_A[1])})


def hand_dynamics(x: ArrayLike, u: ArrayLike, p: br.BrachiationParams) -> Array:
    """The arm by hand, in the layout of :func:`arm_model`: x = (q (2,), q' (2,), qm (4,),
    qm' (4,)), u = (u1, u2) per joint -> x'. The library's two-link rigid body
    (:func:`vsa_jax.models.brachiation.joint_acceleration`) under a MACCEPA (4.34) and
    servos (4.7) on each joint."""
    q, qd, qm, qm_d = x[0:2], x[2:4], x[4:8], x[8:12]
    tau = jnp.stack([maccepa_torque(q[0], qm[0], qm[1], p.maccepa), maccepa_torque(q[1], qm[2], qm[3], p.maccepa)])
    qdd = br.joint_acceleration(q, qd, tau, p)
    return jnp.concatenate([qd, qdd, qm_d, servo_acceleration(qm, qm_d, u, jnp.repeat(p.servo_a, 2))])


def _arm_running_cost(x, u, prm):
    return 1e-2 * u @ u


def _arm_terminal_cost(x, prm):
    e = x[0:2] - prm["target"]
    return 100.0 * (e @ e + 0.1 * x[2:4] @ x[2:4])


@functools.cache
def arm_reach_problem(backend: str, num_steps: int) -> HybridProblem:
    """The reach's problem for ``backend`` ("mjx" or "hand"), built once per structure."""
    if backend not in ARM_BACKENDS:
        raise ValueError(f"arm_reach_problem: backend must be one of {ARM_BACKENDS}, got {backend!r}")
    model = arm_model()
    robot = model.dynamics if backend == "mjx" else hand_dynamics

    def dynamics(x, u, prm):
        return robot(x, u, prm["robot"])

    return single_phase_problem(dynamics, num_steps, _arm_running_cost, _arm_terminal_cost, model.state_dim,
                                model.control_dim, model.u_min, model.u_max, integrator=model.integrator)


def reach_task(backend: str = "mjx", num_steps: int = 60, duration: float = 0.6,
               target: tuple[float, float] = (0.4, 0.3)) -> Task:
    """The arm's reach to the joint target ``target`` (rad) in ``duration`` s."""
    model = arm_model()
    robot = model.params if backend == "mjx" else HAND
    params = {"robot": robot, "target": jnp.asarray(target, dtype=jnp.float64)}
    return Task(arm_reach_problem(backend, int(num_steps)), model.state(jnp.zeros(model.nq)), params,
                jnp.array([float(duration)]))


def arm_u_init(num_steps: int) -> Array:
    """(num_steps, 4) initial controls of the reach (:data:`ARM_U_INIT` at every step)."""
    return jnp.broadcast_to(jnp.asarray(ARM_U_INIT, dtype=jnp.float64), (int(num_steps), 4))


def with_spring_constant(robot, kappa):
    """Robot parameters (MJCFParams or BrachiationParams) with the spring constant kappa_s
    = ``kappa`` on every MACCEPA."""
    if isinstance(robot, br.BrachiationParams):
        return robot._replace(maccepa=robot.maccepa._replace(kappa_s=kappa))
    acts = {k: v._replace(maccepa=v.maccepa._replace(kappa_s=kappa)) if isinstance(v, mjcf.MaccepaServo) else v
            for k, v in robot.actuators.items()}
    return robot._replace(actuators=acts)


# --------------------------------------------------------------------------------------
# The planar leg
# --------------------------------------------------------------------------------------


@functools.cache
def leg_model(contacts: bool = True) -> mjcf.MJCFModel:
    """leg2.xml with torque sources on hip and knee; with ``contacts=False`` the same leg
    with MuJoCo's contacts switched off (for a flight phase). Built once per process."""
    xml = mjcf.LEG2_XML
    if not contacts:
        import mujoco

        spec = mujoco.MjSpec.from_file(mjcf.LEG2_XML)
        spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
        xml = spec.to_xml()
    return mjcf.from_mjcf(xml, {"hip": mjcf.Torque(LEG_TORQUE), "knee": mjcf.Torque(LEG_TORQUE)},
                          contacts=contacts)


def foot_clearance(x: ArrayLike) -> Array:
    """The height (m) of the foot's lowest point above the plane; negative when the foot is
    in it (its penetration). The leg's planar kinematics: the hinges turn about -y, their
    angles from the downward vertical."""
    hip = LEG_HIP_HEIGHT + x[0]
    return (hip - LEG_THIGH * jnp.cos(x[1]) - LEG_SHANK * jnp.cos(x[1] + x[2])) - LEG_FOOT_RADIUS


def _leg_running_cost(x, u, prm):
    return 1e-3 * u @ u


def _leg_terminal_cost(x, prm):
    posture = x[1:3] - prm["posture"]
    return (1000.0 * (x[0] - prm["height"]) ** 2 + 10.0 * (x[3] - prm["speed"]) ** 2
            + prm["w_posture"] * (posture @ posture + 0.01 * x[4:6] @ x[4:6]))


def _lift_off(x, prm):
    # The foot has left the plane at the switch: clearance >= 0, as g <= 0.
    return -foot_clearance(x)[None]


def _above_ground(x, u, prm):
    return _lift_off(x, prm)


@functools.cache
def leg_problem(steps: tuple[int, ...]) -> HybridProblem:
    """One phase in contact (``steps = (N,)``), or stance then flight (``(N1, N2)``):
    the flight phase has no contacts, the foot off the plane at the switch (a via
    inequality) and above it throughout (a path inequality)."""
    model, flight_model = leg_model(True), leg_model(False)
    bounds = (model.u_min, model.u_max)

    def stance_dynamics(x, u, prm):
        return model.dynamics(x, u, prm["robot"])

    def flight_dynamics(x, u, prm):
        # The same bodies and actuators as in stance: the one parameter set serves both.
        return flight_model.dynamics(x, u, prm["robot"])

    if len(steps) == 1:
        return single_phase_problem(stance_dynamics, steps[0], _leg_running_cost, _leg_terminal_cost,
                                    model.state_dim, model.control_dim, *bounds, integrator=model.integrator)
    if len(steps) != 2:
        raise ValueError(f"leg_problem: steps must have one or two phases, got {steps!r}")
    stance = Phase(stance_dynamics, steps[0], _leg_running_cost, *bounds, name="stance",
                   via_inequality=_lift_off)
    flight = Phase(flight_dynamics, steps[1], _leg_running_cost, *bounds, name="flight",
                   inequality=_above_ground)
    return HybridProblem((stance, flight), _leg_terminal_cost, model.state_dim, model.control_dim,
                         integrator=model.integrator)


def _leg_params(height: float, speed: float, w_posture: float) -> dict:
    f64 = lambda v: jnp.asarray(v, dtype=jnp.float64)  # noqa: E731
    return {"robot": leg_model(True).params, "height": f64(height), "speed": f64(speed),
            "posture": f64(LEG_START[1:]), "w_posture": f64(w_posture)}


def push_off_task(num_steps: int = 50, duration: float = 0.25, rise: float = 0.0295, speed: float = 1.0) -> Task:
    """From :data:`LEG_START`, raise the hip by ``rise`` m in ``duration`` s and leave it
    rising at ``speed`` m/s, the foot in contact throughout (one phase)."""
    return Task(leg_problem((int(num_steps),)), leg_model(True).state(jnp.asarray(LEG_START)),
                _leg_params(LEG_START[0] + rise, speed, 0.0), jnp.array([float(duration)]))


def jump_task(phases: int = 1, num_steps: tuple[int, ...] = (70,), durations: tuple[float, ...] = (0.35,),
              rise: float = 0.10, speed: float = 0.0, w_posture: float = 10.0) -> Task:
    """From :data:`LEG_START`, have the hip ``rise`` m higher and rising at ``speed`` m/s
    after ``sum(durations)`` s, which needs the foot to leave the plane: in one phase with
    the soft contact (``phases=1``), or as stance then flight (``phases=2``, one entry of
    ``num_steps`` and ``durations`` per phase). ``w_posture`` weighs the return to the start
    posture at rest at the end (ready to land)."""
    steps = tuple(int(n) for n in num_steps)
    if len(steps) != phases or len(durations) != phases:
        raise ValueError(f"jump_task: num_steps {num_steps!r} and durations {durations!r} need {phases} entries")
    return Task(leg_problem(steps), leg_model(True).state(jnp.asarray(LEG_START)),
                _leg_params(LEG_START[0] + rise, speed, w_posture), jnp.asarray(durations, dtype=jnp.float64))
