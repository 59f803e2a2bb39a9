"""The small dense linear algebra of the backward pass (vsa_jax.smallmat) against numpy.

``inverse_spd`` has three paths: the reciprocal (m = 1), unrolled Gauss-Jordan
(2 <= m <= UNROLL_MAX) and LAPACK (m > UNROLL_MAX); ``clamp_eigenvalues`` has a closed
form for m <= 2 and ``eigh`` otherwise. Every path is checked, alone and under ``vmap``.
Neither function is differentiated anywhere in the package (``solve`` has its own VJP),
so no gradients are tested here.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import vsa_jax  # noqa: F401  (float64)
from vsa_jax.smallmat import UNROLL_MAX, clamp_eigenvalues, inverse_spd

SIZES = (1, 2, 3, UNROLL_MAX, UNROLL_MAX + 1, 6)
EPS = np.finfo(np.float64).eps

inverse_jit = jax.jit(inverse_spd)
clamp_jit = jax.jit(clamp_eigenvalues)


def random_spd(rng, m, cond=10.0):
    """Q diag(w) Q' with eigenvalues w log-spaced over [1, cond]."""
    q, _ = np.linalg.qr(rng.normal(size=(m, m)))
    return (q * np.logspace(0.0, np.log10(cond), m)) @ q.T


def random_symmetric(rng, m, scale=1.0):
    a = rng.normal(size=(m, m)) * scale
    return 0.5 * (a + a.T)


def clamp_reference(h):
    w, v = np.linalg.eigh(0.5 * (h + h.T))
    return (v * np.maximum(w, 0.0)) @ v.T


def test_paths_cover_the_unroll_limit():
    assert UNROLL_MAX >= 2 and max(SIZES) > UNROLL_MAX


# --------------------------------------------------------------------------------------
# inverse_spd
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("m", SIZES)
def test_inverse_matches_numpy(m):
    rng = np.random.default_rng(m)
    for cond in (1.0, 10.0, 1e4):
        h = random_spd(rng, m, cond)
        got = np.asarray(inverse_jit(jnp.asarray(h)))
        assert got.shape == (m, m) and got.dtype == np.float64
        np.testing.assert_allclose(got, np.linalg.inv(h), rtol=1e-10 * cond, atol=1e-12 * cond)


@pytest.mark.parametrize("m", SIZES)
@pytest.mark.parametrize("cond", [1e8, 1e12])
def test_inverse_of_a_near_singular_matrix(m, cond):
    """The forward error of an inverse is of the order cond * eps (numpy's too): they agree to it."""
    rng = np.random.default_rng(10 + m)
    for _ in range(5):
        h = np.array([[1.0 / cond]]) if m == 1 else random_spd(rng, m, cond)
        x = np.asarray(inverse_jit(jnp.asarray(h)))
        ref = np.linalg.inv(h)
        assert np.all(np.isfinite(x))
        assert np.max(np.abs(x - ref)) <= 10.0 * cond * EPS * np.max(np.abs(ref))


@pytest.mark.parametrize("m", [1, 2, 3, UNROLL_MAX])
def test_inverse_of_a_singular_matrix_is_not_finite(m):
    """The closed-form paths do not pivot: a zero pivot shows up as inf/NaN entries."""
    v = np.arange(1.0, m + 1.0)
    h = np.outer(v, v) if m > 1 else np.zeros((1, 1))  # rank one (zero for m = 1)
    assert not np.all(np.isfinite(np.asarray(inverse_jit(jnp.asarray(h)))))


@pytest.mark.parametrize("m", [2, 3, UNROLL_MAX])
def test_inverse_with_a_zero_leading_pivot_is_not_finite(m):
    """An indefinite matrix whose first pivot is zero (invertible, but not SPD)."""
    h = np.eye(m)
    h[:2, :2] = [[0.0, 1.0], [1.0, 0.0]]
    assert not np.all(np.isfinite(np.asarray(inverse_jit(jnp.asarray(h)))))


@pytest.mark.parametrize("m", SIZES)
def test_inverse_of_an_indefinite_matrix_with_nonzero_pivots(m):
    """Not flagged: without a zero pivot the result is the ordinary inverse, so a caller that
    needs positive definiteness has to check it separately."""
    signs = np.where(np.arange(m) % 2 == 0, -3.0, 2.0)  # m = 1: negative definite
    h = np.diag(signs) + 0.1 * random_symmetric(np.random.default_rng(m), m)
    assert np.min(np.linalg.eigvalsh(h)) < 0.0
    np.testing.assert_allclose(np.asarray(inverse_jit(jnp.asarray(h))), np.linalg.inv(h), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("m", SIZES)
def test_inverse_under_vmap(m):
    rng = np.random.default_rng(100 + m)
    batch = np.stack([random_spd(rng, m, cond=10.0 ** (k % 4)) for k in range(7)])
    got = np.asarray(jax.jit(jax.vmap(inverse_spd))(jnp.asarray(batch)))
    assert got.shape == batch.shape
    np.testing.assert_allclose(got, np.linalg.inv(batch), rtol=1e-9, atol=1e-12)
    # Nested vmap, as in a batched solve of a scan over steps.
    nested = np.asarray(jax.vmap(jax.vmap(inverse_spd))(jnp.asarray(batch.reshape(1, 7, m, m))))
    np.testing.assert_allclose(nested[0], got, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("m", [1, 2, 3])
def test_inverse_keeps_the_dtype(m):
    h = jnp.asarray(random_spd(np.random.default_rng(m), m), dtype=jnp.float32)
    assert inverse_spd(h).dtype == jnp.float32


# --------------------------------------------------------------------------------------
# clamp_eigenvalues
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("m", SIZES)
def test_clamp_matches_numpy_on_indefinite_matrices(m):
    rng = np.random.default_rng(200 + m)
    seen_negative = False
    for scale in (1e-3, 1.0, 1e3):
        for _ in range(5):
            h = random_symmetric(rng, m, scale)
            seen_negative |= bool(np.min(np.linalg.eigvalsh(h)) < 0.0)
            got = np.asarray(clamp_jit(jnp.asarray(h)))
            np.testing.assert_allclose(got, clamp_reference(h), rtol=1e-10, atol=1e-12 * scale * m)
            np.testing.assert_allclose(got, got.T, rtol=0, atol=1e-14 * scale * m)
            assert np.min(np.linalg.eigvalsh(got)) >= -1e-12 * scale * m
    assert seen_negative


@pytest.mark.parametrize("m", SIZES)
def test_clamp_leaves_positive_definite_matrices_alone_and_zeroes_negative_ones(m):
    h = random_spd(np.random.default_rng(300 + m), m, cond=1e3)
    np.testing.assert_allclose(np.asarray(clamp_jit(jnp.asarray(h))), h, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(np.asarray(clamp_jit(jnp.asarray(-h))), 0.0, rtol=0, atol=1e-10)


@pytest.mark.parametrize("m", SIZES)
def test_clamp_is_idempotent(m):
    h = random_symmetric(np.random.default_rng(400 + m), m)
    once = clamp_jit(jnp.asarray(h))
    np.testing.assert_allclose(np.asarray(clamp_jit(once)), np.asarray(once), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("m", SIZES)
def test_clamp_uses_the_symmetric_part(m):
    rng = np.random.default_rng(500 + m)
    h = random_symmetric(rng, m) + 0.3 * rng.normal(size=(m, m))  # not symmetric (for m > 1)
    np.testing.assert_allclose(np.asarray(clamp_jit(jnp.asarray(h))), clamp_reference(h), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("m", SIZES)
@pytest.mark.parametrize("value", [2.5, 0.0, -1.5])
def test_clamp_of_a_multiple_of_the_identity(m, value):
    """Repeated eigenvalues: the 2x2 closed form takes its radius-zero branch."""
    got = np.asarray(clamp_jit(jnp.asarray(value * np.eye(m))))
    np.testing.assert_allclose(got, max(value, 0.0) * np.eye(m), rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("off", [1e-150, 1e-20, 1e-8])
def test_two_by_two_clamp_with_a_tiny_eigenvalue_gap(off):
    """Zero diagonal, tiny off-diagonal: eigenvalues +-off, the projector onto the positive one
    is ones/2; next to a unit diagonal the gap is lost only at the level of eps."""
    got = np.asarray(clamp_jit(jnp.array([[0.0, off], [off, 0.0]])))
    np.testing.assert_allclose(got, 0.5 * off * np.ones((2, 2)), rtol=1e-12, atol=0.0)
    h = np.array([[1.0, off], [off, 1.0 + off]])
    np.testing.assert_allclose(np.asarray(clamp_jit(jnp.asarray(h))), h, rtol=0.0, atol=4 * EPS)


def magnitudes(lo_exp, hi_exp):
    """Zero, or a float of either sign with magnitude in [10^lo_exp, 10^hi_exp]."""
    size = st.floats(10.0**lo_exp, 10.0**hi_exp)
    return st.just(0.0) | size | size.map(lambda v: -v)


@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(a=magnitudes(-100, 100), b=magnitudes(-100, 100), c=magnitudes(-100, 100))
def test_two_by_two_clamp_property(a, b, c):
    h = np.array([[a, b], [b, c]])
    got = np.asarray(clamp_jit(jnp.asarray(h)))
    scale = max(abs(a), abs(b), abs(c))
    np.testing.assert_allclose(got, clamp_reference(h), rtol=0, atol=1e-14 * scale)


@pytest.mark.parametrize("scale", [1e-200, 1e200])
def test_two_by_two_clamp_at_extreme_scales(scale):
    for h in (np.array([[scale, 0.0], [0.0, 0.0]]), np.array([[0.0, scale], [scale, 0.0]]),
              np.array([[scale, -scale], [-scale, 0.5 * scale]])):
        got = np.asarray(clamp_jit(jnp.asarray(h)))
        np.testing.assert_allclose(got, clamp_reference(h), rtol=0, atol=1e-14 * scale)


@pytest.mark.parametrize("m", SIZES)
def test_clamp_under_vmap(m):
    rng = np.random.default_rng(600 + m)
    batch = np.stack([random_symmetric(rng, m) for _ in range(9)])
    got = np.asarray(jax.jit(jax.vmap(clamp_eigenvalues))(jnp.asarray(batch)))
    np.testing.assert_allclose(got, np.stack([clamp_reference(h) for h in batch]), rtol=1e-10, atol=1e-12)


def floor_reference(h, floor):
    w, v = np.linalg.eigh(0.5 * (h + h.T))
    return (v * np.maximum(w, floor * np.max(np.abs(w)))) @ v.T


@pytest.mark.parametrize("m", SIZES)
@pytest.mark.parametrize("floor", [1e-6, 0.1])
def test_clamp_with_a_relative_floor_on_numpy_and_jax_matrices(m, floor):
    """floor > 0: eigenvalues at least floor times the largest magnitude (positive
    definite, condition number at most 1 / floor); a NumPy matrix is accepted as it is."""
    rng = np.random.default_rng(700 + m)
    for scale in (1e-3, 1.0, 1e3):
        h = random_symmetric(rng, m, scale)
        want = floor_reference(h, floor)
        np.testing.assert_allclose(np.asarray(clamp_eigenvalues(h, floor)), want, rtol=1e-10,
                                   atol=1e-12 * scale * m)
        got = np.asarray(jax.jit(lambda a: clamp_eigenvalues(a, floor))(jnp.asarray(h)))
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12 * scale * m)
        w = np.linalg.eigvalsh(got)
        assert np.min(w) >= floor * np.max(np.abs(w)) * (1 - 1e-9)
    spd = random_spd(rng, m, cond=10.0)
    np.testing.assert_allclose(np.asarray(clamp_eigenvalues(spd, floor)), spd, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(clamp_eigenvalues(np.zeros((m, m)), floor)), 0.0, atol=0.0)
    np.testing.assert_allclose(np.asarray(clamp_eigenvalues(-2.0 * np.eye(m), floor)), 2.0 * floor * np.eye(m),
                               rtol=1e-14)


def test_clamp_floor_is_checked():
    with pytest.raises(ValueError, match=r"floor must lie in \[0, 1\)"):
        clamp_eigenvalues(np.eye(2), 1.0)
