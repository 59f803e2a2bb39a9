"""Tests for vsa_jax.actuators: MACCEPA (4.34)-(4.37), damping (3.11), (B.3), servo (4.7)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsa_jax import actuators as act

P = act.MaccepaParams()
P_ONE_LINK = act.MaccepaParams(kappa_s=566.0, B=0.03, C=0.13, r_d=0.01)


def _random_points(seed, n=64):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-2.5, 2.5, n)
    qm1 = rng.uniform(-np.pi / 2, np.pi / 2, n)
    qm2 = rng.uniform(0.0, np.pi / 2, n)
    return jnp.asarray(q), jnp.asarray(qm1), jnp.asarray(qm2)


@pytest.mark.parametrize("p", [P, P_ONE_LINK])
def test_stiffness_is_minus_dtau_dq(p):
    q, qm1, qm2 = _random_points(0)
    dtau_dq = jax.vmap(jax.grad(act.maccepa_torque), in_axes=(0, 0, 0, None))(q, qm1, qm2, p)
    k = act.maccepa_stiffness(q, qm1, qm2, p)
    np.testing.assert_allclose(k, -dtau_dq, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("p", [P, P_ONE_LINK])
def test_torque_forms_agree(p):
    q, qm1, qm2 = _random_points(1)
    np.testing.assert_allclose(
        act.maccepa_torque(q, qm1, qm2, p),
        act.maccepa_torque_from_tension(q, qm1, qm2, p),
        rtol=1e-12,
        atol=1e-14,
    )


def test_torque_is_minus_gradient_of_spring_energy():
    q, qm1, qm2 = _random_points(2)
    dV = jax.vmap(jax.grad(act.spring_energy), in_axes=(0, 0, 0, None))(q, qm1, qm2, P)
    np.testing.assert_allclose(act.maccepa_torque(q, qm1, qm2, P), -dV, rtol=1e-10, atol=1e-12)


def test_zero_tension_at_rest_configuration():
    q = jnp.array([-0.7, 0.0, 0.4])
    zero = act.spring_tension(q, q, jnp.zeros(3), P)
    np.testing.assert_allclose(zero, 0.0, atol=1e-12)
    np.testing.assert_allclose(act.maccepa_torque(q, q, jnp.zeros(3), P), 0.0, atol=1e-12)
    np.testing.assert_allclose(act.spring_length(0.0, 0.0, 0.0, P), P.C - P.B, rtol=1e-14)
    # pre-tension alone: F = kappa_s r_d qm2 at alpha = 0, but still no torque
    np.testing.assert_allclose(act.spring_tension(0.3, 0.3, 1.0, P), P.kappa_s * P.r_d, rtol=1e-12)


def test_torque_closed_form_value():
    # alpha = pi/2: gamma = sqrt(B^2 + C^2), tau = kappa_s B C (1 + beta_s / gamma)
    gamma = np.hypot(P.B, P.C)
    beta_s = P.r_d * 0.5 - (P.C - P.B)
    expected = P.kappa_s * P.B * P.C * (1 + beta_s / gamma)
    np.testing.assert_allclose(act.maccepa_torque(0.0, np.pi / 2, 0.5, P), expected, rtol=1e-13)
    # restoring: positive alpha (motor ahead of the joint) pulls the joint forward
    assert act.maccepa_torque(0.0, 0.3, 0.5, P) > 0.0


def test_pretension_increases_stiffness():
    k = act.maccepa_stiffness(0.0, 0.0, jnp.linspace(0.0, np.pi / 2, 5), P)
    assert np.all(np.diff(np.asarray(k)) > 0.0)
    np.testing.assert_allclose(k[0], 0.0, atol=1e-12)


def test_linear_damping():
    p = act.DampingParams()
    np.testing.assert_allclose(act.damping_coefficient(jnp.array([0.0, 0.5, 1.0]), p), [0.0, 0.03, 0.06])
    np.testing.assert_allclose(act.damping_torque(2.0, 0.5, p), -0.06)
    np.testing.assert_allclose(act.damping_command(0.03, p), 0.5)
    np.testing.assert_allclose(act.damping_command(jnp.array([-1.0, 1.0]), p), [0.0, 1.0])


def test_rbf_damping_normalised_and_close_to_linear_default():
    p = act.RbfDampingParams()
    u = jnp.linspace(0.0, 1.0, 21)
    b = jax.vmap(act.damping_coefficient, in_axes=(0, None))(u, p)
    lin = act.damping_coefficient(u, act.DampingParams())
    np.testing.assert_allclose(b, lin, atol=0.1 * 0.06)
    # a constant weight vector gives that constant (the normalisation)
    const = p._replace(weights=jnp.full(6, 0.02))
    np.testing.assert_allclose(jax.vmap(act.damping_coefficient_rbf, in_axes=(0, None))(u, const), 0.02)
    np.testing.assert_allclose(act.damping_torque(3.0, 0.4, p), -3.0 * act.damping_coefficient_rbf(0.4, p))
    with pytest.raises(TypeError, match="DampingParams"):
        act.damping_command(0.01, p)


def test_servo_is_critically_damped_second_order():
    a = jnp.array([20.0, 25.0])
    acc = act.servo_acceleration(jnp.array([0.1, 0.2]), jnp.array([1.0, -1.0]), jnp.array([0.5, 0.0]), a)
    np.testing.assert_allclose(acc, [400 * 0.4 - 40.0, 625 * -0.2 + 50.0])
    # step response against the closed form u (1 - (1 + a t) e^{-a t})
    a0, dt = 20.0, 1e-4

    def step(z, _):
        qm, qd = z
        qdd = act.servo_acceleration(qm, qd, 1.0, a0)
        return (qm + dt * qd + 0.5 * dt**2 * qdd, qd + dt * qdd), qm

    _, qm = jax.lax.scan(step, (0.0, 0.0), None, length=3000)
    t = np.arange(3000) * dt
    np.testing.assert_allclose(qm, 1 - (1 + a0 * t) * np.exp(-a0 * t), atol=2e-3)
