"""launch_local names the process that failed and how, and never waits past its limits.

Each faulty target first joins the group's collectives (so that the processes are
connected, as in a real run), then one process misbehaves while the other waits for it in
a collective: the one waiting must not be blamed.
"""

import math
import os
import signal
import sys
import time

import jax
import pytest

from vsa_jax import distributed
from vsa_jax.checks import ArgumentTypeError
from vsa_jax.distributed import ProcessGroupError


def _misbehave_in(process: int, how: str):
    distributed.allgather_objects(None)  # the processes are connected
    if jax.process_index() == process:
        if how == "exit 3":
            os._exit(3)
        if how == "sys.exit(0)":
            sys.exit(0)
        os.kill(os.getpid(), {"SIGKILL": signal.SIGKILL, "SIGSTOP": signal.SIGSTOP}[how])
    distributed.allgather_objects(None)  # waits for the other process, which never comes
    time.sleep(60)
    return "unreachable"


def _fault(num_processes, process, how, timeout=60.0, heartbeat_timeout=30.0):
    t0 = time.monotonic()
    with pytest.raises(ProcessGroupError) as info:
        distributed.launch_local(num_processes, _misbehave_in, (process, how), timeout=timeout,
                                 heartbeat_timeout=heartbeat_timeout)
    return info.value, time.monotonic() - t0


def test_an_exit_code_without_a_result_names_the_process_and_the_code():
    err, elapsed = _fault(2, 1, "exit 3")
    assert (err.process, err.reason, err.returncode) == (1, "exit code", 3)
    assert "process 1 of 2 exited with code 3 without a result" in str(err)
    assert "process 0 was killed by the launcher" in str(err) or "process 0 exited" in str(err)
    assert elapsed < 40


def test_a_signal_is_named_and_process_0_blamed_when_it_is_the_one():
    err, elapsed = _fault(2, 0, "SIGKILL")
    assert (err.process, err.reason, err.returncode) == (0, "signal", -signal.SIGKILL)
    assert "process 0 of 2 was killed by signal SIGKILL (9)" in str(err)
    assert elapsed < 40


def test_exit_code_0_without_a_result_is_a_failure():
    err, _ = _fault(1, 0, "sys.exit(0)")
    assert (err.process, err.reason, err.returncode) == (0, "no result", 0)
    assert "process 0 of 1 exited with code 0 without a result" in str(err)


def test_a_stopped_process_is_named_unresponsive_within_the_heartbeat_timeout():
    """Process 1 stops itself (SIGSTOP): its heartbeat goes silent; the overall timeout is
    infinite, so only the heartbeat can end the call."""
    err, elapsed = _fault(2, 1, "SIGSTOP", timeout=math.inf, heartbeat_timeout=2.0)
    assert (err.process, err.reason, err.returncode) == (1, "unresponsive", None)
    assert "process 1 of 2 is unresponsive: no heartbeat for" in str(err)
    assert "it is stopped, e.g. by SIGSTOP" in str(err) and "process 0 was killed by the launcher" in str(err)
    assert elapsed < 40


@pytest.mark.parametrize("kwargs, error, message", [
    ({"timeout": "30"}, ArgumentTypeError, "timeout must be a real number"),
    ({"timeout": math.nan}, ValueError, "timeout must be a positive number"),
    ({"timeout": 0}, ValueError, "timeout must be a positive number"),
    ({"timeout": -1.0}, ValueError, "timeout must be a positive number"),
    ({"heartbeat_timeout": math.inf}, ValueError, "heartbeat_timeout must be a finite number"),
    ({"heartbeat_timeout": 0.0}, ValueError, r"heartbeat_timeout must lie in \(0, inf\]"),
    ({"env": {"A": 1}}, ArgumentTypeError, r"env\['A'\] must be a str"),
    ({"env": {3: "x"}}, ArgumentTypeError, "env keys must be non-empty str"),
    ({"env": {"A=B": "x"}}, ArgumentTypeError, "env keys must be non-empty str"),
    ({"env": ["A", "B"]}, ArgumentTypeError, "env must be a mapping of str to str"),
    ({"devices_per_process": 0}, ValueError, r"devices_per_process must be an int in \[1, inf\]"),
    ({"devices_per_process": 2.0}, ArgumentTypeError, "devices_per_process must be an int"),
    ({"args": 5}, ArgumentTypeError, "args must be a sequence"),
    ({"kwargs": {1: 2}}, ArgumentTypeError, "kwargs must be a mapping with str keys"),
])
def test_launch_local_refuses_bad_arguments_by_name(kwargs, error, message):
    with pytest.raises(error, match=message):
        distributed.launch_local(2, "time:sleep", **{"args": (0,), **kwargs})


@pytest.mark.parametrize("count, error, message", [
    (True, ArgumentTypeError, "num_processes must be an int"),
    (0, ValueError, r"num_processes must be an int in \[1, inf\]"),
    ("2", ArgumentTypeError, "num_processes must be an int"),
])
def test_launch_local_refuses_bad_process_counts(count, error, message):
    with pytest.raises(error, match=message):
        distributed.launch_local(count, "time:sleep", (0,))


SLURM = {"SLURM_JOB_ID": "1", "SLURM_STEP_NODELIST": "node001", "SLURM_NTASKS": "2", "SLURM_PROCID": "0",
         "SLURM_LOCALID": "0"}


@pytest.mark.parametrize("var, value, message", [
    ("SLURM_NTASKS", "abc", r"SLURM_NTASKS must be an integer in \[1, inf\], got 'abc'"),
    ("SLURM_NTASKS", "0", r"SLURM_NTASKS must be an integer in \[1, inf\], got 0"),
    ("SLURM_PROCID", "2", r"SLURM_PROCID must be an integer in \[0, 1\], got 2"),
    ("SLURM_LOCALID", "-1", r"SLURM_LOCALID must be an integer in \[0, inf\], got -1"),
])
def test_slurm_variables_are_parsed_with_their_names(monkeypatch, var, value, message):
    for name in [v for v in os.environ if v.startswith(("SLURM_", "OMPI_"))]:
        monkeypatch.delenv(name)
    for name, text in {**SLURM, var: value}.items():
        monkeypatch.setenv(name, text)
    with pytest.raises(ValueError, match=message):
        distributed.cluster_process_count()
    with pytest.raises(ValueError, match=message):
        distributed.initialize()


def test_slurm_and_open_mpi_counts(monkeypatch):
    for name in [v for v in os.environ if v.startswith(("SLURM_", "OMPI_"))]:
        monkeypatch.delenv(name)
    for name, text in SLURM.items():
        monkeypatch.setenv(name, text)
    assert distributed.cluster_process_count() == 2
    for name in SLURM:
        monkeypatch.delenv(name)
    monkeypatch.setenv("OMPI_MCA_orte_hnp_uri", "x")
    monkeypatch.setenv("OMPI_COMM_WORLD_SIZE", "3")
    assert distributed.cluster_process_count() == 3
    monkeypatch.setenv("OMPI_COMM_WORLD_SIZE", "three")
    with pytest.raises(ValueError, match="OMPI_COMM_WORLD_SIZE must be an integer"):
        distributed.cluster_process_count()


@pytest.mark.parametrize("kwargs, error, message", [
    ({"num_processes": 2, "process_id": 2}, ValueError, r"process_id must be an int in \[0, 1\]"),
    ({"num_processes": 2.0}, ArgumentTypeError, "num_processes must be an int"),
    ({"num_processes": 2, "process_id": 0, "initialization_timeout": math.nan}, ValueError,
     "initialization_timeout must be a finite number"),
    ({"coordinator_address": 1234, "num_processes": 2, "process_id": 0}, ArgumentTypeError,
     "coordinator_address must be a 'host:port' str"),
])
def test_initialize_refuses_bad_arguments_by_name(kwargs, error, message):
    with pytest.raises(error, match=message):
        distributed.initialize(**kwargs)
    assert not jax.distributed.is_initialized()
