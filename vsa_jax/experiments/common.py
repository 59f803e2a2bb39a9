"""Shared plumbing of the experiments: JSON result files, the set of files one run writes,
comparison tables and the record of the machine a run ran on."""

from __future__ import annotations

import contextlib
import importlib.metadata
import json
import math
import os
import platform
import shutil
import tempfile
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from .. import xla_tuning
from ..arraytypes import ArrayLike, PyTree
from ..ilqr import ILQROptions, Solution, solve, status_name
from ..io import atomic_open, sync_directory, write_text
from ..problem import HybridProblem


def to_jsonable(obj: Any) -> Any:
    """Convert numpy/JAX scalars and arrays (nested in dicts/lists) to plain JSON types."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if hasattr(obj, "tolist"):
        return to_jsonable(np.asarray(obj).tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json(out_dir: Path, name: str, data: dict) -> Path:
    """Write ``data`` (numpy values converted) to ``out_dir/name.json`` atomically, so a
    reader or an interrupted run never sees a partial file; returns the path."""
    return write_text(Path(out_dir) / f"{name}.json", json.dumps(to_jsonable(data), indent=2) + "\n")


class ResultFileError(ValueError):
    """A saved result that cannot be used as it is: a damaged or incomplete file, a missing
    or mistyped key, files of two different runs side by side, or a task builder that is
    not known. The message names the file and the key."""


def read_json(path: str | os.PathLike) -> dict:
    """The JSON object in ``path``; :class:`ResultFileError` naming the file if it is not
    valid JSON (e.g. truncated) or not an object. ``OSError`` as usual if it cannot be read."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise ResultFileError(f"{path}: not valid JSON ({err.msg} at line {err.lineno}, column "
                              f"{err.colno}): the file is damaged or truncated") from None
    except UnicodeDecodeError as err:
        raise ResultFileError(f"{path}: not UTF-8 text ({err.reason}): not a result file") from None
    if type(data) is not dict:
        raise ResultFileError(f"{path}: holds a JSON {type(data).__name__}, not the object of a result file")
    return data


def check_writable(out_dir: str | os.PathLike) -> Path:
    """Create ``out_dir`` if needed and write, then remove, a probe file there the way
    results are written (:func:`vsa_jax.io.atomic_open`), so that an unusable output
    directory fails before a long computation rather than after it. Returns the directory;
    raises the ``OSError`` of the failed step."""
    out_dir = Path(out_dir)
    probe = out_dir / ".vsa_jax-write-probe"
    with atomic_open(probe, "wb") as f:
        f.write(b"ok")
    os.unlink(probe)
    return out_dir


def new_run_id() -> str:
    """A fresh identifier for one run, written into every file of its result set."""
    return uuid.uuid4().hex


def write_result_set(out_dir: str | os.PathLike, name: str, write: Callable[[Path], None]) -> list[str]:
    """Write one run's files so that ``out_dir`` never holds files of two runs under one name.

    ``write(folder)`` writes every file of the set into a new hidden folder inside
    ``out_dir``, ``NAME.json`` among them. Only when it has returned are the files moved in
    (``os.replace``): first the previous ``NAME.json`` is removed, then the other files are
    moved, then ``NAME.json``. An exception in ``write`` (a full disk, Ctrl-C while drawing a
    figure) leaves the previous set untouched; one during the moves leaves no ``NAME.json``,
    which a reader reports as an incomplete set. The hidden folder is removed either way.
    Returns the names of the files moved in, ``NAME.json`` last.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    folder = Path(tempfile.mkdtemp(dir=out_dir, prefix=f".{name}.writing-"))
    try:
        write(folder)
        summary = f"{name}.json"
        if not (folder / summary).is_file():
            raise FileNotFoundError(f"{folder / summary}: the result set of {name!r} was written without it")
        files = sorted(p.name for p in folder.iterdir() if p.name != summary and not p.name.startswith("."))
        with contextlib.suppress(FileNotFoundError):
            os.unlink(out_dir / summary)
        for fname in files + [summary]:
            os.replace(folder / fname, out_dir / fname)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    sync_directory(out_dir)  # make the renames durable
    return files + [summary]


# Reading a result set back: each check names the file and the key

_TASK_FIELDS = (("task", (str,)), ("task_kwargs", (dict,)), ("cost", (int, float)))
#: The arrays every saved solution holds besides its ``params`` (and, optionally, ``x``).
SOLUTION_ARRAYS = ("x0", "u", "durations")


def checked_tasks(path: Path, meta: Mapping[str, Any]) -> dict:
    """``metadata["tasks"]`` of a solutions file, each entry's fields present and typed."""
    tasks = meta.get("tasks")
    if type(tasks) is not dict:
        got = "nothing" if tasks is None else type(tasks).__name__
        raise ResultFileError(f"{path}: metadata['tasks'] must be an object (solution -> task), got {got}")
    for key, entry in tasks.items():
        where = f"{path}: metadata['tasks'][{key!r}]"
        if type(entry) is not dict:
            raise ResultFileError(f"{where} must be an object, got {type(entry).__name__}")
        for field, types in _TASK_FIELDS:
            if field not in entry:
                raise ResultFileError(f"{where} has no {field!r}")
            if not isinstance(entry[field], types) or type(entry[field]) is bool:
                raise ResultFileError(f"{where}[{field!r}] must be {' or '.join(t.__name__ for t in types)}, "
                                      f"got {type(entry[field]).__name__}")
    return tasks


def check_solutions(path: Path, contents: Any, tasks: Mapping[str, Any]) -> None:
    """The solutions of a loaded file: one per task entry, each with its arrays."""
    solutions = contents.get("solutions") if type(contents) is dict else None
    if type(solutions) is not dict:
        raise ResultFileError(f"{path}: holds no 'solutions' object: not a solutions file of an experiment")
    missing = [key for key in tasks if key not in solutions]
    if missing:
        raise ResultFileError(f"{path}: metadata['tasks'] names solution {missing[0]!r}, which the file does not hold")
    for key, sol in solutions.items():
        if key not in tasks:
            raise ResultFileError(f"{path}: solution {key!r} has no entry in metadata['tasks']")
        for field in (*SOLUTION_ARRAYS, "params"):
            if type(sol) is not dict or field not in sol:
                raise ResultFileError(f"{path}: solutions[{key!r}] has no {field!r}")
        for field in SOLUTION_ARRAYS:
            if not (isinstance(sol[field], np.ndarray) and sol[field].dtype.kind in "biuf"):
                raise ResultFileError(f"{path}: solutions[{key!r}][{field!r}] must be a real array, "
                                      f"got {type(sol[field]).__name__}")


def summary_of_the_same_run(out_dir: Path, name: str, path: Path, meta: Mapping[str, Any]) -> dict:
    """``NAME.json`` beside the solutions file ``path``, refused unless both carry the same
    run id (sets written before run ids, with neither, are read as one run)."""
    json_path = out_dir / f"{name}.json"
    try:
        summary = read_json(json_path)
    except FileNotFoundError:
        raise ResultFileError(f"{json_path}: missing beside {path}: the run that wrote {path.name} did not "
                              "finish, or the files were separated; rerun the experiment") from None
    ours, theirs = meta.get("run_id"), summary.get("run_id")
    if ours != theirs:
        raise ResultFileError(f"{path} (run {ours or 'without a run id'}) and {json_path} (run "
                              f"{theirs or 'without a run id'}) are files of two different runs; "
                              "rerun the experiment")
    return summary


def reported_cost(json_path: Path, summary: Mapping[str, Any], key: str) -> float:
    """The cost ``NAME.json`` (read into ``summary``) reports for solution ``key`` (NaN
    where it wrote null: the JSON holds non-finite numbers as null)."""
    reported = summary.get("solutions")
    if type(reported) is not dict:
        got = "nothing" if reported is None else type(reported).__name__
        raise ResultFileError(f"{json_path}: 'solutions' must be an object (solution -> cost), got {got}")
    entry = reported.get(key)
    if type(entry) is not dict or "cost" not in entry:
        raise ResultFileError(f"{json_path}: 'solutions' has no entry {key!r} with a 'cost' "
                              "(the solutions file beside it holds that solution)")
    cost = entry["cost"]
    if cost is None:  # what the JSON writer makes of NaN and inf
        return math.nan
    if not isinstance(cost, (int, float)) or type(cost) is bool:
        raise ResultFileError(f"{json_path}: solutions[{key!r}]['cost'] must be a number, got {type(cost).__name__}")
    return float(cost)


def refuse_non_finite_solution(path: Path, key: str, sol: Mapping[str, Any]) -> None:
    """What a replay applies must be finite: NaN or inf would only replay to NaN."""
    import jax

    leaves = [(f"[{f!r}]", sol[f]) for f in SOLUTION_ARRAYS]
    leaves += [(f"['params']{jax.tree_util.keystr(p)}", leaf)
               for p, leaf in jax.tree_util.tree_leaves_with_path(sol["params"])]
    for where, leaf in leaves:
        arr = np.asarray(leaf)
        if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
            raise ResultFileError(f"{path}: solutions[{key!r}]{where} holds NaN or inf: the saved solution "
                                  "cannot replay to a cost")


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        a = abs(float(v))
        if a != 0 and (a < 1e-3 or a >= 1e5):
            return f"{float(v):.3e}"
        return f"{float(v):.4g}"
    return str(v)


def timed_solves(problem: HybridProblem, x0: ArrayLike, u_init: ArrayLike, params: PyTree, durations: ArrayLike,
                 options: ILQROptions, repeats: int) -> tuple[Solution, dict]:
    """A first solve (it compiles) and ``repeats`` timed re-solves of the same problem: the
    last :class:`~vsa_jax.Solution` and the row fields ``iterations``, ``solve_s`` (the
    median re-solve, s), ``per_iteration_ms``, ``compile_s`` (the first solve minus that
    median: compiling and first-call overhead), ``cost`` and ``status``."""
    def once():
        t0 = time.perf_counter()
        sol = jax.block_until_ready(solve(problem, x0, u_init, params, durations, options=options))
        return sol, time.perf_counter() - t0

    sol, first = once()
    times = []
    for _ in range(repeats):
        sol, seconds = once()
        times.append(seconds)
    solve_s, iterations = float(np.median(times)), int(sol.iterations)
    return sol, {"iterations": iterations, "solve_s": solve_s, "per_iteration_ms": 1e3 * solve_s / max(iterations, 1),
                 "compile_s": max(first - solve_s, 0.0), "cost": float(sol.cost), "status": status_name(sol.status)}


def comparison_table(rows: Sequence[Sequence], header: Sequence[str] = ("quantity", "ours", "thesis")) -> str:
    """A plain-text table; each row is (label, ours, thesis[, more...])."""
    cells = [list(map(str, header))] + [[_fmt(c) if i else str(c) for i, c in enumerate(r)] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    line = lambda r: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))  # noqa: E731
    sep = "  ".join("-" * w for w in widths)
    return "\n".join([line(cells[0]), sep] + [line(r) for r in cells[1:]])


def machine_record() -> dict:
    """What a run's compiled programs depend on besides the code: the JAX version, the CPU
    (model, cores and vector extensions, from /proc/cpuinfo where there is one) and the XLA
    flags and options in effect."""
    cpuinfo = Path("/proc/cpuinfo")
    lines = cpuinfo.read_text().splitlines() if cpuinfo.exists() else []

    def field(key: str) -> str:
        return next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith(key)), "")

    flags = field("flags").split()
    return {"jax": importlib.metadata.version("jax"), "jaxlib": importlib.metadata.version("jaxlib"),
            "cpu": field("model name") or platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
            "cpu_vector_extensions": [f for f in ("avx", "avx2", "fma", "avx512f") if f in flags],
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "xla_tuning": xla_tuning.status()}
