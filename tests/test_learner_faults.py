"""Robustness of the local-regression learner against bad inputs and bad files.

Covers: samples that are non-finite or too large for the float64 statistics (rejected,
counted, without any effect on the state, also inside a user's jit), predictions far from
every field (exactly 0, finite derivatives), empty batches, input dtypes and shapes, and
save / load (atomic writes, files that are not learner files or contradict their config).
"""

import json
import os
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from vsa_jax import io
from vsa_jax.learning import local_regression as lr

# Powers of two in norm_in make z / norm_in exact however XLA evaluates it, so the reference
# rejection rule below agrees with the learner's at the limits too. A non-diagonal D makes
# u' D u mix signs of large products (inf - inf if it overflowed).
NORM_IN = (1.0, 2.0, 4.0)
INIT_D = ((1.0, 0.3, 0.0), (0.3, 1.0, 0.0), (0.0, 0.0, 0.5))
CONFIG = lr.LocalRegressionConfig(n_in=3, n_out=2, max_fields=8, n_random_features=4, init_D=INIT_D,
                                  feature_warmup=0.0, norm_in=NORM_IN)
N = 60
BAD_VALUES = (1e160, -1e160, 1e300, np.inf, -np.inf, np.nan, 2.0 * lr.MAX_INPUT * 4.0)


def target(z):
    return np.stack([np.sin(z[:, 0]) + 0.25 * z[:, 1] * z[:, 2], np.cos(z[:, 2])], axis=1)


def batch(seed, n=N):
    z = np.random.default_rng(seed).uniform(-1.0, 1.0, (n, 3)) * np.asarray(NORM_IN)
    return z, target(z)


@pytest.fixture(scope="module")
def trained():
    z, y = batch(0)
    return lr.update(lr.init_state(CONFIG), z, y, CONFIG)


def leaves(state):
    return {name: np.asarray(value) for name, value in state._asdict().items()}


def assert_same_state_except_counters(a, b):
    for name, x in leaves(a).items():
        if name not in ("n_rejected", "n_seen"):
            assert x.tobytes() == np.asarray(getattr(b, name)).tobytes(), name


def assert_finite(state):
    for name, x in leaves(state).items():
        assert np.all(np.isfinite(x)), name


def reference_predict(state, z):
    """The prediction formula in NumPy (QUADRATIC features), for inputs near the data."""
    zt = z / np.asarray(NORM_IN)
    active, omega = np.asarray(state.active), np.asarray(state.omega)
    c, D, theta = (np.asarray(x)[active] for x in (state.centres, state.D, state.theta))
    u = zt[:, None, :] - c[None]
    w = np.exp(-0.5 * np.einsum("bki,kij,bkj->bk", u, D, u))
    phi = np.concatenate([np.ones(u.shape[:2] + (1,)), u, 0.5 * (u @ omega) ** 2], axis=-1)
    psi = np.einsum("bki,kio->bko", phi, theta)
    return np.einsum("bk,bko->bo", w, psi) / (w.sum(axis=1, keepdims=True) + CONFIG.eps)


# --- rejected samples -----------------------------------------------------------------------


@pytest.mark.parametrize("where", ["z", "y"])
def test_a_bad_sample_is_rejected_and_changes_nothing(trained, where):
    z_next, y_next = batch(1)
    never_saw_it = lr.update(trained, z_next, y_next, CONFIG)
    for value in BAD_VALUES:
        z, y = np.zeros((1, 3)), np.zeros((1, 2))
        (z if where == "z" else y)[0, 1] = value
        after = lr.update(trained, z, y, CONFIG)
        assert int(after.n_rejected) == int(trained.n_rejected) + 1, value
        assert int(after.n_seen) == int(trained.n_seen), value
        assert_finite(after)
        assert_same_state_except_counters(after, trained)
        # Learning from clean data afterwards is exactly as if the sample had never come.
        later = lr.update(after, z_next, y_next, CONFIG)
        assert_same_state_except_counters(later, never_saw_it)
        assert int(later.n_seen) == int(never_saw_it.n_seen)


def test_a_bad_row_is_dropped_and_the_rest_of_the_batch_used(trained):
    z, y = batch(1)
    clean = lr.update(trained, z, y, CONFIG)
    z_bad, y_bad = np.insert(z, 10, 1e160, axis=0), np.insert(y, 10, 0.5, axis=0)
    z_bad, y_bad = np.insert(z_bad, 30, 0.1, axis=0), np.insert(y_bad, 30, 1e300, axis=0)
    # Inside a user's jit as well: the rejection is a traced mask, not a Python test.
    for update in (lambda s, z, y: lr.update(s, z, y, CONFIG), jax.jit(lambda s, z, y: lr.update(s, z, y, CONFIG))):
        dirty = update(trained, z_bad, y_bad)
        assert int(dirty.n_rejected) == int(trained.n_rejected) + 2
        assert int(dirty.n_seen) == int(clean.n_seen) == int(trained.n_seen) + N
        assert_finite(dirty)
        np.testing.assert_array_equal(np.asarray(dirty.active), np.asarray(clean.active))
        np.testing.assert_array_equal(np.asarray(dirty.centres), np.asarray(clean.centres))
        for name in ("info", "rhs", "count"):
            np.testing.assert_allclose(np.asarray(getattr(dirty, name)), np.asarray(getattr(clean, name)),
                                       rtol=1e-12, atol=1e-14, err_msg=name)
        z_test = batch(2, 20)[0]
        np.testing.assert_allclose(np.asarray(lr.predict(dirty, z_test, CONFIG)),
                                   np.asarray(lr.predict(clean, z_test, CONFIG)), rtol=1e-8, atol=1e-12)


def test_a_rejected_sample_triggers_no_pruning():
    # Two fields both active above w_prune at the origin, where a rejected row would sit if it
    # were merely zeroed, but never both above it at an accepted sample.
    config = lr.LocalRegressionConfig(n_in=3, n_out=2, max_fields=4, n_random_features=0, init_D=1.0,
                                      w_gen=0.7, w_prune=0.5)  # w = 0.73 at the origin from both
    z = np.array([[0.8, 0.0, 0.0], [-0.8, 0.0, 0.0]])
    state = lr.update(lr.init_state(config), z, np.ones((2, 2)), config)
    assert state.n_fields == 2 and int(state.n_pruned) == 0
    after = lr.update(state, np.array([[np.nan, 0.0, 0.0]]), np.ones((1, 2)), config)
    assert after.n_fields == 2 and int(after.n_pruned) == 0 and int(after.n_rejected) == 1
    # An accepted sample at the origin does prune (so the test above can fail).
    pruned = lr.update(state, np.zeros((1, 3)), np.ones((1, 2)), config)
    assert pruned.n_fields == 1 and int(pruned.n_pruned) == 1


def test_the_limits_are_inclusive_and_apply_to_normalised_inputs(trained):
    limit = lr.MAX_INPUT
    z = np.array([[limit, 2.0 * limit, -4.0 * limit],  # z~ = (1, 1, -1) limit: accepted
                  [0.0, 2.0 * np.nextafter(limit, np.inf), 0.0]])  # just above: rejected
    y = np.array([[lr.MAX_TARGET, -lr.MAX_TARGET], [0.0, 0.0]])
    state = lr.update(trained, z, y, CONFIG)
    assert int(state.n_seen) == int(trained.n_seen) + 1 and int(state.n_rejected) == 1
    assert_finite(state)
    y_big = lr.update(trained, np.zeros((1, 3)), np.array([[0.0, np.nextafter(lr.MAX_TARGET, np.inf)]]), CONFIG)
    assert int(y_big.n_rejected) == 1


_ELEMENT = st.one_of(
    st.floats(-3.0, 3.0),
    st.sampled_from([np.nan, np.inf, -np.inf, 1e160, -1e300, 1e49, 4e50, 1.7e308, 5e-324]),
    st.floats(allow_nan=True, allow_infinity=True),
)
_B = 8


@pytest.fixture(scope="module")
def property_start(trained):
    return trained, np.asarray(lr.predict(trained, batch(3, 10)[0], CONFIG))


@settings(max_examples=60, deadline=None, database=None, derandomize=True)
@given(z=hnp.arrays(np.float64, (_B, 3), elements=_ELEMENT), y=hnp.arrays(np.float64, (_B, 2), elements=_ELEMENT))
def test_property_state_stays_finite_and_bad_rows_are_counted(property_start, z, y):
    start, _ = property_start
    with np.errstate(invalid="ignore", over="ignore"):
        good = (np.all(np.abs(z / np.asarray(NORM_IN)) <= lr.MAX_INPUT, axis=1)
                & np.all(np.abs(y) <= lr.MAX_TARGET, axis=1))
    state = lr.update(start, z, y, CONFIG)
    assert int(state.n_rejected) - int(start.n_rejected) == int(np.sum(~good))
    assert int(state.n_seen) - int(start.n_seen) == int(np.sum(good))
    assert_finite(state)
    y_hat, nan_row = np.asarray(lr.predict(state, z, CONFIG)), np.any(np.isnan(z), axis=1)
    assert np.all(np.isfinite(y_hat[~nan_row])) and np.all(np.isnan(y_hat[nan_row]))
    if not np.any(good):
        assert_same_state_except_counters(state, start)


# --- predictions far from the data ----------------------------------------------------------


def test_prediction_far_from_every_field_is_exactly_zero(trained):
    far = np.array([[1e3, 0.0, 0.0], [1e10, -1e10, 5.0], [1e160, 1.0, 1.0], [1e300, -1e300, 1e300],
                    [-1.7e308, 1.7e308, 0.0], [np.inf, 0.0, -np.inf]])
    y_hat, jac = lr.predict_with_jacobian(trained, far, CONFIG)
    assert np.all(np.asarray(y_hat) == 0.0) and not np.any(np.signbit(np.asarray(y_hat)))
    assert np.all(np.asarray(jac) == 0.0)
    np.testing.assert_array_equal(np.asarray(lr.predict(trained, far, CONFIG)), 0.0)
    for z in far:  # reverse mode too (0 * inf would be NaN in a derivative)
        grad = jax.grad(lambda z: jnp.sum(lr.predict(trained, z, CONFIG)))(jnp.asarray(z))
        np.testing.assert_array_equal(np.asarray(grad), 0.0)


def test_a_nan_input_predicts_nan_with_nan_derivatives(trained):
    # Six rows and single inputs: the programs of the test above, already compiled.
    z = np.array([[np.nan, 0.0, 0.0], [0.1, np.nan, np.inf], [0.1, 0.2, 0.3], [np.inf, 0.0, 0.0],
                  [-0.5, 0.3, 1.0], [0.0, 0.0, np.nan]])
    y_hat, jac = lr.predict_with_jacobian(trained, z, CONFIG)
    y_hat, jac = np.asarray(y_hat), np.asarray(jac)
    nan = [0, 1, 5]
    assert np.all(np.isnan(y_hat[nan])) and np.all(np.isnan(jac[nan]))  # every output of a NaN input
    np.testing.assert_allclose(y_hat[[2, 4]], reference_predict(trained, z[[2, 4]]), rtol=1e-10)  # the others as usual
    assert np.all(y_hat[3] == 0.0) and np.all(jac[3] == 0.0)  # an infinite input lies in no field: 0
    np.testing.assert_array_equal(np.asarray(lr.predict(trained, z, CONFIG)), y_hat)
    assert np.all(np.isnan(np.asarray(lr.predict(trained, z[0], CONFIG))))  # a single input too
    grad = jax.grad(lambda z: jnp.sum(lr.predict(trained, z, CONFIG)))
    assert np.isnan(np.asarray(grad(jnp.asarray(z[0])))[0])  # reverse mode: NaN where the input is NaN
    np.testing.assert_array_equal(np.asarray(grad(jnp.asarray(z[3]))), 0.0)  # but not at an infinite one


def test_prediction_near_the_data_is_the_formula(trained):
    z = batch(4, 20)[0]
    y_hat = np.asarray(lr.predict(trained, z, CONFIG))
    np.testing.assert_allclose(y_hat, reference_predict(trained, z), rtol=1e-10, atol=1e-12)
    assert np.max(np.abs(y_hat)) > 0.1


# --- inputs: empty batches, dtypes, shapes --------------------------------------------------


def test_an_empty_batch_is_a_no_op(trained):
    assert lr.update(trained, np.zeros((0, 3)), np.zeros((0, 2)), CONFIG) is trained
    assert lr.predict(trained, np.zeros((0, 3)), CONFIG).shape == (0, 2)
    y_hat, jac = lr.predict_with_jacobian(trained, np.zeros((0, 3)), CONFIG)
    assert y_hat.shape == (0, 2) and jac.shape == (0, 2, 3)


@pytest.mark.parametrize("dtype", [np.float32, np.int32, np.int64])
def test_float32_and_integer_inputs_are_converted_to_float64(trained, dtype):
    z, y = batch(5)
    z, y = (np.round(z * 4) if dtype != np.float32 else z).astype(dtype), np.round(y * 4).astype(dtype)
    as_float64 = lr.update(trained, z.astype(np.float64), y.astype(np.float64), CONFIG)
    converted = lr.update(trained, z, y, CONFIG)
    for name, x in leaves(as_float64).items():
        assert x.tobytes() == np.asarray(getattr(converted, name)).tobytes(), name
    y_hat = lr.predict(converted, z[:3], CONFIG)
    assert y_hat.dtype == jnp.float64
    np.testing.assert_array_equal(np.asarray(y_hat), np.asarray(lr.predict(converted, z[:3].astype(float), CONFIG)))


@pytest.mark.parametrize("bad", [
    np.zeros((4, 3), dtype=complex), np.zeros((4, 3), dtype=bool), np.full((4, 3), "a"),
    np.array([[1.0, None, 2.0]] * 4, dtype=object), jnp.zeros((4, 3), dtype=jnp.complex128),
])
def test_other_dtypes_are_refused_naming_the_argument(trained, bad):
    with pytest.raises(lr.DtypeError, match=r"^z must hold real numbers"):
        lr.update(trained, bad, np.zeros((4, 2)), CONFIG)
    with pytest.raises(ValueError, match=r"^y must hold real numbers"):  # also a ValueError
        lr.update(trained, np.zeros((4, 3)), np.asarray(bad)[:, :2], CONFIG)
    with pytest.raises(TypeError, match=r"^z must hold real numbers"):  # and a TypeError
        lr.predict(trained, bad, CONFIG)
    with pytest.raises(ValueError, match=r"^z must"):
        lr.update(trained, [[1.0, 2.0, 3.0], [1.0]], np.zeros((2, 2)), CONFIG)  # ragged


def test_wrong_shapes_name_the_argument_and_the_expected_shape(trained):
    with pytest.raises(ValueError, match=r"^z must have shape \(batch, 3\), got \(4, 2\)"):
        lr.update(trained, np.zeros((4, 2)), np.zeros((4, 2)), CONFIG)
    with pytest.raises(ValueError, match=r"^z must have shape \(batch, 3\), got \(3,\)"):
        lr.update(trained, np.zeros(3), np.zeros((1, 2)), CONFIG)
    with pytest.raises(ValueError, match=r"^y must have shape \(4, 2\)"):
        lr.update(trained, np.zeros((4, 3)), np.zeros((4, 3)), CONFIG)
    with pytest.raises(ValueError, match=r"^z must have shape \(3,\) or \(batch, 3\), got \(4,\)"):
        lr.predict(trained, np.zeros(4), CONFIG)
    with pytest.raises(ValueError, match=r"^z must have shape \(3,\) or \(batch, 3\), got \(1, 2, 3\)"):
        lr.predict_with_jacobian(trained, np.zeros((1, 2, 3)), CONFIG)


# --- save / load ----------------------------------------------------------------------------


def _rewrite(path, out, *, config=None, metadata=None, drop=(), replace=None):
    """Copy a learner file, changing its stored config, its metadata or its arrays."""
    obj, meta = io.load(path)
    arrays = {name: a for name, a in obj["learner_state"].items() if name not in drop}
    arrays.update(replace or {})
    meta = dict(meta, config=dict(meta["config"], **(config or {})), **(metadata or {}))
    io.save(out, {"learner_state": arrays}, metadata=meta)
    return out


def test_save_is_atomic_and_keeps_the_path(trained, tmp_path, monkeypatch):
    path = tmp_path / "learner.state"  # no .npz suffix: kept as given
    lr.save(path, trained, CONFIG)
    assert os.listdir(tmp_path) == ["learner.state"]
    before = path.read_bytes()

    def fail(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(lr.np, "savez", fail)
    with pytest.raises(RuntimeError, match="disk full"):
        lr.save(path, lr.init_state(CONFIG), CONFIG)
    assert path.read_bytes() == before  # the old file intact, no temporary left behind
    assert os.listdir(tmp_path) == ["learner.state"]
    monkeypatch.undo()
    loaded, config = lr.load(path)
    assert config == CONFIG
    assert_same_state_except_counters(loaded, trained)


def test_save_refuses_a_state_that_contradicts_the_config(trained, tmp_path):
    other = lr.LocalRegressionConfig(n_in=3, n_out=2, max_fields=16, n_random_features=4, norm_in=NORM_IN)
    with pytest.raises(ValueError, match=r"^state: 'centres' has shape \(8, 3\)"):
        lr.save(tmp_path / "x.npz", trained, other)
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.parametrize("change", [{"n_in": 10, "norm_in": None, "init_D": 1.0}, {"max_fields": 16},
                                    {"n_random_features": 5}, {"n_out": 1}])
def test_load_refuses_a_config_that_contradicts_the_arrays(trained, tmp_path, change):
    good = tmp_path / "good.npz"
    lr.save(good, trained, CONFIG)
    bad = _rewrite(good, tmp_path / "bad.npz", config=change)
    with pytest.raises(ValueError, match=f"^{re.escape(str(bad))}: '(centres|D|info|rhs)' has shape"):
        lr.load(bad)


@pytest.mark.parametrize("name", lr.LocalRegressionState._fields)
def test_load_checks_every_array_shape_and_dtype(trained, tmp_path, name):
    good = tmp_path / "good.npz"
    lr.save(good, trained, CONFIG)
    array = np.asarray(getattr(trained, name))
    wrong_dtype = array.astype(np.float32 if array.dtype != np.float32 else np.float64)
    for replacement in (np.stack([array, array]), wrong_dtype):
        bad = _rewrite(good, tmp_path / "bad.npz", replace={name: replacement})
        with pytest.raises(ValueError, match=f"^{re.escape(str(bad))}: '{name}' has shape"):
            lr.load(bad)


def test_load_refuses_files_that_are_not_learner_files(trained, tmp_path):
    good = tmp_path / "good.npz"
    lr.save(good, trained, CONFIG)
    data = good.read_bytes()
    cases = {
        "text.npz": b"centres = [1, 2, 3]\n",
        "empty.npz": b"",
        "truncated.npz": data[: len(data) // 2],
        "truncated_tail.npz": data[:-100],
    }
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
    np.save(tmp_path / "array.npy", np.zeros(3))
    np.savez(tmp_path / "plain.npz", centres=np.zeros(3))  # an .npz, but no vsa_jax file
    io.save(tmp_path / "other_result.npz", {"x": np.zeros(3)})  # a vsa_jax file, but no learner
    _rewrite(good, tmp_path / "no_learner_metadata.npz", metadata={"learner_format_version": None})
    _rewrite(good, tmp_path / "bad_config.npz", config={"n_in": -1})
    files = list(cases) + ["array.npy", "plain.npz", "other_result.npz", "no_learner_metadata.npz", "bad_config.npz"]
    for name in files:
        with pytest.raises(ValueError, match=f"^{re.escape(str(tmp_path / name))}: not a learner file"):
            lr.load(tmp_path / name)
    missing = _rewrite(good, tmp_path / "missing.npz", drop=("theta",))
    with pytest.raises(ValueError, match=f"^{re.escape(str(missing))}: no array 'theta'"):
        lr.load(missing)
    with pytest.raises(FileNotFoundError):
        lr.load(tmp_path / "absent.npz")


def test_a_saved_learner_is_a_vsa_jax_io_file(trained, tmp_path):
    """save(path, state, config) has io.save's argument order and writes an io file."""
    path = lr.save(tmp_path / "learner.npz", trained, CONFIG)
    obj, meta = io.load(path)
    assert meta["config"] == json.loads(CONFIG.to_json())
    for name, value in trained._asdict().items():
        assert np.asarray(value).tobytes() == obj["learner_state"][name].tobytes(), name


# --- config fields --------------------------------------------------------------------------


@pytest.mark.parametrize(("field", "value", "message"), [
    ("n_in", 2.5, "must be an int, got 2.5"),
    ("n_in", "3", "must be an int, got '3'"),
    ("n_out", 0, r"must be an int in \[1, inf\], got 0"),
    ("max_fields", True, "must be an int, got True"),
    ("n_random_features", -1, r"must be an int in \[0, inf\]"),
    ("n_random_features", 4.0, "must be an int, got 4.0"),
    ("field_chunk", np.float64(2.0), "must be an int"),
    ("seed", 1.5, "must be an int"),
    ("w_gen", "0.2", "must be a real number, got '0.2'"),
    ("w_prune", 1.0, r"must lie in \(0, 1\), got 1.0"),
    ("forgetting", 0.0, r"must lie in \(0, 1\]"),
    ("eps", np.nan, "must be a finite number"),
    ("init_P", -1.0, r"must lie in \(0, inf\]"),
    ("feature_warmup", -1.0, "must be >= 0"),
    ("field_buckets", 1, "must be True or False, got 1"),
    ("features", "gaussian", "must be a RandomFeatures or one of 'quadratic', 'fourier'"),
    ("init_D", "big", "must be a real number, got 'big'"),
    ("init_D", ((1.0, 0.0), (0.0, 1.0)), r"must be a scalar or \(3, 3\), got \(2, 2\)"),
    ("init_D", ((1.0, 0.0, 0.0), (0.0, 1.0)), r"must be a scalar or \(3, 3\), got ragged rows"),
    ("norm_in", 2.0, "must be a sequence of real numbers, got 2.0"),
    ("norm_in", (1.0, 2.0), "must hold 3 positive finite numbers"),
    ("norm_in", (1.0, "a", 2.0), "must be a real number, got 'a'"),
])
def test_a_bad_config_field_is_named(field, value, message):
    with pytest.raises(ValueError, match=rf"^LocalRegressionConfig\.{field}\S* {message}"):
        lr.LocalRegressionConfig(**{**CONFIG.__dict__, field: value})


def test_config_fields_are_stored_as_plain_python_values():
    config = lr.LocalRegressionConfig(n_in=np.int64(2), n_out=1, max_fields=np.int32(4), n_random_features=np.uint8(1),
                                      w_gen=np.float32(0.25), init_D=np.eye(2), norm_in=np.array([1.0, 2.0]),
                                      features="FOURIER", feature_warmup=np.inf)
    assert (type(config.n_in), type(config.max_fields), type(config.w_gen)) == (int, int, float)
    assert config.init_D == ((1.0, 0.0), (0.0, 1.0)) and config.norm_in == (1.0, 2.0)
    assert config.features is lr.RandomFeatures.FOURIER and config.feature_warmup == np.inf
    assert lr.LocalRegressionConfig.from_json(config.to_json()) == config  # JSON-safe, hashable
    assert hash(config) == hash(lr.LocalRegressionConfig.from_json(config.to_json()))


# --- save / load: what a file is and what it lacks --------------------------------------------


def test_save_names_a_state_of_the_wrong_type(trained, tmp_path):
    with pytest.raises(ValueError, match=r"^state must be a LocalRegressionState .*got 'state' \(str\)"):
        lr.save(tmp_path / "x.npz", "state", CONFIG)
    with pytest.raises(ValueError, match=r"^state must be a LocalRegressionState .*\(dict\)"):
        lr.save(tmp_path / "x.npz", leaves(trained), CONFIG)
    with pytest.raises(ValueError, match=r"^save takes \(path, state, config\): state and config are swapped"):
        lr.save(tmp_path / "x.npz", CONFIG, trained)
    with pytest.raises(ValueError, match=r"^config must be a LocalRegressionConfig, got \{"):
        lr.save(tmp_path / "x.npz", trained, json.loads(CONFIG.to_json()))
    assert not (tmp_path / "x.npz").exists()


def test_load_of_other_vsa_jax_files_says_what_they_hold(trained, tmp_path):
    expected = r"; a learner file is written by vsa_jax\.learning\.local_regression\.save\(path, state, config\)$"
    io.save(tmp_path / "result.npz", {"cost": np.zeros(3), "u": np.ones(2)})
    io.save(tmp_path / "state.npz", trained)  # the state alone, without its config
    io.save(tmp_path / "list.npz", [np.zeros(2)])
    cases = {"result.npz": r"a vsa_jax\.io result file holding a dict with the keys \['cost', 'u'\] and no "
                           "'learner_state' dict",
             "state.npz": r"a vsa_jax\.io result file holding a LocalRegressionState written by vsa_jax\.io\.save, "
                          r"without its config \(save it with local_regression\.save\(path, state, config\)\)",
             "list.npz": "a vsa_jax\\.io result file holding a list"}
    for name, holds in cases.items():
        file = re.escape(str(tmp_path / name))
        with pytest.raises(ValueError, match=f"^{file}: not a learner file: {holds}{expected}"):
            lr.load(tmp_path / name)
    good = lr.save(tmp_path / "good.npz", trained, CONFIG)
    data = good.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 3])
    with pytest.raises(ValueError, match=f"^{re.escape(str(tmp_path / 'cut.npz'))}: not a learner file: not a "
                                         rf"vsa_jax result file \(damaged: .*\){expected}"):
        lr.load(tmp_path / "cut.npz")
    no_config = _rewrite(good, tmp_path / "no_config.npz")
    obj, meta = io.load(no_config)
    io.save(no_config, obj, metadata={"learner_format_version": meta["learner_format_version"]})
    with pytest.raises(ValueError, match="not a learner file: its metadata holds no learner config"):
        lr.load(no_config)


def test_a_file_that_lacks_an_array_names_the_file_and_the_array(trained, tmp_path):
    good = lr.save(tmp_path / "good.npz", trained, CONFIG)
    missing = _rewrite(good, tmp_path / "missing.npz", drop=("count",))  # the learner state lacks a key
    with pytest.raises(ValueError, match=f"^{re.escape(str(missing))}: no array 'count' in this learner file "
                                         r"\(truncated or edited\?\): .* holds the arrays centres, D, active, info"):
        lr.load(missing)
    # The archive lacks an array its header lists: io.load names where it belongs.
    with np.load(good) as f:
        arrays = {k: f[k] for k in f.files}
    header = json.loads(bytes(arrays["__header__"]).decode())
    del arrays[header["structure"]["dict"]["learner_state"]["dict"]["theta"]["array"]]
    np.savez(tmp_path / "lacking.npz", **arrays)
    where = re.escape("holding obj['learner_state']['theta'] is missing (truncated or edited?)")
    with pytest.raises(ValueError, match=f"^{re.escape(str(tmp_path / 'lacking.npz'))}: not a learner file: damaged "
                                         f"vsa_jax result file: the array 'a\\d+' {where}"):
        lr.load(tmp_path / "lacking.npz")
