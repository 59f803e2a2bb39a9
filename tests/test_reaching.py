"""Reaching experiments R1, R2 (one-link MACCEPA-VD)."""

import json

import numpy as np
import pytest

from vsa_jax import rollout
from vsa_jax.experiments import framework
from vsa_jax.experiments import reaching as R
from vsa_jax.tasks import one_link as tasks


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("reaching")
    return out, R.run(out, quick=True)


def test_quick_experiment_files_and_keys(quick):
    out, _ = quick
    data = json.loads((out / "reaching.json").read_text())
    for k in ("fixed_xi", "fixed_b", "variable_b", "servo", "settings", "thesis", "checks", "timings",
              "comparison", "solutions", "figures"):
        assert k in data
    for k in ("fixed_xi", "fixed_b", "variable_b"):
        assert {"cost", "settling_s"} <= set(data[k])
    assert {"u3", "b_const", "dJ_du3", "evaluations"} <= set(data["fixed_b"])
    assert 0.0 <= data["fixed_b"]["u3"] <= 1.0
    for speed in ("fast", "slow"):
        for k in ("fixed_b", "variable_b"):
            assert {"cost", "settling_s", "status", "iterations"} <= set(data["servo"][speed][k])
        assert "fixed_cost_worse_pct" in data["servo"][speed]
    assert data["settings"]["num_steps"] == 200 and data["settings"]["quick"] is True
    assert data["thesis"] == R.THESIS
    assert data["figures"] == ["reaching_r1.png", "reaching_r2.png"]
    contents, _ = framework.load_result(out, "reaching")
    assert contents["arrays"]["r1_variable_b_u"].shape == (200, 3)
    assert contents["arrays"]["r2_slow_fixed_b_x"].shape == (201, 6)
    for name in ("reaching_r1.png", "reaching_r2.png"):
        assert (out / name).stat().st_size > 10_000


def test_comparison_rows_have_units_and_the_thesis_values(quick):
    out, res = quick
    rows = {r["quantity"]: r for r in json.loads((out / "reaching.json").read_text())["comparison"]}
    assert rows["R1 fixed_b cost"] == {"quantity": "R1 fixed_b cost", "unit": "rad^2 s",
                                       "ours": res["fixed_b"]["cost"], "thesis": R.THESIS["fixed_b"]["cost"]}
    assert rows["R1 variable_b settling"]["unit"] == "s" and rows["R1 variable_b settling"]["thesis"] == 1.30
    assert rows["R2 slow fixed cost worse"]["unit"] == "%" and rows["R2 slow fixed cost worse"]["thesis"] == 8.7
    # The thesis gives no cost gap for its fast servos and no costs for the slow ones.
    assert rows["R2 fast fixed cost worse"]["thesis"] is None
    assert rows["R2 slow variable_b cost"]["thesis"] is None
    assert all(r["unit"] for r in rows.values())


def test_saved_solutions_replay_to_the_reported_costs(quick):
    out, _ = quick
    costs = framework.replay(out, "reaching")
    assert set(costs) == {"r1_fixed_xi", "r1_fixed_b", "r1_variable_b", "r2_fast_fixed_b",
                          "r2_fast_variable_b", "r2_slow_fixed_b", "r2_slow_variable_b"}
    for key, (replayed, reported) in costs.items():
        assert replayed == pytest.approx(reported, rel=1e-9), key
    # The schemes' costs differ, so replaying one with another's params would fail.
    assert costs["r1_fixed_b"][1] != pytest.approx(costs["r1_variable_b"][1], rel=1e-3)


def test_saved_constant_damping_holds_the_optimal_command(quick):
    """The constant schemes store the applied damping command in their u3 column."""
    out, res = quick
    contents, meta = framework.load_result(out, "reaching")
    sols = contents["solutions"]
    np.testing.assert_array_equal(sols["r1_fixed_b"]["u"][:, 2], res["fixed_b"]["u3"])
    np.testing.assert_array_equal(sols["r2_slow_fixed_b"]["u"][:, 2], res["servo"]["slow"]["fixed_b"]["u3"])
    np.testing.assert_array_equal(sols["r1_fixed_xi"]["u"][:, :2],
                                  np.broadcast_to([tasks.U1_FIXED, tasks.U2_FIXED], (200, 2)))
    assert meta["tasks"]["r2_slow_variable_b"]["task_kwargs"] == {"num_steps": 200, "servo": True,
                                                                  "integrator": "euler"}


def test_quick_experiment_orderings(quick):
    """The thesis' qualitative results: R1 fixed xi = 1 worst, variable damping best (cost
    and settling); R2 variable damping never worse, and its advantage larger with slow
    servos than with fast ones."""
    _, res = quick
    assert res["fixed_xi"]["cost"] > res["fixed_b"]["cost"] > res["variable_b"]["cost"]
    assert res["variable_b"]["settling_s"] < min(res["fixed_xi"]["settling_s"],
                                                 res["fixed_b"]["settling_s"])
    for speed in ("fast", "slow"):
        s = res["servo"][speed]
        assert s["variable_b"]["cost"] <= s["fixed_b"]["cost"]
    slow, fast = res["servo"]["slow"], res["servo"]["fast"]
    assert slow["fixed_cost_worse_pct"] > fast["fixed_cost_worse_pct"]
    # slow servos cost more than ideal ones
    assert slow["variable_b"]["cost"] > fast["variable_b"]["cost"]


def test_r1_envelope_gradient_is_the_slope_of_the_held_scheme_cost(quick):
    """With every command held R1's policy is open loop, so the envelope derivative dJ/du3
    is the slope of the cost of the held commands: check it by central differences."""
    _, res = quick
    u3, N = res["fixed_b"]["u3"], 200
    task = tasks.reaching_task(N)

    def cost(v):
        u = tasks.held_controls(N, tasks.U1_FIXED, tasks.U2_FIXED, v)
        return float(rollout(task.problem, task.x0, u, tasks.r1_params("fixed_b", u3=v), task.durations)[2])

    h = 1e-5
    slope = (cost(u3 + h) - cost(u3 - h)) / (2 * h)
    assert res["fixed_b"]["dJ_du3"] == pytest.approx(slope, rel=1e-6)
    assert abs(slope) > 1e-4  # quick mode's few golden steps stop short of the optimum
