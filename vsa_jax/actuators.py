"""Actuator models: MACCEPA, variable damping, servo motors (thesis ch. 3 and 4).

All functions are pure, scalar-in/scalar-out JAX code that broadcasts over array
arguments, so they can be vmapped, jitted and differentiated.

Units: angles in rad, lengths in m, kappa_s in N/m, torques in N m, stiffness in N m/rad,
damping in N m s/rad, servo bandwidth in rad/s.

MACCEPA geometry (4.34)-(4.37): joint angle q, equilibrium motor angle qm1 and
pre-tension motor angle qm2; the lever of length B at the joint, the spring anchored at
distance C from the joint, the pre-tension drum of radius r_d winding the spring cable.

  alpha  = qm1 - q
  gamma  = sqrt(B^2 + C^2 - 2 B C cos alpha)     (distance lever tip - spring pin)
  beta_s = r_d qm2 - (C - B)

Assumptions
-----------
- alpha = qm1 - q throughout (the thesis prints alpha = u1 + q once in ch. 3).
- C > B, so gamma >= C - B > 0 and no formula is singular.
- The spring is linear and never slack: F = kappa_s (l - l0) may become negative for
  qm2 < 0, which the motor bounds (qm2 >= 0) exclude.
- Variable damping (3.11), (B.4): the thesis gives only a fitted curve, so the default
  law is linear, b(u3) = b_min + (b_max - b_min) u3 with b_min = 0 and
  b_max = 0.06 N m s/rad; the damping is modulated instantly (no motor dynamics on u3).
- The optional RBF damping law (B.3) is a normalised Gaussian RBF network in u3 whose
  default weights sample the linear law at the centres (the thesis gives only a fitted
  curve, not the fitted weights).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .arraytypes import Array, ArrayLike


class MaccepaParams(NamedTuple):
    """MACCEPA parameters (defaults: the brachiation robot, Table 4.1).

    Attributes:
        kappa_s: spring constant (N/m).
        B: lever length (m).
        C: pin displacement (m), C > B.
        r_d: radius of the pre-tension drum (m).
    """

    kappa_s: float = 771.0
    B: float = 0.03
    C: float = 0.125
    r_d: float = 0.01


def _alpha_gamma(q, qm1, p: MaccepaParams):
    alpha = qm1 - q
    gamma = jnp.sqrt(p.B**2 + p.C**2 - 2.0 * p.B * p.C * jnp.cos(alpha))
    return alpha, gamma


def _beta_s(qm2, p: MaccepaParams):
    return p.r_d * qm2 - (p.C - p.B)


def maccepa_torque(q: ArrayLike, qm1: ArrayLike, qm2: ArrayLike, p: MaccepaParams) -> Array:
    """Joint torque of the MACCEPA (4.34), N m.

    tau = kappa_s B C sin(alpha) (1 + beta_s / gamma).

    Args:
        q: joint angle (rad), any shape (broadcasts with qm1, qm2).
        qm1: equilibrium-position motor angle (rad).
        qm2: pre-tension motor angle (rad).
        p: MaccepaParams.
    """
    alpha, gamma = _alpha_gamma(q, qm1, p)
    return p.kappa_s * p.B * p.C * jnp.sin(alpha) * (1.0 + _beta_s(qm2, p) / gamma)


def maccepa_stiffness(q: ArrayLike, qm1: ArrayLike, qm2: ArrayLike, p: MaccepaParams) -> Array:
    """Joint stiffness k = -d tau / d q of the MACCEPA in closed form (4.35), N m/rad.

    k = kappa_s B C cos(alpha) (1 + beta_s/gamma)
        - kappa_s sin^2(alpha) B^2 C^2 beta_s / gamma^3.
    """
    alpha, gamma = _alpha_gamma(q, qm1, p)
    beta_s = _beta_s(qm2, p)
    bc = p.B * p.C
    return p.kappa_s * bc * jnp.cos(alpha) * (1.0 + beta_s / gamma) - p.kappa_s * jnp.sin(
        alpha
    ) ** 2 * bc**2 * beta_s / gamma**3


def spring_length(q: ArrayLike, qm1: ArrayLike, qm2: ArrayLike, p: MaccepaParams) -> Array:
    """Spring length l = gamma + r_d qm2 (4.36), m."""
    _, gamma = _alpha_gamma(q, qm1, p)
    return gamma + p.r_d * qm2


def spring_tension(q: ArrayLike, qm1: ArrayLike, qm2: ArrayLike, p: MaccepaParams) -> Array:
    """Spring tension F = kappa_s (l - l0), rest length l0 = C - B (4.36), N."""
    return p.kappa_s * (spring_length(q, qm1, qm2, p) - (p.C - p.B))


def spring_energy(q: ArrayLike, qm1: ArrayLike, qm2: ArrayLike, p: MaccepaParams) -> Array:
    """Elastic energy 1/2 kappa_s (l - l0)^2 of the MACCEPA spring, J.

    With the motors held still, tau = -d(spring_energy)/dq, so the MACCEPA is a
    conservative joint spring.
    """
    return 0.5 * p.kappa_s * (spring_length(q, qm1, qm2, p) - (p.C - p.B)) ** 2


def maccepa_torque_from_tension(q: ArrayLike, qm1: ArrayLike, qm2: ArrayLike, p: MaccepaParams) -> Array:
    """Joint torque written through the spring tension (4.37): tau = B C sin(alpha) F / gamma.

    Equal to maccepa_torque (4.34); kept as the independent form the tests compare with.
    """
    alpha, gamma = _alpha_gamma(q, qm1, p)
    return p.B * p.C * jnp.sin(alpha) * spring_tension(q, qm1, qm2, p) / gamma


class DampingParams(NamedTuple):
    """Linear variable-damping law b(u3) = b_min + (b_max - b_min) u3 (assumed: module docstring).

    Attributes:
        b_min: damping at u3 = 0 (N m s/rad).
        b_max: damping at u3 = 1 (N m s/rad).
    """

    b_min: float = 0.0
    b_max: float = 0.06


class RbfDampingParams(NamedTuple):
    """Normalised Gaussian RBF damping law (B.3).

    b(u3) = sum_i w_i phi_i(u3) / sum_i phi_i(u3),
    phi_i(u3) = exp(-(u3 - c_i)^2 / (2 sigma_i^2)).

    Attributes:
        centres: c_i, shape (n,), in duty-cycle units [0, 1].
        widths: sigma_i, shape (n,) (or scalar).
        weights: w_i, shape (n,) (N m s/rad).

    The defaults place 6 centres on [0, 1] with weights sampling the linear law
    (b_min = 0, b_max = 0.06) at the centres.
    """

    centres: jnp.ndarray = np.linspace(0.0, 1.0, 6)
    widths: jnp.ndarray = np.full((6,), 0.15)
    weights: jnp.ndarray = 0.06 * np.linspace(0.0, 1.0, 6)


AnyDampingParams = DampingParams | RbfDampingParams


def damping_coefficient_linear(u3: ArrayLike, p: DampingParams) -> ArrayLike:
    """Link-side damping b(u3) = b_min + (b_max - b_min) u3, N m s/rad (the default law)."""
    return p.b_min + (p.b_max - p.b_min) * u3


def damping_coefficient_rbf(u3: ArrayLike, p: RbfDampingParams) -> Array:
    """Link-side damping from a normalised Gaussian RBF network (B.3), N m s/rad.

    Args:
        u3: duty cycle, scalar (vmap for batches).
    """
    phi = jnp.exp(-0.5 * ((u3 - p.centres) / p.widths) ** 2)
    return jnp.sum(p.weights * phi) / jnp.sum(phi)


def damping_coefficient(u3: ArrayLike, p: AnyDampingParams) -> ArrayLike:
    """Damping b(u3) for either law; the law is chosen by the (static) parameter type."""
    if isinstance(p, RbfDampingParams):
        return damping_coefficient_rbf(u3, p)
    return damping_coefficient_linear(u3, p)


def damping_torque(qdot: ArrayLike, u3: ArrayLike, p: AnyDampingParams) -> ArrayLike:
    """Variable-damping joint torque tau_b = -b(u3) q' (3.11), N m."""
    return -damping_coefficient(u3, p) * qdot


def damping_command(b: ArrayLike, p: DampingParams) -> Array:
    """Duty cycle u3 in [0, 1] that realises damping b, clipped to [0, 1].

    Inverse of the linear law ``damping_coefficient_linear`` (the RBF law has no closed
    form inverse).
    """
    if not isinstance(p, DampingParams):
        raise TypeError("damping_command needs DampingParams (the linear damping law)")
    return jnp.clip((b - p.b_min) / (p.b_max - p.b_min), 0.0, 1.0)


def servo_acceleration(qm: ArrayLike, qm_dot: ArrayLike, u: ArrayLike, a: ArrayLike) -> ArrayLike:
    """Critically damped second-order servo (4.7): qm'' = a^2 (u - qm) - 2 a qm'.

    Args:
        qm: motor angle (rad), shape (n_motors,) or anything that broadcasts.
        qm_dot: motor velocity (rad/s), same shape.
        u: servo command (rad), same shape.
        a: bandwidth (rad/s), scalar or per motor.

    Returns:
        qm'' (rad/s^2), broadcast shape.
    """
    return a**2 * (u - qm) - 2.0 * a * qm_dot
