"""A run's files form one result set: replay rebuilds problems only with known task
builders, never with a name read from a file; files of two runs are never read as one; an
interrupted or failed write leaves the previous set; every kind of damage to a saved
result is refused with an error naming the file and the key."""

import dataclasses
import errno
import functools
import json
import os
import re
import shutil
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from output_dirs import unwritable_outs

from vsa_jax import HybridProblem, Phase, io
from vsa_jax.experiments import common
from vsa_jax.experiments import framework as fw
from vsa_jax.ilqr import rollout
from vsa_jax.tasks import Task

N = 6
NAME = "line"


@functools.cache
def line(num_steps: int) -> Task:
    """A point pushed along a line towards params["target"] (a task builder)."""
    phase = Phase(lambda x, u, p: u / p["mass"], num_steps, lambda x, u, p: 1e-2 * u @ u, -3.0, 3.0)
    problem = HybridProblem((phase,), lambda x, p: (x[0] - p["target"]) ** 2, 1, 1)
    return Task(problem, jnp.zeros(1), {"target": jnp.asarray(1.0), "mass": jnp.asarray(1.0)}, jnp.array([1.0]))


LINE = fw.register_task(line)


@dataclasses.dataclass(frozen=True)
class LineSettings:
    """label: which run wrote the files."""

    label: str


def _draw_ok(path):
    with io.atomic_open(path, "wb") as f:
        f.write(b"a figure")


def experiment(label, *, task=LINE, draw=_draw_ok, calls=None):
    """The line experiment: two saved solutions (masses 1 and 2) and one figure."""

    def compute(s, progress):
        if calls is not None:
            calls.append(s.label)
        base = line(N)
        sols = {}
        for mass in (1.0, 2.0):
            params = dict(base.params, mass=jnp.asarray(mass))
            u = jnp.full((N, 1), 0.5)
            x, _, cost = rollout(base.problem, base.x0, u, params, base.durations)
            sols[f"mass_{mass:g}"] = fw.saved_solution(task, {"num_steps": N}, base.x0, np.asarray(u), params,
                                                       base.durations, float(cost), x)
        return fw.ExperimentResult(summary={"label": s.label}, solutions=sols, figures={"line.png": draw})

    return fw.Experiment(name=NAME, settings=lambda quick, seed: LineSettings(label), compute=compute)


def run(out, label, **kw):
    return fw.run(experiment(label, **kw), out, quick=True, show_progress=False)


def snapshot(out):
    """Every file in ``out`` (hidden ones included) with its bytes."""
    return {p.name: p.read_bytes() for p in sorted(Path(out).iterdir())}


def rewrite(out, change_contents=None, change_meta=None):
    """Rewrite the solutions file with its contents or metadata changed (the run id kept)."""
    path = Path(out) / f"{NAME}_solutions.npz"
    contents, meta = io.load(path)
    meta.pop("vsa_jax_version")
    if change_contents:
        change_contents(contents)
    if change_meta:
        change_meta(meta)
    io.save(path, contents, metadata=meta)
    return path


def edit_json(out, change):
    path = Path(out) / f"{NAME}.json"
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))
    return path


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """One complete run's files, copied into each test's folder by ``fresh``."""
    out = tmp_path_factory.mktemp("saved")
    run(out, "first")
    return out


@pytest.fixture
def fresh(saved, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(saved, out)
    return out


# --------------------------------------------------------------------------------------
# Task builders: a registry, never a name from the file
# --------------------------------------------------------------------------------------


def test_a_run_writes_one_run_id_into_its_json_and_solutions_file_and_replays(fresh):
    data = json.loads((fresh / f"{NAME}.json").read_text())
    meta = io.load_metadata(fresh / f"{NAME}_solutions.npz")
    assert re.fullmatch(r"[0-9a-f]{32}", data["run_id"]) and meta["run_id"] == data["run_id"]
    assert data["figures"] == ["line.png"] and data["solutions"]["mass_1"]["task"] == LINE
    assert sorted(p.name for p in fresh.iterdir()) == ["line.json", "line.png", "line_solutions.npz"]
    costs = fw.replay(fresh, NAME)
    for replayed, reported in costs.values():
        assert replayed == pytest.approx(reported, rel=1e-12)
    assert costs["mass_1"][1] != pytest.approx(costs["mass_2"][1], rel=1e-3)


@pytest.mark.parametrize("task", ["os:makedirs", "this:anything"])
def test_a_tampered_builder_name_is_refused_before_anything_is_imported_or_run(fresh, task, capsys):
    target = fresh.parent / "made_by_the_file"
    path = rewrite(fresh, change_meta=lambda m: m["tasks"]["mass_2"].update(task=task,
                                                                             task_kwargs={"name": str(target)}))
    was_imported = "this" in sys.modules
    with pytest.raises(common.ResultFileError) as err:
        fw.replay(fresh, NAME)
    message = str(err.value)
    assert str(path) in message and repr(task) in message and "'mass_2'" in message
    assert "register_task" in message
    contents, meta = fw.load_result(fresh, NAME)  # loading runs nothing either
    assert meta["tasks"]["mass_2"]["task"] == task and set(contents["solutions"]) == {"mass_1", "mass_2"}
    assert not target.exists()
    assert ("this" in sys.modules) == was_imported and "Zen of Python" not in capsys.readouterr().out


def test_saving_a_solution_of_an_unknown_builder_is_refused_before_any_file_is_written(fresh):
    before = snapshot(fresh)
    with pytest.raises(common.ResultFileError, match=r"line: solution 'mass_1': task builder 'm:f' is not"):
        run(fresh, "second", task="m:f")
    assert snapshot(fresh) == before


def test_register_task_names_builders_and_refuses_clashes():
    assert fw.register_task(line) == LINE == f"{__name__}:line"  # again: the same builder
    assert fw.task_builder(LINE) is line
    assert fw.register_task(line, "my_tasks:line") == "my_tasks:line"
    with pytest.raises(ValueError, match="'my_tasks:line' is already registered"):
        fw.register_task(lambda num_steps: line(num_steps), "my_tasks:line")
    with pytest.raises(ValueError, match="is a task of the project"):
        fw.register_task(line, fw.PROJECT_TASKS[0])
    with pytest.raises(TypeError, match="builder must be callable"):
        fw.register_task("vsa_jax.tasks.hopper:cycle")
    with pytest.raises(TypeError, match="name must be a non-empty str"):
        fw.register_task(line, "")


def test_every_task_the_experiments_name_is_a_project_task():
    """The experiments' saved solutions (and the files they wrote before) name these."""
    names = set()
    for source in Path(fw.__file__).parent.glob("*.py"):
        names |= set(re.findall(r'"(vsa_jax\.tasks\.[a-z_]+:[a-z_]+)"', source.read_text()))
    assert names == set(fw.PROJECT_TASKS)
    for name in fw.PROJECT_TASKS:
        module, _, function = name.partition(":")
        assert fw.task_builder(name) is getattr(sys.modules[module], function)


def test_task_kwargs_the_builder_does_not_take_are_refused_before_it_is_called(fresh):
    path = rewrite(fresh, change_meta=lambda m: m["tasks"]["mass_1"].update(task_kwargs={"steps": 3}))
    with pytest.raises(common.ResultFileError, match=r"solution 'mass_1': task_kwargs \{'steps': 3\} do not fit") \
            as err:
        fw.replay(fresh, NAME)
    assert str(path) in str(err.value)


# --------------------------------------------------------------------------------------
# One run, one result set
# --------------------------------------------------------------------------------------


def _enospc(*_args, **_kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


def _ctrl_c(*_args, **_kwargs):
    raise KeyboardInterrupt


@pytest.mark.parametrize("where", ["solutions", "figure", "json"])
@pytest.mark.parametrize("fault", [_enospc, _ctrl_c], ids=["disk full", "ctrl-c"])
def test_a_rewrite_stopped_while_writing_leaves_the_previous_set(fresh, monkeypatch, where, fault):
    before = snapshot(fresh)
    draw = _draw_ok
    if where == "solutions":
        monkeypatch.setattr(fw, "save_result", fault)
    elif where == "json":
        monkeypatch.setattr(fw, "write_json", fault)
    else:
        draw = fault
    expected = KeyboardInterrupt if fault is _ctrl_c else OSError
    with pytest.raises(expected):
        run(fresh, "second", draw=draw)
    assert snapshot(fresh) == before  # no new file, no hidden folder left, the old set as it was
    assert json.loads((fresh / f"{NAME}.json").read_text())["label"] == "first"
    assert fw.load_result(fresh, NAME)[1]["run_id"] == json.loads(before["line.json"])["run_id"]


def test_a_rewrite_stopped_while_moving_the_files_in_is_refused_as_incomplete(fresh, monkeypatch):
    moved = []
    real_replace = os.replace

    def replace(src, dst):  # Ctrl-C after the solutions file, before the JSON, moved in
        if Path(dst) == fresh / f"{NAME}.json":
            raise KeyboardInterrupt
        moved.append(Path(dst).name)
        real_replace(src, dst)

    monkeypatch.setattr(common.os, "replace", replace)
    with pytest.raises(KeyboardInterrupt):
        run(fresh, "second")
    monkeypatch.undo()
    assert "line_solutions.npz" in moved and not (fresh / f"{NAME}.json").exists()
    assert not [p for p in fresh.iterdir() if p.name.startswith(".")]
    for read in (fw.load_result, fw.replay):
        with pytest.raises(common.ResultFileError, match="line.json: missing beside .*line_solutions.npz: the run "
                                                         "that wrote line_solutions.npz did not finish"):
            read(fresh, NAME)


def test_files_of_two_runs_side_by_side_are_refused(fresh):
    old_json = (fresh / f"{NAME}.json").read_bytes()
    old_id = json.loads(old_json)["run_id"]
    run(fresh, "second")
    new_id = json.loads((fresh / f"{NAME}.json").read_text())["run_id"]
    assert new_id != old_id and fw.load_result(fresh, NAME)[1]["run_id"] == new_id
    (fresh / f"{NAME}.json").write_bytes(old_json)  # the previous run's JSON beside the new solutions
    for read in (fw.load_result, fw.replay):
        with pytest.raises(common.ResultFileError) as err:
            read(fresh, NAME)
        message = str(err.value)
        assert "files of two different runs" in message and new_id in message and old_id in message
        assert str(fresh / "line_solutions.npz") in message and str(fresh / "line.json") in message
    edit_json(fresh, lambda d: d.pop("run_id"))  # a JSON written before run ids existed
    with pytest.raises(common.ResultFileError, match="without a run id"):
        fw.replay(fresh, NAME)


def test_a_set_written_before_run_ids_still_loads_and_replays(fresh):
    rewrite(fresh, change_meta=lambda m: m.pop("run_id"))
    edit_json(fresh, lambda d: d.pop("run_id"))
    for replayed, reported in fw.replay(fresh, NAME).values():
        assert replayed == pytest.approx(reported, rel=1e-12)


def test_run_checks_its_output_directory_before_computing(tmp_path):
    calls = []
    for out in unwritable_outs(tmp_path):
        with pytest.raises(OSError, match=f"cannot write the results of 'line' to {re.escape(str(out))}: "):
            run(out, "never", calls=calls)
    assert calls == []


# --------------------------------------------------------------------------------------
# Damaged files: an error naming the file and the key
# --------------------------------------------------------------------------------------


def _set_nan_mass(contents):
    contents["solutions"]["mass_2"]["params"]["mass"] = np.array(np.nan)


def _drop_u(contents):
    del contents["solutions"]["mass_1"]["u"]


def _u_as_text(contents):
    contents["solutions"]["mass_1"]["u"] = "0.5"


DAMAGED_NPZ = {
    "task missing": (None, lambda m: m["tasks"].pop("mass_2"),
                     r"solution 'mass_2' has no entry in metadata\['tasks'\]"),
    "tasks of the wrong type": (None, lambda m: m.update(tasks=list(m["tasks"])),
                                r"metadata\['tasks'\] must be an object \(solution -> task\), got list"),
    "no tasks": (None, lambda m: m.pop("tasks"), r"metadata\['tasks'\] must be an object .*got nothing"),
    "entry without kwargs": (None, lambda m: m["tasks"]["mass_1"].pop("task_kwargs"),
                             r"metadata\['tasks'\]\['mass_1'\] has no 'task_kwargs'"),
    "builder of the wrong type": (None, lambda m: m["tasks"]["mass_1"].update(task=3),
                                  r"metadata\['tasks'\]\['mass_1'\]\['task'\] must be str, got int"),
    "array missing": (_drop_u, None, r"solutions\['mass_1'\] has no 'u'"),
    "array of the wrong type": (_u_as_text, None, r"solutions\['mass_1'\]\['u'\] must be a real array, got str"),
    "solution missing": (lambda c: c["solutions"].pop("mass_1"), None,
                         r"metadata\['tasks'\] names solution 'mass_1', which the file does not hold"),
    "NaN parameter": (_set_nan_mass, None, r"solutions\['mass_2'\]\['params'\]\['mass'\] holds NaN or inf"),
}


@pytest.mark.parametrize("damage", DAMAGED_NPZ)
def test_a_damaged_solutions_file_is_refused_naming_the_file_and_the_key(fresh, damage):
    change_contents, change_meta, expected = DAMAGED_NPZ[damage]
    path = rewrite(fresh, change_contents, change_meta)
    with pytest.raises(common.ResultFileError, match=expected) as err:
        fw.replay(fresh, NAME)
    assert str(err.value).startswith(f"{path}: ")


DAMAGED_JSON = {
    "no solutions": (lambda d: d.pop("solutions"), r"'solutions' must be an object \(solution -> cost\), got nothing"),
    "an entry missing": (lambda d: d["solutions"].pop("mass_2"), r"'solutions' has no entry 'mass_2' with a 'cost'"),
    "a cost of the wrong type": (lambda d: d["solutions"]["mass_1"].update(cost="2.9"),
                                 r"solutions\['mass_1'\]\['cost'\] must be a number, got str"),
}


@pytest.mark.parametrize("damage", DAMAGED_JSON)
def test_a_damaged_json_is_refused_naming_the_file_and_the_key(fresh, damage):
    change, expected = DAMAGED_JSON[damage]
    path = edit_json(fresh, change)
    with pytest.raises(common.ResultFileError, match=expected) as err:
        fw.replay(fresh, NAME)
    assert str(err.value).startswith(f"{path}: ")


@pytest.mark.parametrize("damage", ["truncated", "a list", "binary"])
def test_a_json_that_is_no_result_object_is_refused_naming_the_file(fresh, damage):
    path = fresh / f"{NAME}.json"
    text = path.read_bytes()
    path.write_bytes({"truncated": text[: len(text) // 2], "a list": b"[1, 2]", "binary": b"\xff\xfe\x00"}[damage])
    expected = {"truncated": r"not valid JSON \(.* at line \d+, column \d+\): the file is damaged or truncated",
                "a list": "holds a JSON list, not the object of a result file", "binary": "not UTF-8 text"}[damage]
    for read in (fw.load_result, fw.replay):
        with pytest.raises(common.ResultFileError, match=expected) as err:
            read(fresh, NAME)
        assert str(err.value).startswith(f"{path}: ")


def test_a_reported_cost_written_as_null_replays_against_nan(fresh):
    edit_json(fresh, lambda d: d["solutions"]["mass_1"].update(cost=None))
    replayed, reported = fw.replay(fresh, NAME)["mass_1"]
    assert np.isnan(reported) and np.isfinite(replayed)
