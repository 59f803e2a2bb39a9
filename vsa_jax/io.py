"""Saving and loading results without loss: one ``.npz`` with the arrays and a JSON
description of the structure and metadata (library version, settings).

Works for any nesting of NamedTuples registered here (solutions, temporal-optimisation
results, learner states), dicts, lists, tuples, arrays and plain scalars/strings/None.
Arrays round-trip bit-identically (dtype and shape preserved).
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np

_REGISTRY: dict = {}


@contextlib.contextmanager
def atomic_open(path, mode: str = "wb"):
    """Open a temporary file beside ``path`` for writing; on success it is flushed, fsynced
    and renamed over ``path`` (``os.replace``), so a reader (or a crash) sees either the
    old file or the complete new one, never a partial one. On an exception the temporary
    file is removed and ``path`` is left untouched.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # make the rename itself durable
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


def register(cls):
    """Make a NamedTuple class loadable by name (returns the class: usable as decorator)."""
    _REGISTRY[cls.__name__] = cls
    return cls


def _known():
    # Imported lazily so that this module has no import cycle with the solver.
    from .ilqr import History, Solution
    from .timing import TimingResult

    for cls in (Solution, History, TimingResult):
        register(cls)
    try:
        from .learning.local_regression import LocalRegressionState
        register(LocalRegressionState)
    except ImportError:  # pragma: no cover - learner is part of the package
        pass


def _encode(obj, arrays: dict):
    if hasattr(obj, "_fields") and isinstance(obj, tuple):
        name = type(obj).__name__
        return {"namedtuple": name, "fields": {f: _encode(getattr(obj, f), arrays) for f in obj._fields}}
    if isinstance(obj, dict):
        return {"dict": {str(k): _encode(v, arrays) for k, v in obj.items()}}
    if isinstance(obj, (list, tuple)):
        return {"list" if isinstance(obj, list) else "tuple": [_encode(v, arrays) for v in obj]}
    if obj is None or isinstance(obj, (bool, str)):
        return {"value": obj}
    if isinstance(obj, (int, float)) and not isinstance(obj, bool):
        return {"scalar": type(obj).__name__, "array": _store(np.asarray(obj), arrays)}
    return {"array": _store(np.asarray(obj), arrays)}


def _store(arr: np.ndarray, arrays: dict) -> str:
    key = f"a{len(arrays)}"
    arrays[key] = arr
    return key


def _decode(spec, arrays):
    if "namedtuple" in spec:
        cls = _REGISTRY.get(spec["namedtuple"])
        if cls is None:
            raise ValueError(f"unknown result type {spec['namedtuple']!r}: register() it first")
        return cls(**{f: _decode(v, arrays) for f, v in spec["fields"].items()})
    if "dict" in spec:
        return {k: _decode(v, arrays) for k, v in spec["dict"].items()}
    if "list" in spec:
        return [_decode(v, arrays) for v in spec["list"]]
    if "tuple" in spec:
        return tuple(_decode(v, arrays) for v in spec["tuple"])
    if "value" in spec:
        return spec["value"]
    arr = arrays[spec["array"]]
    if "scalar" in spec:
        return {"int": int, "float": float}[spec["scalar"]](arr)
    return arr


def save(path, obj, metadata: dict | None = None) -> Path:
    """Write ``obj`` (and JSON-serialisable ``metadata``) to ``path`` (.npz)."""
    from . import __version__

    _known()
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict = {}
    structure = _encode(obj, arrays)
    header = {"vsa_jax_version": __version__, "structure": structure, "metadata": metadata or {}}
    np.savez(path, __header__=np.frombuffer(json.dumps(header).encode(), dtype=np.uint8), **arrays)
    return path


def load(path):
    """Read what :func:`save` wrote: returns (obj, metadata). Arrays come back as numpy."""
    _known()
    with np.load(Path(path), allow_pickle=False) as data:
        header = json.loads(bytes(data["__header__"]).decode())
        arrays = {k: data[k] for k in data.files if k != "__header__"}
    meta = dict(header.get("metadata", {}))
    meta["vsa_jax_version"] = header.get("vsa_jax_version")
    return _decode(header["structure"], arrays), meta
