"""Two-link brachiating robot with a MACCEPA elbow (thesis ch. 4 and 6).

Geometry: angles from the downward vertical, counter-clockwise positive. q1 is link 1
(the proximal link, hanging from the bar it holds, pivot at the origin), q2 the elbow
angle relative to link 1. The free gripper is at

    r = ( l1 sin q1 + l2 sin(q1 + q2),  -l1 cos q1 - l2 cos(q1 + q2) ).

Dynamics (4.33): M(q) q'' + C(q, q') q' + g(q) + D q' = [0, tau(q2, qm)], D = diag(d),
tau the MACCEPA torque (4.34) at the elbow (joint angle q2), motors qm = (qm1, qm2)
driven by critically damped servos (4.7).

State (4.8): x = [q1, q2, q1', q2', qm1, qm2, qm1', qm2'] (8,); control u = [u1, u2]
(2,) servo commands, bounds ``U_MIN`` = (-pi/2, 0) <= u <= ``U_MAX`` = (pi/2, pi/2).
Task output y = [r, r'] (4,), target y* = [d_R, 0, 0, 0] (``target``).

Handhold change (4.38)-(4.39): x+ = Gamma x- + gamma (``handhold_transition``); the
origin moves to the new handhold and the links swap roles (``swap_links``).

Units: SI (m, kg, kg m^2, rad, N m, N m s/rad, N).

Assumptions
-----------
- Motors at the start of a swing (the thesis does not state them): qm = u =
  [clip(q2(0)), 0] to the bounds, zero motor velocity (the nearest admissible
  zero-tension state).
- ``swap_links``: the masses, inertias and lengths swap order; the COM distances are
  re-measured from the new proximal joint, lc+ = (l2 - lc2, l1 - lc1), because lc is
  measured from a link's proximal joint and the proximal end of each link changes at a
  handhold (a literal swap of lc would move both COMs). The viscous friction d is a
  joint property (d1: gripper pivot at the bar, d2: elbow) and is *not* swapped. The
  MACCEPA and servo parameters stay with the elbow; the mirrored elbow angle is handled
  by Gamma (qm1 -> -qm1).
- ``handhold_transition`` is geometrically exact only for an arrival with the gripper on
  the bar; it re-expresses the posture about the new pivot (see its docstring).
- ``start_state`` puts the elbow below the bars; for a bar distance outside
  [|l1 - l2|, l1 + l2] the elbow cosine is clipped (the arm straight or folded, the
  gripper then misses the rear bar).
- ``total_energy`` = kinetic + gravitational (zero at the pivot height) + MACCEPA spring
  energy; it is conserved by the passive robot (d = 0, motors held still) only.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from vsa_jax import actuators
from vsa_jax.actuators import MaccepaParams
from vsa_jax.arraytypes import Array, ArrayLike

U_MIN = np.array([-np.pi / 2, 0.0])
U_MAX = np.array([np.pi / 2, np.pi / 2])


class LinkParams(NamedTuple):
    """Per-link parameters (Table 4.1), each of shape (2,): index 0 = link 1 (proximal,
    holding the bar), index 1 = link 2 (distal, free gripper).

    Attributes:
        m: mass (kg).
        I: inertia about the COM (kg m^2).
        l: length (m).
        lc: COM distance from the link's proximal joint (m).
        d: viscous friction of joint i (N m s/rad): d[0] gripper pivot, d[1] elbow.
    """

    m: jnp.ndarray = np.array([1.390, 0.527])
    I: jnp.ndarray = np.array([0.0297, 0.0104])
    l: jnp.ndarray = np.array([0.46, 0.46])
    lc: jnp.ndarray = np.array([0.362, 0.233])
    d: jnp.ndarray = np.array([0.03, 0.035])


class BrachiationParams(NamedTuple):
    """Brachiating robot parameters (Table 4.1).

    Attributes:
        links: LinkParams.
        maccepa: MaccepaParams (kappa_s = 771 N/m, B = 0.03 m, C = 0.125 m, r_d = 0.01 m).
        servo_a: servo bandwidths (rad/s), shape (2,) = [20, 25].
        g: gravity (m/s^2).
    """

    links: LinkParams = LinkParams()
    maccepa: MaccepaParams = MaccepaParams(kappa_s=771.0, B=0.03, C=0.125, r_d=0.01)
    servo_a: jnp.ndarray = np.array([20.0, 25.0])
    g: float = 9.81


def mass_matrix(q: ArrayLike, p: BrachiationParams) -> Array:
    """Joint-space inertia matrix M(q) of (4.33), (2, 2), kg m^2; q = [q1, q2]."""
    m, inertia, l, lc = p.links.m, p.links.I, p.links.l, p.links.lc
    c2 = jnp.cos(q[1])
    m22 = inertia[1] + m[1] * lc[1] ** 2
    m12 = m22 + m[1] * l[0] * lc[1] * c2
    m11 = inertia[0] + m[0] * lc[0] ** 2 + m22 + m[1] * (l[0] ** 2 + 2.0 * l[0] * lc[1] * c2)
    return jnp.array([[m11, m12], [m12, m22]])


def _coriolis_gravity(q, qd, p: BrachiationParams):
    """C(q, q') q' + g(q) of (4.33), (2,), N m."""
    m, l, lc = p.links.m, p.links.l, p.links.lc
    h = m[1] * l[0] * lc[1] * jnp.sin(q[1])
    coriolis = jnp.array([-h * (2.0 * qd[0] * qd[1] + qd[1] ** 2), h * qd[0] ** 2])
    s1, s12 = jnp.sin(q[0]), jnp.sin(q[0] + q[1])
    gravity = p.g * jnp.array(
        [(m[0] * lc[0] + m[1] * l[0]) * s1 + m[1] * lc[1] * s12, m[1] * lc[1] * s12]
    )
    return coriolis + gravity


def joint_acceleration(q: ArrayLike, qd: ArrayLike, tau: ArrayLike, p: BrachiationParams) -> Array:
    """q'' of the two-link rigid body (4.33) under joint torques tau (2,), rad/s^2.

    M(q) q'' = tau - C(q, q') q' - g(q) - D q', solved in closed form (a 2x2 solve is
    cheaper written out than a LAPACK call inside the solver's scans).
    """
    rhs = tau - _coriolis_gravity(q, qd, p) - p.links.d * qd
    mq = mass_matrix(q, p)
    det = mq[0, 0] * mq[1, 1] - mq[0, 1] ** 2
    return jnp.array(
        [mq[1, 1] * rhs[0] - mq[0, 1] * rhs[1], mq[0, 0] * rhs[1] - mq[0, 1] * rhs[0]]
    ) / det


def joint_torque(x: ArrayLike, p: BrachiationParams) -> Array:
    """MACCEPA elbow torque tau(q2, qm) (4.34), N m; x the state (8,)."""
    return actuators.maccepa_torque(x[1], x[4], x[5], p.maccepa)


def joint_stiffness(x: ArrayLike, p: BrachiationParams) -> Array:
    """MACCEPA elbow stiffness k (4.35), N m/rad."""
    return actuators.maccepa_stiffness(x[1], x[4], x[5], p.maccepa)


def spring_tension(x: ArrayLike, p: BrachiationParams) -> Array:
    """MACCEPA spring tension F (4.36), N — the R2 F^2 term of the swing cost (4.42)."""
    return actuators.spring_tension(x[1], x[4], x[5], p.maccepa)


def dynamics(x: ArrayLike, u: ArrayLike, p: BrachiationParams) -> Array:
    """Continuous dynamics (4.33) with servo motors (4.7).

    Args:
        x: state [q1, q2, q1', q2', qm1, qm2, qm1', qm2'] (8,).
        u: servo commands [u1, u2] (2,), rad.
        p: BrachiationParams.

    Returns:
        x' (8,).
    """
    q, qd, qm, qm_d = x[0:2], x[2:4], x[4:6], x[6:8]
    qdd = joint_acceleration(q, qd, jnp.array([0.0, joint_torque(x, p)]), p)
    qm_dd = actuators.servo_acceleration(qm, qm_d, u, p.servo_a)
    return jnp.concatenate([qd, qdd, qm_d, qm_dd])


def gripper_position(x: ArrayLike, p: BrachiationParams) -> Array:
    """Free-gripper position r (2,), m, relative to the current handhold."""
    l = p.links.l
    q1, q12 = x[0], x[0] + x[1]
    return jnp.array(
        [l[0] * jnp.sin(q1) + l[1] * jnp.sin(q12), -l[0] * jnp.cos(q1) - l[1] * jnp.cos(q12)]
    )


def gripper_velocity(x: ArrayLike, p: BrachiationParams) -> Array:
    """Free-gripper velocity r' (2,), m/s."""
    l = p.links.l
    q1, q12 = x[0], x[0] + x[1]
    w1, w12 = x[2], x[2] + x[3]
    return jnp.array(
        [
            l[0] * jnp.cos(q1) * w1 + l[1] * jnp.cos(q12) * w12,
            l[0] * jnp.sin(q1) * w1 + l[1] * jnp.sin(q12) * w12,
        ]
    )


def gripper_state(x: ArrayLike, p: BrachiationParams) -> Array:
    """Task output y = [r, r'] (4,) of the swing cost (4.42)."""
    return jnp.concatenate([gripper_position(x, p), gripper_velocity(x, p)])


def elbow_position(x: ArrayLike, p: BrachiationParams) -> Array:
    """Elbow position (2,), m, relative to the current handhold."""
    return p.links.l[0] * jnp.array([jnp.sin(x[0]), -jnp.cos(x[0])])


def target(d_R: ArrayLike) -> Array:
    """Swing target y* = [d_R, 0, 0, 0] (4,): gripper on the bar at (d_R, 0), at rest."""
    return jnp.array([d_R, 0.0, 0.0, 0.0])


def kinetic_energy(x: ArrayLike, p: BrachiationParams) -> Array:
    """Kinetic energy 1/2 q'^T M(q) q', J."""
    qd = x[2:4]
    return 0.5 * qd @ mass_matrix(x[0:2], p) @ qd


def potential_energy(x: ArrayLike, p: BrachiationParams) -> Array:
    """Gravitational potential energy, J, zero with both COMs at the pivot height."""
    m, l, lc = p.links.m, p.links.l, p.links.lc
    c1, c12 = jnp.cos(x[0]), jnp.cos(x[0] + x[1])
    return -p.g * (m[0] * lc[0] * c1 + m[1] * (l[0] * c1 + lc[1] * c12))


def total_energy(x: ArrayLike, p: BrachiationParams) -> Array:
    """Kinetic + gravitational + MACCEPA spring energy, J (see Assumptions)."""
    return (
        kinetic_energy(x, p)
        + potential_energy(x, p)
        + actuators.spring_energy(x[1], x[4], x[5], p.maccepa)
    )


def swap_links(p: BrachiationParams) -> BrachiationParams:
    """Parameters for the swing after a handhold change: the links swap roles.

    The old distal link now holds the bar (index 0); the heavy link 1 becomes distal.
    lc is re-measured from the new proximal joint (l - lc); d stays per joint
    (see the module's Assumptions).
    """
    lk = p.links
    return p._replace(
        links=LinkParams(m=lk.m[::-1], I=lk.I[::-1], l=lk.l[::-1], lc=(lk.l - lk.lc)[::-1], d=lk.d)
    )


# NumPy constants: importing the model starts no JAX backend.
_GAMMA = np.zeros((8, 8))
_GAMMA[0, 0:2] = 1.0
_GAMMA[1, 1] = -1.0
_GAMMA[4:, 4:] = np.diag([-1.0, 1.0, -1.0, 1.0])
_GAMMA_OFFSET = np.zeros(8)
_GAMMA_OFFSET[0] = -np.pi


def handhold_transition(x: ArrayLike, p: BrachiationParams | None = None) -> ArrayLike:
    """Handhold change (4.38)-(4.39): x+ = Gamma x- + gamma.

    Gamma = blockdiag([[1, 1], [0, -1]], 0_2x2, diag(-1, 1), diag(-1, 1)),
    gamma = [-pi, 0, ..., 0]:

        q1+ = q1 + q2 - pi,  q2+ = -q2,  q'+ = 0,
        qm1+ = -qm1, qm2+ = qm2, qm1'+ = -qm1', qm2'+ = qm2'.

    Re-expression of positions: the free gripper becomes the new pivot and the origin
    moves there. With the gripper at (d, 0), the new link 1 (old link 2) points from
    the gripper to the elbow, at angle (q1 + q2) - pi from the downward vertical; the
    new link 2 (old link 1) points from the elbow to the old pivot, at angle q1 - pi, so
    the new relative angle is -q2 and the old handhold is the rear bar at (-d, 0). The
    elbow angle's sign flips, so the MACCEPA equilibrium motor angle flips with it.
    Use it with ``swap_links(p)`` for the next phase. ``p`` is unused (the map is
    parameter-free) and accepted for the solver's ``transition(x, params)`` signature.
    """
    del p
    return _GAMMA @ x + _GAMMA_OFFSET


def start_state(d_L: ArrayLike, p: BrachiationParams) -> Array:
    """Start posture of a swing: both grippers on bars d_L apart, at rest.

    Link 1 hangs from the bar at the origin, the free gripper holds the rear bar at
    (-d_L, 0), the elbow below the bars; motors qm = [clip(q2), 0] to the bounds, zero
    motor velocity (state (8,)).
    """
    l1, l2 = p.links.l[0], p.links.l[1]
    cos_q2 = jnp.clip((d_L**2 - l1**2 - l2**2) / (2.0 * l1 * l2), -1.0, 1.0)
    # target direction -pi/2 (to the left); the negative elbow branch puts the elbow below
    q2 = -jnp.arccos(cos_q2)
    q1 = -jnp.pi / 2 - jnp.arctan2(l2 * jnp.sin(q2), l1 + l2 * jnp.cos(q2))
    qm1 = jnp.clip(q2, U_MIN[0], U_MAX[0])
    return jnp.array([q1, q2, 0.0, 0.0, qm1, 0.0, 0.0, 0.0])
