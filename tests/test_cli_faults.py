"""Faults of `vsa-bench`: an unwritable --out, a bad --seed and Ctrl-C must each end with
one clear line and an exit status, before (or without) running anything heavy."""

import os
import signal
import subprocess
import sys
import types

import pytest
from output_dirs import unwritable_outs

from vsa_jax import cli, io
from vsa_jax.experiments.common import write_json


@pytest.fixture
def fake_runs(monkeypatch):
    """Replace every experiment by a fake module whose run() records its call and then does
    what the test puts in ``behaviour`` (nothing heavy); leaves JAX's settings alone."""
    calls, behaviour = [], {}

    def make(name):
        def run(out_dir, quick=False, seed=0):
            calls.append((name, out_dir, quick, seed))
            behaviour.get(name, lambda out_dir: None)(out_dir)
        return types.SimpleNamespace(run=run)

    for name, entry in list(cli.EXPERIMENTS.items()):
        module = f"_fake_vsa_bench_{name.replace('-', '_')}"
        monkeypatch.setitem(sys.modules, module, make(name))
        monkeypatch.setitem(cli.EXPERIMENTS, name, entry._replace(module=module))
    monkeypatch.setattr(cli, "_one_device_per_core", lambda: None)
    monkeypatch.setattr(cli, "_enable_compilation_cache", lambda: None)
    return calls, behaviour


def one_line(text):
    assert "Traceback" not in text
    lines = text.splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def test_an_unwritable_out_fails_at_once_with_one_line(tmp_path, capsys, fake_runs):
    calls, _ = fake_runs
    for out in unwritable_outs(tmp_path):
        assert cli.main(["swing", "--quick", "--out", str(out)]) == 2
        captured = capsys.readouterr()
        line = one_line(captured.err)
        assert line.startswith("vsa-bench: cannot write results to --out") and str(out) in line
        assert "== swing" not in captured.out
    assert calls == []
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_a_writable_out_is_created_and_left_without_probe(tmp_path, fake_runs):
    calls, _ = fake_runs
    out = tmp_path / "new" / "results"
    assert cli.main(["--out", str(out), "--seed", "7"]) == 0
    assert calls == [(cli.DEFAULT, out, False, 7)]
    assert out.is_dir() and list(out.iterdir()) == []


@pytest.mark.parametrize("seed", ["-1", "abc", "1.5", str(2**63)])
def test_a_bad_seed_is_refused_by_argparse(capsys, fake_runs, seed):
    calls, _ = fake_runs
    with pytest.raises(SystemExit) as exit_:
        cli.main(["swing", "--seed", seed])
    assert exit_.value.code == 2 and calls == []
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert "argument --seed: must be a non-negative integer" in err and seed in err


@pytest.mark.parametrize("seed", ["0", "12345", str(2**63 - 1)])
def test_good_seeds_reach_the_experiment(tmp_path, fake_runs, seed):
    calls, _ = fake_runs
    assert cli.main(["reaching", "--quick", "--seed", seed, "--out", str(tmp_path)]) == 0
    assert calls == [("reaching", tmp_path, True, int(seed))]


def test_ctrl_c_inside_a_run_prints_one_line_exits_130_and_leaves_no_partial_file(tmp_path, capsys, fake_runs):
    calls, behaviour = fake_runs

    def interrupted_while_writing(out_dir):
        write_json(out_dir, "done", {"complete": True})
        with io.atomic_open(out_dir / "half.json", "w") as f:
            f.write('{"incomplete": ')
            raise KeyboardInterrupt

    behaviour["swing"] = interrupted_while_writing
    assert cli.main(["all", "--out", str(tmp_path)]) == 130
    assert one_line(capsys.readouterr().err) == "vsa-bench: interrupted"
    assert [name for name, *_ in calls] == ["swing"]  # 'all' stops at the interruption
    assert sorted(p.name for p in tmp_path.iterdir()) == ["done.json"]


def test_all_runs_every_experiment_and_list_still_lists(tmp_path, capsys, fake_runs):
    calls, _ = fake_runs
    assert cli.main(["all", "--quick", "--out", str(tmp_path)]) == 0
    assert [c[0] for c in calls] == list(cli.EXPERIMENTS)
    capsys.readouterr()
    assert cli.main(["--list"]) == 0
    assert [line.split()[0] for line in capsys.readouterr().out.splitlines()] == list(cli.EXPERIMENTS)


# Each child first takes SIGINT as in an interactive shell: a test run started in the
# background (``cmd &``) passes SIGINT on ignored, and Python then raises no KeyboardInterrupt.
_INTERRUPTED = """
import signal, sys, time, types
signal.signal(signal.SIGINT, signal.default_int_handler)
from vsa_jax import cli

def run(out_dir, quick=False, seed=0):
    print("running", flush=True)
    time.sleep(60)

sys.modules["_fake_slow"] = types.SimpleNamespace(run=run)
cli.EXPERIMENTS["swing"] = cli.Entry("_fake_slow", "sleeps", "forever")
sys.exit(cli.main(["swing", "--out", sys.argv[1]]))
"""


def _interrupted(script: str, out) -> tuple[int, str]:
    """Run ``script`` (a fake run that prints "running") in a child, send it SIGINT once it
    runs, and return its exit status and stderr."""
    env = {**os.environ, "VSA_JAX_CACHE": ""}
    child = subprocess.Popen([sys.executable, "-c", script, str(out)], env=env, text=True,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert child.stdout.readline().strip().startswith("== swing")
        assert child.stdout.readline().strip() == "running"
        child.send_signal(signal.SIGINT)
        _, err = child.communicate(timeout=30)
    finally:
        child.kill()
        child.wait()
    return child.returncode, err


def test_a_real_sigint_exits_130_with_one_line(tmp_path):
    returncode, err = _interrupted(_INTERRUPTED, tmp_path)
    assert returncode == 130
    assert one_line(err) == "vsa-bench: interrupted"
    assert list(tmp_path.iterdir()) == []


_INTERRUPTED_WITH_BACKGROUND_WORK = """
import signal, sys, threading, time, types
signal.signal(signal.SIGINT, signal.default_int_handler)
from vsa_jax import cli

def run(out_dir, quick=False, seed=0):
    # Work that outlives the interruption, as XLA's threads do for an interrupted program.
    threading.Thread(target=time.sleep, args=(120,), daemon=False).start()
    print("running", flush=True)
    time.sleep(60)

sys.modules["_fake_slow"] = types.SimpleNamespace(run=run)
cli.EXPERIMENTS["swing"] = cli.Entry("_fake_slow", "sleeps", "forever")
sys.argv = ["vsa-bench", "swing", "--out", sys.argv[1]]
sys.exit(cli.main())
"""


def test_the_command_exits_130_at_once_on_sigint_with_background_work_running(tmp_path):
    """As the command (no argv), an interrupted run ends the process at once, without
    the interpreter's shutdown, which would wait for (or tear down beneath) that work."""
    returncode, err = _interrupted(_INTERRUPTED_WITH_BACKGROUND_WORK, tmp_path)
    assert returncode == 130
    assert one_line(err) == "vsa-bench: interrupted"


def test_help_lists_every_experiment_with_its_run_time(capsys):
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    text = capsys.readouterr().out
    for name, entry in cli.EXPERIMENTS.items():
        assert f"{name} " in text and f"({entry.run_time})" in text


def test_a_failed_worker_of_processes_is_named_in_one_line_with_exit_1(tmp_path, capsys, fake_runs, monkeypatch):
    from vsa_jax import distributed

    def failing(*args, **kwargs):
        raise distributed.ProcessGroupError("process 1 of 2 exited with code 3 (process 0 was killed by the launcher)",
                                            1, "exit code", 3)

    monkeypatch.setattr(distributed, "launch_local", failing)
    assert cli.main(["reach-range", "--quick", "--processes", "2", "--out", str(tmp_path)]) == 1
    assert one_line(capsys.readouterr().err) == ("vsa-bench: process 1 of 2 exited with code 3 (process 0 was "
                                                 "killed by the launcher)")


def test_an_experiment_whose_extra_is_missing_is_named_alone_and_skipped_in_all(tmp_path, capsys, fake_runs,
                                                                                monkeypatch):
    calls, _ = fake_runs
    monkeypatch.setitem(cli.EXTRAS, "mjx", "vsa_jax_no_such_package.mjx")
    assert cli.main(["mjcf", "--out", str(tmp_path)]) == 2
    assert one_line(capsys.readouterr().err) == ("vsa-bench: mjcf needs the mjx extra: "
                                                 "python -m pip install 'vsa_jax[mjx]'")
    assert cli.main(["all", "--quick", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    needs_mjx = [name for name, entry in cli.EXPERIMENTS.items() if entry.extra == "mjx"]
    assert needs_mjx == ["mjcf", "mjcf-contact"]
    for name in needs_mjx:
        assert f"== {name} skipped: it needs the mjx extra" in out
    ran = [name for name, *_ in calls]
    assert not set(needs_mjx) & set(ran) and len(calls) == len(cli.EXPERIMENTS) - len(needs_mjx)
