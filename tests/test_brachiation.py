"""Tests for vsa_jax.models.brachiation (thesis ch. 4)."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from finite_differences import central_jacobian

from vsa_jax import actuators as act
from vsa_jax.integrators import rk4
from vsa_jax.models import brachiation as br

P = br.BrachiationParams()
PASSIVE = P._replace(
    maccepa=P.maccepa._replace(kappa_s=0.0), links=P.links._replace(d=jnp.zeros(2))
)


def _random_state(rng):
    return jnp.asarray(
        np.concatenate(
            [
                rng.uniform(-np.pi, np.pi, 2),
                rng.uniform(-3, 3, 2),
                rng.uniform([-np.pi / 2, 0], [np.pi / 2, np.pi / 2]),
                rng.uniform(-2, 2, 2),
            ]
        )
    )


def _com_positions(x, p):
    """World COM positions of both links (2, 2), from the geometry alone."""
    lk = p.links
    e1 = jnp.array([jnp.sin(x[0]), -jnp.cos(x[0])])
    e2 = jnp.array([jnp.sin(x[0] + x[1]), -jnp.cos(x[0] + x[1])])
    return jnp.stack([lk.lc[0] * e1, lk.l[0] * e1 + lk.lc[1] * e2])


def _lagrangian_dynamics(x, u, p):
    """Independent oracle: Euler-Lagrange equations by autodiff of T - V from COM kinematics."""
    lk = p.links

    def kinetic(q, qd):
        v = jax.jvp(lambda qq: _com_positions(jnp.concatenate([qq, jnp.zeros(6)]), p), (q,), (qd,))[1]
        omega = jnp.array([qd[0], qd[0] + qd[1]])
        return 0.5 * jnp.sum(lk.m * jnp.sum(v**2, axis=1)) + 0.5 * jnp.sum(lk.I * omega**2)

    def potential(q):
        return p.g * jnp.sum(lk.m * _com_positions(jnp.concatenate([q, jnp.zeros(6)]), p)[:, 1])

    q, qd = x[:2], x[2:4]
    m = jax.hessian(kinetic, argnums=1)(q, qd)
    dT_dqd_dq = jax.jacfwd(jax.grad(kinetic, argnums=1), argnums=0)(q, qd)
    rhs = (
        jnp.array([0.0, act.maccepa_torque(x[1], x[4], x[5], p.maccepa)])
        - lk.d * qd
        - dT_dqd_dq @ qd
        + jax.grad(kinetic, argnums=0)(q, qd)
        - jax.grad(potential)(q)
    )
    return jnp.linalg.solve(m, rhs), m


def test_mass_matrix_symmetric_positive_definite_and_matches_lagrangian():
    rng = np.random.default_rng(0)
    oracle = jax.jit(_lagrangian_dynamics)
    for p in (P, br.swap_links(P)):
        for _ in range(10):
            x = _random_state(rng)
            u = jnp.asarray(rng.uniform(br.U_MIN, br.U_MAX))
            m = br.mass_matrix(x[:2], p)
            np.testing.assert_allclose(m, m.T, rtol=0, atol=0)
            assert np.all(np.linalg.eigvalsh(m) > 0.0)
            qdd, m_oracle = oracle(x, u, p)
            np.testing.assert_allclose(m, m_oracle, rtol=1e-12)
            np.testing.assert_allclose(br.dynamics(x, u, p)[2:4], qdd, rtol=1e-10, atol=1e-10)


def test_hanging_still_is_an_equilibrium_and_servos_track():
    np.testing.assert_allclose(br.dynamics(jnp.zeros(8), jnp.zeros(2), P), 0.0, atol=1e-14)
    xd = br.dynamics(jnp.zeros(8), jnp.array([0.1, 0.2]), P)
    np.testing.assert_allclose(xd[6:], [400 * 0.1, 625 * 0.2], rtol=1e-13)


def _energy_trace(p, x0, dt, n):
    def step(x, _):
        x = rk4(br.dynamics, x, x[4:6], dt, p)
        return x, br.total_energy(x, p)

    return jax.lax.scan(step, x0, None, length=n)[1]


_energy_trace_jit = jax.jit(_energy_trace, static_argnums=(2, 3))


@pytest.mark.parametrize("frozen_spring", [False, True])
def test_passive_robot_conserves_energy(frozen_spring):
    # passive: no friction; either no spring, or the spring with the motors held still
    # (servo bandwidth 0 and zero motor velocity, so qm never moves)
    p = PASSIVE
    if frozen_spring:
        p = PASSIVE._replace(maccepa=P.maccepa, servo_a=jnp.zeros(2))
    x0 = jnp.array([1.0, -0.5, 0.0, 2.0, 0.3, 0.6, 0.0, 0.0])
    e = _energy_trace_jit(p, x0, 1e-3, 2000)
    e0 = br.total_energy(x0, p)
    scale = br.kinetic_energy(x0, p) + jnp.abs(br.potential_energy(x0, p))
    # stated bound: relative drift < 1e-8 over 2 s at dt = 1e-3 (RK4; measured ~4e-10)
    assert np.max(np.abs(e - e0)) < 1e-8 * scale


def test_friction_dissipates_monotonically():
    p = PASSIVE._replace(links=P.links)
    x0 = jnp.array([1.0, -0.5, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0])
    e = np.asarray(_energy_trace_jit(p, x0, 1e-3, 2000))
    e = np.concatenate([[br.total_energy(x0, p)], e])
    assert np.all(np.diff(e) <= 1e-12)
    assert e[-1] < e[0] - 0.01


def _arrival_state(d, p, qd, qm_d):
    """Gripper on the bar at (d, 0), elbow below the bars (independent inverse kinematics)."""
    l1, l2 = float(p.links.l[0]), float(p.links.l[1])
    q2 = np.arccos((d**2 - l1**2 - l2**2) / (2 * l1 * l2))
    q1 = np.pi / 2 - np.arctan2(l2 * np.sin(q2), l1 + l2 * np.cos(q2))
    qm1 = np.clip(q2, -np.pi / 2, np.pi / 2)
    return jnp.array([q1, q2, qd[0], qd[1], qm1, 0.0, qm_d[0], qm_d[1]])


@pytest.mark.parametrize("lengths", [(0.46, 0.46), (0.5, 0.4)])
def test_handhold_transition_gives_next_start_posture(lengths):
    p = P._replace(links=P.links._replace(l=jnp.asarray(lengths)))
    d = 0.46
    x_arr = _arrival_state(d, p, qd=(1.3, -0.7), qm_d=(0.0, 0.0))
    np.testing.assert_allclose(br.gripper_position(x_arr, p), [d, 0.0], atol=1e-14)
    assert br.elbow_position(x_arr, p)[1] < 0.0
    x_plus = br.handhold_transition(x_arr, p)
    p_next = br.swap_links(p)
    start = br.start_state(d, p_next)
    np.testing.assert_allclose(x_plus, start, atol=1e-12)
    np.testing.assert_allclose(x_plus[2:4], 0.0, atol=0)
    # re-expressed about the new pivot: the old pivot is now the rear bar at (-d, 0)
    np.testing.assert_allclose(br.gripper_position(x_plus, p_next), [-d, 0.0], atol=1e-12)


def test_handhold_transition_geometry_for_any_posture():
    """The map moves the origin to the free gripper without moving the robot."""
    rng = np.random.default_rng(5)
    p = P._replace(links=P.links._replace(l=jnp.array([0.5, 0.4])))
    p_next = br.swap_links(p)
    for _ in range(5):
        x = _random_state(rng)
        r = br.gripper_position(x, p)
        x_plus = br.handhold_transition(x, p)
        np.testing.assert_allclose(br.gripper_position(x_plus, p_next), -r, atol=1e-12)
        np.testing.assert_allclose(br.elbow_position(x_plus, p_next), br.elbow_position(x, p) - r, atol=1e-12)
        # the physical COMs stay put (checks the lc re-measurement of swap_links)
        com = _com_positions(x, p)
        com_plus = _com_positions(x_plus, p_next)[::-1] + r
        np.testing.assert_allclose(com_plus, com, atol=1e-12)
        # the MACCEPA sees the mirrored elbow: torque flips sign, tension unchanged
        np.testing.assert_allclose(br.joint_torque(x_plus, p_next), -br.joint_torque(x, p), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(br.spring_tension(x_plus, p_next), br.spring_tension(x, p), rtol=1e-12)
        np.testing.assert_allclose(br.joint_stiffness(x_plus, p_next), br.joint_stiffness(x, p), rtol=1e-12)


def test_swap_links():
    s = br.swap_links(P)
    np.testing.assert_allclose(s.links.m, [0.527, 1.390])
    np.testing.assert_allclose(s.links.I, [0.0104, 0.0297])
    np.testing.assert_allclose(s.links.lc, [0.46 - 0.233, 0.46 - 0.362])
    np.testing.assert_allclose(s.links.d, P.links.d)
    twice = br.swap_links(s)
    for a, b in zip(jax.tree_util.tree_leaves(twice), jax.tree_util.tree_leaves(P)):
        np.testing.assert_allclose(a, b, rtol=1e-15)


def test_start_state_and_target():
    for d_L in (0.40, 0.42, 0.46):
        x = br.start_state(d_L, P)
        np.testing.assert_allclose(br.gripper_position(x, P), [-d_L, 0.0], atol=1e-14)
        assert br.elbow_position(x, P)[1] < 0.0
        np.testing.assert_allclose(x[jnp.array([2, 3, 5, 6, 7])], 0.0)
        np.testing.assert_allclose(x[4], np.clip(x[1], -np.pi / 2, np.pi / 2))
    np.testing.assert_allclose(br.target(0.46), [0.46, 0, 0, 0])
    x = br.start_state(0.42, P)
    np.testing.assert_allclose(br.gripper_state(x, P), [-0.42, 0, 0, 0], atol=1e-14)


def test_gripper_velocity_is_time_derivative_of_position():
    rng = np.random.default_rng(6)
    x = _random_state(rng)
    _, v = jax.jvp(lambda q: br.gripper_position(jnp.concatenate([q, x[2:]]), P), (x[:2],), (x[2:4],))
    np.testing.assert_allclose(br.gripper_velocity(x, P), v, rtol=1e-13)


def test_jacobians_match_finite_differences():
    rng = np.random.default_rng(7)
    jac = jax.jit(jax.jacfwd(br.dynamics, argnums=(0, 1)))
    for p in (P, br.swap_links(P)):
        for _ in range(3):
            x = _random_state(rng)
            u = jnp.asarray(rng.uniform(br.U_MIN, br.U_MAX))
            jx, ju = jac(x, u, p)
            np.testing.assert_allclose(jx, central_jacobian(br.dynamics, 0, x, u, p), rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(ju, central_jacobian(br.dynamics, 1, x, u, p), rtol=1e-6, atol=1e-6)
    x = _random_state(rng)
    gamma = jax.jit(jax.jacfwd(br.handhold_transition))(x, P)
    np.testing.assert_allclose(gamma, central_jacobian(br.handhold_transition, 0, x, P), rtol=1e-6, atol=1e-9)
    expected = np.zeros((8, 8))
    expected[0, :2] = 1.0
    expected[1, 1] = -1.0
    expected[4:, 4:] = np.diag([-1.0, 1.0, -1.0, 1.0])
    np.testing.assert_array_equal(gamma, expected)
    # gradients of the output and the tension (used in costs) are finite and FD-exact
    for fun in (br.gripper_state, lambda z, p: br.spring_tension(z, p)[None]):
        np.testing.assert_allclose(
            jax.jit(jax.jacfwd(fun))(x, P), central_jacobian(fun, 0, x, P), rtol=1e-6, atol=1e-8
        )


def test_miss_distance_reads_each_phase_end_with_its_robot():
    """Phase j ends in x_pre[j] (robot j, target j), the last phase in x[-1]."""
    from vsa_jax.tasks import brachiation as bt

    params = bt.task_params((0.40, 0.42))
    robots = params["robot"]
    on_first = _arrival_state(0.40, robots[0], qd=(0.5, -0.2), qm_d=(0.0, 0.0))
    on_second = _arrival_state(0.42, robots[1], qd=(0.0, 0.0), qm_d=(0.0, 0.0))
    x = jnp.stack([jnp.zeros(8), br.handhold_transition(on_first, robots[0]), on_second])
    np.testing.assert_allclose(bt.miss_distance(x, on_first[None], params), [0.0, 0.0], atol=1e-12)
    # The second phase's end 1 cm short of its bar, the first phase's end on the wrong bar.
    short = _arrival_state(0.41, robots[1], qd=(0.0, 0.0), qm_d=(0.0, 0.0))
    miss = bt.miss_distance(x.at[-1].set(short), on_second[None], params)
    np.testing.assert_allclose(miss, [0.02, 0.01], atol=1e-9)
    # A one-phase plan: no pre-transition states.
    single = bt.task_params((0.42,), robots[1])
    np.testing.assert_allclose(bt.miss_distance(x[-1:], jnp.zeros((0, 8)), single), [0.0], atol=1e-12)


def test_swing_tasks_share_one_problem_per_structure():
    from vsa_jax.tasks import Task
    from vsa_jax.tasks import brachiation as bt

    task = bt.swing_task(50, hold_u2=True)
    assert isinstance(task, Task) and task.durations.tolist() == [bt.SWING_T]
    assert task.problem is bt.swing_problem(50, hold_u2=True) is bt.single_swing(50, hold_u2=True)[0]
    assert task.problem is not bt.swing_problem(50)
    multi = bt.multiphase_swing_task([40, 10, 10])
    assert multi.problem is bt.multiphase_task((40, 10, 10))[0]
    assert multi.durations.tolist() == list(bt.MULTI_DURATIONS) and multi.params["w_T"].tolist() == [1.0, 0.0, 0.0]
