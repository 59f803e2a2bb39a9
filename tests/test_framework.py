"""The experiment framework: files written, settings and records in the JSON, thesis values
from one source, saved solutions and their replay, progress."""

import dataclasses
import functools
import io as stdio
import json

import jax.numpy as jnp
import numpy as np
import pytest

from vsa_jax import HybridProblem, ILQROptions, Phase, solve
from vsa_jax.experiments import framework as fw
from vsa_jax.tasks import Task

N = 40


@functools.cache
def pendulum(num_steps: int) -> Task:
    """A torque-limited pendulum swing towards params["target"] (a task builder)."""

    def f(x, u, p):
        return jnp.array([x[1], -9.81 * jnp.sin(x[0]) + u[0] / p["mass"]])

    phase = Phase(f, num_steps, lambda x, u, p: 1e-2 * u @ u, -3.0, 3.0)
    problem = HybridProblem((phase,), lambda x, p: 50.0 * (x[0] - p["target"]) ** 2 + x[1] ** 2, 2, 1)
    return Task(problem, jnp.zeros(2), {"target": jnp.asarray(1.0), "mass": jnp.asarray(1.0)}, jnp.array([1.0]))


PENDULUM = fw.register_task(pendulum)

THESIS = {"cost": 0.5}


@dataclasses.dataclass(frozen=True)
class DemoSettings:
    """num_steps: steps of the swing. seed: recorded. label: a derived field."""

    num_steps: int
    seed: int = 0
    label: str = dataclasses.field(init=False)

    def __post_init__(self):
        object.__setattr__(self, "label", f"N = {self.num_steps}")


def _settings(quick, seed):
    return DemoSettings(N if quick else 2 * N, seed)


def _compute(s, progress):
    task = pendulum(s.num_steps)
    sols = {}
    for mass in progress.bar([1.0, 2.0], "masses"):
        params = dict(task.params, mass=jnp.asarray(mass))
        sol = solve(task.problem, task.x0, jnp.zeros((s.num_steps, 1)), params, task.durations,
                    options=ILQROptions(max_iter=50))
        sols[f"mass_{mass:g}"] = fw.saved_solution(PENDULUM, {"num_steps": s.num_steps},
                                                   task.x0, sol, params)
        progress.write(f"mass {mass}: J = {float(sol.cost):.4f}")
    cost = sols["mass_1"].cost

    def draw(path):
        import matplotlib.pyplot as plt

        from vsa_jax.plotting import save_figure

        fig, ax = plt.subplots()
        ax.plot(np.asarray(sols["mass_1"].x)[:, 0], label="q")
        ax.set(title="pendulum", xlabel="step", ylabel="q (rad)")
        ax.legend()
        save_figure(fig, path)

    return fw.ExperimentResult(summary={"cost": cost},
                               comparison=(fw.Quantity("J", cost, THESIS["cost"]),
                                           fw.Quantity("T", 1.0, None, "s")),
                               solutions=sols, arrays={"extra": np.arange(3.0)},
                               figures={"demo_pendulum.png": draw}, records={"solves": len(sols)})


DEMO = fw.Experiment(name="demo", settings=_settings, compute=_compute,
                     thesis=THESIS)


def test_run_writes_json_solutions_figures_and_replays(tmp_path, capsys):
    data = fw.run(DEMO, tmp_path, quick=True, seed=3)
    on_disk = json.loads((tmp_path / "demo.json").read_text())
    # The settings' fields in their order (derived ones too), the records, quick and the times.
    assert list(on_disk["settings"]) == ["num_steps", "seed", "label", "solves", "quick", "wall_time_s",
                                         "compile_time_s"]
    assert on_disk["settings"]["num_steps"] == N and on_disk["settings"]["seed"] == 3
    assert on_disk["settings"]["label"] == f"N = {N}" and on_disk["settings"]["solves"] == 2
    assert on_disk["settings"]["quick"] is True and on_disk["settings"]["wall_time_s"] > 0
    assert on_disk["thesis"] == THESIS and on_disk["cost"] == pytest.approx(data["cost"])
    assert on_disk["comparison"][0] == {"quantity": "J", "unit": "", "ours": data["cost"], "thesis": 0.5}
    assert on_disk["figures"] == ["demo_pendulum.png"] and (tmp_path / "demo_pendulum.png").stat().st_size > 0
    contents, meta = fw.load_result(tmp_path, "demo")
    assert set(contents["solutions"]) == {"mass_1", "mass_2"}
    np.testing.assert_array_equal(contents["arrays"]["extra"], np.arange(3.0))
    assert meta["tasks"]["mass_2"]["task_kwargs"] == {"num_steps": N}
    costs = fw.replay(tmp_path, "demo")
    for key, (replayed, reported) in costs.items():
        assert replayed == pytest.approx(reported, rel=1e-9), key
    # The two masses give different costs, so a replay with the wrong params would fail.
    assert costs["mass_1"][1] != pytest.approx(costs["mass_2"][1], rel=1e-3)
    out = capsys.readouterr()
    assert "mass 1.0: J =" in out.out and "T (s)" in out.out and "thesis" in out.out


def test_replay_detects_a_solution_saved_without_what_was_applied(tmp_path):
    """A saved control that is not what produced the reported cost must not replay to it."""
    fw.run(DEMO, tmp_path, quick=True, show_progress=False)
    contents, meta = fw.load_result(tmp_path, "demo")
    contents["solutions"]["mass_1"]["u"] = contents["solutions"]["mass_1"]["u"] * 0.0
    from vsa_jax import io

    io.save(tmp_path / "demo_solutions.npz", contents, metadata=meta)
    replayed, reported = fw.replay(tmp_path, "demo")["mass_1"]
    assert replayed != pytest.approx(reported, rel=1e-3)


def test_settings_must_be_a_dataclass_and_nest_as_dicts(tmp_path):
    @dataclasses.dataclass(frozen=True)
    class Inner:
        a: int = 1
        b: tuple = (2.0, 3.0)

    @dataclasses.dataclass(frozen=True)
    class Outer:
        inner: Inner = Inner()
        name: str = "x"

    assert fw.settings_dict(Outer()) == {"inner": {"a": 1, "b": (2.0, 3.0)}, "name": "x"}
    with pytest.raises(TypeError, match="dataclass instance"):
        fw.settings_dict({"num_steps": N})
    with pytest.raises(TypeError, match="dataclass instance"):
        fw.settings_dict(Outer)
    old_style = fw.Experiment(name="old", settings=lambda quick, seed: {"num_steps": N}, compute=_compute)
    with pytest.raises(TypeError, match="dataclass instance"):
        fw.run(old_style, tmp_path, quick=True, show_progress=False)


def test_saved_solution_takes_a_solution_or_its_controls():
    task = pendulum(N)
    sol = solve(task.problem, task.x0, jnp.zeros((N, 1)), task.params, task.durations,
                options=ILQROptions(max_iter=5))
    saved = fw.saved_solution(PENDULUM, {"num_steps": N}, task.x0, sol, task.params)
    assert PENDULUM == f"{__name__}:pendulum" and saved.task == PENDULUM and saved.task_kwargs == {"num_steps": N}
    assert saved.u is sol.u and saved.x is sol.x and saved.cost == float(sol.cost)
    assert saved.durations.dtype == np.float64 and saved.durations.tolist() == np.asarray(sol.durations).tolist()
    # What was applied instead of the solution's own: controls, durations, cost and states as given.
    applied = fw.saved_solution("m:f", {}, task.x0, np.ones((N, 1)), task.params, 2.0, 1.5, sol.x)
    assert applied.durations.tolist() == [2.0] and applied.cost == 1.5 and applied.x is sol.x
    np.testing.assert_array_equal(applied.u, np.ones((N, 1)))
    assert fw.saved_solution("m:f", {}, task.x0, sol, task.params, cost=0.25).cost == 0.25
    with pytest.raises(TypeError, match="durations and cost"):
        fw.saved_solution("m:f", {}, task.x0, np.ones((N, 1)), task.params)


def test_progress_off_a_terminal_prints_one_line_per_stage_with_compile_time():
    stream = stdio.StringIO()
    with fw.Progress(stream=stream) as progress:
        with progress.stage("outer"):
            for _ in progress.bar(range(3), "inner"):
                pass
            tick = progress.callback("outer iterations")
            tick()
            tick()
    lines = stream.getvalue().splitlines()
    assert lines[0].startswith("  inner: ") and lines[-1].startswith("outer: ") and "compile" in lines[-1]
    assert len(lines) == 2 and "\r" not in stream.getvalue()


def test_progress_on_a_terminal_redraws_one_status_line():
    class Tty(stdio.StringIO):
        def isatty(self):
            return True

    stream = Tty()
    with fw.Progress(stream=stream) as progress:
        with progress.stage("outer"):
            for _ in progress.bar(range(2), "inner"):
                progress.write("a printed line")
    text = stream.getvalue()
    assert "\r\x1b[K" in text and "outer > inner 1/2" in text


def test_disabled_progress_prints_nothing():
    stream = stdio.StringIO()
    with fw.Progress(enabled=False, stream=stream) as progress:
        with progress.stage("x"):
            list(progress.bar(range(2), "y"))
    assert stream.getvalue() == ""
