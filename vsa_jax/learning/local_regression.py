"""Batched random-feature local regression: an LWPR stand-in for the learned dynamics residual
(thesis ch. 6).

The learned residual f_tilde(z) of the composite model (6.1) is a blend of local models

    y_hat(z) = sum_k w_k(z) psi_k(z) / (sum_k w_k(z) + eps),
    w_k(z)   = exp(-1/2 (z~ - c_k)' D_k (z~ - c_k)),       z~ = z / norm_in,
    psi_k(z) = theta_k' phi(z~ - c_k),
    phi(u)   = [1, u, r_1(u), ..., r_m(u)]                  (1 + n_in + m features),

with random features r_j of the local coordinates u: ``QUADRATIC`` r_j(u) = (omega_j' u)^2 / 2
(for m >= n_in (n_in + 1) / 2 they span every quadratic form, i.e. a local quadratic model) or
``FOURIER`` r_j(u) = sqrt(2 / m) cos(omega_j' u + b_j); m = 0 is a plain local linear model.

Receptive fields (LWPR's rules, Vijayakumar et al. 2005):
- allocation: a sample at which no field is active above ``w_gen`` gets a new field centred on
  it, D_k = init_D;
- pruning: if two fields are both active above ``w_prune`` at a sample, the one with the smaller
  effective sample count (ties: the higher slot index, i.e. usually the newer) is dropped. With a
  common D this needs w_gen > w_prune^4 (allocation keeps centres apart), so with the thesis'
  0.2 / 0.8 it does not fire; it matters for user-set thresholds or per-field D.

Local models are fitted by weighted recursive least squares with forgetting factor lambda, each
sample discounting a field's past by lambda^w (forgetting only where the field is active, which
avoids covariance wind-up in regions the robot has left):

    A_k <- lambda^{w_ik} A_k + w_ik phi_ik phi_ik',   b_k <- lambda^{w_ik} b_k + w_ik phi_ik y_i',
    theta_k = A_k^{-1} b_k,                          A_k(0) = I / init_P,  b_k(0) = 0.

The state holds the information form (A = P^{-1}, b) instead of P: a whole batch is then one
exact update (the per-sample discounts are a reverse cumulative sum of the weights), and with
lambda = 1 updating on two batches in turn gives the same A, b, theta as one update on their
concatenation (up to float summation order), provided the set of fields and of enabled features
does not change between the batches.

Random features of a field are enabled only once its effective sample count reaches
``feature_warmup``: until then the field is a local linear model. A handful of trajectories pins
down a linear model but not 55 quadratic coefficients, which then extrapolate badly to other
trajectories (on the residual benchmark, nMSE 1.4 instead of 0.28 after 1000 samples); it also
makes the first updates cheap, as LWPR's are (it starts with two projections per field).

Batches: allocation is decided sample by sample in batch order (exactly the sequential rule:
the first uncovered sample gets a field, coverage is recomputed, and so on), then every field
is updated with the whole batch, so a field allocated in a batch learns from all of it.
Capacity: arrays hold ``max_fields`` slots. Once all are in use no field is allocated; every
sample that would have allocated one increments ``n_dropped_allocations`` and the existing
fields keep learning from it.

Rejected samples: a sample (row of z, y) is used only if every entry of its normalised input
z~ = z / norm_in is at most ``MAX_INPUT`` = 1e50 in magnitude and every entry of y at most
``MAX_TARGET`` = 1e50 (NaN and inf fail these tests). Other rows are counted in ``n_rejected``
and have no effect at all: they allocate no field, trigger no pruning, carry zero weight in
every statistic (no forgetting either), and the other rows of the batch are used as usual.
The limit comes from the arithmetic: centres are accepted samples, so local coordinates obey
|u_i| <= 2e50; a quadratic random feature (omega_j' u)^2 / 2 is then at most 2e100 |omega_j|_1^2,
its square in Phi' W Phi at most 4e200 |omega_j|_1^4, products with y at most 2e150 |omega_j|_1^2
and u' D u at most 4e100 n_in max|D|. That leaves a factor > 1e100 below float64's maximum
(1.8e308) for the feature scale, the dimension and the sample count, so the statistics stay
finite (each sample is computed before its weight multiplies it, so the bound must hold even
where w = 0). Without the limit one sample with |z~| ~ 1e160 overflows (omega' u)^2, and
0 * inf turns the statistics to NaN for good; a target of 1e300 overflows y y'. Nothing
useful is lost: a sample that far from all the others only ever informs its own field.

Inputs: z and y are converted to float64 (float and integer dtypes); complex, bool, string
and object arrays are refused (:class:`DtypeError`). An empty batch leaves the state unchanged.

Cost: allocation and prediction work on the prefix of slots in use, rounded up to a power of
four (a ``lax.switch`` over those static lengths, vectorised over fields); the RLS update loops
in place over the chunks of ``field_chunk`` slots in use. Their cost grows with the number of
fields in use, not with the capacity. Per field a batch costs one small GEMM (the feature map:
linear features, random-feature projections and targets of all samples at once), one
elementwise pass X = sqrt(W) [Phi, Y] and one GEMM X X' (the sufficient statistics Phi' W Phi
and Phi' W Y: 2 (d + o)^2 = 9.2 kflop per sample for d = 66, n_out = 2), then one Cholesky
solve; no per-sample loop. For streaming, ``update(..., donate=True)`` reuses the state's
buffers instead of copying the (K, d, d) information matrices on every call.

Examples:
    >>> import jax.numpy as jnp
    >>> from vsa_jax.learning import local_regression as lr
    >>> config = lr.LocalRegressionConfig(n_in=2, n_out=1, max_fields=8, n_random_features=3)
    >>> state = lr.init_state(config)
    >>> z = jnp.linspace(-1.0, 1.0, 200)[:, None] * jnp.array([1.0, 0.5])
    >>> state = lr.update(state, z, jnp.sin(z[:, :1]), config)
    >>> y_hat, jac = lr.predict_with_jacobian(state, z[:3], config)
    >>> y_hat.shape, jac.shape
    ((3, 1), (3, 1, 2))
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.scipy.linalg import cho_factor, cho_solve

from .. import compilation
from ..arraytypes import Array, ArrayLike
from .learner_state import (
    MAX_INPUT,
    MAX_TARGET,
    DtypeError,
    LocalRegressionConfig,
    LocalRegressionState,
    RandomFeatures,
    init_state,
    load,
    save,
)
from .learner_state import init_D as new_field_metric

__all__ = ["MAX_INPUT", "MAX_TARGET", "DtypeError", "LocalRegressionConfig", "LocalRegressionState", "RandomFeatures",
           "compile_count", "init_state", "load", "lower_predict", "lower_update", "predict", "predict_with_jacobian",
           "save", "update"]

# In predict, a field is evaluated only where every local coordinate |u_i| <= _REACH: beyond
# it u' D u >= lambda_min(D) 1e200 > 1500 for any lambda_min(D) > 1e-197, so w = exp(-q / 2)
# is exactly 0 in float64 anyway, and zeroing u there keeps u' D u and phi(u) finite.
_REACH = 1e100


def _normalise(z, config):
    if config.norm_in is None:
        return z
    return z / jnp.asarray(config.norm_in, dtype=z.dtype)


def _activation(zt, centres, D, active):
    """w_k(z) for z~ (..., n_in) and fields (c, n_in), (c, n_in, n_in), (c,) -> (..., c)."""
    diff = zt[..., None, :] - centres
    q = jnp.sum(jnp.einsum("...ki,kij->...kj", diff, D) * diff, axis=-1)
    return jnp.where(active, jnp.exp(-0.5 * q), 0.0)


def _activation_batch(zt, centres, D, active):
    """_activation for a batch zt (B, n_in) and k fields -> (B, k), with one 2-D GEMM.

    (z~ - c_k)' D_k (z~ - c_k) = sum_j ((z~ D_k)_j - (c_k' D_k)_j) (z~ - c_k)_j, with z~ D_k for
    all fields as (B, n) x (n, k n): XLA's CPU backend runs the batched small dots of the
    einsum in _activation several times slower than one GEMM.
    """
    k, n = centres.shape
    if k == 0:
        return jnp.zeros((zt.shape[0], 0), dtype=zt.dtype)
    # Samples along the contiguous axis (as in the RLS step): (k n, n) x (n, B), then the sum
    # over the leading n axis; the sum over a minor axis of length n is several times slower.
    zt_t = zt.T
    Dz = (jnp.swapaxes(D, 1, 2).reshape(k * n, n) @ zt_t).reshape(k, n, -1)  # (D_k' z~)_j
    Dc = jnp.sum(D * centres[:, :, None], axis=1)  # (k, n): (c_k' D_k)_j
    q = jnp.sum((Dz - Dc[:, :, None]) * (zt_t[None] - centres[:, :, None]), axis=1)  # (k, B)
    return jnp.where(active[:, None], jnp.exp(-0.5 * q), 0.0).T


def _features(u, omega, phase, config, enabled=None):
    """phi(u) for local coordinates u (..., n_in) -> (..., n_features); random part times enabled."""
    linear = jnp.concatenate([jnp.ones_like(u[..., :1]), u], axis=-1)
    m = config.n_random_features
    if m == 0:
        return linear
    proj = u @ omega
    if config.features is RandomFeatures.QUADRATIC:
        extra = 0.5 * proj**2
    else:
        extra = math.sqrt(2.0 / m) * jnp.cos(proj + phase)
    if enabled is not None:
        extra = extra * enabled
    return jnp.concatenate([linear, extra], axis=-1)


def _bucket_sizes(max_fields):
    """Static prefix lengths 0, 1, 4, 16, ..., max_fields that computations are compiled for
    (powers of 4: at most 4x the work of the fields in use, few branches to compile)."""
    sizes, k = [0], 1
    while k < max_fields:
        sizes.append(k)
        k *= 4
    return tuple(sizes + [max_fields])


def _over_fields_in_use(fn, config, active, *operands):
    """fn(k, *operands) for the smallest compiled prefix length k covering every slot in use
    (k = 0 or max_fields without ``config.field_buckets``).

    Allocation fills the lowest free slot, so the slots in use form (nearly) a prefix; a
    ``lax.switch`` over a few static lengths keeps the cost proportional to the fields in use
    rather than to the capacity, without loops (whose per-iteration overhead on XLA's CPU
    runtime, tens of microseconds, would dominate small updates).
    """
    sizes = _bucket_sizes(active.shape[0]) if config.field_buckets else (0, active.shape[0])
    n_used = jnp.max(jnp.where(active, jnp.arange(1, active.shape[0] + 1), 0))
    index = jnp.searchsorted(jnp.asarray(sizes), n_used)
    return lax.switch(index, [functools.partial(fn, k) for k in sizes], *operands)


class _Fields(NamedTuple):
    """The small per-field arrays that allocation and pruning change (the RLS arrays are
    touched only in the RLS loop, so that loop is the one place that writes K x d x d data)."""

    centres: jax.Array
    D: jax.Array
    active: jax.Array
    count: jax.Array
    fresh: jax.Array  # (K,) allocated in this batch: RLS statistics still to be reset


def _coverage(fields, zt, config):
    """Per sample: the largest activation, and how many fields are active above w_prune."""

    def in_use(k, fields):
        w = _activation_batch(zt, fields.centres[:k], fields.D[:k], fields.active[:k])
        return jnp.max(w, axis=1, initial=0.0), jnp.sum(w > config.w_prune, axis=1, dtype=jnp.int64)

    return _over_fields_in_use(in_use, config, fields.active, fields)


def _allocate(fields, zt, valid, config):
    """LWPR's allocation rule applied sample by sample in batch order.

    Returns the fields, per-sample (max activation, number of fields above w_prune) after
    allocation, and the number of refused allocations (capacity full).
    """
    init_D = new_field_metric(config)
    cover, n_above = _coverage(fields, zt, config)

    def uncovered(cover):
        return valid & (cover < config.w_gen)

    def cond(carry):
        fields, cover, _ = carry
        return jnp.any(uncovered(cover)) & ~jnp.all(fields.active)

    def body(carry):
        fields, cover, n_above = carry
        # Samples before the first uncovered one are covered and stay covered, so taking the
        # first uncovered sample each time is exactly the one-sample-at-a-time rule.
        i = jnp.argmax(uncovered(cover))
        s = jnp.argmin(fields.active)  # the lowest free slot
        fields = _Fields(
            centres=fields.centres.at[s].set(zt[i]),
            D=fields.D.at[s].set(init_D),
            active=fields.active.at[s].set(True),
            count=fields.count.at[s].set(0.0),
            fresh=fields.fresh.at[s].set(True),
        )
        w_new = jnp.exp(-0.5 * jnp.sum(((zt - zt[i]) @ init_D) * (zt - zt[i]), axis=1))
        return fields, jnp.maximum(cover, w_new), n_above + (w_new > config.w_prune).astype(n_above.dtype)

    fields, cover, n_above = lax.while_loop(cond, body, (fields, cover, n_above))
    # The loop stops with uncovered samples only when every slot is in use: each of them
    # would have allocated a field.
    return fields, n_above, jnp.sum(uncovered(cover), dtype=jnp.int64)


def _prune(fields, zt, valid, n_above, config):
    """Drop the weaker of two fields both active above w_prune at a valid sample; (fields, n_dropped)."""
    n_above = jnp.where(valid, n_above, 0)

    def prune(fields):
        # Rare (see the module docstring), so the dense (B, K) activations are affordable here.
        above = (_activation(zt, fields.centres, fields.D, fields.active) > config.w_prune) & valid[:, None]
        a = above.astype(zt.dtype)
        overlap = (a.T @ a > 0.0) & ~jnp.eye(config.max_fields, dtype=bool)
        slot = jnp.arange(config.max_fields)
        count = fields.count
        # stronger[l, k]: l has seen more data than k (ties: the lower slot survives).
        stronger = (count[:, None] > count[None, :]) | (
            (count[:, None] == count[None, :]) & (slot[:, None] < slot[None, :]))
        drop = jnp.any(overlap & stronger, axis=0) & fields.active
        return fields._replace(active=fields.active & ~drop), jnp.sum(drop, dtype=jnp.int64)

    return lax.cond(
        jnp.any(n_above >= 2), prune, lambda fields: (fields, jnp.zeros((), dtype=jnp.int64)), fields
    )


def _feature_map(omega, config, with_features):
    """The linear map A (r, 1 + n_in + n_out) taking v = [1; u; y] (a sample, u = z~ - c_k its
    local coordinates in a field) to the rows [1; u; omega' u (if with_features); y].

    One small GEMM A V per field then yields the linear features, the random features'
    projections and the targets of a whole batch in the layout of the statistics' GEMM,
    without concatenating per-sample arrays. A is the same for every field.
    """
    n, o, m = config.n_in, config.n_out, config.n_random_features
    rows = [jnp.eye(1 + n, 1 + n + o, dtype=omega.dtype)]
    if with_features:
        rows.append(jnp.concatenate([jnp.zeros((m, 1)), omega.T, jnp.zeros((m, o))], axis=1))
    rows.append(jnp.eye(o, 1 + n + o, 1 + n, dtype=omega.dtype))
    return jnp.concatenate(rows, axis=0)


def _weighted_moments(rows, sqrt_w, phase, config, enabled):
    """[Phi' W Phi, Phi' W Y] per field from rows = A V (see _feature_map).

    rows (c, d' + o, B) are [1; u; omega' u; y] (d' = 1 + n_in (+ m with features)), sqrt_w
    (c, B). X = sqrt(W) [phi; y] is one elementwise pass (the random features applied to the
    projection rows, times enabled (c,)), and X X' one GEMM whose blocks are Phi' W Phi
    (d' x d') and Phi' W Y (d' x o) (Y' W Y comes along: 3 % extra work for n_out = 2, cheaper
    than slicing X). Samples lie along the contiguous axis: XLA's CPU GEMM is fastest so.
    """
    L, o = 1 + config.n_in, config.n_out
    d = rows.shape[1] - o
    if d > L:
        # The projection rows L..d-1 become the random features (elementwise on all rows,
        # selected by row: one fused pass, no concatenation).
        r = lax.broadcasted_iota(jnp.int32, (1, rows.shape[1], 1), 1)
        if config.features is RandomFeatures.QUADRATIC:
            extra = 0.5 * rows * rows
        else:
            extra = math.sqrt(2.0 / config.n_random_features) * jnp.cos(rows + jnp.pad(phase, (L, o))[None, :, None])
        rows = jnp.where((r >= L) & (r < d), extra * enabled[:, None, None], rows)
    x = sqrt_w[:, None, :] * rows
    moments = lax.dot_general(x, x, (((2,), (2,)), ((0,), (0,))))
    return moments[:, :d, :d], moments[:, :d, d:]


def _rls_update(state, fields, zt, y, valid, config):
    """Batched weighted RLS with forgetting, in information form, for the fields in use.

    Per field k the batch enters through its sufficient statistics Phi_k' W_k Phi_k and
    Phi_k' W_k Y (one GEMM over the batch, _weighted_moments) and one Cholesky solve for
    theta_k; with forgetting 1 that is exactly the sample-by-sample recursion. Work per
    sample and field with random features: ~2 (d + o)^2 flops for the statistics (d = 66:
    9.2 kflop) plus 2 (d + o)(1 + n + o) = 1.8 kflop for the map A V and 2 n^2 = 0.2 kflop for
    the activation. The loop runs over chunks of ``field_chunk`` fields in use, writing the
    (K, d, d) arrays in place.
    """
    c, n, d, m = config.field_chunk, config.n_in, config.n_features, config.n_random_features
    lam = config.forgetting
    prior = jnp.eye(d) / config.init_P
    zt_t, y_t = zt.T, y.T  # (n, B), (o, B)
    weight_valid = valid.astype(zt.dtype)

    def chunk(x, j):
        return lax.dynamic_slice_in_dim(x, j * c, c, axis=0)

    def body(j, state):
        centres, active, fresh = chunk(fields.centres, j), chunk(fields.active, j), chunk(fields.fresh, j)
        count = jnp.where(fresh, 0.0, chunk(fields.count, j))
        info = jnp.where(fresh[:, None, None], prior, chunk(state.info, j))
        rhs = jnp.where(fresh[:, None, None], 0.0, chunk(state.rhs, j))
        D = chunk(fields.D, j)
        # v = [1; u; y] per field (c, 1 + n + o, B).
        v = jnp.concatenate([jnp.ones((c, 1) + zt_t.shape[1:], dtype=zt.dtype), zt_t[None] - centres[:, :, None],
                             jnp.broadcast_to(y_t, (c,) + y_t.shape)], axis=1)
        enabled = (count >= config.feature_warmup) & active

        # u' D u per sample: D' u as a GEMM, then a column-wise dot (the order of _activation).
        Du = lax.dot_general(D, v[:, 1 : 1 + n], (((1,), (1,)), ((0,), (0,))))
        q = jnp.sum(Du * v[:, 1 : 1 + n], axis=1)  # (c, B)

        def statistics(with_features, info, rhs):
            A = _feature_map(state.omega, config, with_features)
            # A batched (over the chunk) GEMM keeps the samples contiguous in the result.
            rows = lax.dot_general(jnp.broadcast_to(A, (c,) + A.shape), v, (((2,), (1,)), ((0,), (0,))))
            sqrt_w = jnp.where(active[:, None], jnp.exp(-0.25 * q), 0.0) * weight_valid  # sqrt(w)
            if lam == 1.0:
                decay = jnp.ones((c,))
            else:
                # Sample i is discounted by lambda^(sum of the weights of the samples after it).
                w = sqrt_w * sqrt_w
                after = jnp.sum(w, axis=1, keepdims=True) - jnp.cumsum(w, axis=1)
                sqrt_w, decay = sqrt_w * lam ** (0.5 * after), lam ** jnp.sum(w, axis=1)
            gram, cross = _weighted_moments(rows, sqrt_w, state.phase, config, enabled.astype(zt.dtype))
            k = gram.shape[1]
            info = (decay[:, None, None] * info).at[:, :k, :k].add(gram)
            rhs = (decay[:, None, None] * rhs).at[:, :k].add(cross)
            theta_k = cho_solve(cho_factor(info[:, :k, :k]), rhs[:, :k])
            # Without random features the data only touch the linear block, and theta's
            # feature rows are zero (A is block diagonal there, b zero).
            theta = theta_k if k == d else jnp.zeros_like(rhs).at[:, :k].set(theta_k)
            return info, rhs, theta, decay * count + jnp.sum(sqrt_w * sqrt_w, axis=1)

        if m == 0:
            info, rhs, theta, count = statistics(False, info, rhs)
        else:
            info, rhs, theta, count = lax.cond(jnp.any(enabled), functools.partial(statistics, True),
                                               functools.partial(statistics, False), info, rhs)
        # In-place writes: a loop carry is updated in place, a switch's result would be a copy.
        return state._replace(
            info=lax.dynamic_update_slice_in_dim(state.info, info, j * c, axis=0),
            rhs=lax.dynamic_update_slice_in_dim(state.rhs, rhs, j * c, axis=0),
            theta=lax.dynamic_update_slice_in_dim(state.theta, theta, j * c, axis=0),
            count=lax.dynamic_update_slice_in_dim(state.count, count, j * c, axis=0),
        )

    n_used = jnp.max(jnp.where(fields.active, jnp.arange(1, config.max_fields + 1), 0))
    # Fields whose count is reset (fresh) must be written even if pruned in the same batch.
    n_used = jnp.maximum(n_used, jnp.max(jnp.where(fields.fresh, jnp.arange(1, config.max_fields + 1), 0)))
    state = state._replace(count=fields.count)
    return lax.fori_loop(0, (n_used + c - 1) // c, body, state)


def _update(state, z, y, config):
    zt = _normalise(z, config)
    # Comparisons with NaN are false, so this also rejects non-finite rows (a traced mask:
    # rejected rows are replaced by zeros and given zero weight, the others are used).
    valid = jnp.all(jnp.abs(zt) <= MAX_INPUT, axis=1) & jnp.all(jnp.abs(y) <= MAX_TARGET, axis=1)
    zt = jnp.where(valid[:, None], zt, 0.0)
    y = jnp.where(valid[:, None], y, 0.0)
    fields = _Fields(state.centres, state.D, state.active, state.count, jnp.zeros_like(state.active))
    fields, n_above, n_refused = _allocate(fields, zt, valid, config)
    fields, n_pruned = _prune(fields, zt, valid, n_above, config)
    state = state._replace(centres=fields.centres, D=fields.D, active=fields.active)
    state = _rls_update(state, fields, zt, y, valid, config)
    n_valid = jnp.sum(valid, dtype=jnp.int64)
    return state._replace(
        n_seen=state.n_seen + n_valid,
        n_rejected=state.n_rejected + (valid.shape[0] - n_valid),
        n_dropped_allocations=state.n_dropped_allocations + n_refused,
        n_pruned=state.n_pruned + n_pruned,
    )


_COMPILE_GROUP = "learner"
_update_counted = compilation.counted(_COMPILE_GROUP)(_update)
_update_jit = jax.jit(_update_counted, static_argnames="config")
_update_donating_jit = jax.jit(_update_counted, static_argnames="config", donate_argnums=0)


def _as_float64(x, name):
    """x as a float64 array: float and integer inputs are converted (the statistics need
    float64's range and precision), other dtypes refused with an error naming ``name``."""
    if not isinstance(x, jax.Array):  # tracers are jax.Arrays too: no host conversion for them
        try:
            x = np.asarray(x)
        except (TypeError, ValueError) as e:  # e.g. ragged nested lists
            raise ValueError(f"{name} must be a real numeric array: {e}") from e
    if not (jnp.issubdtype(x.dtype, jnp.floating) or jnp.issubdtype(x.dtype, jnp.integer)):
        raise DtypeError(f"{name} must hold real numbers (a float or integer dtype), got dtype {x.dtype}")
    # jnp.asarray costs ~15 us per call even for a jax.Array: convert only what needs it.
    return x if isinstance(x, jax.Array) and x.dtype == jnp.float64 else jnp.asarray(x, dtype=jnp.float64)


def _check_batch(config, z, y=None):
    if z.ndim != 2 or z.shape[1] != config.n_in:
        raise ValueError(f"z must have shape (batch, {config.n_in}), got {z.shape}")
    if y is not None and (y.ndim != 2 or y.shape != (z.shape[0], config.n_out)):
        raise ValueError(f"y must have shape ({z.shape[0]}, {config.n_out}) (batch, n_out), got {y.shape}")


def update(state: LocalRegressionState, z: ArrayLike, y: ArrayLike, config: LocalRegressionConfig, *,
           donate: bool = False) -> LocalRegressionState:
    """Learn from a batch of samples in stream order (jit-compiled; config is static).

    Args:
        state: learner state.
        z: (B, n_in) inputs, unnormalised; float or integer (converted to float64). Rows with
            a non-finite or out-of-range entry in z~ or y are ignored and counted in
            ``n_rejected`` (module docstring). B = 0 returns ``state`` unchanged.
        y: (B, n_out) targets.
        config: settings (static).
        donate: reuse the buffers of ``state`` for the result (``state`` is invalid afterwards),
            which saves copying the (K, d, d) information matrices on every call of a stream.

    Returns:
        The new state. Samples allocate fields in batch order, then all fields learn from the
        whole batch (module docstring).
    """
    z, y = _as_float64(z, "z"), _as_float64(y, "y")
    _check_batch(config, z, y)
    if z.shape[0] == 0:
        return state
    return (_update_donating_jit if donate else _update_jit)(state, z, y, config)


def _predict_one(state, z, config):
    """y_hat (n_out,) at one unnormalised input z (n_in,).

    Far from a field its weight is exactly 0 but u' D u and phi(u) may overflow, and 0 * inf
    is NaN (in the value or, with autodiff, in the derivative): beyond _REACH u is replaced by
    0 before u' D u is formed, and wherever w = 0 the local model is evaluated at the centre
    and its contribution set to 0. The result equals the formula wherever that is finite.
    """
    zt = _normalise(z, config)

    def in_use(k, state):
        u = zt - state.centres[:k]
        near = state.active[:k] & jnp.all(jnp.abs(u) <= _REACH, axis=1)
        u = jnp.where(near[:, None], u, 0.0)
        q = jnp.sum(jnp.einsum("ki,kij->kj", u, state.D[:k]) * u, axis=-1)  # as in _activation
        w = jnp.where(near, jnp.exp(-0.5 * q), 0.0)
        on = w > 0.0
        phi = _features(jnp.where(on[:, None], u, 0.0), state.omega, state.phase, config)
        psi = jnp.where(on[:, None], jnp.einsum("ki,kio->ko", phi, state.theta[:k]), 0.0)
        return (w @ psi) / (jnp.sum(w) + config.eps)

    return _propagate_nan(z, _over_fields_in_use(in_use, config, state.active, state))


def _propagate_nan(z, y):
    """``y``, or NaN in every entry where an entry of ``z`` is NaN; its derivatives there are
    NaN as well (the tangent 2 z dz of z * z is NaN at a NaN z), in forward and reverse mode."""
    nan = jnp.isnan(z)
    z_nan = jnp.where(nan, z, 0.0)  # not z * z itself: at z = inf its cotangent would be inf * 0
    poison = jnp.sum(z_nan * z_nan)
    return jnp.where(jnp.any(nan), poison, y)


@functools.partial(jax.jit, static_argnames="config")
@compilation.counted(_COMPILE_GROUP)
def _predict_jit(state, z, config):
    return jax.vmap(_predict_one, in_axes=(None, 0, None))(state, z, config)


@functools.partial(jax.jit, static_argnames="config")
@compilation.counted(_COMPILE_GROUP)
def _predict_with_jacobian_jit(state, z, config):
    def value_and_jac(z):
        return _predict_one(state, z, config), jax.jacfwd(_predict_one, argnums=1)(state, z, config)

    return jax.vmap(value_and_jac)(z)


def _inputs(z, config):
    """z as a float64 (B, n_in) batch, and whether it was a single (n_in,) input."""
    z = _as_float64(z, "z")
    if z.ndim not in (1, 2) or z.shape[-1] != config.n_in:
        raise ValueError(f"z must have shape ({config.n_in},) or (batch, {config.n_in}), got {z.shape}")
    return (z[None], True) if z.ndim == 1 else (z, False)


def predict(state: LocalRegressionState, z: ArrayLike, config: LocalRegressionConfig) -> Array:
    """y_hat(z): (B, n_in) -> (B, n_out), or (n_in,) -> (n_out,); z as in :func:`update`.

    Exactly 0 (never NaN) where no field is active, e.g. far from all data, also for huge or
    infinite inputs. An input with a NaN entry predicts NaN in every output (a NaN state
    is no point of the model; 0 there would pass for a prediction), and derivatives there
    are NaN too.
    """
    z, single = _inputs(z, config)
    y_hat = _predict_jit(state, z, config)
    return y_hat[0] if single else y_hat


def predict_with_jacobian(state: LocalRegressionState, z: ArrayLike,
                          config: LocalRegressionConfig) -> tuple[Array, Array]:
    """y_hat(z) and d y_hat / d z (autodiff, jacfwd): (B, n_in) -> (B, n_out), (B, n_out, n_in).

    z is unnormalised, so the Jacobian is with respect to the raw inputs (what iLQR needs).
    A single (n_in,) input gives (n_out,), (n_out, n_in). Where no field is active both are 0;
    at an input with a NaN entry both are NaN (as in :func:`predict`).
    """
    z, single = _inputs(z, config)
    y_hat, jac = _predict_with_jacobian_jit(state, z, config)
    return (y_hat[0], jac[0]) if single else (y_hat, jac)


def compile_count() -> int:
    """How many programs of the learner (:func:`update`, :func:`predict`,
    :func:`predict_with_jacobian`; one per config and batch shape) this process has built:
    compare it before and after a call to see whether the call compiled anything."""
    return compilation.compile_count(_COMPILE_GROUP)


def lower_update(config: LocalRegressionConfig, batch: int) -> jax.stages.Lowered:
    """The program :func:`update` runs for a batch of ``batch`` samples, lowered but not run:
    ``.compile()`` it ahead of the first such update (e.g. in a worker thread); every later
    update of that batch size, any state, finds it compiled."""
    return _update_jit.lower(init_state(config), jnp.zeros((batch, config.n_in)),
                             jnp.zeros((batch, config.n_out)), config)


def lower_predict(config: LocalRegressionConfig, batch: int) -> jax.stages.Lowered:
    """The program :func:`predict` runs for a batch of ``batch`` inputs, lowered (as
    :func:`lower_update`)."""
    return _predict_jit.lower(init_state(config), jnp.zeros((batch, config.n_in)), config)
