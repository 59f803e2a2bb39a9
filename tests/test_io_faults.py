"""Faults of vsa_jax.io: values that used to make unloadable or lossy files, files that are
not result files, and atomic writes (permissions, clean-up, a writer killed mid-save, a
reader beside a writer)."""

import collections
import json
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from typing import NamedTuple

import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from vsa_jax import io
from vsa_jax.experiments.common import write_json
from vsa_jax.ilqr import History, Solution
from vsa_jax.learning.local_regression import LocalRegressionState
from vsa_jax.timing import TimingResult


def assert_same(a, b, where="obj"):
    """Exact equality: same types (NamedTuple classes, containers, scalar types), same dict
    keys with their types, arrays bit-identical in dtype and shape."""
    assert type(a) is type(b), f"{where}: {type(a)} != {type(b)}"
    if isinstance(a, dict):
        assert [(type(k), k) for k in a] == [(type(k), k) for k in b], where
        for k in a:
            assert_same(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, (np.ndarray, np.generic)):
        assert a.dtype == b.dtype and np.shape(a) == np.shape(b), where
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes(), where
    elif isinstance(a, float):
        assert repr(a) == repr(b), where  # NaN and -0.0 included
    else:
        assert a == b, where


def round_trip(tmp_path, obj, metadata=None):
    back, meta = io.load(io.save(tmp_path / "r.npz", obj, metadata))
    return back, meta


def no_temp_files(directory):
    return [p.name for p in directory.iterdir() if p.name.endswith(".tmp")] == []


# --- values that used to make unloadable or lossy files ------------------------------------

@pytest.mark.parametrize("value", [np.float64(1.5), np.float32(-0.0), np.float16(3.0), np.int8(-3),
                                   np.int64(2**62), np.uint64(2**64 - 1), np.bool_(True),
                                   np.complex128(1 - 2j), np.str_("text"), np.datetime64("2024-01-02"),
                                   np.float64("nan")])
def test_numpy_scalars_round_trip_as_the_same_numpy_scalar(tmp_path, value):
    back, _ = round_trip(tmp_path, {"v": value, "in_list": [value]})
    assert_same(back, {"v": value, "in_list": [value]})


@pytest.mark.parametrize("value", [0, -7, 2**80, 1.5, -0.0, float("inf"), float("nan"), 1e-310, True,
                                   None, "", "é\n", 2 + 3j])
def test_python_scalars_round_trip_exactly(tmp_path, value):
    back, _ = round_trip(tmp_path, [value])
    assert_same(back, [value])


def test_dict_keys_of_different_types_are_all_kept(tmp_path):
    obj = {1: "int", "1": "str", None: "none", 2.5: "float", False: "bool", "nested": {0: [1], "0": [2]}}
    back, _ = round_trip(tmp_path, obj)
    assert_same(back, obj)


@pytest.mark.parametrize("key, where", [((1, 2), "obj['a'][(1, 2)]"), (np.int64(1), "obj['a'][np.int64(1)]"),
                                        (frozenset(), "obj['a'][frozenset()]")])
def test_dict_keys_that_json_cannot_keep_are_refused_with_their_path(tmp_path, key, where):
    with pytest.raises(TypeError) as err:
        io.save(tmp_path / "r.npz", {"a": {key: 1}})
    assert where in str(err.value)
    assert not (tmp_path / "r.npz").exists()


@pytest.mark.parametrize("dtype", [jnp.bfloat16, ml_dtypes.float8_e4m3fn, ml_dtypes.float8_e5m2, ml_dtypes.int4])
@pytest.mark.parametrize("shape", [(), (5,), (2, 3)])
def test_extended_dtypes_round_trip_bit_identically(tmp_path, dtype, shape):
    arr = np.asarray(jnp.asarray(np.linspace(-3.0, 3.0, int(np.prod(shape))).reshape(shape)).astype(dtype))
    obj = {"np": arr, "jax": jnp.asarray(arr), "scalar": arr.reshape(-1)[0]}
    back, _ = round_trip(tmp_path, obj)
    assert_same(back["np"], arr)
    assert_same(back["jax"], arr)
    assert_same(back["scalar"], arr.reshape(-1)[0])


class Unregistered(NamedTuple):
    a: object


@io.register
class Registered(NamedTuple):
    a: object
    b: object = None


class Plain:
    pass


@pytest.mark.parametrize("obj, where", [
    ({"a": [1, 2, object()]}, "obj['a'][2]"),
    ({"a": [1, 2, Plain()]}, "obj['a'][2]"),
    ({"f": print}, "obj['f']"),
    ({"f": lambda x: x}, "obj['f']"),
    ([np.array([1, "a", None], dtype=object)], "obj[0]"),
    ({"s": np.zeros(2, [("a", "O")])}, "obj['s']"),
    ({"t": (1, Unregistered(1))}, "obj['t'][1]"),
    (Registered(a={"x": {1, 2}}), "obj.a['x']"),
    ({"d": collections.OrderedDict(a=1)}, "obj['d']"),
    ({"m": np.ma.masked_array([1.0, 2.0], mask=[0, 1])}, "obj['m']"),
    ({"b": b"bytes"}, "obj['b']"),
])
def test_objects_load_cannot_restore_are_refused_at_save_time(tmp_path, obj, where):
    target = tmp_path / "r.npz"
    with pytest.raises(TypeError) as err:
        io.save(target, obj)
    assert f"cannot save {where}:" in str(err.value)
    assert list(tmp_path.iterdir()) == []


def test_refused_save_leaves_the_previous_file_intact(tmp_path):
    target = io.save(tmp_path / "r.npz", {"v": 1})
    with pytest.raises(TypeError):
        io.save(target, {"v": object()})
    assert io.load(target)[0] == {"v": 1}


def test_a_class_that_shares_a_registered_name_is_refused(tmp_path):
    class Registered(NamedTuple):  # same name, other class: would load as the other one
        a: object

    with pytest.raises(TypeError, match="not registered"):
        io.save(tmp_path / "r.npz", Registered(1))


def test_metadata_takes_numpy_numbers_and_refuses_what_json_cannot_hold(tmp_path):
    _, meta = round_trip(tmp_path, 1, {"x": np.float64(0.1), "n": np.int32(3), "v": np.arange(3), "l": (1, "a")})
    assert meta["x"] == 0.1 and type(meta["x"]) is float and meta["n"] == 3 and meta["v"] == [0, 1, 2]
    assert meta["l"] == [1, "a"]
    for bad, where in (({"a": {1: 2}}, "metadata['a']"), ({"a": [object()]}, "metadata['a'][0]")):
        with pytest.raises(TypeError, match=re.escape(where)):
            io.save(tmp_path / "m.npz", 1, bad)
    assert not (tmp_path / "m.npz").exists()


@pytest.mark.parametrize("name", ["result.v1", "result", "result.tar.npz", "r.NPZ"])
def test_the_path_is_kept_exactly(tmp_path, name):
    path = io.save(tmp_path / name, {"a": np.arange(3)})
    assert path == tmp_path / name and path.is_file()
    assert [p.name for p in tmp_path.iterdir()] == [name]
    assert_same(io.load(path)[0], {"a": np.arange(3)})


def test_result_named_tuples_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    history = History(*(rng.normal(size=5) for _ in range(5)), accepted=np.array([True, False] * 2 + [True]))
    sol = Solution(u=rng.normal(size=(6, 2)), x=rng.normal(size=(7, 3)), x_pre=np.zeros((0, 3)),
                   gains=rng.normal(size=(6, 2, 3)), feedforward=rng.normal(size=(6, 2)),
                   cost=np.asarray(1.25), status=np.asarray(1, np.int32), iterations=np.asarray(4),
                   mu=np.float64(1e-6), durations=np.array([0.5, 0.7]), history=history)
    timing = TimingResult(solution=sol, durations=np.array([0.5, 0.7]), switching_times=np.array([0.5, 1.2]),
                          cost=1.25, outer_iterations=3, converged=True,
                          history={"cost": [np.float64(2.0), np.float64(1.25)], "stopped": "tol"})
    state = LocalRegressionState(**{f: rng.normal(size=(2, 3)) for f in LocalRegressionState._fields})
    obj = {"timing": timing, "state": state, "many": [sol, sol]}
    back, meta = round_trip(tmp_path, obj, {"settings": {"N": 6}})
    assert_same(back, obj)
    assert meta["settings"] == {"N": 6} and meta["vsa_jax_version"]
    # JAX arrays come back as numpy arrays with the same bits
    back, _ = round_trip(tmp_path, sol._replace(x=jnp.asarray(sol.x), cost=jnp.asarray(sol.cost)))
    assert_same(back, sol)


_leaves = st.one_of(
    st.none(), st.booleans(), st.integers(), st.floats(allow_nan=True), st.text(max_size=5),
    st.complex_numbers(allow_nan=False),
    hnp.arrays(hnp.scalar_dtypes(), hnp.array_shapes(min_dims=0, max_dims=3, max_side=3)),
    hnp.from_dtype(np.dtype("float64")).map(np.float64),
)
_keys = st.one_of(st.text(max_size=3), st.integers(-3, 3), st.none(), st.floats(allow_nan=False))
_trees = st.recursive(_leaves, lambda c: st.one_of(
    st.lists(c, max_size=3), st.lists(c, max_size=3).map(tuple), st.dictionaries(_keys, c, max_size=3)),
    max_leaves=8)


@settings(max_examples=40, deadline=None, database=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(obj=_trees)
def test_any_supported_nesting_round_trips_exactly(tmp_path, obj):
    back, _ = round_trip(tmp_path, obj)
    assert_same(back, obj)


# --- files that are not (loadable) result files ---------------------------------------------

def _rewrite_header(path, change):
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    header = json.loads(bytes(arrays["__header__"]).decode())
    change(header)
    arrays["__header__"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    with open(path, "wb") as f:
        np.savez(f, **arrays)


@pytest.mark.parametrize("version", [io.FORMAT_VERSION + 1, 99, "2", None, 0])
def test_an_unknown_format_version_is_refused(tmp_path, version):
    path = io.save(tmp_path / "r.npz", {"a": 1})
    _rewrite_header(path, lambda h: h.update(format_version=version))
    with pytest.raises(ValueError) as err:
        io.load(path)
    assert str(path) in str(err.value) and repr(version) in str(err.value)


def test_the_format_version_is_stored(tmp_path):
    with np.load(io.save(tmp_path / "r.npz", 1)) as data:
        header = json.loads(bytes(data["__header__"]).decode())
    assert header["format"] == "vsa_jax.io" and header["format_version"] == io.FORMAT_VERSION


def test_files_of_the_first_format_still_load(tmp_path):
    """Files written before the format version was stored: Python numbers as 0-d arrays."""
    header = {"vsa_jax_version": "0.1.0", "metadata": {"seed": 0},
              "structure": {"dict": {"x": {"scalar": "float", "array": "a0"}, "n": {"scalar": "int", "array": "a1"},
                                     "u": {"array": "a2"}, "s": {"value": "ok"}}}}
    path = tmp_path / "old.npz"
    np.savez(path, __header__=np.frombuffer(json.dumps(header).encode(), dtype=np.uint8),
             a0=np.asarray(0.1), a1=np.asarray(3), a2=np.arange(4.0))
    obj, meta = io.load(path)
    assert_same(obj, {"x": 0.1, "n": 3, "u": np.arange(4.0), "s": "ok"})
    assert meta == {"seed": 0, "vsa_jax_version": "0.1.0"}


def _not_result_file(path):
    with pytest.raises(ValueError) as err:
        io.load(path)
    assert str(path) in str(err.value) and "not a vsa_jax result file" in str(err.value)


def test_other_files_are_named_and_called_not_result_files(tmp_path):
    np.savez(tmp_path / "plain.npz", a=np.ones(2))
    np.save(tmp_path / "one.npy", np.ones(2))
    (tmp_path / "text.txt").write_text("hello\n")
    (tmp_path / "empty.npz").write_bytes(b"")
    (tmp_path / "json.npz").write_text(json.dumps({"structure": {}}))
    for name in ("plain.npz", "one.npy", "text.txt", "empty.npz", "json.npz"):
        _not_result_file(tmp_path / name)
    with pytest.raises(FileNotFoundError):
        io.load(tmp_path / "missing.npz")


def test_truncated_and_damaged_files_are_called_not_result_files(tmp_path):
    raw = io.save(tmp_path / "full.npz", {"a": np.arange(5000.0), "b": [1, "x"]}).read_bytes()
    cuts = sorted(set(range(0, 64)) | set(range(64, len(raw), 211)) | {len(raw) - 1})
    for n in cuts:
        (tmp_path / "cut.npz").write_bytes(raw[:n])
        _not_result_file(tmp_path / "cut.npz")
    damaged = bytearray(raw)
    damaged[len(raw) // 2] ^= 0xFF
    (tmp_path / "damaged.npz").write_bytes(bytes(damaged))
    _not_result_file(tmp_path / "damaged.npz")


@pytest.mark.parametrize(("obj", "where"), [
    ({"run": {"u": np.zeros(3), "x": np.ones(2)}}, "obj['run']['x']"),
    ([np.zeros(2), (1.5 + 2j, np.ones(4))], "obj[1][0]"),
    (History(*[np.full(2, float(i)) for i in range(len(History._fields))]), f"obj.{History._fields[-1]}"),
])
def test_an_archive_that_lacks_an_array_names_the_place_of_the_array(tmp_path, obj, where):
    path = io.save(tmp_path / "full.npz", obj)
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    key = {"obj['run']['x']": "a1", "obj[1][0]": "a1"}.get(where, f"a{len(arrays) - 2}")
    del arrays[key]
    np.savez(tmp_path / "lacking.npz", **arrays)
    with pytest.raises(ValueError, match=f"^{re.escape(str(tmp_path / 'lacking.npz'))}: damaged vsa_jax result file: "
                                         f"the array '{key}' holding {re.escape(where)} is missing"):
        io.load(tmp_path / "lacking.npz")


def test_a_learner_file_loads_as_a_dict_of_its_arrays_and_its_config(tmp_path):
    from vsa_jax.learning import local_regression as lr

    config = lr.LocalRegressionConfig(n_in=2, n_out=1, max_fields=4, n_random_features=1)
    obj, meta = io.load(lr.save(tmp_path / "learner.npz", lr.init_state(config), config))
    assert sorted(obj) == ["learner_state"] and sorted(obj["learner_state"]) == sorted(LocalRegressionState._fields)
    assert lr.LocalRegressionConfig.from_json(json.dumps(meta["config"])) == config


def test_a_header_that_is_not_ours_is_refused(tmp_path):
    path = tmp_path / "other.npz"
    np.savez(path, __header__=np.frombuffer(b'{"format": "something-else", "structure": {}}', dtype=np.uint8))
    _not_result_file(path)
    np.savez(path, __header__=np.frombuffer(b"\xff\xfe not json", dtype=np.uint8))
    _not_result_file(path)


# --- atomic_open and the writers built on it ------------------------------------------------

@pytest.fixture
def umask():
    """Set the process umask for one test (restored afterwards)."""
    old = os.umask(0o022)
    yield lambda mask: os.umask(mask)
    os.umask(old)


@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_atomic_files_get_the_permissions_of_a_plain_open(tmp_path, umask, mask):
    umask(mask)
    with io.atomic_open(tmp_path / "a.bin") as f:
        f.write(b"x")
    with open(tmp_path / "plain.bin", "wb") as f:
        f.write(b"x")
    expected = 0o666 & ~mask
    assert (tmp_path / "a.bin").stat().st_mode & 0o777 == expected
    assert (tmp_path / "plain.bin").stat().st_mode & 0o777 == expected
    for path in (io.save(tmp_path / "r.npz", 1), io.write_text(tmp_path / "t.json", "{}"),
                 io.save_arrays(tmp_path / "s.npz", a=np.ones(1))):
        assert path.stat().st_mode & 0o777 == expected, path


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_an_exception_while_writing_leaves_the_old_file_and_no_temporary(tmp_path, error):
    target = tmp_path / "a.txt"
    target.write_text("old")
    with pytest.raises(error):
        with io.atomic_open(target, "w") as f:
            f.write("new, but incomplete")
            f.flush()
            raise error()
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_atomic_open_text_mode_creates_parents_and_replaces(tmp_path):
    target = tmp_path / "new" / "dir" / "a.txt"
    for text in ("first é", "second"):
        with io.atomic_open(target, "w") as f:
            f.write(text)
        assert target.read_bytes() == text.encode("utf-8")
    assert no_temp_files(target.parent)
    with pytest.raises(ValueError, match="mode"):
        with io.atomic_open(target, "a"):
            pass


def test_save_arrays_and_write_text_write_exactly_at_the_path(tmp_path):
    path = io.save_arrays(tmp_path / "sol.v2", path=np.arange(3), x=np.ones((2, 2), np.float32))
    assert path == tmp_path / "sol.v2"
    with np.load(path) as data:
        assert sorted(data.files) == ["path", "x"] and data["x"].dtype == np.float32
    assert io.write_text(tmp_path / "t.json", '{"a": 1}').read_text() == '{"a": 1}'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sol.v2", "t.json"]


def test_figures_are_written_atomically_in_the_format_of_the_suffix(tmp_path):
    import matplotlib.pyplot as plt

    from vsa_jax.plotting import save_figure

    magic = {"png": b"\x89PNG", "pdf": b"%PDF"}
    for fmt, start in magic.items():
        fig, ax = plt.subplots()
        ax.plot([0, 1])
        path = save_figure(fig, tmp_path / f"fig.{fmt}")
        assert path.read_bytes().startswith(start) and not plt.fignum_exists(fig.number)
    fig, _ = plt.subplots()
    with pytest.raises(ValueError):
        save_figure(fig, tmp_path / "fig.notaformat")
    assert not plt.fignum_exists(fig.number)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig.pdf", "fig.png"]


# Imports vsa_jax once, then per round forks a saver that writes two large versions of a
# result in turn, reports its pid after its first complete save and runs until SIGKILLed;
# "reaped" tells the test that the saver is gone, "go" on stdin starts the next round. The
# real atomic_open is used; only the writes into its temporary file are slowed down, so
# that most kills land in the middle of writing.
_SAVER = """
import contextlib, os, sys, time
import numpy as np
from vsa_jax import io

class SlowFile:
    def __init__(self, f):
        self._f = f
    def __getattr__(self, name):
        return getattr(self._f, name)
    def write(self, data):
        data = memoryview(data).cast("B")
        for i in range(0, len(data), 1 << 16):
            self._f.write(data[i:i + (1 << 16)])
            time.sleep(0.0005)
        return len(data)

atomic_open = io.atomic_open

@contextlib.contextmanager
def slow_atomic_open(path, mode="wb"):
    with atomic_open(path, mode) as f:
        yield SlowFile(f)

io.atomic_open = slow_atomic_open
target, n, rounds = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
versions = [{"version": k, "data": np.full(n, float(k))} for k in (1, 2)]
for _ in range(rounds):
    pid = os.fork()
    if pid == 0:
        i = 0
        while True:
            io.save(target, versions[i % 2], {"i": i})
            if i == 0:
                print(os.getpid(), flush=True)
            i += 1
    os.waitpid(pid, 0)
    print("reaped", flush=True)
    sys.stdin.readline()
"""


def test_a_save_killed_at_a_random_moment_leaves_the_old_or_the_new_file(tmp_path):
    """Savers SIGKILLed at random moments after a complete save: the file is always one
    complete version (the old or the new one), never a broken one."""
    n, rounds, rng = 300_000, 6, random.Random()
    target = tmp_path / "result.npz"
    child = subprocess.Popen([sys.executable, "-c", _SAVER, str(target), str(n), str(rounds)],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    delays, interrupted = [], 0
    try:
        for _ in range(rounds):
            pid = int(child.stdout.readline())
            delays.append(rng.uniform(0.0, 0.2))
            time.sleep(delays[-1])
            os.kill(pid, signal.SIGKILL)
            assert child.stdout.readline().strip() == "reaped"
            obj, meta = io.load(target)  # a broken file would raise here
            assert set(obj) == {"version", "data"} and obj["version"] in (1, 2), delays
            assert np.array_equal(obj["data"], np.full(n, float(obj["version"]))), delays
            assert meta["i"] % 2 == obj["version"] - 1
            temporaries = [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
            interrupted += bool(temporaries)  # SIGKILL cannot clean up: a temporary shows a cut save
            for p in temporaries:
                p.unlink()
            child.stdin.write("go\n")
            child.stdin.flush()
    finally:
        child.kill()
        child.wait()
    assert interrupted >= 1, f"no kill landed inside a save (delays {delays}): nothing was tested"


def test_a_reader_beside_a_writer_never_sees_a_partial_json(tmp_path):
    docs = [{"version": k, "payload": [k + 0.5] * 20_000} for k in (0, 1)]
    path = write_json(tmp_path, "result", docs[0])
    done, reads = threading.Event(), []

    def writer():
        try:
            for i in range(1, 21):
                write_json(tmp_path, "result", docs[i % 2])
        finally:
            done.set()

    thread = threading.Thread(target=writer)
    thread.start()
    try:
        while not done.is_set():
            reads.append(json.loads(path.read_text())["version"])
    finally:
        thread.join()
    assert reads and set(reads) <= {0, 1}
    assert json.loads(path.read_text()) == docs[0]
    assert no_temp_files(tmp_path)
