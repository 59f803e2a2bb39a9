"""Tests for receding-horizon control (``vsa_jax.mpc``) and the ``vsa-bench mpc`` experiment:
the phase schedule and the window mask, the warm start and the re-indexing of the
feedback law, the closed loop on a disturbed double integrator (better than open loop,
no recompiles), a small swing run and the result file."""

import json
import os
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsa_jax import HybridProblem, ILQROptions, Phase, Status, compile_count, mpc, rollout
from vsa_jax.experiments import mpc as mx

N = 40
T = 2.0
OPTIONS = mpc.MPCOptions(ilqr=ILQROptions(max_iter=10, tol=1e-9, mu_init=1e-2))


def _double_integrator(x, u, p):
    return jnp.array([x[1], u[0] / p["mass"] + p["force"]])


def _effort(x, u, p):
    return 1e-2 * u @ u


def _reach(x, p):
    return 100.0 * jnp.sum((x - p["target"]) ** 2)


PROBLEM = HybridProblem((Phase(_double_integrator, N, _effort, -2.0, 2.0),), _reach, 2, 1)
MODEL = {"mass": jnp.asarray(1.0), "force": jnp.asarray(0.0), "target": jnp.array([1.0, 0.0])}


# Two phases with a via cost and a jump, for the window and the re-indexing.
def _drift(x, u, p):
    return jnp.array([x[1], u[0]])


def _via(x, p):
    return 10.0 * x[0] ** 2


def _jump(x, p):
    return x + jnp.array([5.0, 0.0])


def _settle(x, p):
    return 10.0 * x @ x


TWO_PHASES = HybridProblem((Phase(_drift, 4, _effort, -1.0, 1.0, _via, _jump), Phase(_drift, 3, _effort, -1.0, 1.0)),
                           _settle, 2, 1)


@pytest.fixture(scope="module")
def nominal():
    """The converged plan of the double integrator (the MPC's solve repeated at t = 0)."""
    ref = mpc.Reference(jnp.zeros((N, 1)), jnp.array([T]))
    meas = mpc.Measurement(jnp.zeros(2), 0, 0.0)
    plan = mpc.start_plan(PROBLEM, ref, options=OPTIONS)
    for _ in range(20):
        plan = mpc.replan(PROBLEM, plan, ref, meas, MODEL, options=OPTIONS)
        if int(plan.status) == 1:
            break
    assert int(plan.status) == 1
    return plan


def test_phase_schedule_shrinks_the_current_phase_and_drops_done_ones():
    nominal = jnp.array([0.5, 0.3, 0.4])
    d, a = mpc.phase_schedule(nominal, 1, 0.1, min_remaining=0.01)
    np.testing.assert_allclose(d, [mpc.DONE_DURATION, 0.2, 0.4])
    np.testing.assert_array_equal(a, [0.0, 1.0, 1.0])
    # a phase that runs longer than planned keeps the floor, not a negative time
    d, _ = mpc.phase_schedule(nominal, 1, 0.5, min_remaining=0.01)
    np.testing.assert_allclose(d[1], 0.01)
    # the last phase: the horizon shrinks to the task's end
    d, a = mpc.phase_schedule(nominal, 2, 0.25, min_remaining=0.01)
    np.testing.assert_allclose(d, [mpc.DONE_DURATION, mpc.DONE_DURATION, 0.15])
    np.testing.assert_array_equal(a, [0.0, 0.0, 1.0])


def test_window_position_of_a_task_run_once_and_of_a_periodic_one():
    once = mpc.MPCOptions()
    assert [tuple(int(v) for v in mpc.window_position(p, 3, once)) for p in (0, 2, 5)] == [(0, 0), (2, 0), (2, 0)]
    gait = mpc.MPCOptions(period=2, phase_offset=0)  # window (flight, stance), phase 0 the first flight
    got = [tuple(int(v) for v in mpc.window_position(p, 2, gait)) for p in range(5)]
    assert got == [(0, 0), (1, 0), (0, 2), (1, 2), (0, 4)]  # (position, absolute phase of position 0)
    with pytest.raises(ValueError, match="period"):
        mpc.window_position(0, 2, mpc.MPCOptions(period=3))


def test_the_window_freezes_done_phases_and_is_the_problem_when_all_are_active():
    win = mpc.windowed(TWO_PHASES)
    assert mpc.windowed(TWO_PHASES) is win  # built once per problem
    x0, u = jnp.array([0.3, -0.2]), jnp.linspace(-0.5, 0.5, 7)[:, None]
    d = jnp.array([0.4, 0.3])
    x, x_pre, cost = rollout(TWO_PHASES, x0, u, {}, d)
    xw, x_pre_w, cost_w = rollout(win, x0, u, mpc.window_params({}, [1.0, 1.0]), d)
    np.testing.assert_allclose(xw, x, rtol=1e-12)
    np.testing.assert_allclose(cost_w, cost, rtol=1e-12)
    # phase 0 done: the state passes it unchanged, no via cost and no jump
    d, a = mpc.phase_schedule(d, 1, 0.1, min_remaining=0.01)
    xw, x_pre_w, _ = rollout(win, x0, u, mpc.window_params({}, a), d)
    np.testing.assert_array_equal(xw[:5], np.tile(x0, (5, 1)))
    np.testing.assert_array_equal(x_pre_w[0], x0)


def _two_phase_plan(current=0, elapsed=0.0):
    """A hand-made plan of TWO_PHASES with recognisable entries (u[k] = k)."""
    ref = mpc.Reference(jnp.arange(7.0)[:, None], jnp.array([0.4, 0.3]))
    plan = mpc.start_plan(TWO_PHASES, ref, current, elapsed)
    x = jnp.stack([jnp.arange(8.0), jnp.zeros(8)], axis=1)
    return plan._replace(x=x, x_pre=jnp.array([[3.5, 0.0]]), gains=jnp.ones((7, 1, 2)))


def test_feedback_follows_the_plants_phase_and_interpolates_the_reference():
    plan = _two_phase_plan()  # phase 0: 4 steps of 0.1 s, phase 1: 3 steps of 0.1 s
    # mid-step: u_bar of the step, x_ref halfway between its start and end
    k, frac = mpc.plan_step(TWO_PHASES, plan, 0, 0.15)
    assert (int(k), float(frac)) == (1, pytest.approx(0.5))
    u = mpc.feedback(TWO_PHASES, plan, jnp.array([1.5, 0.0]), 0, 0.15)
    np.testing.assert_allclose(u, [1.0])  # x = x_ref: no feedback correction
    # an early switch: the plant is in phase 1 at 0.02 s -> the first stance step, not step 3 of phase 0
    assert int(mpc.plan_step(TWO_PHASES, plan, 1, 0.02)[0]) == 4
    # a late switch: the phase ran out, the controller holds its last step, x_ref = x_pre
    k, frac = mpc.plan_step(TWO_PHASES, plan, 0, 0.55)
    assert (int(k), float(frac)) == (3, 1.0)
    u = mpc.feedback(TWO_PHASES, plan, jnp.array([3.5, 0.0]), 0, 0.55)
    np.testing.assert_allclose(u, [1.0])  # u_bar[3] = 3 clipped to the bound 1


def test_the_warm_start_shifts_the_previous_plan_in_time_and_across_phases():
    plan = _two_phase_plan()
    ref = mpc.Reference(-jnp.ones((7, 1)), jnp.array([0.4, 0.3]))
    # 0.2 s later in phase 0: phase 0's remaining 0.2 s in 4 steps of 0.05 s
    d, _ = mpc.phase_schedule(ref.durations, 0, 0.2, min_remaining=0.01)
    u, x_ref, gains = mpc.shift_plan(TWO_PHASES, plan, ref, 0, 0.2, 0, d, mpc.MPCOptions())
    np.testing.assert_allclose(u[:, 0], [2, 2, 3, 3, 4, 5, 6])
    np.testing.assert_allclose(x_ref[:4, 0], [2.0, 2.5, 3.0, 3.25])  # last: halfway to x_pre = 3.5
    # after the switch into phase 1: phase 0 done (reference), phase 1 shifted by 0.1 s
    d, _ = mpc.phase_schedule(ref.durations, 1, 0.1, min_remaining=0.01)
    u, _, gains = mpc.shift_plan(TWO_PHASES, plan, ref, 1, 0.1, 0, d, mpc.MPCOptions())
    np.testing.assert_allclose(u[:, 0], [-1, -1, -1, -1, 5, 5, 6])
    np.testing.assert_array_equal(gains[:4], 0.0)
    # a periodic window (period 2) in the next cycle: the previous plan's cycle, one cycle on
    gait = mpc.MPCOptions(period=2)
    plan1 = plan._replace(current=jnp.asarray(1, jnp.int32), elapsed=jnp.asarray(0.0))  # made in phase 1
    d, _ = mpc.phase_schedule(ref.durations, 0, 0.0, min_remaining=0.01)
    u, _, _ = mpc.shift_plan(TWO_PHASES, plan1, ref, 0, 0.0, 2, d, gait)
    # phase 0 of the new cycle: the old plan's phase 0 was done -> reference; phase 1: the old one
    np.testing.assert_allclose(u[:, 0], [-1, -1, -1, -1, 4, 5, 6])


def test_mpc_beats_open_loop_on_a_disturbed_plant_without_recompiling(nominal):
    ref = mpc.Reference(nominal.u, jnp.array([T]))
    plant = mpc.time_based_plant(PROBLEM, 5, T / N)
    start = mpc.TimedPlantState(jnp.zeros(2), jnp.asarray(0, jnp.int32), jnp.asarray(0.0))
    meas = mpc.Measurement(jnp.zeros(2), 0, 0.0)
    target = np.asarray(MODEL["target"])

    def mpc_error(force, mass):
        pp = {"params": dict(MODEL, force=jnp.asarray(force)), "durations": jnp.array([T])}
        res = mpc.run(PROBLEM, ref, meas, dict(MODEL, mass=jnp.asarray(mass)), plant=plant, plant_state=start,
                      plant_params=pp, num_replans=N // 5, options=OPTIONS, plan=nominal)
        assert res.replan_seconds.shape == (N // 5,) and np.all(res.replan_seconds > 0)
        assert res.logs["x"].shape == (N // 5, 5, 2)
        return np.linalg.norm(np.asarray(res.state.x) - target)

    err = mpc_error(-0.5, 1.0)
    pp = {"params": dict(MODEL, force=jnp.asarray(-0.5)), "durations": jnp.array([T])}
    open_loop, _, _ = mpc.execute(plant, nominal._replace(gains=jnp.zeros_like(nominal.gains)), start, pp, N // 5)
    err_open = np.linalg.norm(np.asarray(open_loop.x) - target)
    assert err < 0.1 * err_open  # open loop ends ~1.4 away (the force takes 1 m and 1 m/s), MPC ~0.1
    # new disturbances and a new model mass: no solver program and no re-plan program compiled
    solves, replans = compile_count(), mpc.replan_compile_count()
    mpc_error(0.4, 1.1)
    mpc_error(-0.2, 0.9)
    assert compile_count() == solves
    assert mpc.replan_compile_count() == replans


def test_options_are_checked():
    with pytest.raises(ValueError, match="min_remaining"):
        mpc.MPCOptions(min_remaining=0.0)
    with pytest.raises(ValueError, match="period"):
        mpc.MPCOptions(period=0)
    with pytest.raises(TypeError, match="ilqr"):
        mpc.MPCOptions(ilqr="fast")


def test_the_quick_swing_rows():
    s = mx.settings(True, 0)  # N = 100 steps of 8 ms, a re-plan every 4
    setup = mx.prepare_swing(s)
    rows, data = mx.run_swing(s, setup)
    assert [r["controller"] for r in rows] == ["open_loop", "ilqr_gains", "mpc"]
    by = {r["controller"]: r for r in rows}
    assert by["mpc"]["miss_m"] < by["open_loop"]["miss_m"]
    for r in rows:
        assert {"controller", "case", "success", "miss_m", "compute_ms_per_step", "real_time_factor"} <= set(r)
        assert r["compute_ms_per_step"] > 0
    assert by["mpc"]["replans"] == 25
    assert data["paths"]["link1_mass+20%"]["mpc"].shape == (101, 8)


def _fake_rows_and_data(s):
    t = np.arange(0, 3.001, 1e-3)
    x = np.zeros((t.size, 10))
    x[:, 0], x[:, 1], x[:, 5] = 2.0 * t, 0.75 + 0.1 * np.sin(10 * t), 2.0
    mode = (np.sin(10 * t) < -0.9).astype(int)
    runs = {case: {name: {"t": t, "x": x, "mode": mode, "fallen": name == "ilqr_gains",
                          "fall_time": 2.0 if name == "ilqr_gains" else None,
                          **({"replan_ms": np.full(300, 3.0)} if name == "mpc" else {})}
                   for name in ("periodic_gains", "ilqr_gains", "mpc")} for case in s.hopper_cases}
    hop_rows = [mx.with_success_rate({"controller": name, "case": case, "success": name != "ilqr_gains", "hops": 6,
                                      "compute_ms_per_step": 0.3, "real_time_factor": 3.3,
                                      "fallen": name == "ilqr_gains",
                                      "fall_time": 2.0 if name == "ilqr_gains" else None},
                                     [{"success": name == "mpc"}] * 2)
                for case in s.hopper_cases for name in ("periodic_gains", "ilqr_gains", "mpc")]
    hop = {"runs": runs, "nominal_speed": 2.0, "nominal_cost": 1.69, "periodic_gains_converged": True,
           "replan_every": 10, "dt": 1e-3}
    xs = np.zeros((101, 8))
    xs[:, 0], xs[:, 1] = np.linspace(-1.5, 0.8, 101), np.linspace(-2.0, 1.2, 101)
    paths = {case: {"open_loop": xs, "ilqr_gains": xs, "mpc": xs, "replan_ms": np.full(25, 2.0)}
             for case in s.swing_cases}
    swing_rows = [mx.with_success_rate({"controller": name, "case": case, "success": True, "miss_m": 0.02,
                                        "compute_ms_per_step": 0.1, "real_time_factor": 80.0}, [])
                  for case in s.swing_cases for name in ("open_loop", "ilqr_gains", "mpc")]
    swing = {"paths": paths, "robot": mx.tb.task_params((0.46,))["robot"][0], "nominal_cost": 2.96, "dt": 0.008,
             "replan_every": 4}
    return (hop_rows, hop), (swing_rows, swing)


def test_run_writes_the_result_file_and_figures(tmp_path, monkeypatch):
    """run() with the solves replaced by fixed rows (the pieces are tested above): the JSON
    rows, the settings and the figures."""
    s = mx.settings(True, 0)
    (hop_rows, hop), (swing_rows, swing) = _fake_rows_and_data(s)
    monkeypatch.setattr(mx, "warm_up_hopper", lambda s: None)
    monkeypatch.setattr(mx, "prepare_hopper", lambda s, before_gains=None: SimpleNamespace(
        nominal=SimpleNamespace(cost=1.69), gains=SimpleNamespace(converged=True, status=Status.CONVERGED)))
    monkeypatch.setattr(mx, "prepare_swing", lambda s: SimpleNamespace(nominal=SimpleNamespace(cost=2.96)))
    monkeypatch.setattr(mx, "run_hopper", lambda s, setup, say=None: (hop_rows, hop))
    monkeypatch.setattr(mx, "run_swing", lambda s, setup, say=None: (swing_rows, swing))
    res = mx.run(tmp_path, quick=True)
    data = json.loads((tmp_path / "mpc.json").read_text())
    assert set(data) >= {"rows", "settings", "figures"}
    assert len(data["rows"]) == len(res["rows"]) == 6
    for row in data["rows"]:
        assert {"controller", "case", "success", "compute_ms_per_step", "real_time_factor"} <= set(row)
        assert ("hops" in row) != ("miss_m" in row)
        assert isinstance(row["success"], bool)
    rates = {(r["controller"], "hops" in r): r["success_rate"] for r in data["rows"]}
    assert rates == {("periodic_gains", True): 1 / 3, ("ilqr_gains", True): 0.0, ("mpc", True): 1.0,
                     ("open_loop", False): 1.0, ("ilqr_gains", False): 1.0, ("mpc", False): 1.0}
    assert "mpc_hopper_success_rates.png" in data["figures"]
    assert data["settings"]["swing_tolerance_m"] == mx.SWING_TOLERANCE
    machine = data["settings"]["machine"]
    assert machine["jax"] == jax.__version__ and machine["cpu_count"] == os.cpu_count()
    assert machine["xla_tuning"]["enabled"] in (True, False)
    for name in data["figures"]:
        assert (tmp_path / name).stat().st_size > 10_000
    assert (tmp_path / "mpc_solutions.npz").exists()


def test_each_push_case_runs_its_family_of_perturbed_pushes(monkeypatch):
    """run_hopper with the runs replaced by a rule on the push (the hopper survives pushes
    below 410 N starting before 1.003 s): the perturbed pushes each controller gets, the
    rates and the outcomes of the perturbed runs."""
    s = mx.MPCSettings(0, hopper_cases={"no push": [], "push": [[1.0, 0.05, 400.0]]})
    seen = []

    def runs(s, setup, case, push, feedback_s, names=("periodic_gains", "mpc")):
        seen.append((case, [list(p) for p in push]))
        ok = all(abs(f) < 410.0 and t < 1.003 for t, _, f in push)
        rows = [{"controller": n, "case": case, "success": ok, "hops": 9 if ok else 3, "fallen": not ok,
                 "fall_time": None if ok else 2.0, "recovered": ok} for n in names]
        return rows, {n: {} for n in names}

    monkeypatch.setattr(mx, "_hopper_gain_runs", lambda *a: runs(*a, names=("periodic_gains",)))
    monkeypatch.setattr(mx, "_hopper_mpc_runs", lambda *a: runs(*a, names=("mpc",)))
    rows, data = mx.run_hopper(s, SimpleNamespace(nominal_speed=2.0, nominal=SimpleNamespace(cost=1.7),
                                                  gains=SimpleNamespace(converged=True)))
    assert mx.perturbed_pushes([], s.hopper_push_perturbations) == []
    pushes = sorted(p[0] for c, p in seen if c == "push")
    assert pushes == sorted(2 * [[1.0, 0.05, 400.0], [0.995, 0.05, 400.0], [1.005, 0.05, 400.0],
                                 [1.0, 0.05, 380.0], [1.0, 0.05, 420.0]])  # once for each runner
    by = {(r["case"], r["controller"]): r for r in rows}
    assert by["no push", "mpc"]["success_rate"] == 1.0 and by["no push", "mpc"]["perturbations"] == []
    row = by["push", "periodic_gains"]
    assert row["success"] and row["success_rate"] == 3 / 5
    assert [(p["time_shift_s"], p["force_scale"], p["success"]) for p in row["perturbations"]] == [
        (-0.005, 1.0, True), (0.005, 1.0, False), (0.0, 0.95, True), (0.0, 1.05, False)]
    assert row["perturbations"][1]["fall_time"] == 2.0 and row["perturbations"][1]["hops"] == 3
    assert set(data["runs"]["push"]) == {"periodic_gains", "mpc"}
