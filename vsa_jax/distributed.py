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
for tests, benchmarks and trying multi-process code without a cluster. It watches its
processes: each child touches a heartbeat file about every second, and when one exits
without a result (an exit code, a signal, exit 0 with no result) or goes silent for
``heartbeat_timeout`` seconds (stopped, e.g. by ``SIGSTOP``, or hung), the launcher stops
the others and raises :class:`ProcessGroupError` naming that process and how it failed.
A process that waits in a collective for a failed or stopped peer is not the one blamed.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import os
import pickle
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import jax
import numpy as np

from .checks import ArgumentTypeError, concrete_real, describe, is_int, option_float, option_int, str_mapping
from .io import atomic_open

_SLURM_VARS = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID", "SLURM_LOCALID")


def cluster_process_count() -> int | None:
    """The number of processes a cluster launcher started (SLURM's ``srun``, Open MPI's
    ``mpirun``), read from its environment variables; None outside such a launcher.

    The SLURM variables checked are those ``jax.distributed.initialize`` itself needs to
    detect a SLURM job step, so a count here means JAX will find its coordinator.

    Raises:
        ValueError: a count or an index among those variables is not an integer in its
            range (``SLURM_NTASKS`` >= 1, ``0 <= SLURM_PROCID < SLURM_NTASKS``, ...); the
            message names the variable.
    """
    if all(v in os.environ for v in _SLURM_VARS):
        count = _env_int("SLURM_NTASKS", 1)
        _env_int("SLURM_PROCID", 0, count - 1)
        _env_int("SLURM_LOCALID", 0)
        return count
    if "OMPI_COMM_WORLD_SIZE" in os.environ and "OMPI_MCA_orte_hnp_uri" in os.environ:
        count = _env_int("OMPI_COMM_WORLD_SIZE", 1)
        if "OMPI_COMM_WORLD_RANK" in os.environ:
            _env_int("OMPI_COMM_WORLD_RANK", 0, count - 1)
        return count
    return None


def _env_int(var: str, lo: int, hi: int | None = None) -> int:
    """The environment variable ``var`` as an int in [lo, hi], or a ValueError naming it."""
    text = os.environ[var]
    bounds = f"[{lo}, {'inf' if hi is None else hi}]"
    try:
        value = int(text)
    except ValueError:
        raise ValueError(f"the environment variable {var} must be an integer in {bounds}, got {text!r}") from None
    if value < lo or (hi is not None and value > hi):
        raise ValueError(f"the environment variable {var} must be an integer in {bounds}, got {value}")
    return value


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

    Raises:
        ValueError: an argument out of range (``num_processes`` < 1, ``process_id`` not in
            ``range(num_processes)``, ``initialization_timeout`` not a positive finite
            number) or a cluster variable that is not a count (see
            :func:`cluster_process_count`); an ``ArgumentTypeError`` for a wrong type.
    """
    if coordinator_address is not None and not isinstance(coordinator_address, str):
        raise ArgumentTypeError(f"coordinator_address must be a 'host:port' str, got {describe(coordinator_address)}")
    if num_processes is not None:
        num_processes = option_int("num_processes", num_processes, 1)
    if process_id is not None:
        process_id = option_int("process_id", process_id, 0, None if num_processes is None else num_processes - 1)
    wait_s = math.ceil(option_float("initialization_timeout", initialization_timeout, 0.0, lo_open=True))
    if jax.distributed.is_initialized():
        return True
    if coordinator_address is None and num_processes is None and process_id is None:
        detected = cluster_process_count()
        if detected is None or detected <= 1:
            return False
    elif num_processes == 1:
        return False
    _enable_cpu_collectives()
    kwargs = {"local_device_ids": local_device_ids, "initialization_timeout": wait_s}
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


class ProcessGroupError(RuntimeError):
    """A process of a :func:`launch_local` group failed, or the group ran past its timeout.

    Attributes:
        process: index of the process that failed (None when the group ran past its
            timeout with every process still responding).
        reason: how: ``"exit code"`` (a non-zero exit), ``"signal"`` (killed by a signal),
            ``"no result"`` (exit code 0 without a result), ``"unresponsive"`` (no heartbeat
            for ``heartbeat_timeout`` seconds, or stopped while another process failed) or
            ``"timeout"``.
        returncode: the exit code, minus the signal number, or None (still running).
    """

    def __init__(self, message: str, process: int | None, reason: str, returncode: int | None = None):
        super().__init__(message)
        self.process, self.reason, self.returncode = process, reason, returncode

    def __reduce__(self):
        return type(self), (str(self), self.process, self.reason, self.returncode)


# A launch_local child: a heartbeat thread first (it needs only the standard library, so it
# beats during the imports too), then the worker. argv: spec, heartbeat file, interval (s).
_CHILD = """import os, sys, threading, time
def beat(path, interval):
    while True:
        try:
            os.utime(path)
        except OSError:
            return
        time.sleep(interval)
threading.Thread(target=beat, args=(sys.argv[2], float(sys.argv[3])), daemon=True).start()
from vsa_jax.distributed import _worker
_worker()
"""


@dataclasses.dataclass
class _Child:
    """One process of a launch_local group, as its launcher watches it."""
    index: int
    proc: subprocess.Popen
    log: IO[bytes]
    heartbeat: Path
    result: Path
    exited_at: float | None = None  # time.monotonic() when it ended (set by its waiter thread)

    def wait(self) -> None:
        self.proc.wait()
        self.exited_at = time.monotonic()

    def silence(self) -> float:
        """Seconds since its last heartbeat."""
        try:
            return max(0.0, time.time() - os.stat(self.heartbeat).st_mtime)
        except OSError:
            return math.inf

    def succeeded(self) -> bool:
        return self.proc.returncode == 0 and self.result.exists()

    def stopped(self) -> bool:
        """Still running but stopped (``SIGSTOP``, a debugger); Linux only, False elsewhere."""
        if self.exited_at is not None:
            return False
        try:
            with open(f"/proc/{self.proc.pid}/stat", "rb") as f:
                stat = f.read()
        except OSError:
            return False
        return stat[stat.rfind(b")") + 2:][:1] in (b"T", b"t")

    def how_it_ended(self) -> tuple[str, str]:
        """(reason, words) of a process that ended without success."""
        code = self.proc.returncode
        if code < 0:
            try:
                name = signal.Signals(-code).name
            except ValueError:
                name = "an unknown signal"
            return "signal", f"was killed by signal {name} ({-code})"
        kept = " after writing its result" if self.result.exists() else " without a result"
        return ("exit code" if code else "no result"), f"exited with code {code}{kept}"

    def tail(self, limit: int = 4000) -> str:
        self.log.flush()
        self.log.seek(0)
        return self.log.read().decode(errors="replace")[-limit:]


def _check_launch(num_processes, args, kwargs, devices_per_process, timeout, heartbeat_timeout, env):
    """The validated arguments of :func:`launch_local` (timeout and env normalised)."""
    option_int("num_processes", num_processes, 1)
    option_int("devices_per_process", devices_per_process, 1)
    if isinstance(args, (str, bytes)) or not isinstance(args, Sequence):
        raise ArgumentTypeError(f"args must be a sequence (tuple or list), got {describe(args)}")
    if kwargs is not None and (not isinstance(kwargs, Mapping) or not all(isinstance(k, str) for k in kwargs)):
        raise ArgumentTypeError(f"kwargs must be a mapping with str keys, got {describe(kwargs)}")
    t = concrete_real(timeout, "timeout")
    if not t > 0:  # also refuses NaN
        raise ValueError(f"timeout must be a positive number of seconds (math.inf: no limit), got {t!r}")
    option_float("heartbeat_timeout", heartbeat_timeout, 0.0, lo_open=True)
    return t, ({} if env is None else str_mapping("env", env))


def launch_local(num_processes: int, target: Callable[..., Any] | str, args: Sequence[Any] = (),
                 kwargs: Mapping[str, Any] | None = None, *, devices_per_process: int = 1,
                 timeout: float = 300.0, env: Mapping[str, str] | None = None,
                 heartbeat_timeout: float = 30.0) -> list:
    """Run ``target(*args, **kwargs)`` in ``num_processes`` new CPU processes on this
    machine, joined into one JAX group, and return their results in process order.

    Each process gets ``devices_per_process`` CPU devices (``JAX_PLATFORMS=cpu``), calls
    :func:`initialize` with its process id and a free port on 127.0.0.1 for the coordinator
    (the gloo collectives listen on the address this machine's host name resolves to, as
    JAX chooses; it must resolve, e.g. through /etc/hosts), runs the target, and
    shuts the group down. ``target`` is a module-level function (its module's folder is
    put on the children's import path) or a ``"module:function"`` string; arguments and
    results travel pickled. ``env`` adds environment variables (str to str) for the children.

    The launcher watches the group and stops it at the first fault: a process that ends
    without a result (a non-zero exit code, a signal, or exit code 0 with no result), or
    one whose heartbeat (a file each process touches about every second, from a thread of
    its own) stays silent for ``heartbeat_timeout`` seconds, as when it is stopped by
    ``SIGSTOP``. A process that fails while another is stopped is a casualty of it: the
    stopped one is named. So the call returns within ``timeout``, or within about
    ``heartbeat_timeout`` of a process freezing, also with ``timeout=math.inf``.

    Args:
        timeout: seconds the whole group may run, a positive number (``math.inf``: no
            limit; a frozen process is still caught by its heartbeat).
        heartbeat_timeout: seconds without a heartbeat after which a process counts as
            unresponsive, a positive finite number. The heartbeat thread needs Python's
            GIL now and then; JAX releases it while it runs compiled code and while it
            waits for the other processes, but code that holds it longer than this
            (a long call into a C extension) looks unresponsive.

    Raises:
        ProcessGroupError: (a ``RuntimeError``) a process failed, or the group ran past
            ``timeout``; all processes are stopped. The message names the process, how it
            failed (its exit code, the signal's name, no result, unresponsive), what became
            of the others, and holds the end of its output (stdout and stderr).
        ValueError: an invalid argument, named (an ``ArgumentTypeError`` for a wrong type).
    """
    timeout, extra_env = _check_launch(num_processes, args, kwargs, devices_per_process, timeout,
                                       heartbeat_timeout, env)
    spec_target, root = _target_spec(target)
    child_env = dict(os.environ)
    child_env.update(extra_env)
    child_env["JAX_PLATFORMS"] = "cpu"
    if root is not None:
        child_env["PYTHONPATH"] = os.pathsep.join(p for p in (root, child_env.get("PYTHONPATH")) if p)
    base = {"target": spec_target, "args": tuple(args), "kwargs": dict(kwargs or {}),
            "address": f"127.0.0.1:{_free_port()}", "num_processes": num_processes,
            "devices": devices_per_process, "timeout": timeout}
    with tempfile.TemporaryDirectory(prefix="vsa_jax_launch_") as tmp:
        children, fault = [], None
        try:
            try:
                for pid in range(num_processes):
                    children.append(_start_child(Path(tmp), pid, base, child_env, heartbeat_timeout))
                fault = _watch(children, timeout, heartbeat_timeout)
            finally:
                stopped = _stop_running(children)
            if fault is not None:
                raise ProcessGroupError(_fault_message(children, fault, stopped, timeout), *fault[:3])
            return [pickle.loads(child.result.read_bytes()) for child in children]
        finally:
            for child in children:
                child.log.close()


def _start_child(tmp: Path, pid: int, base: dict, env: dict, heartbeat_timeout: float) -> _Child:
    """Start process ``pid`` of the group, with its spec, heartbeat and log files in ``tmp``,
    and a thread that notes when it ends."""
    spec = {**base, "process_id": pid, "result": str(tmp / f"result{pid}.pkl")}
    spec_path, heartbeat = tmp / f"spec{pid}.pkl", tmp / f"heartbeat{pid}"
    with atomic_open(spec_path) as f:
        f.write(pickle.dumps(spec))
    with atomic_open(heartbeat) as f:  # its time counts from now: a child that never starts is silent
        pass
    log = open(tmp / f"log{pid}.txt", "w+b")
    try:
        interval = min(1.0, heartbeat_timeout / 10)
        proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(spec_path), str(heartbeat), repr(interval)],
                                env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    except BaseException:
        log.close()
        raise
    child = _Child(pid, proc, log, heartbeat, Path(spec["result"]))
    threading.Thread(target=child.wait, daemon=True).start()
    return child


def _watch(children: list[_Child], timeout: float, heartbeat_timeout: float) -> tuple | None:
    """Wait for the group; None when every process succeeded, else the fault as
    (process or None, reason, returncode, what happened in words or None).

    The process blamed: one silent for ``heartbeat_timeout`` (the stopped ones first, then
    the longest silent); else, once a process has failed, a stopped one (the others' failure
    follows from it); else the first to fail."""
    deadline = time.monotonic() + timeout
    awake = last = time.time()
    while True:
        now = time.time()
        if now - last > 1.0:  # the launcher itself was stopped or the machine slept:
            awake = now       # the children's silence counts only from its return
        last = now
        running = [c for c in children if c.exited_at is None]
        silent = [c for c in running if min(c.silence(), now - awake) > heartbeat_timeout]
        failed = sorted((c for c in children if c.exited_at is not None and not c.succeeded()),
                        key=lambda c: c.exited_at)
        if silent or failed:
            suspects = sorted(silent, key=lambda c: (not c.stopped(), -c.silence())) or \
                [c for c in running if c.stopped()]
            if suspects:
                culprit = suspects[0]
                words = (f"is unresponsive: no heartbeat for {culprit.silence():.1f} s (heartbeat_timeout="
                         f"{heartbeat_timeout:g} s){'; it is stopped, e.g. by SIGSTOP' if culprit.stopped() else ''}")
                return culprit.index, "unresponsive", None, words
            reason, words = failed[0].how_it_ended()
            return failed[0].index, reason, failed[0].proc.returncode, words
        if not running:
            return None
        if time.monotonic() > deadline:
            return None, "timeout", None, None
        time.sleep(0.02)


def _stop_running(children: list[_Child]) -> list[int]:
    """Kill the processes still running (they may be stopped: SIGKILL ends those too);
    their indices."""
    stopped = []
    for child in children:
        if child.proc.poll() is None:
            child.proc.kill()
            stopped.append(child.index)
    for child in children:
        child.proc.wait()
    return stopped


def _fault_message(children: list[_Child], fault: tuple, stopped: list[int], timeout: float) -> str:
    """The message of :class:`ProcessGroupError`: what failed, the others' fate, output tails."""
    index, _, _, why = fault
    n = len(children)
    if index is None:
        shown = [children[i] for i in stopped]
        head = (f"launch_local: the group of {n} processes ran past the timeout of {timeout:g} s with "
                f"processes {stopped} still running (responding); they were stopped")
    else:
        shown = [children[index]]
        others = []
        for c in children:
            if c.index != index:
                fate = "was killed by the launcher" if c.index in stopped else (
                    "finished" if c.succeeded() else c.how_it_ended()[1])
                others.append(f"process {c.index} {fate}")
        head = f"launch_local: process {index} of {n} {why}" + (f" ({'; '.join(others)})" if others else "")
    tails = "\n".join(f"--- process {c.index}'s output ends with:\n{c.tail(4000 // max(1, len(shown)))}" for c in shown)
    return f"{head}\n{tails}"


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
    except SystemExit as stop:  # sys.exit(code) in the target: that exit code, without a result
        code = stop.code if is_int(stop.code) else (0 if stop.code is None else 1)
        if not (stop.code is None or is_int(stop.code)):
            print(stop.code, file=sys.stderr)
        sys.stderr.flush()
        os._exit(int(code))
    except BaseException:
        # Exit at once: a normal exit would wait in JAX's shutdown barrier for the others.
        traceback.print_exc()
        sys.stderr.flush()
        os._exit(1)
    with atomic_open(spec["result"]) as f:
        f.write(pickle.dumps(result))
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
