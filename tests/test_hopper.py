"""Tests for vsa_jax.models.hopper (thesis ch. 5), and for what vsa_jax.tasks.hopper builds on
its simulator: the closed-loop return map and the event-based plant of receding-horizon control."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from finite_differences import central_jacobian

from vsa_jax import mpc
from vsa_jax.integrators import rk4
from vsa_jax.models import hopper as hp
from vsa_jax.tasks import hopper as ht
from vsa_jax.tasks.hopper import R11_PUSHES

P = hp.HopperParams()
PASSIVE_U = jnp.array([0.0, 0.0, 10.0, 17000.0])


def _stance_state(theta, r, theta_d, r_d, phi=0.05, phi_d=-0.3, x_f=0.2):
    """A state consistent with the stance constraint, foot at (x_f, 0)."""
    s, c = np.sin(theta), np.cos(theta)
    return jnp.array(
        [x_f - r * s, r * c, theta, phi, r, -r_d * s - r * theta_d * c, r_d * c - r * theta_d * s, theta_d, phi_d, r_d]
    )


def _liftoff_state(x_d=2.0, y_d=2.0, theta=-np.deg2rad(6.0)):
    """Lift-off state of the passive-hopping test: x' = 2.0 m/s, theta = -6 deg (thesis ch. 5);
    y' = 2.0 m/s gives a flight of about 0.41 s, the thesis' T1; leg and body at rest
    in rotation, foot on the ground."""
    return jnp.array([0.0, P.r0 * np.cos(theta), theta, 0.0, P.r0, x_d, y_d, 0.0, 0.0, 0.0])


def _rollout(f, x0, u, dt, n, f_ext=0.0):
    def step(x, _):
        x = rk4(lambda xx, uu, pp: f(xx, uu, pp, f_ext), x, u, dt, P)
        return x, x

    return jax.lax.scan(step, x0, None, length=n)[1]


_rollout_jit = jax.jit(_rollout, static_argnums=(0, 3, 4))


def test_flight_is_ballistic():
    x0 = jnp.array([0.1, 1.0, 0.2, -0.1, P.r0, 1.5, 2.0, 0.7, -0.4, 0.0])
    u = jnp.array([3.0, 50.0, 0.0, 5000.0])  # constant hip torque, no hip spring
    dt, n, f_ext = 1e-3, 300, 20.0
    xs = _rollout_jit(hp.flight_dynamics, x0, u, dt, n, f_ext)
    t = dt * np.arange(1, n + 1)
    expected = np.stack(
        [
            0.1 + 1.5 * t + 0.5 * f_ext / P.M * t**2,
            1.0 + 2.0 * t - 0.5 * P.g * t**2,
            0.2 + 0.7 * t - 0.5 * 3.0 / P.J_l * t**2,
            -0.1 - 0.4 * t + 0.5 * 3.0 / P.J_b * t**2,
            np.full(n, P.r0),
        ],
        axis=1,
    )
    np.testing.assert_allclose(xs[:, :5], expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(xs[:, 9], 0.0)


def test_stance_keeps_foot_fixed_and_conserves_energy():
    x0 = _stance_state(theta=0.12, r=P.r0, theta_d=-2.8, r_d=-1.2)
    np.testing.assert_allclose(hp.foot_velocity(x0), 0.0, atol=1e-14)
    # the constraint accelerations: d/dt (foot velocity) = 0 along the stance dynamics
    _, foot_acc = jax.jvp(hp.foot_velocity, (x0,), (hp.stance_dynamics(x0, PASSIVE_U, P),))
    np.testing.assert_allclose(foot_acc, 0.0, atol=1e-12)
    xs = _rollout_jit(hp.stance_dynamics, x0, PASSIVE_U, 1e-4, 1000)
    e = jax.jit(jax.vmap(hp.total_energy, in_axes=(0, None, None)))(xs, PASSIVE_U, P)
    e0 = hp.total_energy(x0, PASSIVE_U, P)
    assert np.max(np.abs(e - e0)) < 1e-9 * e0
    assert float(jnp.min(xs[:, 4])) < P.r0 - 0.02  # the leg spring really works
    feet = jax.jit(jax.vmap(hp.foot_position))(xs)
    np.testing.assert_allclose(feet, np.broadcast_to([0.2, 0.0], feet.shape), atol=1e-9)


def test_stance_matches_flight_when_leg_is_unloaded():
    """Sanity of the stance equations: with gravity off, no springs and no leg force the
    hip moves on a straight line (Newton for the point mass at the hip)."""
    p0 = P._replace(g=0.0, J_l=1e-12)
    x0 = _stance_state(theta=0.1, r=0.6, theta_d=-1.0, r_d=0.5)
    u = jnp.zeros(4)
    a = hp.stance_dynamics(x0, u, p0)
    np.testing.assert_allclose(a[5:7], 0.0, atol=1e-9)


def test_touchdown_map():
    rng = np.random.default_rng(0)
    for _ in range(5):
        theta = rng.uniform(-0.3, 0.3)
        x = jnp.array([0.3, P.r0 * np.cos(theta), theta, 0.1, P.r0, *rng.uniform(-2, 2, 4), 0.0])
        mu_minus = hp.energy_loss_coefficient(x, P)
        x_plus = hp.touchdown(x, P)
        np.testing.assert_array_equal(x_plus[:5], x[:5])
        np.testing.assert_allclose(hp.energy_loss_coefficient(x_plus, P), 0.0, atol=1e-13)
        np.testing.assert_allclose(hp.foot_velocity(x_plus), 0.0, atol=1e-13)
        # kinetic energy lost = 1/2 mu^2 / (J M_f^-1 J') (Carnot): mu = 0 means no loss
        j = np.array([np.cos(theta), np.sin(theta), P.r0, 0.0])
        m_eff = 1.0 / np.sum(j**2 / np.array([P.M, P.M, P.J_l, P.J_b]))
        loss = hp.mechanical_energy(x, P) - hp.mechanical_energy(x_plus, P)
        np.testing.assert_allclose(loss, 0.5 * m_eff * mu_minus**2, rtol=1e-10, atol=1e-12)
        # already consistent with the constraint: nothing changes
        np.testing.assert_allclose(hp.touchdown(x_plus, P), x_plus, atol=1e-13)


def test_liftoff_map():
    x = _stance_state(theta=-0.1, r=P.r0 - 1e-9, theta_d=-2.5, r_d=0.8)
    x_plus = hp.liftoff(x, P)
    np.testing.assert_allclose(x_plus[4], P.r0)
    np.testing.assert_allclose(x_plus[9], 0.0)
    np.testing.assert_array_equal(x_plus[jnp.array([0, 1, 2, 3, 5, 6, 7, 8])], x[jnp.array([0, 1, 2, 3, 5, 6, 7, 8])])


def test_jacobians_match_finite_differences():
    rng = np.random.default_rng(1)
    u = jnp.asarray(rng.uniform(hp.U_MIN, hp.U_MAX))
    x = _stance_state(theta=0.15, r=0.62, theta_d=-2.0, r_d=0.4) + jnp.asarray(rng.normal(0, 0.01, 10))
    for f in (hp.flight_dynamics, hp.stance_dynamics):
        jx, ju = jax.jit(jax.jacfwd(f, argnums=(0, 1)))(x, u, P)
        np.testing.assert_allclose(jx, central_jacobian(f, 0, x, u, P), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(ju, central_jacobian(f, 1, x, u, P), rtol=1e-6, atol=1e-6)
    for transition in (hp.touchdown, hp.liftoff):
        np.testing.assert_allclose(
            jax.jit(jax.jacfwd(transition))(x, P), central_jacobian(transition, 0, x, P), rtol=1e-6, atol=1e-8
        )
    jmu = jax.grad(hp.energy_loss_coefficient)(x, P)
    np.testing.assert_allclose(jmu, central_jacobian(hp.energy_loss_coefficient, 0, x, P), rtol=1e-6)


def passive_policy(x, mode, tau, policy_params):
    return policy_params


# one compiled simulator (2 s, dt = 1e-3, no push) shared by most tests below
T_RUN = 2.0
NO_PUSH = ((1.0, 0.05, 0.0), (2.0, 0.05, 0.0))  # same shape as R11_PUSHES, zero force


def _run(push=NO_PUSH, **kwargs):
    return hp.simulate(passive_policy, _liftoff_state(), P, T_RUN, push=push, policy_params=PASSIVE_U, **kwargs)


def test_passive_hopping_completes_a_cycle_then_falls():
    res = _run()
    assert res.x.shape == (2001, 10) and res.u.shape == (2000, 4) and res.mode.shape == (2001,)
    assert int(res.n_hops) >= 1
    td, lo = np.asarray(res.touchdown_times), np.asarray(res.liftoff_times)
    # alternating events: touch-down, lift-off, touch-down, ...; flight ~0.41 s, stance ~0.08 s
    assert 0.3 < td[0] < lo[0] < td[1] < lo[1]
    # the third touch-down strikes with the foot far behind the hip: a bounce
    assert int(res.n_touchdowns) == 3 and int(res.n_hops) == 3 and td[2] == lo[2]
    assert bool(res.fallen)
    assert float(res.fall_time) > lo[0]
    k_fall = int(round(float(res.fall_time) / 1e-3))
    assert abs(float(res.x[k_fall, 2])) > hp.FallLimits().max_leg_angle  # the leg swung too far
    np.testing.assert_array_equal(res.x[k_fall:], np.broadcast_to(res.x[k_fall], res.x[k_fall:].shape))
    # the foot never sinks into the ground in flight, and in stance it stays where it
    # touched down
    flight = np.asarray(res.mode[:k_fall]) == hp.FLIGHT
    feet = np.asarray(jax.jit(jax.vmap(hp.foot_position))(res.x[:k_fall]))
    assert np.all(feet[flight, 1] > -1e-6)
    stance1 = (res.t[:k_fall] > td[0] + 2e-3) & (res.t[:k_fall] < lo[0] - 2e-3)
    assert np.all(np.asarray(res.mode[:k_fall])[stance1] == hp.STANCE)
    np.testing.assert_allclose(feet[stance1, 0], res.foot_x[0], atol=1e-9)
    np.testing.assert_allclose(feet[stance1, 1], 0.0, atol=1e-9)


def test_slipping_counts_as_a_fall():
    # the passive leg strikes behind the hip: the required friction ratio is large at once
    res = _run(limits=hp.FallLimits(friction_coefficient=0.05))
    td0 = float(res.touchdown_times[0])
    assert bool(res.fallen) and td0 < float(res.fall_time) < td0 + 2e-3
    assert int(res.n_hops) == 0


def test_events_are_located_inside_the_step():
    coarse = _run()
    # a quarter of the step over a quarter of the time: the same 2000-step compiled program
    fine = hp.simulate(
        passive_policy, _liftoff_state(), P, T_RUN / 4, dt=2.5e-4, push=NO_PUSH, policy_params=PASSIVE_U
    )
    np.testing.assert_allclose(coarse.touchdown_times[0], fine.touchdown_times[0], atol=1e-8)
    np.testing.assert_allclose(coarse.liftoff_times[0], fine.liftoff_times[0], atol=1e-7)
    # off the grid by a fraction of a step: not rounded to grid points
    frac = float(coarse.touchdown_times[0]) / 1e-3
    assert abs(frac - round(frac)) > 1e-3


def test_push_changes_velocity_by_its_impulse():
    base, pushed = _run(), _run(push=R11_PUSHES)
    before = base.t < 1.0
    np.testing.assert_array_equal(base.x[before], pushed.x[before])
    window = (base.t >= 0.99) & (base.t <= 1.06)
    assert np.all(np.asarray(base.mode)[window] == hp.FLIGHT)
    assert np.all(np.asarray(pushed.mode)[window] == hp.FLIGHT)
    k = int(round(1.06 / 1e-3))
    np.testing.assert_allclose(pushed.x[k, 5] - base.x[k, 5], 150.0 * 0.05 / P.M, rtol=1e-9)
    np.testing.assert_allclose(hp.push_force(2.01, jnp.asarray(R11_PUSHES)), -250.0)
    np.testing.assert_allclose(hp.push_force(2.05, jnp.asarray(R11_PUSHES)), 0.0)


def test_simulate_rejects_bad_input():
    with pytest.raises(ValueError, match="dt"):
        hp.simulate(passive_policy, _liftoff_state(), P, 1.0, dt=0.0, policy_params=PASSIVE_U)
    with pytest.raises(ValueError, match="x0"):
        hp.simulate(passive_policy, jnp.zeros(9), P, 1.0, policy_params=PASSIVE_U)


# --------------------------------------------------------------------------------------
# vsa_jax.tasks.hopper on the simulator: return map, receding-horizon plant
# --------------------------------------------------------------------------------------


def _zero_plan(problem, durations=(0.409, 0.090)):
    """A plan of zeros (the commands sit on their lower bounds) in ``problem``'s layout."""
    n, m, N, K1 = problem.state_dim, problem.control_dim, problem.num_steps, problem.num_phases
    return mpc.Plan(u=np.zeros((N, m)), x=np.zeros((N + 1, n)), x_pre=np.zeros((K1 - 1, n)),
                    gains=np.zeros((N, m, n)), durations=np.asarray(durations), active=np.ones(K1),
                    current=np.int32(0), elapsed=0.0, origin=np.int32(0), cost=0.0, status=np.int32(0),
                    iterations=np.int32(0))


def test_event_plant_counts_events_and_restarts_the_phase_clock():
    # Zero plan: the first flight lands at ~0.4 s.
    problem = ht.cost_to_go_problem((41, 18))
    plan = _zero_plan(problem)
    x0 = ht.cost_to_go_params()["x0"]
    plant = ht.event_plant(problem, 100, 1e-3)
    assert ht.event_plant(problem, 100, 1e-3) is plant  # one plant, one compiled segment
    state = ht.plant_state(x0)
    pp = {"robot": hp.HopperParams(), "push": ht.padded_pushes([])}
    for _ in range(5):
        state, meas, log = mpc.segment(plant, state, plan, pp)
        if int(meas.phase) > 0:
            break
    assert int(meas.phase) == 1 and int(state.mode) == hp.STANCE  # touched down: absolute phase 1
    assert 0.0 < float(meas.elapsed) < 0.1 and float(state.t) == pytest.approx(0.5)
    touchdown = float(state.t) - float(meas.elapsed)
    assert 0.35 < touchdown < 0.45
    assert log["x"].shape == (100, 10) and log["mode"].shape == (100,)


def test_cost_to_go_is_zero_without_P_and_quadratic_with_it():
    params = ht.cost_to_go_params()
    x = params["x0"] + 0.01
    periodicity = float(ht.periodicity_cost(x, params))
    assert float(ht.cost_to_go_terminal_cost(x, params)) == periodicity
    with_P = ht.cost_to_go_params(2.0 * np.eye(10), params["x0"])
    assert float(ht.cost_to_go_terminal_cost(x, with_P)) == pytest.approx(periodicity + 10 * 0.01**2, rel=1e-12)
    assert ht.cost_to_go_problem((41, 18)) is ht.cost_to_go_problem((41, 18))


def test_pushes_are_padded_to_one_shape():
    rows = np.asarray(ht.padded_pushes(R11_PUSHES))
    assert rows.shape == (ht.MAX_PUSHES, 3)
    np.testing.assert_array_equal(rows[:2], np.asarray(R11_PUSHES))
    np.testing.assert_array_equal(rows[2:], 0.0)
    np.testing.assert_array_equal(ht.padded_pushes([]), np.zeros((ht.MAX_PUSHES, 3)))


def test_cycle_speeds_from_sampled_modes():
    t = np.arange(0.0, 1.6, 0.1)
    x = np.zeros((t.size, 10))
    x[:, 0] = 2.0 * t**2
    mode = np.array([hp.FLIGHT] * 3 + [hp.STANCE] * 2 + [hp.FLIGHT] * 5 + [hp.STANCE] + [hp.FLIGHT] * 5)
    # lift-offs at samples 5 and 11 (the run starts at one): two complete cycles
    np.testing.assert_allclose(ht.mode_cycle_speeds(t, x, mode), [2.0 * 0.5, 2.0 * (1.1 + 0.5)], rtol=1e-12)


def test_return_map_of_a_controller_without_feedback():
    # The lift-off state with the guessed commands and no feedback: one return map step
    # is defined, the Jacobian on the section is finite; iterated, the robot falls.
    n1, n2 = 41, 18
    u = np.broadcast_to(np.asarray(ht.U_GUESS), (n1 + n2, 4))
    ctrl = ht.controller_params(u[:n1], np.zeros((n1, 10)), np.zeros((n1, 4, 10)), ht.DURATIONS_GUESS[0],
                                u[n1:], np.zeros((n2, 10)), np.zeros((n2, 4, 10)), ht.DURATIONS_GUESS[1])
    x0, cycle_time = ht.liftoff_state(), sum(ht.DURATIONS_GUESS)
    one = ht.return_map_multipliers(ctrl, x0, P, cycle_time, iterations=1)
    assert len(one["multipliers"]) == len(ht.SECTION_INDEX) and len(one["fixed_point"]) == 10
    assert np.all(np.isfinite(one["multipliers"])) and one["multipliers"] == sorted(one["multipliers"])[::-1]
    assert one["fixed_point"][0] == 0.0 and np.isfinite(one["residual"])
    fell = ht.return_map_multipliers(ctrl, x0, P, cycle_time, iterations=10)
    assert np.isnan(fell["residual"]) and np.all(np.isnan(fell["fixed_point"]))
