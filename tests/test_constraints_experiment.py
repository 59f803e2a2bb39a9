"""The constraints experiment (``vsa-bench constraints``) in quick mode: the row contract,
the grasp held to 1e-6 m by the constrained plans, active motor limits, the implicit
gradient through the constraints against finite differences, figures, and the saved
solutions replaying to their costs."""

import json
import math

import numpy as np
import pytest

from vsa_jax import cli
from vsa_jax.experiments import constraints, framework

ROW_KEYS = {"name", "constraint", "shooting", "iterations", "solve_s", "cost", "constraint_violation", "miss_m"}


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("constraints")
    return out, constraints.run(out, quick=True)


def _row(res, name, constraint, shooting, start=None) -> dict:
    """The one row of ``name`` solved with ``constraint`` and ``shooting`` (from ``start``)."""
    found = [r for r in res["rows"] if (r["name"], r["constraint"], r["shooting"]) == (name, constraint, shooting)
             and start in (None, r["start"])]
    assert len(found) == 1, (name, constraint, shooting, start)
    return found[0]


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def test_json_rows_and_files(quick):
    out, res = quick
    on_disk = json.loads((out / "constraints.json").read_text())
    assert on_disk.keys() == res.keys()
    assert {"rows", "gradient_check", "codesign", "settings", "comparison", "solutions"} <= res.keys()
    assert sorted(p.name for p in out.glob("constraints*.png")) == sorted(
        ["constraints_grasp.png", "constraints_motor_limits.png", "constraints_swing_equality.png"])
    assert (out / "constraints_solutions.npz").exists()
    assert len(res["rows"]) == 13
    for r in res["rows"]:
        assert ROW_KEYS <= r.keys(), r["name"]
        assert all(_number(r[k]) for k in ROW_KEYS - {"name", "constraint", "shooting"}), r
        assert r["constraint"] in ("penalty", "equality", "equality+inequality")
        assert r["shooting"] in ("single", "multiple")
        assert r["status"] in {"converged", "max_iter", "infeasible", "stalled", "regularisation_limit"}
    shootings = {(r["name"], r["constraint"], r["shooting"]) for r in res["rows"]}
    assert {("swing", "penalty", "multiple"), ("swing", "equality", "multiple")} <= shootings
    assert res["settings"]["quick"] is True and res["settings"]["swing_steps"] == 100


def test_constrained_plans_grasp_the_bar(quick):
    _, res = quick
    for r in res["rows"]:
        if r["constraint"] == "penalty":
            assert r["constraint_violation"] == 0.0
            assert 1e-4 < r["miss_m"] < 0.02, r  # a soft target: missed by millimetres
        elif "rho0" not in r["name"]:  # the penalty_init study's rows may fail: their status says how
            assert r["status"] == "converged", r
            assert r["miss_m"] < constraints.MISS_TOL and r["constraint_violation"] <= 1e-8, r
    pen, eq = _row(res, "swing", "penalty", "single"), _row(res, "swing", "equality", "single")
    ms = _row(res, "swing", "equality", "multiple")
    assert pen["status"] == "converged" and pen["T"] == pytest.approx(res["settings"]["swing_T"])
    # the exact grasp costs more than the penalty's near miss, and is the same optimum in
    # single and multiple shooting (the state guess is no trajectory: its defects closed)
    assert eq["cost"] > pen["cost"]
    assert ms["cost"] == pytest.approx(eq["cost"], rel=1e-6) and ms["max_gap"] == 0.0
    three = [r for r in res["rows"] if r["name"] == "multiphase"]
    assert len(three) == 3 and all(len(r["misses_m"]) == 3 for r in three)
    first = _row(res, "multiphase", "penalty", "single", "R8 sequential plan")
    again = _row(res, "multiphase", "penalty", "single", "constrained plan")
    assert first["status"] == "converged" and again["status"] == "converged"
    T_f = sum(res["settings"]["multiphase_durations"])
    assert _row(res, "multiphase", "equality", "single")["T"] == pytest.approx(T_f)


def test_motor_limits_are_active(quick):
    _, res = quick
    free = _row(res, "swing", "equality", "single")
    limited = [r for r in res["rows"] if r["constraint"] == "equality+inequality" and "rho0" not in r["name"]]
    assert [r["name"] for r in limited] == [f"swing, {n} motor limits" for n, _, _ in res["settings"]["limits"]]
    for r in limited:
        assert r["status"] == "converged"
        assert r["active_steps"]["qm1"] > 0 and r["active_steps"]["qm2"] > 0
        for name in ("qm1", "qm2"):
            assert r["limit_details"][name]["max_g_rad"] <= 1e-8
        assert r["cost"] > free["cost"]  # limits the optimum uses cost something
    assert limited[1]["cost"] > limited[0]["cost"]  # tighter costs more


def test_gradient_through_constraints_matches_finite_differences(quick):
    _, res = quick
    g = res["gradient_check"]
    assert g["equality_point"]["status"] == "converged" and g["limits_point"]["status"] == "converged"
    assert [c["variable"] for c in g["equality"]] == list(constraints.GRADIENT_VARIABLES)
    assert [c["variable"] for c in g["limits"]] == ["kappa_s", "T"]
    assert sum(v["active_steps"] for v in g["limits_active"].values()) > 0
    for c in g["equality"] + g["limits"]:
        assert c["ad"] != 0.0 and np.sign(c["ad"]) == np.sign(c["fd"]), c
        assert c["rel_err"] < 1e-4, c
    cd = res["codesign"]
    assert cd["final"]["cost"] <= cd["initial"]["cost"]
    assert cd["resolved"]["status"] == "converged" and cd["resolved"]["miss_m"] < constraints.MISS_TOL


def test_solutions_replay_to_their_costs(quick):
    out, res = quick
    costs = framework.replay(out, "constraints")
    assert len(costs) == len(res["rows"])
    for key, (replayed, reported) in costs.items():
        assert replayed == pytest.approx(reported, rel=1e-9), key
    reported = sorted(r["cost"] for r in res["rows"])
    assert sorted(c for _, c in costs.values()) == pytest.approx(reported, rel=1e-12)


def test_registered_in_the_cli():
    entry = cli.EXPERIMENTS["constraints"]
    assert entry.module == "vsa_jax.experiments.constraints" and "--quick" in entry.run_time
