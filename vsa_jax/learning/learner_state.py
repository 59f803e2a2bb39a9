"""The local-regression learner's static settings and its state.

:class:`LocalRegressionConfig` (hashable: a static argument of the learner's programs)
and :class:`LocalRegressionState` (fixed-size arrays, a pytree), with :func:`init_state`,
the empty learner. The learning and prediction algorithms are
:mod:`vsa_jax.learning.local_regression`, which re-exports every name of this module.
"""

from __future__ import annotations

import dataclasses
import enum
import json
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import io
from ..arraytypes import Array

__all__ = ["MAX_INPUT", "MAX_TARGET", "DtypeError", "LocalRegressionConfig", "LocalRegressionState", "RandomFeatures",
           "init_D", "init_state"]

MAX_INPUT = 1e50  # largest accepted |z~| entry (normalised input); see the module docstring
MAX_TARGET = 1e50  # largest accepted |y| entry
class DtypeError(TypeError, ValueError):
    """An argument's dtype is not accepted. A TypeError, and also a ValueError like the other
    argument checks, so that one ``except ValueError`` catches every bad input."""


class RandomFeatures(enum.Enum):
    """Kind of random features r_j(u) of the local coordinates u = z~ - c_k."""

    QUADRATIC = "quadratic"  # (omega_j' u)^2 / 2, omega_j ~ N(0, feature_scale^2 I)
    FOURIER = "fourier"  # sqrt(2 / m) cos(omega_j' u + b_j), b_j ~ U[0, 2 pi)


@dataclasses.dataclass(frozen=True)
class LocalRegressionConfig:
    """Static settings of the learner (hashable: passed to jit as a static argument).

    Defaults are the ones used for the 10-in / 2-out learned-dynamics residual (thesis ch. 6),
    chosen on a validation split of the training stream (benchmarks/data/README.md).

    Attributes:
        n_in, n_out: input / output dimensions.
        max_fields: capacity (number of receptive-field slots).
        init_D: distance metric of a new field on normalised inputs: a scalar s (D = s I) or an
            (n_in, n_in) symmetric positive definite matrix (nested tuples). The thesis uses
            25 I (LWPR: local linear models, thousands of fields); the residual is smooth, and
            wide fields (0.5 I, i.e. a width of 1.4 normalised units) carrying local quadratic
            models generalise across trajectories far better. On the validation split 0.5 I and
            1.0 I were equally accurate; 0.5 I needs fewer fields, so it is cheaper.
        w_gen: allocate a new field where no field is active above this.
        w_prune: prune one of two fields that are both active above this at a sample.
        forgetting: RLS forgetting factor lambda in (0, 1]; 1 = no forgetting.
        init_P: initial RLS covariance P(0) = init_P I, i.e. ridge 1 / init_P on theta.
        n_random_features: m, number of random features per field (0 = plain local linear).
        features: which random features.
        feature_scale: standard deviation of the entries of omega (1 / lengthscale for FOURIER).
        feature_warmup: effective sample count (sum of weights) a field needs before its random
            features are used.
        norm_in: input normalisation z~ = z / norm_in (thesis: [1,1,5,5,1,1,10,10,1,1]); None = 1.
        eps: added to sum_k w_k in the prediction, so it falls back to 0 where no field is active.
        field_chunk: fields the RLS update processes together (vectorised) per loop step; a
            larger chunk amortises the loop's per-step overhead when many fields are in use.
        field_buckets: allocation and prediction evaluate only the prefix of slots in use,
            rounded up to a power of four (a ``lax.switch`` over those lengths, module
            docstring). False: over none (an empty learner) or all ``max_fields`` slots, two
            branches instead of log4(max_fields) + 2; for a small capacity as fast, and
            quicker to compile (a composite model inside iLQR compiles about a third faster).
        seed: seed of the random features.
    """

    n_in: int = 10
    n_out: int = 2
    max_fields: int = 64
    init_D: float | tuple[tuple[float, ...], ...] = 0.5
    w_gen: float = 0.2
    w_prune: float = 0.8
    forgetting: float = 1.0
    init_P: float = 10.0
    n_random_features: int = 55
    features: RandomFeatures = RandomFeatures.QUADRATIC
    feature_scale: float = 1.0
    feature_warmup: float = 250.0
    norm_in: tuple[float, ...] | None = None
    eps: float = 1e-12
    field_chunk: int = 1
    field_buckets: bool = True
    seed: int = 0

    def __post_init__(self):
        for name in ("n_in", "n_out", "max_fields", "field_chunk"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        if self.n_random_features < 0:
            raise ValueError(f"n_random_features must be >= 0, got {self.n_random_features}")
        if self.max_fields % self.field_chunk:
            raise ValueError(f"max_fields ({self.max_fields}) must be a multiple of field_chunk ({self.field_chunk})")
        if not isinstance(self.features, RandomFeatures):
            object.__setattr__(self, "features", RandomFeatures(self.features))
        for name in ("w_gen", "w_prune"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ValueError(f"{name} must lie in (0, 1), got {getattr(self, name)}")
        if not 0.0 < self.forgetting <= 1.0:
            raise ValueError(f"forgetting must lie in (0, 1], got {self.forgetting}")
        for name in ("init_P", "feature_scale", "eps"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not self.feature_warmup >= 0.0:
            raise ValueError(f"feature_warmup must be >= 0, got {self.feature_warmup}")
        init_D = np.asarray(self.init_D, dtype=float)
        if init_D.ndim == 0:
            if not init_D > 0.0:
                raise ValueError(f"init_D must be positive, got {self.init_D}")
            object.__setattr__(self, "init_D", float(init_D))
        else:
            if init_D.shape != (self.n_in, self.n_in):
                raise ValueError(f"init_D must be a scalar or ({self.n_in}, {self.n_in}), got {init_D.shape}")
            if not np.allclose(init_D, init_D.T) or np.linalg.eigvalsh(init_D).min() <= 0.0:
                raise ValueError("init_D must be symmetric positive definite")
            object.__setattr__(self, "init_D", tuple(tuple(float(v) for v in row) for row in init_D))
        if self.norm_in is not None:
            norm_in = tuple(float(v) for v in self.norm_in)
            if len(norm_in) != self.n_in or min(norm_in) <= 0.0:
                raise ValueError(f"norm_in must hold {self.n_in} positive numbers, got {self.norm_in!r}")
            object.__setattr__(self, "norm_in", norm_in)

    @property
    def n_features(self) -> int:
        """Length of phi: 1 + n_in + n_random_features."""
        return 1 + self.n_in + self.n_random_features

    def to_json(self) -> str:
        fields = dataclasses.asdict(self)
        fields["features"] = self.features.value
        return json.dumps(fields)

    @classmethod
    def from_json(cls, text: str) -> LocalRegressionConfig:
        fields = json.loads(text)
        fields["features"] = RandomFeatures(fields["features"])
        return cls(**fields)


class LocalRegressionState(NamedTuple):
    """Learner state, fixed-size arrays (K = max_fields, d = n_features, m = n_random_features).

    Attributes:
        centres: (K, n_in) field centres c_k on normalised inputs.
        D: (K, n_in, n_in) distance metrics.
        active: (K,) bool, slot in use.
        info: (K, d, d) RLS information matrices A_k = P_k^{-1}.
        rhs: (K, d, n_out) b_k = sum w phi y' (discounted).
        theta: (K, d, n_out) local model coefficients A_k^{-1} b_k.
        count: (K,) effective sample counts (discounted sum of weights).
        omega: (n_in, m) random feature directions, shared by all fields.
        phase: (m,) random Fourier phases (zeros for QUADRATIC).
        n_seen: () int, samples used.
        n_rejected: () int, samples ignored as non-finite or out of range (module docstring).
        n_dropped_allocations: () int, allocations refused because all slots were in use.
        n_pruned: () int, fields removed by pruning.
    """

    centres: jax.Array
    D: jax.Array
    active: jax.Array
    info: jax.Array
    rhs: jax.Array
    theta: jax.Array
    count: jax.Array
    omega: jax.Array
    phase: jax.Array
    n_seen: jax.Array
    n_rejected: jax.Array
    n_dropped_allocations: jax.Array
    n_pruned: jax.Array

    @property
    def n_fields(self) -> int:
        """Number of receptive fields in use (a host sync)."""
        return int(jnp.sum(self.active))


io.register(LocalRegressionState)  # so that io.load restores a saved state


def init_state(config: LocalRegressionConfig) -> LocalRegressionState:
    """An empty learner: no fields, random features drawn from ``config.seed``."""
    K, n, d, m = config.max_fields, config.n_in, config.n_features, config.n_random_features
    k_omega, k_phase = jax.random.split(jax.random.PRNGKey(config.seed))
    omega = config.feature_scale * jax.random.normal(k_omega, (n, m), dtype=jnp.float64)
    if config.features is RandomFeatures.FOURIER:
        phase = jax.random.uniform(k_phase, (m,), dtype=jnp.float64, maxval=2.0 * jnp.pi)
    else:
        phase = jnp.zeros((m,), dtype=jnp.float64)
    return LocalRegressionState(
        centres=jnp.zeros((K, n)),
        D=jnp.tile(init_D(config), (K, 1, 1)),
        active=jnp.zeros((K,), dtype=bool),
        info=jnp.tile(jnp.eye(d) / config.init_P, (K, 1, 1)),
        rhs=jnp.zeros((K, d, config.n_out)),
        theta=jnp.zeros((K, d, config.n_out)),
        count=jnp.zeros((K,)),
        omega=omega,
        phase=phase,
        n_seen=jnp.zeros((), dtype=jnp.int64),
        n_rejected=jnp.zeros((), dtype=jnp.int64),
        n_dropped_allocations=jnp.zeros((), dtype=jnp.int64),
        n_pruned=jnp.zeros((), dtype=jnp.int64),
    )


def init_D(config: LocalRegressionConfig) -> Array:
    """The distance metric D of a new field, (n_in, n_in)."""
    if isinstance(config.init_D, float):
        return config.init_D * jnp.eye(config.n_in)
    return jnp.asarray(config.init_D, dtype=jnp.float64)
