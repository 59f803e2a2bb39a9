"""Several processes and hosts: starting ``jax.distributed`` and a local launcher.

JAX runs one Python process per host (or per accelerator); ``jax.distributed`` connects
them so that ``jax.devices()`` lists the devices of every process and one compiled program
can span them all. :func:`vsa_jax.solve_batch` uses that when ``jax.process_count() > 1``:
the batch is split over every process's devices and each process gets the whole result.

The contract (:func:`vsa_jax.solve_batch` says the same):

- every process calls :func:`initialize` (or ``jax.distributed.initialize``) once, before
  any JAX computation;
- every process then runs the same script: it calls ``solve_batch`` with the same
  arguments (the full batch, not a slice of it), and all processes make their
  ``solve_batch`` calls in the same order, since each call is a collective operation;
- each process solves the members on its own devices, and every process gets back the
  same complete :class:`~vsa_jax.multistart.BatchResult`, equal to a one-process run.

:func:`launch_local` starts such a group of CPU processes on this machine (the coordinator
on 127.0.0.1),
for tests, benchmarks and trying multi-process code without a cluster.
"""

from __future__ import annotations

import importlib
import os
import pickle
import socket
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

_SLURM_VARS = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID", "SLURM_LOCALID")


def cluster_process_count() -> int | None:
    """The number of processes a cluster launcher started (SLURM's ``srun``, Open MPI's
    ``mpirun``), read from its environment variables; None outside such a launcher.

    The SLURM variables checked are those ``jax.distributed.initialize`` itself needs to
    detect a SLURM job step, so a count here means JAX will find its coordinator."""
    if all(v in os.environ for v in _SLURM_VARS):
        return int(os.environ["SLURM_NTASKS"])
    if "OMPI_COMM_WORLD_SIZE" in os.environ and "OMPI_MCA_orte_hnp_uri" in os.environ:
        return int(os.environ["OMPI_COMM_WORLD_SIZE"])
    return None


def _enable_cpu_collectives() -> None:
    """Cross-process collectives for CPU devices (gloo over TCP): they must be chosen
    before the CPU backend starts. jax 0.10 uses gloo by default; older versions had none.
    The setting only concerns CPU devices, so it is harmless on accelerator hosts."""
    try:
        current = jax.config.jax_cpu_collectives_implementation
    except AttributeError:  # pragma: no cover - jax without the option
        return
    if current in (None, "none"):
        jax.config.update("jax_cpu_collectives_implementation", "gloo")


def initialize(coordinator_address: str | None = None, num_processes: int | None = None,
               process_id: int | None = None, *, local_device_ids: int | Sequence[int] | None = None,
               initialization_timeout: int = 300, coordinator_bind_address: str | None = None) -> bool:
    """Join this process to a multi-process JAX group (``jax.distributed.initialize``).

    Call it once, first thing, in every process. Arguments left as None are found by
    JAX's own cluster detection (SLURM job steps started with ``srun``, Open MPI,
    Kubernetes, Cloud TPU): under ``srun`` a bare ``initialize()`` is enough. Outside a
    cluster launcher and without arguments, or with ``num_processes=1``, there is nothing
    to join and it does nothing, so the same script runs unchanged on one machine.

    Args:
        coordinator_address: ``host:port`` of process 0, reachable from every process.
        num_processes: how many processes take part.
        process_id: this process's index in ``range(num_processes)``.
        local_device_ids: restrict this process to these local accelerators.
        initialization_timeout: seconds to wait for all processes to connect.
        coordinator_bind_address: where process 0 listens (default all interfaces, on
            the port of ``coordinator_address``).

    Returns:
        True when JAX now runs distributed (also if it already did), False for a single
        process.
    """
    if jax.distributed.is_initialized():
        return True
    if coordinator_address is None and num_processes is None and process_id is None:
        detected = cluster_process_count()
        if detected is None or detected <= 1:
            return False
    elif num_processes == 1:
        return False
    if num_processes is not None and (not isinstance(num_processes, int) or num_processes < 1):
        raise ValueError(f"num_processes must be a positive int, got {num_processes!r}")
    _enable_cpu_collectives()
    kwargs = {"local_device_ids": local_device_ids, "initialization_timeout": int(initialization_timeout)}
    if coordinator_bind_address is not None:
        kwargs["coordinator_bind_address"] = coordinator_bind_address
    jax.distributed.initialize(coordinator_address, num_processes, process_id, **kwargs)
    return True


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _target_spec(target) -> tuple[str, str | None]:
    """``"module:function"`` for ``target`` and the folder to import its module from."""
    if isinstance(target, str):
        if ":" not in target:
            raise ValueError(f"target must be 'module:function', got {target!r}")
        return target, None
    module = getattr(target, "__module__", None)
    name = getattr(target, "__qualname__", "")
    if not callable(target) or module in (None, "__main__") or "<" in name:
        raise ValueError("target must be a module-level function of an importable module (not __main__), "
                         f"or a 'module:function' string; got {target!r}")
    file = getattr(sys.modules.get(module), "__file__", None)
    root = None
    if file is not None:
        path = Path(file).resolve()
        depth = module.count(".") + (path.name == "__init__.py")
        root = str(path.parents[depth])
    return f"{module}:{name}", root


def launch_local(num_processes: int, target: Callable[..., Any] | str, args: Sequence[Any] = (),
                 kwargs: Mapping[str, Any] | None = None, *, devices_per_process: int = 1,
                 timeout: float = 300.0, env: dict | None = None) -> list:
    """Run ``target(*args, **kwargs)`` in ``num_processes`` new CPU processes on this
    machine, joined into one JAX group, and return their results in process order.

    Each process gets ``devices_per_process`` CPU devices (``JAX_PLATFORMS=cpu``), calls
    :func:`initialize` with its process id and a free port on 127.0.0.1 for the coordinator
    (the gloo collectives listen on the address this machine's host name resolves to, as
    JAX chooses; it must resolve, e.g. through /etc/hosts), runs the target, and
    shuts the group down. ``target`` is a module-level function (its module's folder is
    put on the children's import path) or a ``"module:function"`` string; arguments and
    results travel pickled. ``env`` adds environment variables for the children.

    Raises:
        RuntimeError: a process failed or the group ran past ``timeout`` seconds (then all
            of them are stopped); the message holds the failing process's stderr tail.
    """
    if not isinstance(num_processes, int) or num_processes < 1:
        raise ValueError(f"num_processes must be a positive int, got {num_processes!r}")
    if not isinstance(devices_per_process, int) or devices_per_process < 1:
        raise ValueError(f"devices_per_process must be a positive int, got {devices_per_process!r}")
    spec_target, root = _target_spec(target)
    child_env = dict(os.environ)
    child_env.update(env or {})
    child_env["JAX_PLATFORMS"] = "cpu"
    if root is not None:
        child_env["PYTHONPATH"] = os.pathsep.join(p for p in (root, child_env.get("PYTHONPATH")) if p)
    address = f"127.0.0.1:{_free_port()}"
    with tempfile.TemporaryDirectory(prefix="vsa_jax_launch_") as tmp:
        tmp = Path(tmp)
        procs, logs, killed = [], [], set()
        try:
            for pid in range(num_processes):
                spec = {"target": spec_target, "args": tuple(args), "kwargs": dict(kwargs or {}),
                        "address": address, "num_processes": num_processes, "process_id": pid,
                        "devices": devices_per_process, "timeout": timeout,
                        "result": str(tmp / f"result{pid}.pkl")}
                spec_path = tmp / f"spec{pid}.pkl"
                spec_path.write_bytes(pickle.dumps(spec))
                out = open(tmp / f"log{pid}.txt", "w+b")
                logs.append(out)
                procs.append(subprocess.Popen(
                    [sys.executable, "-c", "from vsa_jax.distributed import _worker; _worker()", str(spec_path)],
                    env=child_env, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL))
            deadline = time.monotonic() + timeout
            while any(p.poll() is None for p in procs):
                failed = [i for i, p in enumerate(procs) if p.poll() not in (None, 0)]
                if failed or time.monotonic() > deadline:
                    break
                time.sleep(0.05)
        finally:
            for i, p in enumerate(procs):  # stop what is still running (a failure or the timeout)
                if p.poll() is None:
                    p.kill()
                    p.wait()
                    killed.add(i)
        codes = [p.returncode for p in procs]
        failed = [i for i, c in enumerate(codes) if c != 0 and i not in killed]
        if failed or killed:
            bad = failed[0] if failed else min(killed)
            why = f"exited with {codes[bad]}" if failed else f"ran past the timeout of {timeout} s"
            logs[bad].seek(0)
            tail = logs[bad].read().decode(errors="replace")[-4000:]
            for f in logs:
                f.close()
            raise RuntimeError(f"launch_local: process {bad} of {num_processes} {why}; "
                               f"its output ends with:\n{tail}")
        for f in logs:
            f.close()
        return [pickle.loads((tmp / f"result{pid}.pkl").read_bytes()) for pid in range(num_processes)]


def _worker() -> None:
    """Entry point of a :func:`launch_local` child (its spec file is ``sys.argv[1]``)."""
    spec = pickle.loads(Path(sys.argv[1]).read_bytes())
    jax.config.update("jax_num_cpu_devices", spec["devices"])
    initialize(spec["address"], spec["num_processes"], spec["process_id"],
               coordinator_bind_address=spec["address"],
               initialization_timeout=max(1, int(min(spec["timeout"], 300))))
    try:
        module, _, name = spec["target"].partition(":")
        fn = importlib.import_module(module)
        for part in name.split("."):
            fn = getattr(fn, part)
        result = fn(*spec["args"], **spec["kwargs"])
    except BaseException:
        # Exit at once: a normal exit would wait in JAX's shutdown barrier for the others.
        traceback.print_exc()
        sys.stderr.flush()
        os._exit(1)
    path = Path(spec["result"])
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(pickle.dumps(result))
    os.replace(tmp, path)
    jax.distributed.shutdown()


def allgather_objects(obj: Any) -> list:
    """``obj`` of every process, in process order (a list of one outside a multi-process
    run). Any picklable object travels, pickled, through JAX's collectives, so this is
    for results a trusted set of processes exchanges (e.g. their shares of a sweep)."""
    if jax.process_count() == 1:
        return [obj]
    from jax.experimental import multihost_utils

    obj = jax.tree.map(lambda a: np.asarray(a) if isinstance(a, jax.Array) else a, obj)
    data = np.frombuffer(pickle.dumps(obj), np.uint8)
    size = int(np.max(multihost_utils.process_allgather(np.array([data.size], np.int64))))
    padded = np.zeros(size, np.uint8)
    padded[:data.size] = data
    return [pickle.loads(bytes(b)) for b in np.asarray(multihost_utils.process_allgather(padded))]
