"""solve_batch over several processes (jax.distributed, gloo collectives on 127.0.0.1)."""

import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsa_jax import HybridProblem, ILQROptions, Phase, distributed, random_initial_controls, solve_batch


def pendulum(x, u, p):
    return jnp.array([x[1], -9.81 * jnp.sin(x[0]) - 0.1 * x[1] + u[0]])


# A bounded swing-up: |u| <= 4 cannot lift the pendulum (it needs 9.81) in one push.
PROBLEM = HybridProblem(
    (Phase(pendulum, 50, lambda x, u, p: 1e-2 * u @ u, -4.0, 4.0),),
    lambda x, p: 100.0 * ((x[0] - p["target"]) ** 2 + 0.1 * x[1] ** 2), 2, 1)
OPTIONS = ILQROptions(max_iter=25)
BATCH = 8
STRATEGIES = ("map", "vmap")


def batch_results(batch=BATCH, strategies=STRATEGIES):
    """The batch solved with each strategy: per-member cost, u, status, iterations (numpy)."""
    u0 = random_initial_controls(7, batch, PROBLEM, amplitude=3.0)
    x0 = np.stack([np.zeros(2), *[np.array([0.1 * k, 0.0]) for k in range(1, batch)]])
    out = {"processes": jax.process_count(), "devices": len(jax.devices())}
    for strategy in strategies:
        res = solve_batch(PROBLEM, x0, u0, {"target": jnp.asarray(np.pi)}, 2.5, options=OPTIONS,
                          batch_x0=True, strategy=strategy)
        s = res.solutions
        out[strategy] = {"cost": np.asarray(s.cost), "u": np.asarray(s.u), "status": np.asarray(s.status),
                         "iterations": np.asarray(s.iterations), "best_index": res.best_index,
                         "best_cost": float(res.best.cost)}
    return out


def _assert_same(got, want, exact):
    for key in ("status", "iterations"):
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    assert got["best_index"] == want["best_index"]
    for key in ("cost", "u"):
        if exact:
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)
        else:
            np.testing.assert_allclose(got[key], want[key], rtol=1e-12, atol=1e-12, err_msg=key)


@pytest.mark.slow
def test_two_processes_return_the_single_process_batch():
    results = distributed.launch_local(2, batch_results, timeout=240)
    want = batch_results()
    assert want["processes"] == 1
    assert [r["processes"] for r in results] == [2, 2] and [r["devices"] for r in results] == [2, 2]
    assert want["map"]["u"].shape == (BATCH, 50, 1)
    assert len(set(want["map"]["iterations"].tolist())) > 1  # members stop at different iterations
    for r in results:  # every process holds the whole batch
        _assert_same(r["map"], want["map"], exact=True)  # the single-solve program: same bits
        _assert_same(r["vmap"], want["vmap"], exact=False)


def test_initialize_is_a_no_op_for_one_process(monkeypatch):
    for var in [v for v in os.environ if v.startswith(("SLURM_", "OMPI_"))]:  # no cluster launcher
        monkeypatch.delenv(var)
    assert distributed.initialize() is False
    assert distributed.initialize(num_processes=1) is False
    monkeypatch.setenv("SLURM_JOB_ID", "1")
    monkeypatch.setenv("SLURM_STEP_NODELIST", "node001")
    monkeypatch.setenv("SLURM_NTASKS", "1")
    monkeypatch.setenv("SLURM_PROCID", "0")
    monkeypatch.setenv("SLURM_LOCALID", "0")
    assert distributed.cluster_process_count() == 1
    assert distributed.initialize() is False
    assert not jax.distributed.is_initialized()


@pytest.mark.slow
def test_two_processes_of_two_devices_pad_an_uneven_batch():
    """6 members over 4 devices: padded to 8 with copies of member 0, which are dropped."""
    results = distributed.launch_local(2, batch_results, kwargs={"batch": 6, "strategies": ("map",)},
                                       devices_per_process=2, timeout=240)
    want = batch_results(batch=6, strategies=("map",))
    for r in results:
        assert r["processes"] == 2 and r["devices"] == 4
        _assert_same(r["map"], want["map"], exact=True)


def _fails_in_process_1():
    if jax.process_index() == 1:
        raise RuntimeError("boom in process 1")
    time.sleep(120)  # process 0 waits: the launcher must stop it


def test_launch_local_reports_the_failing_process_and_stops_the_others():
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match=r"process 1 of 2 exited with code 1 (.|\n)*boom in process 1"):
        distributed.launch_local(2, _fails_in_process_1, timeout=100)
    assert time.monotonic() - t0 < 60
    with pytest.raises(distributed.ProcessGroupError,
                       match=r"ran past the timeout of 3 s with processes \[0\] still running") as info:
        distributed.launch_local(1, "time:sleep", (60,), timeout=3)
    assert (info.value.process, info.value.reason) == (None, "timeout")


def test_launch_local_rejects_bad_targets():
    with pytest.raises(ValueError, match="module:function"):
        distributed.launch_local(2, "no_colon", timeout=5)
    with pytest.raises(ValueError, match="module-level function"):
        distributed.launch_local(2, lambda: 1, timeout=5)


def mismatched_inputs():
    """Each process passes a different batch: solve_batch must refuse, in every process."""
    u0 = np.full((2, 50, 1), float(jax.process_index()))
    try:
        solve_batch(PROBLEM, np.zeros(2), u0, {"target": np.pi}, 2.5, options=OPTIONS)
    except ValueError as e:
        return str(e)
    return None


def test_processes_passing_different_inputs_are_refused():
    messages = distributed.launch_local(2, mismatched_inputs, timeout=120)
    assert all(m is not None and "same inputs" in m and "[1]" in m for m in messages), messages
