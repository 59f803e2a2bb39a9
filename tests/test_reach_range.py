"""R5, the reach-range map (quick settings): the result contract, the reach interval, saved
solutions that replay to the reported costs, and the sweep split over two processes."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from vsa_jax import cli, distributed
from vsa_jax.experiments import framework, reach_range
from vsa_jax.tasks import brachiation as bt

MODES = ("variable", "fixed_stiffness")
QUICK_TARGETS = (0.44, 0.46, 0.48)  # 0.46 m and one 2 cm step each way


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("reach_range")
    return out, reach_range.run(out, quick=True)


def test_reach_range_quick(quick):
    out, res = quick
    on_disk = json.loads((out / "reach_range.json").read_text())
    assert on_disk.keys() == res.keys() and (out / "reach_range.png").stat().st_size > 0
    assert {"variable", "fixed_stiffness", "settings", "thesis", "comparison", "solutions"} <= res.keys()
    for k in MODES:
        assert {"min_m", "max_m", "targets"} <= res[k].keys()
        assert [t["d_R"] for t in res[k]["targets"]] == list(QUICK_TARGETS)
        assert all({"d_R", "T", "cost", "miss_m"} <= t.keys() for t in res[k]["targets"])
        # the nominal bar 0.46 m is reached in both modes
        assert res[k]["min_m"] <= 0.46 <= res[k]["max_m"]
    assert all(0.0 <= t["u2"] <= np.pi / 2 for t in res["fixed_stiffness"]["targets"])
    assert res["settings"]["processes"] == 1 and res["settings"]["wall_time_s"] > 0


def test_comparison_rows_have_units_and_the_thesis_values(quick):
    _, res = quick
    rows = {r["quantity"]: r for r in res["comparison"]}
    assert len(rows) == 4 and all(r["unit"] == "m" for r in rows.values())
    assert rows["R5 variable stiffness: max reachable d_R"]["thesis"] == reach_range.THESIS["variable"]["max_m"]
    assert rows["R5 constant stiffness: min reachable d_R"]["thesis"] == reach_range.THESIS["fixed_stiffness"]["min_m"]
    assert rows["R5 constant stiffness: min reachable d_R"]["ours"] == res["fixed_stiffness"]["min_m"]


def test_saved_solutions_replay_to_the_reported_costs(quick):
    out, res = quick
    costs = framework.replay(out, "reach_range")
    assert set(costs) == {f"{m}_d{d:.2f}" for m in MODES for d in QUICK_TARGETS}
    for key, (replayed, reported) in costs.items():
        assert replayed == pytest.approx(reported, rel=1e-9), key
    for m in MODES:  # the JSON's targets are the saved solutions
        assert [costs[f"{m}_d{t['d_R']:.2f}"][1] for t in res[m]["targets"]] == [t["cost"] for t in res[m]["targets"]]
    # A constant pre-tension is saved as the command that was applied.
    contents, _ = framework.load_result(out, "reach_range")
    for t in res["fixed_stiffness"]["targets"]:
        sol = contents["solutions"][f"fixed_stiffness_d{t['d_R']:.2f}"]
        np.testing.assert_array_equal(sol["u"][:, 1], t["u2"])
        assert float(sol["params"]["u2"]) == t["u2"]


def test_reach_interval_is_contiguous():
    rows = [{"d_R": d, "miss_m": m} for d, m in
            [(0.40, 0.002), (0.41, 0.02), (0.42, 0.001), (0.43, 0.001), (0.44, 0.003), (0.45, 0.05)]]
    assert bt.reach_interval(rows, 0.43) == (0.42, 0.44)
    assert bt.reach_interval(rows, 0.45) == (None, None)


@pytest.mark.slow
def test_two_processes_give_the_single_process_sweep(quick, tmp_path):
    """``vsa-bench reach-range --processes 2``: each process solves one mode; process 0
    writes the whole sweep, equal to the one-process run."""
    one = quick[1]
    env = dict(os.environ, VSA_JAX_CACHE=os.environ.get("JAX_COMPILATION_CACHE_DIR", ""))
    done = subprocess.run([sys.executable, "-m", "vsa_jax.cli", "reach-range", "--quick", "--processes", "2",
                           "--out", str(tmp_path)], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "R5 variable stiffness: max reachable d_R (m)" in done.stdout and "2 processes" in done.stdout
    res = json.loads((tmp_path / "reach_range.json").read_text())
    assert res["settings"]["processes"] == 2 and res["settings"]["wall_time_s"] > 0
    for k in MODES:
        assert (res[k]["min_m"], res[k]["max_m"]) == (one[k]["min_m"], one[k]["max_m"])
        got, want = res[k]["targets"], one[k]["targets"]
        assert [t["d_R"] for t in got] == [t["d_R"] for t in want]
        for key in want[0]:  # the same solves: T and J to the last bits, the miss to rounding
            np.testing.assert_allclose([t[key] for t in got], [t[key] for t in want], rtol=1e-12, err_msg=key)
    assert res["solutions"] == one["solutions"]
    for replayed, reported in framework.replay(tmp_path, "reach_range").values():
        assert replayed == pytest.approx(reported, rel=1e-9)


def test_processes_apply_to_the_reach_range_only():
    for argv in (["swing", "--processes", "2"], ["all", "--processes", "2"], ["reach-range", "--processes", "0"]):
        with pytest.raises(SystemExit) as exit_:
            cli.main(argv)
        assert exit_.value.code == 2, argv


def test_chains_split_into_one_mode_per_process_for_two(monkeypatch):
    """With two processes each solves one mode (so each compiles only its own programs)."""
    calls = []
    monkeypatch.setattr(reach_range, "solve_chains",
                        lambda s, sw, chains, progress: calls.append(chains) or ({}, {}))
    monkeypatch.setattr(distributed, "allgather_objects", lambda obj: [obj])
    monkeypatch.setattr(reach_range.jax, "process_count", lambda: 2)
    for index in (0, 1):
        monkeypatch.setattr(reach_range.jax, "process_index", lambda: index)
        with pytest.raises(KeyError):  # the other process's chains are missing here
            reach_range.sweep(None, None, None)
    assert calls == [(("variable", 1), ("variable", -1)), (("fixed_stiffness", 1), ("fixed_stiffness", -1))]
