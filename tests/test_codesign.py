"""MACCEPA co-design (``vsa-bench codesign``), quick settings: result contract, the
re-solved design is no worse than the thesis' one, the implicit gradient of the optimal
cost matches finite differences, figures and solutions are written."""

import json
import math

import numpy as np
import pytest

from vsa_jax import io
from vsa_jax.experiments import codesign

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
    assert {"design_names", "initial", "final", "history", "range", "gradient_check"} <= data.keys()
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


def test_files(quick):
    out, res = quick
    pngs = sorted(out.glob("codesign*.png"))
    assert {p.name for p in pngs} >= {"codesign_history.png", "codesign_profiles.png"}
    for p in pngs:
        assert p.read_bytes()[:8] == PNG
    sols, meta = io.load(out / "codesign_solutions.npz")
    assert meta["experiment"] == "codesign"
    N = res["settings"]["num_steps"]
    for key in ("initial", "final"):
        assert sols[key].u.shape == (N, 2) and sols[key].x.shape == (N + 1, 8)
    np.testing.assert_allclose(float(sols["final"].cost), res["final"]["cost_resolved"])
