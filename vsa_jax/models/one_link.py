"""One-link MACCEPA-VD joint on a horizontal plane (thesis ch. 3).

Dynamics (3.9), (3.11): M q'' = tau_k(q, qm1, qm2) + tau_b(q', u3), no gravity, with
tau_k the MACCEPA torque (4.34) and tau_b = -b(u3) q' the variable damping (3.11).

Two variants share the parameters:

- ``dynamics``: ideal servos (qm = u instantly). x = (q, q') (2,), u = (u1, u2, u3) (3,).
- ``dynamics_servo``: second-order servos (4.7) on both motors.
  x = (q, q', qm1, qm2, qm1', qm2') (6,), u = (u1, u2, u3) (3,); u3 acts instantly.

Units: rad, rad/s, N m, kg m^2. Bounds (-pi/2, 0, 0) <= u <= (pi/2, pi/2, 1):
``U_MIN``, ``U_MAX``.

Assumptions
-----------
- kappa_s = 566 N/m and joint inertia M = 0.00545 kg m^2 (ch. 3 gives neither; M is the
  rod's 0.0036 kg m^2 about its end plus reflected motor and gear inertia). Only the
  ratios kappa_s / M and b / M shape the motion.
- Damping b in [0, 0.06] N m s/rad (the shaded bounds of the thesis' Fig. 3.4), linear in
  the duty cycle u3 (the thesis gives the damping law only as a fitted curve).
- The servo variant uses one bandwidth ``servo_a`` (default 20 rad/s, the brachiation
  robot's first motor; ch. 3 states none); it may also be a (2,) array, one per motor.
- ``joint_stiffness``, ``damping_ratio`` and ``coupled_damping_command`` take the motor
  angles from u for the ideal-servo state (2,) and from the state for the servo state (6,).
- ``damping_ratio`` is +inf where the MACCEPA stiffness is not positive;
  ``coupled_damping_command`` then returns u3 for b = b_min (0).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from vsa_jax.actuators import (
    DampingParams,
    MaccepaParams,
    damping_coefficient,
    damping_command,
    damping_torque,
    maccepa_stiffness,
    maccepa_torque,
    servo_acceleration,
)
from vsa_jax.arraytypes import Array, ArrayLike

U_MIN = np.array([-np.pi / 2, 0.0, 0.0])
U_MAX = np.array([np.pi / 2, np.pi / 2, 1.0])


class OneLinkParams(NamedTuple):
    """One-link MACCEPA-VD parameters (thesis ch. 3; see the module Assumptions).

    Attributes:
        maccepa: MaccepaParams (kappa_s = 566 N/m, B = 0.03 m, C = 0.13 m, r_d = 0.01 m).
        damping: DampingParams (b in [0, 0.06] N m s/rad) or RbfDampingParams.
        M: joint inertia (kg m^2).
        servo_a: servo bandwidth a (rad/s), scalar or (2,), used by ``dynamics_servo``.
        link_length: 0.295 m, for drawing only (no gravity, the dynamics use M).
    """

    maccepa: MaccepaParams = MaccepaParams(kappa_s=566.0, B=0.03, C=0.13, r_d=0.01)
    damping: DampingParams = DampingParams(b_min=0.0, b_max=0.06)
    M: float = 0.00545
    servo_a: float = 20.0
    link_length: float = 0.295


def _motor_angles(x, u):
    """(qm1, qm2): from u for the ideal-servo state (2,), from x for the servo state (6,)."""
    if x.shape[-1] == 2:
        return u[0], u[1]
    return x[2], x[3]


def dynamics(x: ArrayLike, u: ArrayLike, p: OneLinkParams) -> Array:
    """Ideal-servo dynamics (3.9): x = (q, q') (2,), u = (u1, u2, u3) (3,) -> x' (2,)."""
    q, qd = x[0], x[1]
    qdd = (maccepa_torque(q, u[0], u[1], p.maccepa) + damping_torque(qd, u[2], p.damping)) / p.M
    return jnp.stack([qd, qdd])


def dynamics_servo(x: ArrayLike, u: ArrayLike, p: OneLinkParams) -> Array:
    """Dynamics with second-order servos (3.9), (4.7).

    x = (q, q', qm1, qm2, qm1', qm2') (6,), u = (u1, u2, u3) (3,) -> x' (6,).
    """
    q, qd = x[0], x[1]
    qm, qm_d = x[2:4], x[4:6]
    qdd = (maccepa_torque(q, qm[0], qm[1], p.maccepa) + damping_torque(qd, u[2], p.damping)) / p.M
    qm_dd = servo_acceleration(qm, qm_d, u[:2], p.servo_a)
    return jnp.concatenate([jnp.stack([qd, qdd]), qm_d, qm_dd])


def joint_stiffness(x: ArrayLike, u: ArrayLike, p: OneLinkParams) -> Array:
    """MACCEPA joint stiffness k (4.35), N m/rad, for either state layout."""
    qm1, qm2 = _motor_angles(x, u)
    return maccepa_stiffness(x[0], qm1, qm2, p.maccepa)


def _safe_sqrt_km(k, M):
    """sqrt(k M) for k > 0, else 0, with finite derivatives everywhere."""
    positive = k > 0.0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, k, 1.0) * M), 0.0), positive


def damping_ratio(x: ArrayLike, u: ArrayLike, p: OneLinkParams) -> Array:
    """Damping ratio xi = b(u3) / (2 sqrt(k M)) (ch. 3); +inf where k <= 0."""
    root, positive = _safe_sqrt_km(joint_stiffness(x, u, p), p.M)
    b = damping_coefficient(u[2], p.damping)
    return jnp.where(positive, b / (2.0 * jnp.where(positive, root, 1.0)), jnp.inf)


def coupled_damping_command(x: ArrayLike, u: ArrayLike, p: OneLinkParams, xi: ArrayLike = 1.0) -> Array:
    """Duty cycle u3 realising b = 2 xi sqrt(k M), clipped to [0, 1] (R1 scheme (i)).

    Uses the linear damping law; u[2] is ignored (only the motor angles matter).
    """
    root, _ = _safe_sqrt_km(joint_stiffness(x, u, p), p.M)
    return damping_command(2.0 * xi * root, p.damping)
