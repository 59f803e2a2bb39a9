"""Tests of the LWPR stand-in (vsa_jax/learning/local_regression.py)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsa_jax.learning import local_regression as lr

NORM_IN = (1.0, 1.0, 5.0, 5.0, 1.0, 1.0, 10.0, 10.0, 1.0, 1.0)
# One config for most tests, so that they share compiled code.
CONFIG = lr.LocalRegressionConfig(max_fields=8, init_D=1.0, feature_warmup=100.0, norm_in=NORM_IN)
AMPLITUDE = np.array(NORM_IN) * 0.4


def target(z):
    """A smooth 10-D -> 2-D function (the residual benchmark's)."""
    y0 = np.sin(z[:, 0]) + 0.5 * z[:, 1] * z[:, 2] + 0.1 * z[:, 3] ** 2
    y1 = np.cos(z[:, 4]) * z[:, 5] + 0.3 * np.tanh(z[:, 6] + z[:, 7]) + 0.05 * z[:, 8] * z[:, 9]
    return np.stack([y0, y1], axis=1)


def trajectories(n_traj, n_steps, seed):
    """Inputs along smooth trajectories: each channel a sum of three random sinusoids."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_steps) * 0.01
    out = []
    for _ in range(n_traj):
        amp = rng.uniform(0.2, 1.0, (3, 10)) * AMPLITUDE
        freq = rng.uniform(0.5, 3.0, (3, 10)) * 2 * np.pi
        phase = rng.uniform(0, 2 * np.pi, (3, 10))
        out.append(np.sum(amp * np.sin(freq * t[:, None, None] + phase), axis=1))
    return np.concatenate(out)


def nmse(y, y_hat):
    return float(np.mean(np.mean((y - y_hat) ** 2, axis=0) / np.var(y, axis=0)))


def sequential_allocation(z, config, centres=()):
    """Reference: LWPR's allocation rule one sample at a time, in NumPy (common D = s I)."""
    centres = [np.asarray(c) for c in centres]
    zt = z / np.asarray(config.norm_in)
    dropped = 0
    for x in zt:
        w = [np.exp(-0.5 * config.init_D * np.sum((x - c) ** 2)) for c in centres]
        if max(w, default=0.0) >= config.w_gen:
            continue
        if len(centres) < config.max_fields:
            centres.append(x)
        else:
            dropped += 1
    return np.array(centres), dropped


@pytest.fixture(scope="module")
def trained():
    z, z_test = trajectories(8, 250, seed=0), trajectories(2, 250, seed=1)
    state = lr.init_state(CONFIG)
    for i in range(0, z.shape[0], 250):
        state = lr.update(state, z[i : i + 250], target(z[i : i + 250]), CONFIG)
    return state, z, z_test


def test_fits_smooth_function_from_streamed_trajectories(trained):
    state, z, z_test = trained
    y_hat = np.asarray(lr.predict(state, z_test, CONFIG))
    assert nmse(target(z_test), y_hat) < 0.2  # a local linear model gets 0.33 here
    assert int(state.n_seen) == z.shape[0]
    assert int(state.n_dropped_allocations) == 0
    centres, _ = sequential_allocation(z, CONFIG)
    # The same centres up to rounding (XLA may divide by norm_in as a multiply by 1 / norm_in).
    np.testing.assert_allclose(np.asarray(state.centres)[: len(centres)], centres, rtol=1e-15)
    assert state.n_fields == len(centres) > 1


def test_prediction_is_zero_where_no_field_is_active(trained):
    state, _, z_test = trained
    far = np.full((5, 10), 100.0)
    y_hat, jac = lr.predict_with_jacobian(state, far, CONFIG)
    np.testing.assert_array_equal(np.asarray(y_hat), 0.0)
    np.testing.assert_array_equal(np.asarray(jac), 0.0)
    np.testing.assert_array_equal(np.asarray(lr.predict(lr.init_state(CONFIG), z_test[:5], CONFIG)), 0.0)


def test_jacobian_matches_central_differences(trained):
    state, _, z_test = trained
    z0 = z_test[::97][:5]
    y_hat, jac = lr.predict_with_jacobian(state, z0, CONFIG)
    np.testing.assert_allclose(np.asarray(y_hat), np.asarray(lr.predict(state, z0, CONFIG)), rtol=1e-12)
    h = 1e-6 * np.asarray(NORM_IN)
    fd = np.empty((z0.shape[0], 2, 10))
    for i in range(10):
        step = np.zeros(10)
        step[i] = h[i]
        up = np.asarray(lr.predict(state, z0 + step, CONFIG))
        down = np.asarray(lr.predict(state, z0 - step, CONFIG))
        fd[:, :, i] = (up - down) / (2 * h[i])
    np.testing.assert_allclose(np.asarray(jac), fd, rtol=1e-6, atol=1e-8)
    assert np.max(np.abs(np.asarray(jac))) > 1e-2


def _assert_states_close(a, b, rtol):
    """Same fields, same sufficient statistics (info, rhs, count) up to rtol, and theta of a
    the solution of b's statistics to working precision.

    theta = info^{-1} rhs amplifies the statistics' summation-order rounding by cond(info)
    (~1e5 here), so it is compared through its backward error (residual of b's normal
    equations, independent of the conditioning) and a forward error bounded by cond(info).
    """
    np.testing.assert_array_equal(np.asarray(a.active), np.asarray(b.active))
    np.testing.assert_array_equal(np.asarray(a.centres), np.asarray(b.centres))
    for name in ("info", "rhs", "count"):
        np.testing.assert_allclose(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)), rtol=rtol, atol=1e-12)
    eps = np.finfo(np.float64).eps
    for k in np.flatnonzero(np.asarray(b.active)):
        info, rhs = np.asarray(b.info[k]), np.asarray(b.rhs[k])
        theta_a, theta_b = np.asarray(a.theta[k]), np.asarray(b.theta[k])
        scale = np.linalg.norm(info, 2) * np.linalg.norm(theta_a) + np.linalg.norm(rhs)
        assert np.linalg.norm(info @ theta_a - rhs) <= 1e4 * eps * scale
        cond = np.linalg.cond(info)
        assert np.linalg.norm(theta_a - theta_b) <= 1e4 * eps * cond * np.linalg.norm(theta_b)


def test_batch_updates_equal_one_update_on_concatenated_data_without_forgetting():
    # Exact (information form) when the fields and the enabled features do not change between
    # the batches: the second batch revisits the first one's inputs, which are covered.
    config = dataclasses.replace(CONFIG, feature_warmup=0.0)
    z1 = trajectories(1, 250, seed=7)
    z2 = z1[::-1]
    y1, y2 = target(z1), target(z2) + 0.01
    z_all, y_all = np.concatenate([z1, z2]), np.concatenate([y1, y2])
    incremental = lr.update(lr.update(lr.init_state(config), z1, y1, config), z2, y2, config)
    at_once = lr.update(lr.init_state(config), z_all, y_all, config)
    assert incremental.n_fields == at_once.n_fields >= 2
    _assert_states_close(incremental, at_once, rtol=1e-12)
    # A wrong batch update (e.g. each batch replacing the statistics) would differ by O(1).
    single = lr.update(lr.init_state(config), z2, y2, config)
    assert not np.allclose(np.asarray(single.theta), np.asarray(at_once.theta), rtol=1e-3)


def test_batch_update_equals_sample_by_sample_weighted_rls_with_forgetting():
    """Against an independent NumPy recursion A <- lambda^w A + w phi phi', b likewise."""
    config = dataclasses.replace(CONFIG, feature_warmup=0.0, forgetting=0.98)
    z = trajectories(1, 250, seed=3)
    state = lr.update(lr.init_state(config), z, target(z), config)
    z2 = z[::-1]
    y2 = target(z2) * 1.1
    batched = lr.update(state, z2, y2, config)
    k = state.n_fields
    centres, D, omega = (np.asarray(x) for x in (state.centres[:k], state.D[:k], state.omega))
    info, rhs = np.array(state.info[:k]), np.array(state.rhs[:k])
    for x, y in zip(z2 / np.asarray(NORM_IN), y2):
        u = x - centres
        w = np.exp(-0.5 * np.einsum("ki,kij,kj->k", u, D, u))
        phi = np.concatenate([np.ones((k, 1)), u, 0.5 * (u @ omega) ** 2], axis=1)
        decay = config.forgetting**w
        info = decay[:, None, None] * info + w[:, None, None] * phi[:, :, None] * phi[:, None, :]
        rhs = decay[:, None, None] * rhs + w[:, None, None] * phi[:, :, None] * y[None, None, :]
    assert k >= 2
    np.testing.assert_allclose(np.asarray(batched.info[:k]), info, rtol=1e-10)
    np.testing.assert_allclose(np.asarray(batched.rhs[:k]), rhs, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(np.asarray(batched.theta[:k]), np.linalg.solve(info, rhs), rtol=1e-7, atol=1e-10)


def test_capacity_overflow_refuses_allocations_and_keeps_learning():
    config = dataclasses.replace(CONFIG, max_fields=2, init_D=25.0)  # thesis width: many fields wanted
    z = trajectories(2, 250, seed=4)
    state = lr.update(lr.init_state(config), z[:250], target(z[:250]), config)
    centres, dropped = sequential_allocation(z[:250], config)
    assert state.n_fields == 2
    assert int(state.n_dropped_allocations) == dropped > 0
    np.testing.assert_allclose(np.asarray(state.centres), centres, rtol=1e-15)
    count_before = np.asarray(state.count)
    state2 = lr.update(state, z[250:], target(z[250:]), config)
    _, dropped2 = sequential_allocation(z[250:], config, centres)
    assert int(state2.n_dropped_allocations) == dropped + dropped2
    np.testing.assert_array_equal(np.asarray(state2.centres), np.asarray(state.centres))
    assert np.all(np.asarray(state2.count) >= count_before) and np.any(np.asarray(state2.count) > count_before)
    for leaf in jax.tree_util.tree_leaves(state2):
        assert np.all(np.isfinite(np.asarray(leaf)))


def test_pruning_drops_the_weaker_of_two_overlapping_fields():
    # w_gen > w_prune^4, so a new field can overlap an old one above w_prune.
    config = dataclasses.replace(CONFIG, w_gen=0.9, w_prune=0.5, norm_in=None, max_fields=4)
    z = np.zeros((250, 10))
    z[1, 0] = 0.5  # w_0(z_1) = exp(-0.125) = 0.88 < w_gen, > w_prune: a second field, overlapping
    state = lr.update(lr.init_state(config), z, np.ones((250, 2)), config)
    assert state.n_fields == 1 and int(state.n_pruned) == 1  # equal counts: the newer goes
    np.testing.assert_array_equal(np.asarray(state.active), [True, False, False, False])
    z3 = np.zeros((250, 10))
    z3[:, 1] = -0.5
    state = lr.update(state, z3, np.ones((250, 2)), config)
    assert state.n_fields == 1 and int(state.n_pruned) == 2  # the older field, with data, stays
    np.testing.assert_array_equal(np.asarray(state.centres[0]), 0.0)
    assert np.all(np.isfinite(np.asarray(state.theta)))


def test_non_finite_samples_are_ignored(trained):
    state, z, _ = trained
    z_bad, y_bad = np.concatenate([z[:250], z[:2]]), np.concatenate([target(z[:250]), target(z[:2])])
    z_bad[250, 3] = np.nan
    y_bad[251, 0] = np.inf
    clean = lr.update(state, z[:250], target(z[:250]), CONFIG)
    dirty = lr.update(state, z_bad, y_bad, CONFIG)
    assert int(dirty.n_rejected) == 2 and int(dirty.n_seen) == int(state.n_seen) + 250
    _assert_states_close(dirty, clean, rtol=1e-12)


def test_save_load_round_trip_is_bit_identical(trained, tmp_path):
    state = trained[0]
    path = tmp_path / "learner.npz"
    lr.save(path, state, CONFIG)
    loaded, config = lr.load(path)
    assert config == CONFIG
    for name, a, b in zip(lr.LocalRegressionState._fields, state, loaded):
        a, b = np.asarray(a), np.asarray(b)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert a.tobytes() == b.tobytes(), name
    z = trained[2][:5]
    assert np.asarray(lr.predict(loaded, z, config)).tobytes() == np.asarray(lr.predict(state, z, CONFIG)).tobytes()


def test_update_and_predict_do_not_recompile_on_new_data(trained):
    state, z, z_test = trained
    state = lr.update(state, z[:250], target(z[:250]), CONFIG)
    lr.predict_with_jacobian(state, z_test[:5], CONFIG)
    lr.predict(state, z_test[:5], CONFIG)
    before = lr.compile_count()
    for i in range(3):
        state = lr.update(state, z[250 * i : 250 * (i + 1)] * 0.9, target(z[250 * i : 250 * (i + 1)]), CONFIG)
        lr.predict_with_jacobian(state, z_test[5 * i : 5 * (i + 1)], CONFIG)
        lr.predict(state, z_test[5 * i : 5 * (i + 1)], CONFIG)
    assert lr.compile_count() == before
    # the counter sees the learner's programs: a new batch shape builds one
    lr.predict(state, z_test[:7], CONFIG)
    assert lr.compile_count() == before + 1


def test_donating_update_gives_the_same_state(trained):
    state, z, _ = trained
    expected = lr.update(state, z[:250], target(z[:250]), CONFIG)
    copy = jax.tree_util.tree_map(jnp.copy, state)
    donated = lr.update(copy, z[:250], target(z[:250]), CONFIG, donate=True)
    for a, b in zip(expected, donated):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()


def test_bad_input_raises_naming_the_argument():
    state = lr.init_state(CONFIG)
    with pytest.raises(ValueError, match="z must have shape"):
        lr.update(state, np.zeros((5, 9)), np.zeros((5, 2)), CONFIG)
    with pytest.raises(ValueError, match="y must have shape"):
        lr.update(state, np.zeros((5, 10)), np.zeros((4, 2)), CONFIG)
    with pytest.raises(ValueError, match="z must have shape"):
        lr.predict(state, np.zeros((3, 4)), CONFIG)
    with pytest.raises(ValueError, match="init_D"):
        lr.LocalRegressionConfig(init_D=-1.0)
    with pytest.raises(ValueError, match="forgetting"):
        lr.LocalRegressionConfig(forgetting=1.5)
    with pytest.raises(ValueError, match="norm_in"):
        lr.LocalRegressionConfig(norm_in=(1.0, 2.0))


def test_without_field_buckets_updates_and_predictions_are_the_same(trained):
    """field_buckets=False (two branches: no field or all slots) changes what is compiled,
    not what is learned: the same fields, coefficients and predictions as with the buckets."""
    _, z, z_test = trained
    flat = dataclasses.replace(CONFIG, field_buckets=False)
    y = target(z[:500])
    a = lr.update(lr.update(lr.init_state(CONFIG), z[:250], y[:250], CONFIG), z[250:500], y[250:], CONFIG)
    b = lr.update(lr.update(lr.init_state(flat), z[:250], y[:250], flat), z[250:500], y[250:], flat)
    assert a.n_fields == b.n_fields > 1
    np.testing.assert_array_equal(np.asarray(a.centres), np.asarray(b.centres))
    np.testing.assert_allclose(np.asarray(b.theta), np.asarray(a.theta), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(lr.predict(b, z_test[:50], flat)),
                               np.asarray(lr.predict(a, z_test[:50], CONFIG)), rtol=1e-9, atol=1e-12)
