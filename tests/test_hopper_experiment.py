"""Tests for the hopper experiment (R9-R11): the one-cycle problem, the periodic gains
and the phase-indexed feedback controller on the event-based simulator, the result file."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from vsa_jax.experiments import hopper as hx
from vsa_jax.ilqr import ILQROptions, Status, solve
from vsa_jax.models import hopper as hp
from vsa_jax.timing import TimingResult

QUICK_STEPS = (164, 32)


@pytest.fixture(scope="module")
def quick_cycle():
    problems = hx.CycleProblems(QUICK_STEPS)
    params = hx.default_params()
    u0 = jnp.broadcast_to(jnp.asarray(hx.U_GUESS), (sum(QUICK_STEPS), 4))
    # durations near the optimum of the full experiment (T1 = 0.409 s, T_f - T1 = 0.090 s)
    sol = solve(problems.joint, params["x0"], u0, params, jnp.asarray([0.409, 0.090]),
                options=ILQROptions(max_iter=100, tol=1e-7))
    return problems, params, sol


def test_liftoff_state_is_a_stance_consistent_liftoff():
    p = hp.HopperParams()
    x0 = np.asarray(hx.liftoff_state(p))
    np.testing.assert_allclose(x0[[2, 4, 5, 6, 9]], [-np.deg2rad(6.0), p.r0, 2.0, 2.0, 0.0])
    np.testing.assert_allclose(hp.foot_position(x0)[1], 0.0, atol=1e-12)
    # the hip velocity is what a stance leg of length r0 at theta, extending, gives
    s, c = np.sin(x0[2]), np.cos(x0[2])
    rd = x0[6] * c - x0[5] * s
    assert rd > 0
    np.testing.assert_allclose(-rd * s - p.r0 * x0[7] * c, x0[5], atol=1e-12)


def test_one_cycle_optimisation_meets_the_touchdown_condition(quick_cycle):
    problems, params, sol = quick_cycle
    assert int(sol.status) == Status.CONVERGED
    passive = float(hx.periodicity_cost(params["x0"], params))  # zero by construction
    assert passive == 0.0
    x_pre = sol.x_pre[0]
    assert abs(float(hp.foot_position(x_pre)[1])) < 1e-2
    assert abs(float(hp.energy_loss_coefficient(x_pre, params["robot"]))) < 0.05
    # the cycle closes: periodic except x, ending at lift-off
    assert float(hx.periodicity_cost(sol.x[-1], params)) < 0.5
    # (soft: the optimum ends ~6 mm short of r0, costing 0.04 of J ~ 1.7; mid-stance r ~ 0.63 m)
    assert abs(float(sol.x[-1, 4]) - hp.HopperParams().r0) < 1e-2 and float(sol.x[-1, 9]) > 0
    # the x column of the gains vanishes (translation invariance)
    assert float(jnp.max(jnp.abs(sol.gains[:, :, 0]))) < 1e-6 * float(jnp.max(jnp.abs(sol.gains)))


def test_policy_switches_to_the_stance_gains_after_touchdown():
    n1, n2 = 5, 3
    rng = np.random.default_rng(0)
    u_f, u_s = rng.normal(size=(n1, 4)), rng.normal(size=(n2, 4)) + 10.0
    x_f, x_s = rng.normal(size=(n1, 10)), rng.normal(size=(n2, 10))
    L_f, L_s = rng.normal(size=(n1, 4, 10)), rng.normal(size=(n2, 4, 10))
    ctrl = hx.controller_params(u_f, x_f, L_f, 0.5, u_s, x_s, L_s, 0.06)
    x = jnp.asarray(rng.normal(size=10))
    dx_s = x - x_s[0]
    dx_s = dx_s.at[0].set(0.0)  # the horizontal position is excluded from the feedback
    # right after touch-down (tau = 0 in stance): the stance part's first step
    np.testing.assert_allclose(hx.phase_indexed_policy(x, hp.STANCE, 0.0, ctrl), u_s[0] + L_s[0] @ dx_s)
    # step index floor(tau / dt), clipped to the phase's last step
    k = 2
    dx = (x - x_f[k]).at[0].set(0.0)
    np.testing.assert_allclose(hx.phase_indexed_policy(x, hp.FLIGHT, 0.1 * k + 0.05, ctrl),
                               u_f[k] + L_f[k] @ dx)
    dx = (x - x_s[-1]).at[0].set(0.0)
    np.testing.assert_allclose(hx.phase_indexed_policy(x, hp.STANCE, 1.0, ctrl), u_s[-1] + L_s[-1] @ dx)


def test_periodic_gains_stabilise_the_hopping_cycle(quick_cycle):
    problems, params, sol = quick_cycle
    gains = hx.cycle_gains(problems, sol, params)
    assert bool(gains.converged) and int(gains.cycles) < 50
    # the saltation matrices kill a shift along the flow (clock reset at the events)
    f_minus = hp.flight_dynamics(sol.x_pre[0], sol.u[QUICK_STEPS[0] - 1], params["robot"])
    assert float(jnp.max(jnp.abs(gains.saltations[0] @ f_minus))) < 1e-9 * float(jnp.max(jnp.abs(f_minus)))
    ctrl = hx.controller(problems.joint, sol, gains.gains)
    cycle = float(jnp.sum(sol.durations))
    floq = hx.return_map_multipliers(ctrl, params["x0"], params["robot"], cycle, iterations=15)
    assert np.isfinite(floq["residual"]) and floq["residual"] < 1e-3
    assert floq["multipliers"][0] < 1.0  # an asymptotically stable closed-loop orbit


def test_simulator_applies_the_phase_indexed_policy_across_an_event(quick_cycle):
    problems, params, sol = quick_cycle
    ctrl = hx.controller(problems.joint, sol, hx.cycle_gains(problems, sol, params).gains)
    # the run length of the quick experiment: one compiled simulator for both tests
    t_final = hx.simulation_time(hx.QUICK_MAX_HOPS, float(jnp.sum(sol.durations)))
    sim = hx.run_controller(ctrl, params["x0"], params["robot"], t_final, dt=1e-3)
    td = float(sim.touchdown_times[0])
    assert np.isfinite(td) and abs(td - float(sol.durations[0])) < 0.03
    assert int(sim.n_hops) >= 2  # several events: the policy switches back and forth
    assert float(sim.liftoff_times[0]) > td  # the stance part runs until the lift-off event
    # the first full step after the touch-down applies the stance part of the plan
    t = np.asarray(sim.t)
    k = int(np.searchsorted(t, td))
    assert int(sim.mode[k]) == hp.STANCE
    tau = t[k] - td
    expected = np.clip(hx.phase_indexed_policy(sim.x[k], hp.STANCE, tau, ctrl), hp.U_MIN, hp.U_MAX)
    np.testing.assert_allclose(sim.u[k], expected, rtol=1e-10, atol=1e-9)
    n1 = QUICK_STEPS[0]
    j = int(np.floor(tau / (float(sol.durations[1]) / QUICK_STEPS[1])))
    stance_ff = np.asarray(sol.u[n1 + j])
    # near the plan the applied command is close to the stance feed-forward, not the flight one
    assert np.abs(sim.u[k, 3] - stance_ff[3]) < np.abs(sim.u[k, 3] - float(sol.u[n1 - 1, 3])) + 1e-9


def _fake_optimise_durations(sol):
    """Stands in for Algorithm 2 in the result-file test: returns the parts of the quick
    fixture's plan (flight, stance or both) without compiling more solver programs."""
    n1 = QUICK_STEPS[0]

    def fake(problem, x0, u_init, params, durations, *args, **kwargs):
        if problem.num_phases == 2:
            s = sol
        elif problem.phases[0].name == "flight":
            s = sol._replace(u=sol.u[:n1], x=sol.x[: n1 + 1], gains=sol.gains[:n1],
                             x_pre=sol.x_pre[:0], durations=sol.durations[:1])
        else:
            s = sol._replace(u=sol.u[n1:], x=sol.x[n1:], gains=sol.gains[n1:],
                             x_pre=sol.x_pre[:0], durations=sol.durations[1:])
        d = np.asarray(s.durations)
        return TimingResult(s, d, np.cumsum(d), float(s.cost), 1, True, {})

    return fake


def test_run_writes_the_result_keys(tmp_path, monkeypatch, quick_cycle):
    _, _, sol = quick_cycle
    monkeypatch.setattr(hx, "optimise_durations", _fake_optimise_durations(sol))
    res = hx.run(tmp_path, quick=True)
    data = json.loads((tmp_path / "hopper.json").read_text())
    for key in ("joint", "individual", "push", "max_hops", "settings", "thesis"):
        assert key in data
    for part in ("joint", "individual"):
        assert set(("T1", "Tf", "cost", "hops_survived")) <= set(data[part])
    assert set(("recovered", "hops_survived")) <= set(data["push"])
    assert isinstance(data["push"]["recovered"], bool)
    assert data["settings"]["weights"]["R"] == list(hx.R_DIAG)
    assert (tmp_path / "hopper_solutions.npz").exists()
    assert len(list(tmp_path.glob("*.png"))) >= 3
    assert res["joint"]["cost"] == pytest.approx(data["joint"]["cost"])
    assert res["joint"]["hops_survived"] <= data["max_hops"]
    assert data["settings"]["execution_rule"] == hx.EXECUTION_RULE
    assert "one_cycle_gains" in data["push"]  # the full run's diagnostic (None in quick runs)
    assert data["joint"]["hops_survived"] == data["max_hops"]  # the quick plan hops on
    assert data["joint"]["floquet_max"] < 1.0
