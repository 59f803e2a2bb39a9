"""Ball and free joints in MJCF models (vsa_jax.models.mjcf): quaternion states.

The model's integrator (vsa_jax.integrators.SemiImplicitEuler with quaternion blocks)
against MuJoCo's C ``mj_step`` with the Euler integrator, the quaternion exponential's
derivatives at zero rotation, the gradients of a step against central differences, and
an iLQR solve that turns a body on a ball joint to a target orientation. The tests that
build an MJX model need the optional extra (``pip install vsa_jax[mjx]``) and skip
without it. Each model compiles once (module fixtures); the solve compiles in about 25 s
on two CPU cores.
"""

from __future__ import annotations

import copy
import importlib.util

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsa_jax import ILQROptions, SemiImplicitEuler, integrators, single_phase_problem, solve, status_name
from vsa_jax.actuators import DampingParams, damping_coefficient
from vsa_jax.integrators import quaternion_exp, quaternion_integrate, quaternion_multiply, quaternion_rate
from vsa_jax.models import mjcf

needs_mjx = pytest.mark.skipif(importlib.util.find_spec("mujoco") is None,
                               reason="MuJoCo MJX is not installed: pip install vsa_jax[mjx] (Python >= 3.11)")

# A floating base (free joint) with a flap on a hinge; the base's COM is off its frame and
# its principal axes are tilted, so the linear and angular motion couple.
FLOATING = """<mujoco><option gravity="0 0 -9.81"><flag contact="disable"/></option><worldbody>
  <body name="base" pos="0 0 1"><freejoint name="float"/>
    <inertial pos="0.05 -0.02 0.03" quat="0.9 0.1 0.3 -0.2" mass="1.3" diaginertia="0.03 0.05 0.07"/>
    <body name="flap" pos="0.2 0 0"><joint name="flap" type="hinge" axis="0 1 0"/>
      <inertial pos="0.1 0 0" mass="0.2" diaginertia="1e-3 2e-3 2e-3"/></body>
  </body></worldbody></mujoco>"""

# A spherical pendulum (ball joint, with armature) with a second link on a hinge.
PENDULUM = """<mujoco><option gravity="0 0 -9.81"><flag contact="disable"/></option><worldbody>
  <body name="bob"><joint name="ball" type="ball" armature="0.002"/>
    <inertial pos="0.02 0.01 -0.3" mass="0.7" diaginertia="0.01 0.012 0.003"/>
    <body name="lower" pos="0 0 -0.4"><joint name="elbow" type="hinge" axis="1 0 0"/>
      <inertial pos="0 0 -0.15" mass="0.3" diaginertia="2e-3 2e-3 1e-4"/></body>
  </body></worldbody></mujoco>"""

# A rigid body on a ball joint without gravity (a wrist, a satellite's attitude).
BODY = """<mujoco><option gravity="0 0 0"><flag contact="disable"/></option><worldbody>
  <body name="body"><joint name="ball" type="ball"/>
    <inertial pos="0 0 0" mass="0.5" diaginertia="0.01 0.02 0.025"/></body>
</worldbody></mujoco>"""

H = 0.002  # MuJoCo's default time step


def unit(q):
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q)


def jit_step(model, h):
    return jax.jit(lambda x, u: model.integrator(model.dynamics, x, u, h, model.params))


def mujoco_euler(model, qpos, qvel, qfrc, h, steps):
    """qpos and qvel after each of ``steps`` calls of MuJoCo's C mj_step (Euler integrator)."""
    import mujoco

    m = copy.deepcopy(model.mj_model)
    m.opt.integrator, m.opt.timestep = mujoco.mjtIntegrator.mjINT_EULER, h
    assert not np.any(m.dof_damping)  # Euler's implicit damping would differ from the explicit step
    data = mujoco.MjData(m)
    data.qpos[:], data.qvel[:], data.qfrc_applied[:] = qpos, qvel, qfrc
    out = []
    for _ in range(steps):
        mujoco.mj_step(m, data)
        out.append(np.concatenate([data.qpos, data.qvel]))
    return np.array(out)


def model_steps(model, x, u, h, steps):
    step, out = jit_step(model, h), []
    for _ in range(steps):
        x = step(x, u)
        out.append(np.asarray(x))
    return np.array(out)


@pytest.fixture(scope="module")
def floating():
    return mjcf.from_mjcf(FLOATING)


@pytest.fixture(scope="module")
def pendulum():
    return mjcf.from_mjcf(PENDULUM, {"ball": mjcf.Torque(2.0), "elbow": mjcf.Torque(1.0)})


@pytest.fixture(scope="module")
def body():
    return mjcf.from_mjcf(BODY, {"ball": mjcf.Torque(0.5)})


# -- quaternion arithmetic (no MuJoCo needed) --------------------------------------------------------------


@jax.jit
def exp_and_derivatives(v):
    """exp(v), its Jacobian in forward and in reverse mode and its Hessian (one program)."""
    return (quaternion_exp(v), jax.jacfwd(quaternion_exp)(v), jax.jacrev(quaternion_exp)(v),
            jax.hessian(quaternion_exp)(v))


def closed_form_exp(v):
    """exp(v) and its Jacobian from the closed form (NumPy; v != 0)."""
    n = np.linalg.norm(v)
    sinc, dsinc = np.sin(n) / n, (n * np.cos(n) - np.sin(n)) / n ** 3  # d sinc / dv = dsinc v
    return (np.concatenate([[np.cos(n)], sinc * v]),
            np.vstack([-sinc * v[None, :], sinc * np.eye(3) + dsinc * np.outer(v, v)]))


def test_quaternion_exp_is_smooth_at_zero_and_matches_the_closed_form():
    # at 0: exp = 1, d exp / dv = [0; I] in forward and reverse mode, d^2 cos|v| / dv^2 = -I
    value, forward, reverse, hessian = exp_and_derivatives(jnp.zeros(3))
    np.testing.assert_array_equal(value, [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(forward, np.vstack([np.zeros((1, 3)), np.eye(3)]))
    np.testing.assert_array_equal(reverse, forward)
    np.testing.assert_allclose(hessian[0], -np.eye(3), rtol=0, atol=1e-15)
    np.testing.assert_allclose(hessian[1:], 0.0, rtol=0, atol=1e-15)
    # a finite rotation, and either side of where the Taylor branch meets the closed form (|v|^2 = 1e-8)
    direction = np.array([0.6, 0.0, -0.8])
    for v in (np.array([0.3, -0.2, 0.5]), (1 - 1e-9) * 1e-4 * direction, (1 + 1e-9) * 1e-4 * direction):
        value, forward, reverse, _ = exp_and_derivatives(jnp.asarray(v))
        exact, jacobian = closed_form_exp(v)
        np.testing.assert_allclose(value, exact, rtol=1e-15, atol=1e-20)
        np.testing.assert_allclose(forward, jacobian, rtol=0, atol=1e-15)
        np.testing.assert_allclose(reverse, jacobian, rtol=0, atol=1e-15)


def test_quaternion_integrate_turns_in_the_local_frame_and_keeps_unit_norm():
    @jax.jit
    def evaluate(q, omega, dt):
        rate = jax.jvp(lambda t: quaternion_integrate(q, omega, t), (jnp.zeros(()),), (jnp.ones(()),))[1]
        turn = quaternion_exp(0.5 * dt * omega)
        return (quaternion_integrate(q, omega, dt), quaternion_integrate(3.0 * q, omega, dt),
                quaternion_multiply(q, turn), quaternion_multiply(turn, q), rate, quaternion_rate(q, omega))

    q = jnp.asarray(unit([0.8, 0.2, -0.3, 0.4]))
    turned, from_off_sphere, right, left, rate, expected_rate = evaluate(q, jnp.array([1.5, -0.4, 2.0]), 0.3)
    # q ⊗ exp(dt ω / 2): a right multiplication (ω in the rotated frame), not exp ⊗ q
    np.testing.assert_allclose(turned, right, rtol=0, atol=1e-15)
    assert float(jnp.max(jnp.abs(turned - left))) > 0.1
    assert abs(float(jnp.linalg.norm(turned)) - 1.0) < 1e-15
    # a quaternion off the sphere comes back on it, turned the same way
    np.testing.assert_allclose(from_off_sphere, turned, rtol=0, atol=1e-15)
    # the derivative in dt at dt = 0 is the quaternion rate q ⊗ (0, ω) / 2
    np.testing.assert_allclose(rate, expected_rate, rtol=0, atol=1e-15)


def test_integrator_with_quaternion_blocks_is_hashable_and_checks_its_indices():
    a = SemiImplicitEuler((4,), (8,), ((0, 5),))
    assert a == SemiImplicitEuler((4,), (8,), [[0, 5]]) and hash(a) == hash(SemiImplicitEuler((4,), (8,), ((0, 5),)))
    assert a != SemiImplicitEuler((4,), (8,)) and SemiImplicitEuler((0,), (1,)).quaternion_index == ()
    assert integrators.SemiImplicitEuler is SemiImplicitEuler
    with pytest.raises(ValueError, match=r"quaternion x\[0:4\] overlaps a position index"):
        SemiImplicitEuler((2,), (5,), ((0, 5),))
    with pytest.raises(ValueError, match=r"quaternion x\[3:7\] overlaps .* another quaternion"):
        SemiImplicitEuler((), (), ((0, 8), (3, 11)))
    with pytest.raises(ValueError, match="quaternion_index must be a tuple of .* int pairs"):
        SemiImplicitEuler((), (), ((0.5, 4),))
    with pytest.raises(ValueError, match="negative index"):
        SemiImplicitEuler((), (), ((-1, 4),))


def test_integrator_steps_a_torque_free_symmetric_top_exactly():
    """A body spinning about a fixed axis at constant ω: one step turns it by exactly dt ω."""
    x = jnp.concatenate([jnp.asarray(unit([0.9, 0.1, 0.3, -0.2])), jnp.array([0.0, 0.0, 4.0])])
    step = SemiImplicitEuler((), (), ((0, 4),))
    x_next = step(lambda x, u, p: jnp.concatenate([quaternion_rate(x[:4], x[4:]), jnp.zeros(3)]), x, None, 0.05, None)
    expected = quaternion_multiply(x[:4], jnp.array([np.cos(0.1), 0.0, 0.0, np.sin(0.1)]))
    np.testing.assert_allclose(x_next[:4], expected, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(x_next[4:], x[4:])


# -- MJCF models with ball and free joints ------------------------------------------------------------------


@needs_mjx
def test_layout_names_and_integrator(floating, pendulum):
    assert (floating.nq, floating.nv, floating.state_dim, floating.control_dim) == (8, 7, 15, 0)
    assert floating.state_names == ("float.x", "float.y", "float.z", "float.qw", "float.qx", "float.qy", "float.qz",
                                    "flap", "float.x'", "float.y'", "float.z'", "float.rx'", "float.ry'",
                                    "float.rz'", "flap'")
    assert floating.integrator == SemiImplicitEuler((0, 1, 2, 7), (8, 9, 10, 14), ((3, 11),))
    assert (pendulum.nq, pendulum.nv, pendulum.state_dim) == (5, 4, 9)
    assert pendulum.state_names == ("ball.qw", "ball.qx", "ball.qy", "ball.qz", "elbow",
                                    "ball.rx'", "ball.ry'", "ball.rz'", "elbow'")
    assert pendulum.control_names == ("ball.tau_x", "ball.tau_y", "ball.tau_z", "elbow.tau")
    np.testing.assert_array_equal(pendulum.u_max, [2.0, 2.0, 2.0, 1.0])
    np.testing.assert_array_equal(pendulum.u_min, -pendulum.u_max)
    assert pendulum.integrator == SemiImplicitEuler((4,), (8,), ((0, 5),))
    hash(pendulum.integrator)
    np.testing.assert_array_equal(pendulum.state(jnp.array([1.0, 0, 0, 0, 0.3])), [1, 0, 0, 0, 0.3, 0, 0, 0, 0])
    with pytest.raises(ValueError, match=r"state: qpos must have shape \(5,\) \(ball.qw, .*elbow\), got shape \(4,\)"):
        pendulum.state(jnp.zeros(4))
    with pytest.raises(ValueError, match=r"state: qvel must have shape \(4,\) \(ball.rx', .*elbow'\), got "
                                         r"shape \(5,\)"):
        pendulum.state(jnp.array([1.0, 0, 0, 0, 0.3]), jnp.zeros(5))
    with pytest.raises(ValueError, match=r"dynamics: x must have shape \(9,\) = qpos \(5\), qvel \(4\) and 0 motor "
                                         r"states, got shape \(10,\)"):
        pendulum.dynamics(jnp.zeros(10), jnp.zeros(4), pendulum.params)


@needs_mjx
def test_actuators_that_ball_and_free_joints_refuse():
    with pytest.raises(mjcf.UnsupportedJointError, match=r"actuators\['float'\]: 'float' is a free joint"):
        mjcf.from_mjcf(FLOATING, {"float": mjcf.VariableDamping()})
    with pytest.raises(mjcf.UnsupportedJointError, match=r"a MaccepaServo drives a hinge joint, 'ball' is a ball"):
        mjcf.from_mjcf(PENDULUM, {"ball": mjcf.MaccepaServo()})
    with pytest.raises(ValueError, match=r"actuators\['ball'\].limit must be > 0"):
        mjcf.from_mjcf(PENDULUM, {"ball": mjcf.Torque(-1.0)})


@needs_mjx
def test_a_spinning_floating_base_matches_mujocos_euler_step(floating):
    qpos = np.concatenate([[0.1, -0.2, 1.0], unit([0.8, 0.2, -0.3, 0.4]), [0.6]])
    qvel = np.array([0.3, -0.1, 0.5, 2.0, -3.0, 5.0, 1.5])  # spinning near the intermediate axis
    ours = model_steps(floating, floating.state(jnp.asarray(qpos), jnp.asarray(qvel)), jnp.zeros(0), H, 400)
    theirs = mujoco_euler(floating, qpos, qvel, np.zeros(7), H, 400)
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-10)
    assert np.max(np.abs(np.linalg.norm(ours[:, 3:7], axis=1) - 1.0)) < 1e-14
    assert np.max(np.abs(ours[-1, 3:7] - qpos[3:7])) > 0.5  # it has turned far


@needs_mjx
def test_a_driven_ball_pendulum_matches_mujocos_euler_step(pendulum):
    qpos = np.concatenate([unit([0.9, 0.3, -0.2, 0.1]), [0.4]])
    qvel, u = np.array([1.0, -2.0, 0.5, 0.7]), np.array([0.3, -0.2, 0.1, 0.05])
    ours = model_steps(pendulum, pendulum.state(jnp.asarray(qpos), jnp.asarray(qvel)), jnp.asarray(u), H, 400)
    # the controls are the generalised forces of the ball's three dofs and the elbow's
    theirs = mujoco_euler(pendulum, qpos, qvel, u, H, 400)
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-10)
    assert np.max(np.abs(np.linalg.norm(ours[:, :4], axis=1) - 1.0)) < 1e-14


@needs_mjx
def test_dynamics_are_the_time_derivative_so_rk4_steps_it_too(pendulum):
    """f's qpos block is the quaternion rate, so explicit RK4 on f follows MuJoCo's own RK4;
    its quaternion leaves the unit sphere only by the scheme's error."""
    import mujoco

    qpos = np.concatenate([unit([0.9, 0.3, -0.2, 0.1]), [0.4]])
    qvel, u = np.array([1.0, -2.0, 0.5, 0.7]), np.array([0.3, -0.2, 0.1, 0.05])
    x = pendulum.state(jnp.asarray(qpos), jnp.asarray(qvel))
    f = jax.jit(pendulum.dynamics)  # RK4's four evaluations run eagerly: one small program to compile
    xdot = f(x, jnp.asarray(u), pendulum.params)
    np.testing.assert_allclose(xdot[:4], quaternion_rate(x[:4], x[5:8]), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(xdot[4], x[8])
    m = copy.deepcopy(pendulum.mj_model)
    m.opt.integrator, m.opt.timestep = mujoco.mjtIntegrator.mjINT_RK4, H
    data = mujoco.MjData(m)
    data.qpos[:], data.qvel[:], data.qfrc_applied[:] = qpos, qvel, u
    for _ in range(50):
        x = integrators.rk4(f, x, jnp.asarray(u), H, pendulum.params)
        mujoco.mj_step(m, data)
    assert abs(float(jnp.linalg.norm(x[:4])) - 1.0) < 1e-10
    # MuJoCo's RK4 integrates on the sphere, this one in R^4: they agree to the scheme's error
    np.testing.assert_allclose(x[:5] / jnp.concatenate([jnp.full(4, jnp.linalg.norm(x[:4])), jnp.ones(1)]),
                               data.qpos, rtol=0, atol=1e-9)
    np.testing.assert_allclose(x[5:], data.qvel, rtol=0, atol=1e-9)


@needs_mjx
def test_variable_damping_on_a_ball_joint_is_isotropic():
    import mujoco

    damper = DampingParams(0.01, 0.2)
    model = mjcf.from_mjcf(BODY, {"ball": mjcf.VariableDamping(damper)})
    assert model.control_names == ("ball.u3",) and model.control_dim == 1
    q, omega, u = unit([0.9, 0.1, 0.3, -0.2]), np.array([1.0, -2.0, 3.0]), np.array([0.4])
    xdot = jax.jit(model.dynamics)(model.state(jnp.asarray(q), jnp.asarray(omega)), jnp.asarray(u), model.params)
    data = mujoco.MjData(model.mj_model)
    data.qpos[:], data.qvel[:] = q, omega
    data.qfrc_applied[:] = -float(damping_coefficient(u[0], damper)) * omega
    mujoco.mj_forward(model.mj_model, data)
    np.testing.assert_allclose(xdot[4:], data.qacc, rtol=0, atol=1e-12)


@needs_mjx
def test_step_gradients_finite_at_rest_and_match_central_differences(body):
    h = 0.05
    step = jit_step(body, h)
    def one_step(x, u):
        return body.integrator(body.dynamics, x, u, h, body.params)

    # one program for both modes (reverse mode through MJX compiles for about 10 s here)
    jacobians = jax.jit(lambda x, u: (jax.jacfwd(one_step, argnums=(0, 1))(x, u),
                                      jax.jacrev(one_step, argnums=(0, 1))(x, u)))
    # at rest with no torque the exponential map sees ω+ = 0 exactly
    rest, no_torque = body.state(jnp.array([1.0, 0.0, 0.0, 0.0])), jnp.zeros(3)
    np.testing.assert_array_equal(step(rest, no_torque), rest)
    for dx, du in jacobians(rest, no_torque):
        assert np.all(np.isfinite(dx)) and np.all(np.isfinite(du))
        # d q+ / d ω = (h / 2) [0; I] at the identity, and ω+ = ω
        np.testing.assert_allclose(dx[:4, 4:], 0.5 * h * np.vstack([np.zeros((1, 3)), np.eye(3)]), rtol=0, atol=1e-15)
        np.testing.assert_allclose(dx[4:, 4:], np.eye(3), rtol=0, atol=1e-15)
        # a torque turns the body through ω+ = h I^-1 tau: d q+ / d tau = (h^2 / 2) I^-1 there
        np.testing.assert_allclose(du[1:4], 0.5 * h * h * np.diag(1.0 / np.array([0.01, 0.02, 0.025])),
                                   rtol=1e-12, atol=1e-15)
    # a tumbling body (gyroscopic coupling) with a torque: central differences
    x = body.state(jnp.asarray(unit([0.8, 0.2, -0.3, 0.4])), jnp.array([2.0, -3.0, 5.0]))
    u = jnp.array([0.2, -0.1, 0.3])
    (dx_fwd, du_fwd), (dx_rev, du_rev) = jacobians(x, u)
    eps = 1e-6
    fd_x = np.stack([(step(x + eps * e, u) - step(x - eps * e, u)) / (2 * eps) for e in jnp.eye(7)], axis=1)
    fd_u = np.stack([(step(x, u + eps * e) - step(x, u - eps * e)) / (2 * eps) for e in jnp.eye(3)], axis=1)
    for dx, du in ((dx_fwd, du_fwd), (dx_rev, du_rev)):
        np.testing.assert_allclose(dx, fd_x, rtol=0, atol=1e-8)
        np.testing.assert_allclose(du, fd_u, rtol=0, atol=1e-8)
    np.testing.assert_allclose(dx_rev, dx_fwd, rtol=0, atol=1e-13)
    assert np.max(np.abs(dx_fwd[4:, 4:] - np.eye(3))) > 0.01  # the gyroscopic terms are there


def orientation_error(q, target):
    """1 - (q·q*)^2 on the unit sphere, written as the quadratic form |q|^2 - (q·q*)^2: the
    same values there, but convex in R^4 (1 - (q·q*)^2 itself is concave along q*)."""
    return q @ q - (q @ target) ** 2


@needs_mjx
def test_ilqr_turns_a_body_on_a_ball_joint_to_a_target_orientation(body):
    steps = 20
    axis = jnp.array([1.0, 1.0, 0.0]) / jnp.sqrt(2.0)
    target = quaternion_exp(0.25 * jnp.pi * axis)  # a quarter turn about (1, 1, 0)

    def running_cost(x, u, prm):
        return 1e-2 * u @ u

    def terminal_cost(x, prm):
        return 100.0 * orientation_error(x[:4], prm["target"]) + 0.1 * x[4:7] @ x[4:7]

    problem = single_phase_problem(lambda x, u, prm: body.dynamics(x, u, prm["robot"]), steps, running_cost,
                                   terminal_cost, body.state_dim, body.control_dim, body.u_min, body.u_max,
                                   integrator=body.integrator)
    sol = solve(problem, body.state(jnp.array([1.0, 0.0, 0.0, 0.0])), jnp.zeros((steps, 3)),
                {"robot": body.params, "target": target}, jnp.array([1.0]),
                options=ILQROptions(max_iter=100, tol=1e-8))
    assert status_name(sol.status) == "converged", status_name(sol.status)
    q_end = np.asarray(sol.x[-1, :4])
    assert 1.0 - float(q_end @ target) ** 2 < 1e-10  # within 1e-3 degrees
    assert float(jnp.linalg.norm(sol.x[-1, 4:])) < 1e-3  # and at rest
    assert np.max(np.abs(np.linalg.norm(np.asarray(sol.x[:, :4]), axis=1) - 1.0)) < 1e-14
    assert np.all(np.abs(np.asarray(sol.u)) <= 0.5)
