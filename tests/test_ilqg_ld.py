"""iLQG-LD (thesis ch. 6): composite model, Algorithm 3 on a short single swing, no recompiles,
and the learning experiment's JSON keys. Every test shares one tiny setting (40-step swings,
a 120-step swing-up: the shortest Euler-stable one at T = 5.259 s, a 16-field learner), so the
solver programs compile once for the module: every plan, the analytic ones included, is a
composite-model solve (empty learners = the analytic model)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vsa_jax.ilqr as ilqr
from vsa_jax import compile_count
from vsa_jax.experiments import brachiation_tasks as bt
from vsa_jax.experiments import learning
from vsa_jax.experiments.swing import swing_problem, swing_starts
from vsa_jax.learning import ilqg_ld as ld
from vsa_jax.learning import local_regression as lr

TINY = {"swing_steps": 40, "multi_steps": [120, 40, 40], "max_iter": 30, "max_episodes": 2,
        "pretrain_targets": 1, "pretrain_sequences": 2, "pump_amplitudes": [1.0], "pump_phases": [0.0],
        "max_fields": 16, "multi_max_iter": 10, "multi_episodes": 1, "seed": 0}
CONFIG = ld.default_config(TINY["max_fields"])
# The experiment's solver options (learning.run), so the fixture's programs are reused there.
OPTS = ilqr.ILQROptions(max_iter=TINY["max_iter"], parallel_line_search=False, tol=1e-5)


@pytest.fixture(scope="module")
def swing_run():
    N = TINY["swing_steps"]
    _, x0, params = bt.single_swing(N)
    problem = swing_problem(N)
    T = jnp.array([learning.SWING_T])
    nominal = ld.analytic_solve(problem, CONFIG, x0, swing_starts(N, 0, 0)[0][1], params, T, OPTS)
    task = learning._swing_task(N, x0, params, learning.true_robot_kappa(500.0), nominal.u, learning.SWING_T,
                                learning.jitter_targets(0.02))
    # eps_T = 0: run every episode (the plan misses by less than 0.04 m already).
    options = ld.ILQGLDOptions(max_episodes=3, eps_T=0.0, pretrain_targets=TINY["pretrain_targets"],
                               pretrain_sequences=TINY["pretrain_sequences"], ilqr=OPTS)
    return task, ld.learn(task, CONFIG, options)


def test_learning_reduces_gripper_error_on_true_plant(swing_run):
    _, res = swing_run
    before = res.before["error_max"]
    assert len(res.episodes) == 3
    after = res.episodes[-1]["error_max"]
    assert before > 0.01  # the wrong spring constant (500 instead of 771 N/m) makes the plan miss
    assert after < 0.5 * before
    assert res.pretrain["nmse"].mean() < 0.5 * res.before["nmse"].mean()
    assert res.learner.n_fields > 0


def test_composite_jacobian_matches_finite_differences(swing_run):
    task, res = swing_run
    comp = ld.composite_problem(task.problem, CONFIG)
    params = ld.with_learners(task.params, (res.learner,))
    f = lambda xu: comp.phases[0].dynamics(xu[:8], xu[8:], params)  # noqa: E731
    xu = jnp.concatenate([res.solution.x[10], res.solution.u[10]])
    h = 1e-6
    steps = h * jnp.eye(10)
    # One compiled program for the autodiff Jacobian and the central differences (the
    # composite model's compile dominates this test).
    jac, f_plus, f_minus = jax.jit(lambda xu: (jax.jacfwd(f)(xu), jax.vmap(f)(xu + steps),
                                               jax.vmap(f)(xu - steps)))(xu)
    fd = np.asarray((f_plus - f_minus) / (2 * h)).T
    np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-6)
    # The residual really enters: the composite differs from the analytic model.
    analytic = task.problem.phases[0].dynamics(xu[:8], xu[8:], task.params)
    assert float(jnp.max(jnp.abs(f(xu)[2:4] - analytic[2:4]))) > 1e-3
    np.testing.assert_allclose(f(xu)[jnp.array([0, 1, 4, 5, 6, 7])], analytic[jnp.array([0, 1, 4, 5, 6, 7])])


def test_replanning_after_update_does_not_recompile(swing_run):
    task, res = swing_run
    comp = ld.composite_problem(task.problem, CONFIG)
    assert ld.composite_problem(task.problem, CONFIG) is comp
    size = compile_count()
    # A batch of the training batches' size (no new compile of the learner update either).
    n = task.problem.num_steps
    z, y = res.data["z"][:n], res.data["y"][:n]
    learner = lr.update(res.learner, z + 0.01, y, CONFIG)
    sol = ilqr.solve(comp, task.x0, res.solution.u, ld.with_learners(task.params, (learner,)),
                     task.durations, options=OPTS)
    assert np.isfinite(float(sol.cost))
    assert compile_count() == size


def test_acceleration_error_is_exact_model_difference(swing_run):
    task, res = swing_run
    x, u = res.executed[-1]
    y = ld.acceleration_error(task.problem, jnp.asarray(x), jnp.asarray(u), task.params, task.true_params)
    f = task.problem.phases[0].dynamics
    k = 7
    xk, uk = jnp.asarray(x[k]), jnp.asarray(u[k])
    ref = f(xk, uk, task.true_params) - f(xk, uk, task.params)
    np.testing.assert_allclose(y[k], ref[2:4], rtol=1e-12, atol=1e-12)
    assert y.shape == (u.shape[0], 2)


def test_learning_experiment_json_keys(tmp_path, monkeypatch):
    monkeypatch.setattr(learning, "_settings", lambda quick, seed: dict(TINY, seed=seed))
    result = learning.run(tmp_path, quick=True)
    data = json.loads((tmp_path / "learning.json").read_text())
    assert {"mass", "kappa", "bounds", "settings", "thesis"} <= set(data)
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
    assert (tmp_path / "learning_solutions.npz").exists()
    assert (tmp_path / "learning_kappa.png").exists()
    assert result["kappa"]["miss_before_m"] == data["kappa"]["miss_before_m"]
    # The swings of R12 start on the bars at rest (not from the swing-up's end state).
    for p in data["mass"]["phases"][1:]:
        assert "analytic_model_miss_m" in p and len(p["start_state"]) == 8
        assert p["start_state"][2] == p["start_state"][3] == 0.0
