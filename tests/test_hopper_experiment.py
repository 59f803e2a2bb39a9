"""Tests for the hopper experiment (R9-R11) and its task (``vsa_jax.tasks.hopper``): the
one-cycle problem and its phase masks, the periodic gains and the phase-indexed feedback
controller on the event-based simulator, R11's recovery criterion, the result files and
their replay. One quick run of the experiment (module fixture) supplies the plans."""

import json
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np
import pytest

from vsa_jax.experiments import framework
from vsa_jax.experiments import hopper as hx
from vsa_jax.ilqr import Status, rollout
from vsa_jax.models import hopper as hp
from vsa_jax.tasks import hopper as ht

QUICK_STEPS = (164, 32)
N1 = QUICK_STEPS[0]
SOLUTION_KEYS = {"joint", "individual", "individual_fixed_T1", "individual_flight", "individual_stance",
                 "individual_fixed_T1_flight", "individual_fixed_T1_stance"}


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """(output directory, JSON data, solutions file contents) of ``vsa-bench hopper --quick``."""
    out = tmp_path_factory.mktemp("hopper")
    data = framework.run(hx.EXPERIMENT, out, quick=True, show_progress=False)
    contents, _ = framework.load_result(out, "hopper")
    return out, data, contents


def _plan(contents, name):
    """A saved plan with what the controllers and the periodic gains read."""
    sol = contents["solutions"][name]
    return SimpleNamespace(u=jnp.asarray(sol["u"]), x=jnp.asarray(sol["x"]), durations=jnp.asarray(sol["durations"]),
                           x_pre=jnp.asarray(contents["arrays"]["x_pre"][name]),
                           gains=jnp.asarray(contents["arrays"]["one_cycle_gains"][name]))


def test_liftoff_state_is_a_stance_consistent_liftoff():
    p = hp.HopperParams()
    x0 = np.asarray(ht.liftoff_state(p))
    np.testing.assert_allclose(x0[[2, 4, 5, 6, 9]], [-np.deg2rad(6.0), p.r0, 2.0, 2.0, 0.0])
    np.testing.assert_allclose(hp.foot_position(x0)[1], 0.0, atol=1e-12)
    # the hip velocity is what a stance leg of length r0 at theta, extending, gives
    s, c = np.sin(x0[2]), np.cos(x0[2])
    rd = x0[6] * c - x0[5] * s
    assert rd > 0
    np.testing.assert_allclose(-rd * s - p.r0 * x0[7] * c, x0[5], atol=1e-12)


def test_a_masked_phase_holds_the_state_and_costs_nothing():
    """Flight alone + stance alone (from the flight's pre-touch-down state) = the cycle."""
    task = ht.cycle(*QUICK_STEPS)
    rng = np.random.default_rng(0)
    u = np.asarray(ht.initial_controls(task.problem)) + rng.normal(0.0, [2.0, 2.0, 1.0, 100.0], (sum(QUICK_STEPS), 4))
    hold = np.asarray(ht.U_GUESS)
    d = jnp.asarray([0.41, 0.09])
    x, x_pre, cost = rollout(task.problem, task.x0, jnp.asarray(u), task.params, d)
    u_f, u_s = u.copy(), u.copy()
    u_f[N1:], u_s[:N1] = hold, hold
    flight_only, stance_only = (ht.with_phases(task.params, m) for m in (ht.FLIGHT_ONLY, ht.STANCE_ONLY))
    x_f, x_pre_f, cost_f = rollout(task.problem, task.x0, jnp.asarray(u_f), flight_only, d)
    x_s, _, cost_s = rollout(task.problem, x_pre[0], jnp.asarray(u_s), stance_only, d)
    np.testing.assert_array_equal(x_pre_f, x_pre)
    # the masked stance holds the touch-down state, the masked flight the start state
    np.testing.assert_array_equal(x_f[N1:], np.broadcast_to(x_f[N1], (QUICK_STEPS[1] + 1, 10)))
    np.testing.assert_allclose(x_f[N1], hp.touchdown(x_pre[0], task.params["robot"]), rtol=1e-13, atol=1e-15)
    np.testing.assert_array_equal(x_s[:N1], np.broadcast_to(x_pre[0], (N1, 10)))
    np.testing.assert_allclose(x_s[N1:], x[N1:], rtol=1e-12, atol=1e-12)
    assert float(cost_s) > 1.0 and float(cost_f) > 0.1  # both parts count
    np.testing.assert_allclose(float(cost_f) + float(cost_s), float(cost), rtol=1e-12)


def test_one_cycle_optimisation_meets_the_touchdown_condition(quick_run):
    _, data, contents = quick_run
    assert data["joint"]["solver_status"] == Status.CONVERGED
    plan, params = _plan(contents, "joint"), ht.cycle(*QUICK_STEPS).params
    assert abs(float(hp.foot_position(plan.x_pre[0])[1])) < 1e-2
    assert abs(float(hp.energy_loss_coefficient(plan.x_pre[0], params["robot"]))) < 0.05
    assert float(ht.periodicity_cost(params["x0"], params)) == 0.0  # zero by construction
    # the cycle closes: periodic except x, ending at lift-off
    assert float(ht.periodicity_cost(plan.x[-1], params)) < 0.5
    assert abs(float(plan.x[-1, 4]) - hp.HopperParams().r0) < 1e-2 and float(plan.x[-1, 9]) > 0
    # the x column of the gains vanishes (translation invariance)
    assert float(jnp.max(jnp.abs(plan.gains[:, :, 0]))) < 1e-6 * float(jnp.max(jnp.abs(plan.gains)))


def test_policy_switches_to_the_stance_gains_after_touchdown():
    n1, n2 = 5, 3
    rng = np.random.default_rng(0)
    u_f, u_s = rng.normal(size=(n1, 4)), rng.normal(size=(n2, 4)) + 10.0
    x_f, x_s = rng.normal(size=(n1, 10)), rng.normal(size=(n2, 10))
    L_f, L_s = rng.normal(size=(n1, 4, 10)), rng.normal(size=(n2, 4, 10))
    ctrl = ht.controller_params(u_f, x_f, L_f, 0.5, u_s, x_s, L_s, 0.06)
    x = jnp.asarray(rng.normal(size=10))
    dx_s = x - x_s[0]
    dx_s = dx_s.at[0].set(0.0)  # the horizontal position is excluded from the feedback
    # right after touch-down (tau = 0 in stance): the stance part's first step
    np.testing.assert_allclose(ht.phase_indexed_policy(x, hp.STANCE, 0.0, ctrl), u_s[0] + L_s[0] @ dx_s)
    # step index floor(tau / dt), clipped to the phase's last step
    k = 2
    dx = (x - x_f[k]).at[0].set(0.0)
    np.testing.assert_allclose(ht.phase_indexed_policy(x, hp.FLIGHT, 0.1 * k + 0.05, ctrl), u_f[k] + L_f[k] @ dx)
    dx = (x - x_s[-1]).at[0].set(0.0)
    np.testing.assert_allclose(ht.phase_indexed_policy(x, hp.STANCE, 1.0, ctrl), u_s[-1] + L_s[-1] @ dx)


def test_periodic_gains_stabilise_the_hopping_cycle(quick_run):
    _, data, contents = quick_run
    task, plan = ht.cycle(*QUICK_STEPS), _plan(contents, "joint")
    gains = ht.cycle_gains(task.problem, plan, task.params)
    assert bool(gains.converged) and int(gains.cycles) < 50
    np.testing.assert_allclose(gains.gains, contents["arrays"]["periodic_gains"]["joint"], rtol=1e-12, atol=1e-9)
    # the saltation matrices kill a shift along the flow (clock reset at the events)
    f_minus = hp.flight_dynamics(plan.x_pre[0], plan.u[N1 - 1], task.params["robot"])
    assert float(jnp.max(jnp.abs(gains.saltations[0] @ f_minus))) < 1e-9 * float(jnp.max(jnp.abs(f_minus)))
    return_map = data["settings"]["return_maps"]["joint"]
    assert return_map["residual"] < 1e-3
    assert return_map["multipliers"][0] == data["joint"]["floquet_max"] < 1.0  # an asymptotically stable orbit


def test_simulator_applies_the_phase_indexed_policy_across_an_event(quick_run):
    _, _, contents = quick_run
    task, plan = ht.cycle(*QUICK_STEPS), _plan(contents, "joint")
    ctrl = ht.controller(task.problem, plan, contents["arrays"]["periodic_gains"]["joint"])
    sim = SimpleNamespace(**contents["arrays"]["simulations"]["joint"])
    td = float(sim.touchdown_times[0])
    assert np.isfinite(td) and abs(td - float(plan.durations[0])) < 0.03
    assert np.sum(np.isfinite(sim.liftoff_times)) >= 2  # several events: the policy switches back and forth
    assert float(sim.liftoff_times[0]) > td  # the stance part runs until the lift-off event
    # the first full step after the touch-down applies the stance part of the plan
    k = int(np.searchsorted(sim.t, td))
    assert int(sim.mode[k]) == hp.STANCE
    tau = sim.t[k] - td
    expected = np.clip(ht.phase_indexed_policy(jnp.asarray(sim.x[k]), hp.STANCE, tau, ctrl), hp.U_MIN, hp.U_MAX)
    np.testing.assert_allclose(sim.u[k], expected, rtol=1e-10, atol=1e-9)
    j = int(np.floor(tau / (float(plan.durations[1]) / QUICK_STEPS[1])))
    # near the plan the applied command is close to the stance feed-forward, not the flight one
    assert np.abs(sim.u[k, 3] - float(plan.u[N1 + j, 3])) < np.abs(sim.u[k, 3] - float(plan.u[N1 - 1, 3])) + 1e-9


def _run(t_liftoff, speed, fallen=False, dt=0.01):
    """A stand-in for a simulation: forward speed ``speed(t)``, lift-offs at ``t_liftoff``."""
    t = np.arange(0.0, 5.0 + dt / 2, dt)
    x = np.zeros((t.size, 10))
    x[1:, 0] = np.cumsum(speed(t[:-1]) * dt)
    return SimpleNamespace(t=t, x=x, liftoff_times=np.concatenate([t_liftoff, [np.nan] * 3]), fallen=fallen)


def test_push_recovery_needs_no_fall_and_the_forward_speed_back():
    lift = np.arange(0.5, 5.0, 0.5)
    base = _run(lift, lambda t: np.full_like(t, 2.0))
    assert ht.push_recovery(base, _run(lift, lambda t: np.where(t > 3.0, 1.9, 2.5)))["recovered"]
    slow = ht.push_recovery(base, _run(lift, lambda t: np.where(t > 3.0, 1.7, 2.5)))
    assert not slow["recovered"] and slow["speed_end"] == pytest.approx(1.7, rel=0.02)
    assert slow["speed_unpushed"] == pytest.approx(2.0, rel=0.02)
    assert not ht.push_recovery(base, _run(lift, lambda t: np.full_like(t, 2.0), fallen=True))["recovered"]
    assert not ht.push_recovery(base, _run(lift[:2], lambda t: np.full_like(t, 2.0)))["recovered"]  # < 3 cycles


def test_run_writes_the_result_keys(quick_run):
    out, data, _ = quick_run
    on_disk = json.loads((out / "hopper.json").read_text())
    for key in ("joint", "individual", "individual_fixed_T1", "push", "max_hops", "settings", "thesis", "comparison"):
        assert key in on_disk
    for part in ("joint", "individual", "individual_fixed_T1"):
        assert {"T1", "Tf", "cost", "hops_survived", "floquet_max", "solver_status"} <= set(on_disk[part])
    assert {"recovered", "hops_survived", "speed_unpushed", "speed_end", "pushes"} <= set(on_disk["push"])
    assert on_disk["push"]["pushes"] == [list(p) for p in ht.R11_PUSHES]
    assert on_disk["settings"]["weights"]["R"] == list(ht.R_DIAG)
    assert on_disk["settings"]["execution_rule"] == ht.EXECUTION_RULE
    assert {"timing_outer_iterations", "return_maps", "seconds", "steps"} <= set(on_disk["settings"])
    assert on_disk["push"]["one_cycle_gains"] is None  # the full run's diagnostic
    assert on_disk["thesis"] == hx.THESIS
    assert all(row["unit"] in ("s", "") for row in on_disk["comparison"])
    assert all((out / name).stat().st_size > 0 for name in on_disk["figures"]) and len(on_disk["figures"]) == 5
    # the quick plan hops on, also through the pushes; the free-flight-time sequence falls
    assert on_disk["joint"]["hops_survived"] == on_disk["max_hops"] == hx.QUICK_MAX_HOPS
    assert on_disk["push"]["recovered"] is True
    assert on_disk["individual"]["fallen"] is True and on_disk["individual"]["T1"] > on_disk["joint"]["T1"]
    assert on_disk["joint"]["cost"] < on_disk["individual_fixed_T1"]["cost"] < on_disk["individual"]["cost"]
    assert data["joint"]["cost"] == pytest.approx(on_disk["joint"]["cost"])


def test_the_sequence_joins_the_phase_solves(quick_run):
    """R10's plan is the flight solve's flight then the stance solve's stance, the stance
    started from the flight plan's touch-down; held T1 = the joint plan's, not re-optimised."""
    _, data, contents = quick_run
    sols, robot = contents["solutions"], hp.HopperParams()
    for name in ("individual", "individual_fixed_T1"):
        plan, flight, stance = sols[name], sols[f"{name}_flight"], sols[f"{name}_stance"]
        np.testing.assert_array_equal(plan["u"][:N1], flight["u"][:N1])
        np.testing.assert_array_equal(plan["u"][N1:], stance["u"][N1:])
        np.testing.assert_array_equal(stance["x0"], contents["arrays"]["x_pre"][name][0])
        np.testing.assert_allclose(plan["x"][N1], hp.touchdown(jnp.asarray(stance["x0"]), robot), rtol=1e-13)
        np.testing.assert_array_equal(plan["durations"], [flight["durations"][0], stance["durations"][1]])
        assert data[name]["cost"] == pytest.approx(data[name]["cost_flight"] + data[name]["cost_stance"], rel=1e-12)
    assert data["individual_fixed_T1"]["T1"] == data["joint"]["T1"]
    assert data["settings"]["timing_outer_iterations"]["flight"] > 1


def test_every_saved_solution_replays_to_its_reported_cost(quick_run):
    out, _, _ = quick_run
    costs = framework.replay(out, "hopper")
    assert set(costs) == SOLUTION_KEYS
    for key, (replayed, reported) in costs.items():
        assert replayed == pytest.approx(reported, rel=1e-9), key
