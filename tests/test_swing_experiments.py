"""Brachiation experiments R3, R4, R6 (swing) and R7, R8 (multiphase) in quick mode, their
saved solutions replayed, and the duration derivatives of a multi-phase brachiation task
against finite differences."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsa_jax import ILQROptions, duration_derivatives, policy_cost, rollout, solve
from vsa_jax.experiments import framework, multiphase, swing
from vsa_jax.models import brachiation as br
from vsa_jax.tasks import brachiation as bt


@pytest.fixture(scope="module")
def swing_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("swing")
    return out, swing.run(out, quick=True)


@pytest.fixture(scope="module")
def multiphase_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("multiphase")
    return out, multiphase.run(out, quick=True)


def _files(out, name, figures):
    assert (out / f"{name}_solutions.npz").exists()
    assert sorted(p.name for p in out.glob(f"{name}*.png")) == sorted(figures)
    return json.loads((out / f"{name}.json").read_text())


def _assert_replays(out, name, keys):
    costs = framework.replay(out, name)
    assert set(costs) == set(keys)
    for key, (replayed, reported) in costs.items():
        assert replayed == pytest.approx(reported, rel=1e-9), key
    return costs


def _assert_comparison_has_units(res, units):
    got = {row["quantity"]: row["unit"] for row in res["comparison"]}
    for label, unit in units.items():
        assert got[label] == unit, label


def test_swing_quick(swing_run):
    out, res = swing_run
    on_disk = _files(out, "swing", ["swing_variable.png", "swing_fixed_stiffness.png", "swing_sweep.png"])
    assert on_disk.keys() == res.keys()
    assert {"variable", "fixed_stiffness", "sweep", "fixed_stiffness_grid", "starts", "settings",
            "thesis", "comparison", "solutions"} <= res.keys()
    assert {"T", "cost", "miss_m"} <= res["variable"].keys()
    assert {"T", "cost", "u2", "miss_m"} <= res["fixed_stiffness"].keys()
    assert {"T", "cost", "peak_tension_N", "peak_stiffness_Nm_per_rad"} <= res["sweep"][0].keys()
    v, f = res["variable"], res["fixed_stiffness"]
    # R3: a swing near the thesis' optimum that reaches the bar.
    assert 0.7 < v["T"] < 0.9 and v["miss_m"] < 0.01 and v["cost"] < 4.0
    # R4: constant pre-tension costs more; R6: the sweep's ends cost more than the optimum.
    assert f["cost"] > v["cost"]
    assert 0.0 <= f["u2"] <= np.pi / 2
    assert res["sweep"][0]["cost"] > v["cost"] and res["sweep"][-1]["cost"] > v["cost"]
    assert res["settings"]["starts"] >= 2 and res["settings"]["quick"] is True
    _assert_comparison_has_units(res, {"R3 T": "s", "R3 J": "", "R3 miss": "m", "R4 u2": "rad",
                                       "R3 torque start/end": "N m"})
    rows = {row["quantity"]: row for row in res["comparison"]}
    assert rows["R3 T"]["thesis"] == swing.THESIS["variable"]["T"]
    assert rows["R4 J"]["thesis"] == swing.THESIS["fixed_stiffness"]["cost"]


def test_swing_solutions_replay_to_their_costs(swing_run):
    out, res = swing_run
    keys = {"variable", "fixed_stiffness"} | {f"sweep_T{T:.2f}" for T in res["settings"]["sweep_T"]}
    costs = _assert_replays(out, "swing", keys)
    assert costs["variable"][1] == pytest.approx(res["variable"]["cost"], rel=1e-12)
    assert costs["fixed_stiffness"][1] == pytest.approx(res["fixed_stiffness"]["cost"], rel=1e-12)


def _free_rollout_cost(num_steps, sol):
    free = bt.swing_task(num_steps).problem  # u2 a free command: it applies u[:, 1] as given
    _, _, cost = rollout(free, jnp.asarray(sol["x0"]), jnp.asarray(sol["u"]), sol["params"],
                         jnp.asarray(sol["durations"]))
    return float(cost)


def test_swing_fixed_stiffness_saves_the_applied_pretension(swing_run):
    """The R4 controls hold c in their u2 column, so they replay to the reported cost even
    on the problem in which u2 is a free command."""
    out, res = swing_run
    N = res["settings"]["num_steps"]
    contents, _ = framework.load_result(out, "swing")
    sol = contents["solutions"]["fixed_stiffness"]
    c = res["fixed_stiffness"]["u2"]
    np.testing.assert_array_equal(sol["u"][:, 1], c)
    assert float(sol["params"]["u2"]) == c
    assert _free_rollout_cost(N, sol) == pytest.approx(res["fixed_stiffness"]["cost"], rel=1e-9)
    # The same at a pre-tension the solver's own u2 column does not hold.
    sw = swing.study(swing.settings(True, 0))
    p = dict(sw.params, u2=jnp.asarray(0.8))
    solved = solve(bt.swing_problem(N, hold_u2=True), sw.x0, sw.starts[1][1], p, jnp.array([0.8]),
                   options=sw.options)
    assert not np.allclose(solved.u[:, 1], 0.8)
    saved = swing.saved(sw, solved, float(solved.cost), hold_u2=True, params=p)
    applied = {"x0": saved.x0, "u": saved.u, "params": saved.params, "durations": saved.durations}
    assert _free_rollout_cost(N, applied) == pytest.approx(float(solved.cost), rel=1e-9)
    assert _free_rollout_cost(N, dict(applied, u=solved.u)) != pytest.approx(float(solved.cost), rel=1e-3)


def test_multiphase_quick(multiphase_run):
    out, res = multiphase_run
    _files(out, "multiphase", ["multiphase_optimised.png", "multiphase_joint_fixed.png",
                               "multiphase_sequential_fixed.png"])
    assert {"optimised", "fixed_times", "settings", "thesis", "comparison", "solutions"} <= res.keys()
    opt = res["optimised"]
    assert len(opt["T"]) == 3 and np.all(np.diff(opt["T"]) > 0) and len(opt["miss_m"]) == 3
    np.testing.assert_allclose(opt["T"], np.cumsum(opt["durations"]), rtol=1e-12)
    assert np.all(np.asarray(multiphase.DURATION_MIN) <= opt["durations"])
    assert np.all(np.asarray(opt["durations"]) <= multiphase.DURATION_MAX)
    joint, seq = res["fixed_times"]["joint"], res["fixed_times"]["sequential"]
    assert {"cost", "miss_m"} <= joint.keys() and {"cost", "miss_m", "phases"} <= seq.keys()
    # R8: optimising the phases jointly improves on the sequential plan it starts from
    # (strictly: the phases interact through the states they hand on).
    assert joint["iterations"] > 0 and joint["cost"] < seq["cost"] * (1 - 1e-6)
    # The joined sequential plan ends each phase where that phase's own solve ended.
    np.testing.assert_allclose(seq["miss_m"], [p["miss_m"] for p in seq["phases"]], rtol=1e-9, atol=1e-12)
    # R7: temporal optimisation does not increase the cost of the fixed-time solution.
    assert opt["cost"] <= joint["cost"] + 1e-9
    assert res["settings"]["swing_up_starts"] >= 2
    _assert_comparison_has_units(res, {"R7 T1": "s", "R7 J": "", "R8 sequential final miss": "m"})


def test_multiphase_solutions_replay_to_their_costs(multiphase_run):
    out, res = multiphase_run
    costs = _assert_replays(out, "multiphase", {"optimised", "joint_fixed", "sequential_fixed"})
    seq = res["fixed_times"]["sequential"]
    # The composite cost (4.46) of the sequential commands on the multi-phase problem is the
    # sum of what each phase cost alone.
    assert costs["sequential_fixed"][0] == pytest.approx(sum(p["cost"] for p in seq["phases"]), rel=1e-9)
    assert costs["joint_fixed"][1] == pytest.approx(res["fixed_times"]["joint"]["cost"], rel=1e-12)


def test_pumping_frequency_is_the_hanging_mode():
    w = bt.natural_frequency(br.BrachiationParams())
    # a compound pendulum of the straight robot: sqrt(m g l_c / I_pivot) ~ 4 rad/s
    assert 3.0 < w < 6.0


def test_duration_gradient_per_phase_matches_finite_differences():
    """dJ/dbeta_j by autodiff through the closed-loop rollout vs central differences of
    the same policy cost, on a three-swing brachiation task with a time cost."""
    steps = (20, 16, 20)
    problem = bt.task_problem(steps, time_cost=True)
    params = bt.task_params((0.46, 0.42, 0.46), w_T=jnp.array([1.0, 0.5, 0.0]))
    x0 = br.start_state(0.42, params["robot"][0])
    durations = jnp.array([0.8, 0.75, 0.8])
    u0 = jnp.zeros((sum(steps), 2)).at[:, 0].set(jnp.linspace(-1.0, 1.0, sum(steps)))
    sol = solve(problem, x0, u0, params, durations, options=ILQROptions(max_iter=10))
    J, _, _ = duration_derivatives(problem, sol, x0, params, durations, hessian=False)
    assert float(J) == pytest.approx(float(sol.cost), rel=1e-9)
    # Controls resting exactly on a bound sit on the kink of the policy's clip, where
    # neither derivative is defined; move the feedforward into the interior so the check
    # compares autodiff and differences of one smooth function.
    sol = sol._replace(u=jnp.clip(sol.u, problem.lower + 0.05, problem.upper - 0.05))
    J, g, _ = duration_derivatives(problem, sol, x0, params, durations, hessian=False)
    assert np.isfinite(float(J))
    cost = jax.jit(lambda b: policy_cost(problem, b, sol, x0, params, durations))
    eps = 1e-6
    for j in range(3):
        e = jnp.zeros(3).at[j].set(eps)
        fd = (cost(1.0 + e) - cost(1.0 - e)) / (2 * eps)
        assert float(g[j]) == pytest.approx(float(fd), rel=1e-5, abs=1e-6)
