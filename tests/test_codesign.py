"""MACCEPA co-design (``vsa-bench codesign``), quick settings: result contract, the
re-solved design is no worse than the thesis' one, the implicit gradient of the optimal
cost matches finite differences, figures and solutions are written and replay."""

import json
import math

import numpy as np
import pytest

from vsa_jax.experiments import codesign, framework

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("codesign")
    return out, codesign.run(out, quick=True)


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def test_json_contract(quick):
    out, res = quick
    data = json.loads((out / "codesign.json").read_text())
    assert data.keys() == res.keys()
    assert {"design_names", "initial", "final", "history", "range", "gradient_check", "thesis", "comparison",
            "solutions"} <= data.keys()
    assert data["settings"]["solves"] > 0 and data["settings"]["first_point_s"] > 0
    names = data["design_names"]
    assert names == list(codesign.DESIGN_NAMES) and all(isinstance(n, str) for n in names)
    for key in ("initial", "final"):
        assert {"design", "cost", "T"} <= data[key].keys()
        assert len(data[key]["design"]) == len(names) and all(map(_number, data[key]["design"]))
        assert _number(data[key]["cost"]) and _number(data[key]["T"])
    assert _number(data["final"]["cost_resolved"])
    assert data["history"] and data["history"][0]["iteration"] == 0
    for row in data["history"]:
        assert {"iteration", "design", "cost"} <= row.keys()
        assert isinstance(row["iteration"], int) and _number(row["cost"])
        assert len(row["design"]) == len(names)
    assert len(data["range"]) == 3
    for row in data["range"]:
        assert {"d_R", "cost_initial", "cost_final"} <= row.keys()
        assert all(_number(row[k]) for k in ("d_R", "cost_initial", "cost_final"))
        assert 0.38 - 1e-9 <= row["d_R"] <= 0.58 + 1e-9
    assert {"ad", "fd", "rel_err"} <= data["gradient_check"].keys()
    assert all(_number(data["gradient_check"][k]) for k in ("ad", "fd", "rel_err"))


def test_design_improves_within_bounds(quick):
    _, res = quick
    ini, fin = res["initial"], res["final"]
    # the thesis' design is the starting point, solved at its own optimal T
    np.testing.assert_allclose(ini["design"], codesign.thesis_design())
    assert 0.7 < ini["T"] < 0.9 and ini["cost"] < 4.0
    # the co-designed MACCEPA, re-solved from the same initial guesses, is no worse
    assert fin["cost_resolved"] <= ini["cost"]
    assert fin["status_resolved"] == 1  # converged
    lo, hi = np.array(res["design_bounds"]).T
    assert np.all(np.asarray(fin["design"]) >= lo * (1 - 1e-12))
    assert np.all(np.asarray(fin["design"]) <= hi * (1 + 1e-12))
    # the accepted path never increases the optimal cost
    costs = [h["cost"] for h in res["history"]]
    assert np.all(np.diff(costs) <= 1e-12)


def test_gradient_matches_finite_differences(quick):
    _, res = quick
    g = res["gradient_check"]
    assert g["ad"] != 0.0 and np.sign(g["ad"]) == np.sign(g["fd"])
    assert g["rel_err"] < 1e-4


def test_comparison_rows_have_units_and_the_thesis_values(quick):
    _, res = quick
    rows = {r["quantity"]: r for r in res["comparison"]}
    row = rows["J* of the thesis' design at its optimal T"]
    assert row["ours"] == res["initial"]["cost"] and row["thesis"] == codesign.THESIS["swing"]["cost"]
    assert rows["T of the thesis' design"]["unit"] == "s"
    assert rows["T of the thesis' design"]["thesis"] == codesign.THESIS["swing"]["T"]
    for name, unit in zip(codesign.DESIGN_NAMES, codesign.DESIGN_UNITS):
        assert rows[f"co-designed {name}"]["unit"] == unit
        assert rows[f"co-designed {name}"]["thesis"] == codesign.THESIS["design"][name]
    # THESIS holds Table 4.1, which is the model's default MACCEPA
    table_4_1 = [codesign.THESIS["design"][n] for n in codesign.DESIGN_NAMES]
    np.testing.assert_array_equal(codesign.thesis_design(), table_4_1)
    assert all(r["unit"] in ("", "s", "m", "N/m") for r in rows.values())


def test_files(quick):
    out, res = quick
    pngs = sorted(out.glob("codesign*.png"))
    assert {p.name for p in pngs} == {"codesign_history.png", "codesign_profiles.png", "codesign_range.png"}
    for p in pngs:
        assert p.read_bytes()[:8] == PNG
    contents, meta = framework.load_result(out, "codesign")
    assert meta["experiment"] == "codesign"
    N = res["settings"]["num_steps"]
    for key in ("initial", "final"):
        sol = contents["solutions"][key]
        assert sol["u"].shape == (N, 2) and sol["x"].shape == (N + 1, 8)
    np.testing.assert_allclose(contents["arrays"]["final_design"], res["final"]["design"])
    assert res["solutions"]["final"]["cost"] == res["final"]["cost_resolved"]
    assert res["solutions"]["initial"]["cost"] == res["initial"]["cost"]


def test_saved_solutions_replay_to_the_reported_costs(quick):
    out, res = quick
    costs = framework.replay(out, "codesign")
    ranges = {f"range_{key}_d{d:.2f}" for key in ("initial", "final") for d in res["settings"]["range_d_R"]}
    assert set(costs) == {"initial", "final"} | ranges
    for key, (replayed, reported) in costs.items():
        assert replayed == pytest.approx(reported, rel=1e-9), key
    for row in res["range"]:
        for key in ("initial", "final"):
            assert costs[f"range_{key}_d{row['d_R']:.2f}"][1] == row[f"cost_{key}"]
    # each swing is saved with its own robot: the co-designed MACCEPA for "final"
    contents, _ = framework.load_result(out, "codesign")
    maccepa = contents["solutions"]["final"]["params"]["robot"][0].maccepa
    np.testing.assert_allclose([float(getattr(maccepa, n)) for n in codesign.DESIGN_NAMES], res["final"]["design"],
                               rtol=1e-14)
