"""Saving and loading results without loss, and writing files atomically.

``save`` writes one ``.npz`` with the arrays and a JSON header describing the structure
and metadata (library version, settings); ``load`` reads it back. Supported, at any
nesting:

* NamedTuples registered with ``register``: solutions and temporal-optimisation results
  always, others (learner states, robot parameters) once the module that defines them,
  which registers them, is imported;
* dicts (and their key types: ``str`` keys, or ``int``/``float``/``bool``/``None`` keys, so
  ``{1: a, "1": b}`` comes back with both keys), lists and tuples, of exactly those types;
* numpy and JAX arrays, bit-identical in dtype and shape, including extended dtypes such as
  ``bfloat16`` (stored as raw bytes plus the dtype's name); numpy scalars (``np.float64``)
  come back as numpy scalars of the same dtype;
* ``None``, ``bool``, ``int``, ``float``, ``complex`` and ``str``.

Anything else (arbitrary objects, unregistered classes, subclasses of the containers, object
arrays, callables) is refused by ``save`` with a ``TypeError`` naming where it sits in
the object, e.g. ``obj['a'][2]``: a file is only written if ``load`` can restore it.

Every file the package writes goes through ``atomic_open`` (or ``save_arrays``,
``write_text``), so an interrupted or killed run leaves either the previous complete
file or the new complete one, never a truncated one.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import tempfile
import zipfile
import zlib
from collections.abc import Iterator
from importlib import metadata as _metadata
from pathlib import Path
from typing import IO, Any, TypeVar

import jax
import numpy as np

from .arraytypes import ArrayLike

FORMAT = "vsa_jax.io"
# Version 1 files (no "format_version" in the header) are read as well; a file with a higher
# version was written by a newer vsa_jax and is refused rather than misread.
FORMAT_VERSION = 2
_HEADER = "__header__"
_JSON_SCALARS = (type(None), bool, int, float, str)
_REGISTRY: dict = {}
_NamedTupleClass = TypeVar("_NamedTupleClass", bound=type)


def _new_file_mode() -> int:
    """Permissions ``open()`` gives a new file: 0o666 less the process' umask."""
    try:  # Linux reports the umask without changing it (os.umask would, process-wide)
        with open("/proc/self/status") as f:
            umask = next(int(line.split()[1], 8) for line in f if line.startswith("Umask:"))
    except (OSError, StopIteration, ValueError, IndexError):
        umask = os.umask(0o022)
        os.umask(umask)
    return 0o666 & ~umask


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path`` for writing (``mode`` "wb", or "w" for UTF-8
    text); on success it is flushed, fsynced and renamed over ``path`` (``os.replace``), so a
    reader (or a crash) sees either the old file or the complete new one, never a partial
    one. The file gets the permissions a plain ``open()`` would give it (not mkstemp's 0600).
    On an exception (KeyboardInterrupt included) the temporary file is removed and ``path``
    is left untouched. Missing parent directories are created.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, _new_file_mode())
        with os.fdopen(fd, mode, **({"encoding": "utf-8"} if mode == "w" else {})) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    sync_directory(path.parent)  # make the rename itself durable


def sync_directory(path: str | os.PathLike) -> None:
    """fsync the directory ``path``, so that renames into it survive a crash; a file system
    that cannot sync directories is left as it is."""
    with contextlib.suppress(OSError):
        dir_fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path."""
    with atomic_open(path, "w") as f:
        f.write(text)
    return Path(path)


def save_arrays(path: str | os.PathLike, /, **arrays: ArrayLike) -> Path:
    """``np.savez(path, **arrays)``, but atomic and at exactly ``path`` (no ".npz" added)."""
    with atomic_open(path, "wb") as f:
        np.savez(f, **arrays)
    return Path(path)


def register(cls: _NamedTupleClass) -> _NamedTupleClass:
    """Make a NamedTuple class loadable by name (returns the class: usable as decorator)."""
    if not (isinstance(cls, type) and issubclass(cls, tuple) and hasattr(cls, "_fields")):
        raise TypeError(f"register() takes a NamedTuple class, got {cls!r}")
    _REGISTRY[cls.__name__] = cls
    return cls


def _known():
    # Imported lazily so that this module has no import cycle with the solver.
    from .ilqr import History, Multipliers, Solution
    from .timing import TimingResult

    for cls in (Solution, History, Multipliers, TimingResult):
        register(cls)


@functools.cache
def _library_version() -> str:
    """The installed vsa_jax's version (``vsa_jax.__version__``), "0.0.0" in a source tree
    that is not installed."""
    try:
        return _metadata.version("vsa_jax")
    except _metadata.PackageNotFoundError:
        return "0.0.0"


def _refuse(where: str, what: str):
    return TypeError(f"cannot save {where}: {what}. Only what load() restores exactly is saved: "
                     "registered NamedTuples, dict/list/tuple, numpy/JAX arrays, numpy scalars, "
                     "None/bool/int/float/complex/str")


def _encode(obj, arrays: dict, where: str):
    """JSON description of ``obj``, its arrays appended to ``arrays``; ``where`` is its
    position inside the saved object (for error messages)."""
    kind = type(obj)
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):
        name = kind.__name__
        if _REGISTRY.get(name) is not kind:
            raise _refuse(where, f"NamedTuple class {kind.__module__}.{kind.__qualname__} is not "
                                 "registered (call vsa_jax.io.register on it)")
        return {"namedtuple": name,
                "fields": {f: _encode(getattr(obj, f), arrays, f"{where}.{f}") for f in obj._fields}}
    if kind is dict:
        for key in obj:
            if type(key) not in _JSON_SCALARS:
                raise _refuse(f"{where}[{key!r}]", f"dict key of type {type(key).__name__} (keys "
                                                   "must be str, int, float, bool or None)")
        items = [(k, _encode(v, arrays, f"{where}[{k!r}]")) for k, v in obj.items()]
        if all(type(k) is str for k in obj):
            return {"dict": dict(items)}
        return {"dict_items": [list(item) for item in items]}  # JSON keeps 1 and "1" apart here
    if kind in (list, tuple):
        return {kind.__name__: [_encode(v, arrays, f"{where}[{i}]") for i, v in enumerate(obj)]}
    if kind in _JSON_SCALARS:  # Python's json writes floats exactly (repr), NaN/inf included
        return {"value": obj}
    if kind is complex:
        return {"scalar": "complex", "array": _store(np.asarray(obj), arrays)}
    if isinstance(obj, np.generic):
        return {**_array_spec(np.asarray(obj), arrays, where), "item": True}
    if kind is np.ndarray or isinstance(obj, jax.Array):
        try:
            arr = np.asarray(obj)
        except Exception as err:  # e.g. JAX PRNG key arrays
            raise _refuse(where, f"{kind.__name__} cannot be converted to numpy ({err})") from None
        return _array_spec(arr, arrays, where)
    raise _refuse(where, f"unsupported type {kind.__module__}.{kind.__qualname__}")


def _array_spec(arr: np.ndarray, arrays: dict, where: str) -> dict:
    if arr.dtype.hasobject:
        raise _refuse(where, f"array of dtype {arr.dtype} holds Python objects")
    if _npy_keeps(arr.dtype):
        return {"array": _store(arr, arrays)}
    # Extended dtypes (ml_dtypes' bfloat16, float8_*, int4...) would come back from .npy as
    # void: keep the raw bytes and the name, and view the bytes as that dtype on load.
    if _dtype_named(arr.dtype.name) != arr.dtype:
        raise _refuse(where, f"dtype {arr.dtype} cannot be found again by its name")
    return {"array": _store(arr.view(f"V{arr.dtype.itemsize}"), arrays), "dtype": arr.dtype.name}


def _npy_keeps(dtype: np.dtype) -> bool:
    """Whether the .npy format restores ``dtype`` itself."""
    fmt = np.lib.format
    try:
        return fmt.descr_to_dtype(fmt.dtype_to_descr(dtype)) == dtype
    except TypeError:  # a descr numpy writes but cannot read (e.g. float8_e5m2's "<f1")
        return False


def _dtype_named(name: str):
    try:
        return np.dtype(name)
    except TypeError:
        pass
    try:  # extended dtypes are known to numpy by name once ml_dtypes is imported
        import ml_dtypes  # noqa: F401

        return np.dtype(name)
    except (ImportError, TypeError):
        return None


def _store(arr: np.ndarray, arrays: dict) -> str:
    key = f"a{len(arrays)}"
    arrays[key] = arr
    return key


def _decode(spec, arrays, where="obj"):
    """The object ``spec`` describes; ``where`` is its position (for error messages)."""
    if "namedtuple" in spec:
        cls = _REGISTRY.get(spec["namedtuple"])
        if cls is None:
            raise ValueError(f"unknown result type {spec['namedtuple']!r} at {where}: import the module that "
                             "defines it (or register() it) first")
        return cls(**{f: _decode(v, arrays, f"{where}.{f}") for f, v in spec["fields"].items()})
    if "dict" in spec:
        return {k: _decode(v, arrays, f"{where}[{k!r}]") for k, v in spec["dict"].items()}
    if "dict_items" in spec:
        return {k: _decode(v, arrays, f"{where}[{k!r}]") for k, v in spec["dict_items"]}
    if "list" in spec or "tuple" in spec:
        kind = "list" if "list" in spec else "tuple"
        items = [_decode(v, arrays, f"{where}[{i}]") for i, v in enumerate(spec[kind])]
        return items if kind == "list" else tuple(items)
    if "value" in spec:
        return spec["value"]
    if spec["array"] not in arrays:
        raise ValueError(f"damaged vsa_jax result file: the array {spec['array']!r} holding {where} is missing "
                         "(truncated or edited?)")
    arr = arrays[spec["array"]]
    if "scalar" in spec:  # Python complex (and, in version 1 files, int and float)
        return {"int": int, "float": float, "complex": complex}[spec["scalar"]](arr)
    if "dtype" in spec:
        dtype = _dtype_named(spec["dtype"])
        if dtype is None:
            raise ValueError(f"array of dtype {spec['dtype']!r} at {where}, unknown here (is ml_dtypes installed?)")
        arr = arr.view(dtype)
    return arr[()] if spec.get("item") else arr


def _metadata_json(value, where: str = "metadata"):
    """``value`` as plain JSON types (numpy scalars/arrays become numbers/lists); TypeError
    naming the place of anything JSON cannot hold without loss."""
    if type(value) is dict:
        for key in value:
            if type(key) is not str:
                raise TypeError(f"{where}: keys must be str, got {key!r} ({type(key).__name__})")
        return {k: _metadata_json(v, f"{where}[{k!r}]") for k, v in value.items()}
    if type(value) in (list, tuple):
        return [_metadata_json(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if type(value) in _JSON_SCALARS:
        return value
    if isinstance(value, (np.generic, np.ndarray, jax.Array)) and np.asarray(value).dtype.kind in "biufU":
        return np.asarray(value).tolist()
    raise TypeError(f"{where}: {type(value).__name__} is not JSON-serialisable")


def save(path: str | os.PathLike, obj: Any, metadata: dict | None = None) -> Path:
    """Write ``obj`` (and JSON ``metadata``, numpy numbers allowed) to exactly ``path``
    (conventionally ``.npz``; no suffix is added or changed), atomically. Returns the path.

    Raises ``TypeError`` naming the offending place (``obj['a'][2]``, ``metadata['k']``)
    before anything is written if part of ``obj`` could not be loaded back exactly.
    """
    _known()
    path = Path(path)
    arrays: dict = {}
    header = {"format": FORMAT, "format_version": FORMAT_VERSION, "vsa_jax_version": _library_version(),
              "structure": _encode(obj, arrays, "obj"), "metadata": _metadata_json(metadata or {})}
    save_arrays(path, **{_HEADER: np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)}, **arrays)
    return path


def _not_result_file(path, reason) -> ValueError:
    return ValueError(f"{path}: not a vsa_jax result file ({reason})")


def _read(path: Path, *, arrays: bool) -> tuple[dict, dict]:
    """(header, arrays) of a file ``save`` wrote (arrays empty unless asked for), with every
    check of :func:`load`: an .npz archive, undamaged, with a vsa_jax header of a known
    format version."""
    with open(path, "rb") as f:
        magic = f.read(4)
    if magic != b"PK\x03\x04":  # an .npz is a zip archive
        raise _not_result_file(path, "not an .npz archive")
    broken = (ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error)
    try:
        data = np.load(path, allow_pickle=False)
    except broken as err:  # a truncated archive
        raise _not_result_file(path, f"damaged: {err}") from None
    with data:
        if _HEADER not in data.files:
            raise _not_result_file(path, "an .npz archive without the vsa_jax header")
        try:
            header = json.loads(bytes(data[_HEADER]).decode())
            stored = {k: data[k] for k in data.files if k != _HEADER} if arrays else {}
        except broken + (OSError,) as err:
            raise _not_result_file(path, f"damaged: {err}") from None
    if not (isinstance(header, dict) and "structure" in header and header.get("format", FORMAT) == FORMAT):
        raise _not_result_file(path, "unrecognised header")
    version = header.get("format_version", 1)
    if type(version) is not int or not 1 <= version <= FORMAT_VERSION:
        raise ValueError(f"{path}: vsa_jax result format version {version!r} (written by vsa_jax "
                         f"{header.get('vsa_jax_version')}) is unknown to vsa_jax {_library_version()}, "
                         f"which reads versions 1 to {FORMAT_VERSION}; upgrade vsa_jax to load it")
    return header, stored


def load_metadata(path: str | os.PathLike) -> dict:
    """The metadata ``save`` stored in ``path``, without decoding the object (e.g. to
    import the modules that register the types it holds before :func:`load`). Raises as
    :func:`load` does for a file that is not one ``save`` wrote."""
    header, _ = _read(Path(path), arrays=False)
    return dict(header.get("metadata", {}))


def load(path: str | os.PathLike) -> tuple[Any, dict]:
    """Read what ``save`` wrote: returns (obj, metadata); arrays come back as numpy.

    Raises ``ValueError`` naming the file if it is not such a file (another .npz, a text
    file, a truncated or damaged file; an archive that lacks an array its header lists is
    named with the place of that array, e.g. ``obj['learner_state']['theta']``) or was
    written in a newer format than this vsa_jax reads; ``OSError`` (e.g.
    FileNotFoundError) as usual if it cannot be opened. A learner file
    (:func:`vsa_jax.learning.local_regression.save`) is such a file too: ``load`` returns
    its ``{"learner_state": {name: array}}`` and the config in the metadata.
    """
    _known()
    path = Path(path)
    header, arrays = _read(path, arrays=True)
    try:
        obj = _decode(header["structure"], arrays)
    except (KeyError, TypeError, IndexError, AttributeError) as err:
        raise _not_result_file(path, f"damaged structure: {err!r}") from None
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    meta = dict(header.get("metadata", {}))
    meta["vsa_jax_version"] = header.get("vsa_jax_version")
    return obj, meta
