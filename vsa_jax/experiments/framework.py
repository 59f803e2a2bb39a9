"""The experiment framework: what an experiment returns and the one runner that saves it.

An experiment is its science plus a declaration::

    EXPERIMENT = Experiment(name="swing", thesis=THESIS, settings=settings, compute=compute)

    def run(out_dir, quick=False, seed=0):
        return framework.run(EXPERIMENT, out_dir, quick=quick, seed=seed)

``settings(quick, seed)`` returns the experiment's settings, a frozen dataclass whose fields
are written to the JSON (:func:`settings_dict`); ``compute(settings, progress)`` does the
science and returns an :class:`ExperimentResult`: the JSON summary, the rows that compare
our numbers with the thesis', the solutions behind the numbers (each able to replay itself,
built by :func:`saved_solution`), further arrays, the run's records (counts, seconds) and
the figures. :func:`run` does everything else
the same way for every experiment: the output directory, progress display (compiles
included), the JSON file, one ``io.save`` file of solutions and arrays, the figures and the
printed table.

Every file is written atomically (through :mod:`vsa_jax.io` and
:func:`vsa_jax.plotting.save_figure`), and a run's files are written as one set
(:func:`~vsa_jax.experiments.common.write_result_set`) with one run id in the JSON and
the solutions file, so an interrupted run leaves the previous complete set, and
:func:`load_result` and :func:`replay` refuse files of two runs side by side. Replay rebuilds
problems only with task builders of the project (:data:`PROJECT_TASKS`) or ones registered
in code (:func:`register_task`): it never imports or calls a name read from a file.
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
import os
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .. import io
from ..arraytypes import ArrayLike, PyTree
from ..ilqr import Solution
from ..problem import HybridProblem
from .common import (
    ResultFileError,
    check_solutions,
    check_writable,
    checked_tasks,
    comparison_table,
    new_run_id,
    refuse_non_finite_solution,
    reported_cost,
    summary_of_the_same_run,
    write_json,
    write_result_set,
)

# --------------------------------------------------------------------------------------
# What an experiment returns
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Quantity:
    """One reproduced number next to the thesis' value.

    label: what it is (``"R3 swing time T"``). ours: our value (a number, or text).
    thesis: the thesis' value (a number or text, None where the thesis reports none).
    unit: its unit (``"s"``, ``"m"``, ``"N m"``; ``""`` when dimensionless).
    """

    label: str
    ours: Any
    thesis: Any = None
    unit: str = ""

    def as_dict(self) -> dict:
        return {"quantity": self.label, "unit": self.unit, "ours": self.ours, "thesis": self.thesis}


@dataclasses.dataclass(frozen=True)
class SavedSolution:
    """A solution saved so that it replays, as saved, to the cost the JSON reports.

    task: the name of the task builder that makes the problem (it returns a
    :class:`vsa_jax.tasks.Task`, or a tuple whose first element is the problem): one of
    :data:`PROJECT_TASKS` or a name given to :func:`register_task`; with the
    JSON-serialisable ``task_kwargs``. x0, u, durations, params: exactly what was applied:
    ``rollout(problem, x0, u, params, durations)`` gives ``cost``. x: the states (saved for
    plotting and for checking the replay).
    """

    task: str
    task_kwargs: Mapping[str, Any]
    x0: Any
    u: Any
    params: Any
    durations: Any
    cost: float
    x: Any = None


@dataclasses.dataclass(frozen=True)
class ExperimentResult:
    """What ``compute`` returns.

    summary: the JSON body (the public keys of the experiment's result file).
    comparison: the :class:`Quantity` rows printed and written under ``"comparison"``.
    solutions: name -> :class:`SavedSolution`, saved in ``NAME_solutions.npz``.
    arrays: further named arrays (or pytrees) for the same file.
    figures: file name (``"swing_variable.png"``) -> a function drawing it to a path.
    tables: further plain-text tables, printed after the comparison (for results the
    thesis has no counterpart of, e.g. one row per controller and case).
    records: what the run measured about itself (solve counts, seconds, solver
    statistics), written under ``"settings"`` after the settings' own fields.
    """

    summary: Mapping[str, Any]
    comparison: tuple[Quantity, ...] = ()
    solutions: Mapping[str, SavedSolution] = dataclasses.field(default_factory=dict)
    arrays: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    figures: Mapping[str, Callable[[Path], Any]] = dataclasses.field(default_factory=dict)
    tables: tuple[str, ...] = ()
    records: Mapping[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class Experiment:
    """An experiment's declaration (see the module docstring).

    name: the CLI name and the stem of its files. thesis: the thesis' values, the one
    source the comparison rows take them from; written under ``"thesis"``. settings:
    ``(quick, seed) -> settings``, a frozen dataclass instance (its fields are the JSON's
    ``"settings"``, :func:`settings_dict`). compute: ``(settings, progress) ->
    ExperimentResult``. The one-line description and run time shown by ``vsa-bench
    --help`` live in the CLI's table (:data:`vsa_jax.cli.EXPERIMENTS`), so that ``--help``
    imports no experiment.
    """

    name: str
    settings: Callable[[bool, int], Any]
    compute: Callable[[Any, Progress], ExperimentResult]
    thesis: Mapping[str, Any] = dataclasses.field(default_factory=dict)


# --------------------------------------------------------------------------------------
# Progress: one status line on stderr, with elapsed and compile time
# --------------------------------------------------------------------------------------


class _CompileClock:
    """Seconds XLA spent compiling in this process (JAX's monitoring events)."""

    seconds = 0.0
    _installed = False

    @classmethod
    def install(cls) -> None:
        if cls._installed:
            return
        import jax

        def listener(event: str, duration: float, **_kw) -> None:
            if event.endswith("backend_compile_duration"):
                cls.seconds += duration

        jax.monitoring.register_event_duration_secs_listener(listener)
        cls._installed = True


class _CompileWatch(logging.Handler):
    """Turns JAX's compile log (``jax_log_compiles``) into "compiling NAME" on the status
    line; every other JAX log record goes on to the handlers it would have reached."""

    def __init__(self, progress: Progress):
        super().__init__()
        self.progress = progress

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        if msg.startswith("Compiling "):
            self.progress._compiling = msg.split(" ")[1]
        elif msg.startswith("Finished XLA compilation"):
            self.progress._compiling = None
        elif msg.startswith("Finished ") or "with global shapes and types" in msg:
            pass  # tracing and lowering timings of the same compile
        else:
            for handler in logging.getLogger().handlers or [logging.lastResort]:
                if handler is not None and record.levelno >= handler.level:
                    handler.handle(record)


class Progress:
    """Progress of a long run on one status line of stderr.

    ``stage(desc)`` (a context manager) names what runs; ``bar(iterable, desc)`` counts
    through a loop; ``callback(desc)`` gives a function that counts the calls of an
    iterative routine (``optimise_durations(progress=...)``); ``write(text)`` prints a line
    without garbling the status line. On a terminal the status line is redrawn twice a
    second with the elapsed time, the compile time so far and, while XLA compiles,
    ``compiling NAME`` (the first call of each solver program compiles it); elsewhere one
    line is printed as each outer stage ends. ``enabled=False`` prints nothing.
    """

    def __init__(self, enabled: bool = True, stream=None):
        self.enabled = enabled
        self.stream = stream if stream is not None else sys.stderr
        self.tty = enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self._stack: list[_Stage] = []
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread = None
        self._compiling = None
        self._watch = None
        _CompileClock.install()

    def __enter__(self) -> Progress:
        if self.tty:
            import jax

            self._watch = (_CompileWatch(self), logging.getLogger("jax").propagate, jax.config.jax_log_compiles)
            logger = logging.getLogger("jax")
            logger.addHandler(self._watch[0])
            logger.propagate = False
            jax.config.update("jax_log_compiles", True)
            self._stop.clear()
            self._thread = threading.Thread(target=self._tick, daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None
        if self._watch is not None:
            import jax

            handler, propagate, log_compiles = self._watch
            logger = logging.getLogger("jax")
            logger.removeHandler(handler)
            logger.propagate = propagate
            jax.config.update("jax_log_compiles", log_compiles)
            self._watch = None
        with self._lock:
            self._clear()

    # -- the status line -------------------------------------------------------------
    def _line(self) -> str:
        if not self._stack:
            return ""
        first = self._stack[0]
        text = " > ".join(st.label() for st in self._stack)
        text += f": {time.perf_counter() - first.t0:.0f} s (compile {_CompileClock.seconds - first.c0:.0f} s)"
        if self._compiling:
            text += f", compiling {self._compiling} ..."
        return text

    def _draw(self) -> None:
        if self.tty:
            width = 160
            self.stream.write("\r\x1b[K" + self._line()[:width])
            self.stream.flush()

    def _clear(self) -> None:
        if self.tty:
            self.stream.write("\r\x1b[K")
            self.stream.flush()

    def _tick(self) -> None:
        while not self._stop.wait(0.5):
            with self._lock:
                self._draw()

    # -- the protocol the experiments use --------------------------------------------
    def write(self, text: str) -> None:
        """Print a line (to stdout) without garbling the status line."""
        with self._lock:
            self._clear()
            print(text, flush=True)
            self._draw()

    def stage(self, desc: str, total: int | None = None) -> _Stage:
        """Context manager: ``with progress.stage("R3 multi-start"): ...``."""
        return _Stage(self, desc, total)

    def bar(self, iterable: Iterable, desc: str, total: int | None = None):
        """Iterate, counting ``desc i/total`` on the status line."""
        if total is None and hasattr(iterable, "__len__"):
            total = len(iterable)
        with _Stage(self, desc, total) as st:
            for item in iterable:
                yield item
                st.advance()

    def callback(self, desc: str, total: int | None = None) -> Callable[..., None]:
        """A function for an iterative routine's ``progress=`` argument: each call counts
        one step under ``desc`` in the stage that is running when it is first called."""
        stage = None

        def advance(*_args, **_kwargs) -> None:
            nonlocal stage
            with self._lock:
                if stage is None or stage not in self._stack:
                    stage = _Stage(self, desc, total, quiet=True)
                    stage.__enter__()
                stage.advance()

        return advance


class _Stage:
    def __init__(self, progress: Progress, desc: str, total: int | None, quiet: bool = False):
        self.p, self.desc, self.total, self.quiet = progress, desc, total, quiet
        self.count = None if total is None else 0
        self.t0 = self.c0 = 0.0

    def label(self) -> str:
        if self.count is None:
            return self.desc
        return f"{self.desc} {self.count}/{self.total}" if self.total else f"{self.desc} {self.count}"

    def __enter__(self) -> _Stage:
        self.t0, self.c0 = time.perf_counter(), _CompileClock.seconds
        with self.p._lock:
            self.p._stack.append(self)
            self.p._draw()
        return self

    def advance(self) -> None:
        with self.p._lock:
            self.count = (self.count or 0) + 1
            self.p._draw()

    def __exit__(self, *exc) -> None:
        p = self.p
        with p._lock:
            if self in p._stack:
                del p._stack[p._stack.index(self):]  # and the quiet counters opened inside it
            if p.enabled and exc[0] is None and not self.quiet:
                p._clear()
                elapsed, compiled = time.perf_counter() - self.t0, _CompileClock.seconds - self.c0
                print(f"{'  ' * len(p._stack)}{self.desc}: {elapsed:.1f} s (compile {compiled:.1f} s)",
                      file=p.stream, flush=True)
            p._draw()


# --------------------------------------------------------------------------------------
# Settings, tasks, saving and replay
# --------------------------------------------------------------------------------------


def settings_dict(settings: Any) -> dict:
    """The JSON form of an experiment's settings, a dataclass instance: its fields in the
    order the class declares them, nested dataclasses as dicts (``dataclasses.asdict``)."""
    if not dataclasses.is_dataclass(settings) or isinstance(settings, type):
        raise TypeError(f"an experiment's settings must be a dataclass instance, got {type(settings).__name__}")
    return dataclasses.asdict(settings)


def saved_solution(task: str, task_kwargs: Mapping[str, Any], x0: ArrayLike, solution: Solution | ArrayLike,
                   params: PyTree, durations: ArrayLike | None = None, cost: float | None = None,
                   x: ArrayLike | None = None) -> SavedSolution:
    """A :class:`SavedSolution` of ``task(**task_kwargs)``'s problem (``"module:function"``).

    solution: a :class:`~vsa_jax.Solution`, whose controls u (N, m) are saved, and whose
    durations, cost and states stand in for those not given; or the (N, m) controls
    themselves (then ``durations`` and ``cost`` are required). x0 (n,), params: the start
    state and parameters the problem was solved (or executed) with. durations: (K+1,)
    phase durations (s), saved as a float64 array. cost: the cost the JSON reports, which
    ``rollout(problem, x0, u, params, durations)`` gives. x: (N+1, n) states.
    """
    if isinstance(solution, Solution):
        u = solution.u
        durations = solution.durations if durations is None else durations
        cost = solution.cost if cost is None else cost
        x = solution.x if x is None else x
    else:
        u = solution
        if durations is None or cost is None:
            raise TypeError("saved_solution: durations and cost are required with controls instead of a Solution")
    return SavedSolution(task, dict(task_kwargs), x0, u, params, np.atleast_1d(np.asarray(durations, np.float64)),
                         float(cost), x)


#: The project's task builders, by the names its saved solutions give them. Replay
#: rebuilds a problem only with one of these or with a builder given to :func:`register_task`.
PROJECT_TASKS = ("vsa_jax.tasks.brachiation:swing_task", "vsa_jax.tasks.brachiation:multiphase_swing_task",
                 "vsa_jax.tasks.grasp:grasp_swing_task", "vsa_jax.tasks.grasp:grasp_multiphase_task",
                 "vsa_jax.tasks.hopper:cycle", "vsa_jax.tasks.one_link:reaching_task",
                 "vsa_jax.tasks.mjcf:reach_task", "vsa_jax.tasks.mjcf:push_off_task", "vsa_jax.tasks.mjcf:jump_task")
_REGISTERED_TASKS: dict[str, Callable[..., Any]] = {}


def register_task(builder: Callable[..., Any], name: str | None = None) -> str:
    """Let saved solutions name ``builder``, a task builder of your own (see
    :class:`SavedSolution`), so that :func:`replay` can rebuild their problems; returns the
    name, ``"module:qualname"`` of the function unless ``name`` is given. Register in code,
    before saving or replaying: replay finds builders only here and in :data:`PROJECT_TASKS`,
    and never imports or calls a name it reads from a file. Registering the same builder
    again is allowed; a name taken by another builder or by a project task is refused."""
    if not callable(builder):
        raise TypeError(f"register_task: builder must be callable, got {type(builder).__name__}")
    if name is None:
        name = f"{builder.__module__}:{builder.__qualname__}"
    if type(name) is not str or not name:
        raise TypeError(f"register_task: name must be a non-empty str, got {name!r}")
    if name in PROJECT_TASKS:
        raise ValueError(f"register_task: {name!r} is a task of the project; register yours under another name")
    taken = _REGISTERED_TASKS.setdefault(name, builder)
    if taken is not builder:
        raise ValueError(f"register_task: {name!r} is already registered to {taken!r}")
    return name


def task_builder(name: str, where: str = "task") -> Callable[..., Any]:
    """The builder named ``name`` (a project task or a registered one). An unknown name is
    refused with :class:`ResultFileError` that starts with ``where`` (e.g. the file and the
    solution that name it); nothing is imported or called for it."""
    if type(name) is str and name in _REGISTERED_TASKS:
        return _REGISTERED_TASKS[name]
    if type(name) is str and name in PROJECT_TASKS:
        module, _, function = name.partition(":")
        return getattr(importlib.import_module(module), function)
    raise ResultFileError(f"{where}: task builder {name!r} is not a task of the project "
                          "(framework.PROJECT_TASKS) nor registered with framework.register_task; "
                          "nothing was imported or run for it")


def build_task(task: str, kwargs: Mapping[str, Any], where: str = "task") -> HybridProblem:
    """The problem of a saved solution: the builder named ``task`` (:func:`task_builder`)
    called with ``kwargs``, the problem of the Task it returns (or the first element).
    Keyword arguments the builder does not take are refused (``ResultFileError`` starting
    with ``where``) before it is called."""
    import inspect

    builder = task_builder(task, where)
    try:
        inspect.signature(builder).bind(**dict(kwargs))
    except TypeError as err:
        raise ResultFileError(f"{where}: task_kwargs {dict(kwargs)!r} do not fit task builder {task!r}: "
                              f"{err}") from None
    built = builder(**dict(kwargs))
    return getattr(built, "problem", None) or built[0]


def _solutions_file(out_dir: Path, name: str) -> Path:
    return Path(out_dir) / f"{name}_solutions.npz"


def save_result(out_dir: Path, name: str, result: ExperimentResult, run_id: str | None = None) -> Path:
    """One ``io.save`` file with every saved solution and array of ``result`` (and the
    ``run_id`` its JSON holds). A solution whose task builder is not known
    (:func:`task_builder`) is refused before anything is written: it could not replay."""
    for key, s in result.solutions.items():
        task_builder(s.task, f"{name}: solution {key!r}")
    solutions = {k: {"x0": np.asarray(s.x0), "u": np.asarray(s.u), "params": _numpy_tree(s.params),
                     "durations": np.atleast_1d(np.asarray(s.durations, np.float64)),
                     **({} if s.x is None else {"x": np.asarray(s.x)})}
                 for k, s in result.solutions.items()}
    tasks = {k: {"task": s.task, "task_kwargs": dict(s.task_kwargs), "cost": float(s.cost)}
             for k, s in result.solutions.items()}
    arrays = {k: _numpy_tree(v) for k, v in result.arrays.items()}
    return io.save(_solutions_file(out_dir, name), {"solutions": solutions, "arrays": arrays},
                   metadata={"experiment": name, "tasks": tasks, **({} if run_id is None else {"run_id": run_id})})


def _numpy_tree(tree):
    import jax

    return jax.tree_util.tree_map(lambda a: np.asarray(a) if hasattr(a, "shape") or np.isscalar(a) else a,
                                  tree)


def _load_set(out_dir: Path, name: str) -> tuple[dict, dict, dict]:
    path = _solutions_file(out_dir, name)
    meta = io.load_metadata(path)
    tasks = checked_tasks(path, meta)
    summary = summary_of_the_same_run(out_dir, name, path, meta)
    # The project's task modules register the parameter types the file holds (robot
    # parameters); a registered builder's module is imported already. Nothing else is imported.
    for module in sorted({t["task"].partition(":")[0] for t in tasks.values() if t["task"] in PROJECT_TASKS}):
        importlib.import_module(module)
    contents, meta = io.load(path)
    check_solutions(path, contents, tasks)
    return contents, meta, summary


def load_result(out_dir: str | os.PathLike, name: str) -> tuple[dict, dict]:
    """(contents, metadata) of ``NAME_solutions.npz``: ``contents["solutions"][key]`` has
    x0, u, params, durations (and x); ``metadata["tasks"][key]`` the task and its cost.

    The file is checked against ``NAME.json`` beside it: :class:`ResultFileError`, naming
    the file and the key, for a damaged or incomplete file, a missing or mistyped entry,
    or files of two different runs (their run ids differ, or ``NAME.json`` is missing).
    """
    contents, meta, _ = _load_set(Path(out_dir), name)
    return contents, meta


def replay(out_dir: str | os.PathLike, name: str) -> dict[str, tuple[float, float]]:
    """Re-run every saved solution of experiment ``name`` open loop, as saved.

    Returns key -> (replayed cost, reported cost): the saved controls through
    ``rollout(problem, x0, u, params, durations)`` of the problem rebuilt by its task builder
    (:func:`task_builder`: a project task or a registered one), next to the cost the
    experiment's JSON reports for it. Everything is checked before any builder is called:
    the set (:func:`load_result`), every builder's name, the JSON's costs and that what is
    applied is finite; :class:`ResultFileError` naming the file and the key otherwise.
    """
    import jax.numpy as jnp

    from ..ilqr import rollout

    out_dir = Path(out_dir)
    path, json_path = _solutions_file(out_dir, name), out_dir / f"{name}.json"
    contents, meta, summary = _load_set(out_dir, name)
    reported = {}
    for key, sol in contents["solutions"].items():
        task_builder(meta["tasks"][key]["task"], f"{path}: solution {key!r}")
        reported[key] = reported_cost(json_path, summary, key)
        refuse_non_finite_solution(path, key, sol)
    out = {}
    for key, sol in contents["solutions"].items():
        task = meta["tasks"][key]
        problem = build_task(task["task"], task["task_kwargs"], f"{path}: solution {key!r}")
        _, _, cost = rollout(problem, jnp.asarray(sol["x0"]), jnp.asarray(sol["u"]), sol["params"],
                             jnp.asarray(sol["durations"]))
        out[key] = (float(cost), reported[key])
    return out


# --------------------------------------------------------------------------------------
# The runner
# --------------------------------------------------------------------------------------


def print_comparison(comparison: Sequence[Mapping[str, Any]]) -> None:
    """Print the comparison rows, in their JSON form (``Quantity.as_dict``), as a table
    (nothing if there are none)."""
    rows = [(f"{q['quantity']} ({q['unit']})" if q["unit"] else q["quantity"], q["ours"], q["thesis"])
            for q in comparison]
    if rows:
        print(comparison_table(rows))


def run(experiment: Experiment, out_dir: str | os.PathLike, *, quick: bool = False, seed: int = 0,
        show_progress: bool = True) -> dict:
    """Run ``experiment`` and write its files to ``out_dir``; returns the JSON data.

    Files: ``NAME.json`` (the summary, ``"settings"`` with the wall and compile time,
    ``"thesis"``, ``"comparison"`` rows, ``"solutions"``: key -> {"cost", "task"},
    ``"figures"`` and ``"run_id"``), ``NAME_solutions.npz`` (:func:`save_result`, with the
    same run id, read with :func:`load_result`) and the figures (PNG), written as one set
    (:func:`~vsa_jax.experiments.common.write_result_set`): an interrupted or failed write
    leaves the previous set. ``out_dir`` is checked writable before anything is computed
    (``OSError`` naming it). The comparison table is printed. ``"settings"`` holds the fields of
    the settings ``compute`` received (:func:`settings_dict`), then the result's
    ``records``, then ``quick`` and the times.
    """
    out_dir = Path(out_dir)
    try:
        check_writable(out_dir)
    except OSError as err:
        message = f"cannot write the results of {experiment.name!r} to {out_dir}: {err.strerror or err}"
        raise (OSError(err.errno, message) if err.errno else OSError(message)) from err
    settings = experiment.settings(quick, seed)
    written = settings_dict(settings)
    t0 = time.perf_counter()
    _CompileClock.install()
    c0 = _CompileClock.seconds
    with Progress(enabled=show_progress) as progress:
        with progress.stage(experiment.name):
            result = experiment.compute(settings, progress)
        with progress.stage("saving results and figures"):
            run_id = new_run_id()
            data = {**result.summary,
                    "settings": {**written, **result.records, "quick": quick,
                                 "wall_time_s": time.perf_counter() - t0,
                                 "compile_time_s": _CompileClock.seconds - c0},
                    "thesis": dict(experiment.thesis),
                    "comparison": [q.as_dict() for q in result.comparison],
                    "solutions": {k: {"cost": float(s.cost), "task": s.task}
                                  for k, s in result.solutions.items()},
                    "figures": sorted(result.figures), "run_id": run_id}

            def write(folder: Path) -> None:
                save_result(folder, experiment.name, result, run_id)
                for fname, draw in result.figures.items():
                    draw(folder / fname)
                write_json(folder, experiment.name, data)

            write_result_set(out_dir, experiment.name, write)
    print_comparison(data["comparison"])
    for table in result.tables:
        print(table)
    return data
