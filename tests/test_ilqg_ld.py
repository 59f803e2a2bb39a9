"""iLQG-LD (thesis ch. 6): the composite model, Algorithm 3 on the brachiator's swing and on a
second robot (the one-link arm), no recompiles, and the learning experiment in quick mode:
its JSON keys, numbers that follow from its saved trajectories, and saved solutions that
replay. The swing tests use the quick experiment's step count, learner and solver options,
so the module compiles each program once."""

import dataclasses
import json
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vsa_jax.ilqr as ilqr
from vsa_jax import HybridProblem, Phase, compile_count
from vsa_jax.experiments import framework, learning
from vsa_jax.learning import ilqg_ld as ld
from vsa_jax.learning import local_regression as lr
from vsa_jax.models import one_link as ol
from vsa_jax.tasks import brachiation as bt
from vsa_jax.tasks import brachiation_learning as bl

QUICK = learning.settings(True, 0)
N = QUICK.swing_steps
SETUP = learning.LearningSetup.of(QUICK)
CONFIG = SETUP.config


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    out = tmp_path_factory.mktemp("learning")
    learning.run(out, quick=True)
    return out, json.loads((out / "learning.json").read_text())


@pytest.fixture(scope="module")
def swing_run():
    problem = learning.task_problem((N,))
    swing = bt.swing_task(N)
    T = jnp.array([learning.SWING_T])
    nominal = ld.analytic_solve(problem, bl.BRACHIATION, CONFIG, swing.x0, bt.swing_starts(N, 0, 0)[1][1],
                                swing.params, T, SETUP.ilqr)
    true_params = dict(swing.params, robot=bt.robots_for_phases(1, bl.true_robot_kappa(500.0)))
    task = learning.learning_task(problem, swing.x0, swing.params, true_params, T, nominal.u)
    # eps_T = 0: run every episode (the plan misses by less than 0.04 m already).
    options = ld.ILQGLDOptions(max_episodes=3, eps_T=0.0, pretrain_targets=1,
                               pretrain_sequences=QUICK.pretrain_sequences, ilqr=SETUP.ilqr)
    return task, ld.learn(task, CONFIG, options)


def test_learning_reduces_gripper_error_on_true_plant(swing_run):
    _, res = swing_run
    before = res.before["error_max"]
    assert len(res.episodes) == 3
    after = res.final["error_max"]
    assert before > 0.01  # the wrong spring constant (500 instead of 771 N/m) makes the plan miss
    assert after < 0.5 * before
    assert res.pretrain["nmse"].mean() < 0.5 * res.before["nmse"].mean()
    assert isinstance(res.learner, tuple) and len(res.learner) == 1 and res.learner[0].n_fields > 0
    assert len(res.executed) == 1 + len(res.episodes)
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.converged = True


def test_composite_jacobian_matches_finite_differences(swing_run):
    task, res = swing_run
    comp = ld.composite_problem(task.problem, task.residual, CONFIG)
    params = ld.with_learners(task.params, res.learner)
    f = lambda xu: comp.phases[0].dynamics(xu[:8], xu[8:], params)  # noqa: E731
    xu = jnp.concatenate([res.solution.x[10], res.solution.u[10]])
    h = 1e-6
    steps = h * jnp.eye(10)
    # One compiled program for the autodiff Jacobian and the central differences.
    jac, f_plus, f_minus = jax.jit(lambda xu: (jax.jacfwd(f)(xu), jax.vmap(f)(xu + steps),
                                               jax.vmap(f)(xu - steps)))(xu)
    fd = np.asarray((f_plus - f_minus) / (2 * h)).T
    np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-6)
    # The residual really enters, in the joint accelerations only.
    analytic = task.problem.phases[0].dynamics(xu[:8], xu[8:], task.params)
    assert float(jnp.max(jnp.abs(f(xu)[2:4] - analytic[2:4]))) > 1e-3
    np.testing.assert_allclose(f(xu)[jnp.array([0, 1, 4, 5, 6, 7])], analytic[jnp.array([0, 1, 4, 5, 6, 7])])


def test_replanning_after_update_does_not_recompile(swing_run):
    task, res = swing_run
    comp = ld.composite_problem(task.problem, task.residual, CONFIG)
    assert ld.composite_problem(task.problem, task.residual, CONFIG) is comp
    size = compile_count()
    # A batch of the training batches' size (no new compile of the learner update either).
    n = task.problem.num_steps
    z, y = res.data["z"][:n], res.data["y"][:n]
    learner = lr.update(res.learner[0], z + 0.01, y, CONFIG)
    sol = ilqr.solve(comp, task.x0, res.solution.u, ld.with_learners(task.params, (learner,)),
                     task.durations, options=SETUP.ilqr)
    assert np.isfinite(float(sol.cost))
    assert compile_count() == size


def test_training_samples_are_the_exact_model_difference(swing_run):
    task, res = swing_run
    x, u = res.executed[-1]
    z, y, phase = ld.training_samples(task.problem, task.residual, jnp.asarray(x), jnp.asarray(u), task.params,
                                      task.true_params)
    f = task.problem.phases[0].dynamics
    k = 7
    xk, uk = jnp.asarray(x[k]), jnp.asarray(u[k])
    ref = f(xk, uk, task.true_params) - f(xk, uk, task.params)
    np.testing.assert_allclose(y[k], ref[2:4], rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(z[k], np.concatenate([x[k], u[k]]))
    assert y.shape == (u.shape[0], 2) and z.shape == (u.shape[0], 10) and np.all(np.asarray(phase) == 0)


# --- a second robot: the one-link arm reaching with a wrong inertia ------------------------

ONE_LINK = ld.Residual(state_rows=(1,), state_inputs=(0, 1), control_inputs=(0, 1, 2),
                       norm_in=(1.0, 10.0, 1.0, 1.0, 1.0), plant_keys=("robot",))


def _reach_problem(num_steps: int) -> HybridProblem:
    """The one-link arm (ideal servos) from rest to params["target"] (rad), stopping there."""
    def dynamics(x, u, p):
        return ol.dynamics(x, u, p["robot"])

    def running(x, u, p):
        return 1e-3 * u @ u

    def terminal(x, p):
        return 1e3 * (x[0] - p["target"]) ** 2 + x[1] ** 2

    return HybridProblem((Phase(dynamics, num_steps, running, ol.U_MIN, ol.U_MAX, name="reach"),), terminal, 2, 3)


def test_learned_dynamics_on_the_one_link_arm():
    """Algorithm 3 on another robot: 1 corrected row (q''), 5 inputs (q, q', u). The true arm
    is 60 % heavier than the model: the analytic plan misses the target; learning fixes it."""
    num_steps, T = 100, jnp.array([0.4])
    problem = _reach_problem(num_steps)
    robot = ol.OneLinkParams()
    params = {"robot": robot, "target": jnp.asarray(0.6)}
    true_params = {"robot": robot._replace(M=1.6 * robot.M), "target": jnp.asarray(0.6)}
    config = ONE_LINK.config(max_fields=16, field_buckets=False, n_random_features=15)
    options = ld.ILQGLDOptions(max_episodes=4, eps_T=0.0, pretrain_targets=2, pretrain_sequences=4,
                               noise_scale=(0.1, 0.1, 0.1),
                               ilqr=ilqr.ILQROptions(max_iter=60, stall_tol=1e-6, stall_iterations=1))
    x0 = jnp.zeros(2)
    nominal = ld.analytic_solve(problem, ONE_LINK, config, x0, np.tile([0.6, 0.8, 0.3], (num_steps, 1)), params,
                                T, options.ilqr)
    assert abs(float(nominal.x[-1, 0]) - 0.6) < 1e-3  # the model's plan reaches the target on the model

    def angle_error(x, x_pre, p):
        return np.array([abs(float(x[-1, 0]) - float(p["target"]))])

    def perturb(p, rng):
        return dict(p, target=p["target"] + rng.normal(0.0, 0.1))

    task = ld.LearningTask(problem, ONE_LINK, x0, params, true_params, T, nominal.u, angle_error, perturb)
    res = ld.learn(task, config, options)
    assert res.before["error_max"] > 0.01  # rad: the heavier arm falls short
    assert res.final["error_max"] < 0.1 * res.before["error_max"]
    assert res.final["nmse_mean"] < 0.1 * res.before["nmse_mean"]
    assert res.data["z"].shape[1] == 5 and res.data["y"].shape[1] == 1
    # The pre-training variants ran on the true arm: every training target is its model error.
    z, y = res.data["z"], res.data["y"]
    expected = (jax.vmap(lambda zk: ol.dynamics(zk[:2], zk[2:], true_params["robot"])[1]
                         - ol.dynamics(zk[:2], zk[2:], robot)[1]))(jnp.asarray(z))
    np.testing.assert_allclose(y[:, 0], expected, rtol=1e-10, atol=1e-10)


def test_residual_checks_its_dimensions():
    problem = _reach_problem(10)
    with pytest.raises(ValueError, match="n_in=10, n_out=2; the residual needs n_in=5, n_out=1"):
        ld.composite_problem(problem, ONE_LINK, bl.BRACHIATION.config())
    with pytest.raises(ValueError, match="out of range"):
        ld.composite_problem(problem, bl.BRACHIATION, bl.BRACHIATION.config())
    with pytest.raises(ValueError, match="norm_in must hold 5"):
        ld.Residual(state_rows=(1,), state_inputs=(0, 1), control_inputs=(0, 1, 2), norm_in=(1.0,))
    with pytest.raises(ValueError, match="distinct"):
        ld.Residual(state_rows=(1, 1), state_inputs=(0,), control_inputs=())
    assert ONE_LINK.plant_params({"robot": 1, "target": 2}, {"robot": 3, "target": 4}) == {"robot": 3, "target": 2}
    task = ld.LearningTask(problem, ONE_LINK, jnp.zeros(2), {}, {}, jnp.array([0.1]), np.zeros((10, 3)),
                           lambda x, x_pre, p: np.zeros(1), lambda p, rng: p)
    with pytest.raises(ValueError, match=r"noise_scale needs one standard deviation per control \(3\)"):
        ld.learn(task, ONE_LINK.config(max_fields=4), ld.ILQGLDOptions())  # the default is the brachiator's (2)


def test_unified_learner_trains_one_model_on_every_run_in_order():
    config = ONE_LINK.config(max_fields=8)
    rng = np.random.default_rng(0)
    runs = [SimpleNamespace(data={"z": rng.uniform(-1.0, 1.0, (n, 5)), "y": rng.normal(size=(n, 1))})
            for n in (30, 20)]
    state = ld.unified_learner(runs, config, chunk=25)
    z = np.concatenate([r.data["z"] for r in runs])
    y = np.concatenate([r.data["y"] for r in runs])
    manual = lr.update(lr.update(lr.init_state(config), z[:25], y[:25], config), z[25:], y[25:], config)
    assert int(state.n_fields) == int(manual.n_fields) > 0
    np.testing.assert_array_equal(lr.predict(state, z, config), lr.predict(manual, z, config))


# --- the learning experiment in quick mode -------------------------------------------------


def test_learning_experiment_json_keys(experiment):
    out, data = experiment
    assert {"mass", "kappa", "bounds", "settings", "thesis", "comparison", "solutions", "saved_solutions"} <= set(data)
    assert [p["name"] for p in data["mass"]["phases"]] == ["swing-up", "swing 1", "swing 2"]
    for p in data["mass"]["phases"]:
        assert {"name", "miss_before_m", "miss_after_m", "episodes", "nmse_final"} <= set(p)
    multi = data["mass"]["multiphase"]
    assert {"learned_cost", "sum_individual_cost", "unified_cost", "sum_individual_from_rest_cost"} <= set(multi)
    # R13's reference: the learned phases in sequence, each swing planned from the true end state
    # of the previous phase after the handhold change; the multi-phase execution reproduces the
    # phases' own executions, so its cost is the sum of theirs.
    seq = multi["sequential_phases"]
    assert [p["phase"] for p in seq] == [0, 1, 2]
    np.testing.assert_allclose(multi["sum_individual_cost"], sum(p["true_cost"] for p in seq), rtol=1e-9)
    np.testing.assert_allclose(seq[0]["start_state"], 0.0)
    for p in seq[1:]:
        assert p["start_state"][2] == p["start_state"][3] == 0.0  # joint velocities zeroed by the transition
    np.testing.assert_allclose(multi["sum_individual_from_rest_cost"], sum(multi["individual_costs_from_rest"]))
    assert {"miss_before_m", "miss_after_m", "nmse_final"} <= set(data["kappa"])
    for k in ("minus_0.2kg", "plus_0.3kg"):
        assert "episodes_to_target" in data["bounds"][k]
    assert data["figures"] == sorted(f"learning_{k}.png" for k in ("kappa", "minus_0.2kg", "plus_0.3kg", "mass_0",
                                                                  "mass_1", "mass_2"))
    assert all((out / f).stat().st_size > 0 for f in data["figures"])
    # The swings of R12 start on the bars at rest (not from the swing-up's end state).
    for p in data["mass"]["phases"][1:]:
        assert "analytic_model_miss_m" in p and len(p["start_state"]) == 8
        assert p["start_state"][2] == p["start_state"][3] == 0.0
    assert "true plant" in data["saved_solutions"]


def test_reported_misses_are_those_of_the_saved_executions(experiment):
    """The JSON's misses and costs before and after learning follow from the saved
    trajectories executed on the true plant (recomputed here from the saved states)."""
    out, data = experiment
    contents, _ = framework.load_result(out, "learning")
    sols = contents["solutions"]
    runs = {"kappa": data["kappa"], **data["bounds"], **{f"mass_{j}": p for j, p in enumerate(data["mass"]["phases"])}}
    for key, summary in runs.items():
        for when in ("before", "after"):
            s = sols[f"{key}_{when}"]
            miss = bt.miss_distance(s["x"], np.zeros((0, 8)), s["params"])[-1]
            assert miss == pytest.approx(summary[f"miss_{when}_m"], rel=1e-9), (key, when)
            assert data["solutions"][f"{key}_{when}"]["cost"] == pytest.approx(summary[f"true_cost_{when}"],
                                                                              rel=1e-12)
    multi = data["mass"]["multiphase"]
    for key, cost in (("learned", "learned_cost"), ("unified", "unified_cost"), ("sequence", "sum_individual_cost"),
                      ("chained", "sequential_chained_cost")):
        assert data["solutions"][f"multiphase_{key}"]["cost"] == pytest.approx(multi[cost], rel=1e-12)
    # The saved params are the true plant's (Table 6.1's link 1 in R12 and R13, 650 N/m in R14).
    assert float(sols["kappa_after"]["params"]["robot"][0].maccepa.kappa_s) == learning.KAPPA_TRUE
    assert float(sols["multiphase_learned"]["params"]["robot"][0].links.m[0]) == learning.TABLE_6_1["m1"]


def test_saved_solutions_replay_on_the_true_plant(experiment):
    out, _ = experiment
    costs = framework.replay(out, "learning")
    runs = ("kappa", "minus_0.2kg", "plus_0.3kg", "mass_0", "mass_1", "mass_2")
    expected = {f"{k}_{w}" for k in runs for w in ("before", "after")}
    expected |= {f"multiphase_{k}" for k in ("learned", "unified", "sequence", "chained")}
    assert set(costs) == expected
    for key, (replayed, reported) in costs.items():
        assert replayed == pytest.approx(reported, rel=1e-9), key


def test_comparison_rows_take_the_thesis_values_from_thesis(experiment):
    _, data = experiment
    rows = {r["quantity"]: r for r in data["comparison"]}
    assert rows["R14 miss before"]["thesis"] == learning.THESIS["kappa"]["miss_before_m"]
    assert rows["R14 miss before"]["unit"] == "m"
    assert rows["R13 unified model J"]["thesis"] == learning.THESIS["mass"]["multiphase"]["unified_cost"]
    assert rows["R12 swing-up miss after"]["thesis"] == learning.THESIS["mass"]["phases_miss_after_m"]["swing-up"]
    assert rows["R15 plus_0.3kg miss after"]["thesis"] is None
    assert all(r["unit"] in ("", "m") for r in data["comparison"])
