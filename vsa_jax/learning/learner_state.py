"""The local-regression learner's static settings and its state.

:class:`LocalRegressionConfig` (hashable: a static argument of the learner's programs)
and :class:`LocalRegressionState` (fixed-size arrays, a pytree), with :func:`init_state`,
the empty learner, and the learner's files (:func:`save`, :func:`load`). The learning and prediction algorithms are
:mod:`vsa_jax.learning.local_regression`, which re-exports every name of this module.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import os
import zipfile
import zlib
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import io
from ..arraytypes import Array
from ..checks import (
    ArgumentTypeError,
    concrete_real,
    describe,
    option_bool,
    option_enum,
    option_float,
    option_int,
)

__all__ = ["MAX_INPUT", "MAX_TARGET", "DtypeError", "LocalRegressionConfig", "LocalRegressionState", "RandomFeatures",
           "init_D", "init_state", "load", "save"]

MAX_INPUT = 1e50  # largest accepted |z~| entry (normalised input); see the module docstring
MAX_TARGET = 1e50  # largest accepted |y| entry
_FORMAT_VERSION = 1  # of the learner metadata in a saved file
class DtypeError(TypeError, ValueError):
    """An argument's dtype is not accepted. A TypeError, and also a ValueError like the other
    argument checks, so that one ``except ValueError`` catches every bad input."""


class RandomFeatures(enum.Enum):
    """Kind of random features r_j(u) of the local coordinates u = z~ - c_k."""

    QUADRATIC = "quadratic"  # (omega_j' u)^2 / 2, omega_j ~ N(0, feature_scale^2 I)
    FOURIER = "fourier"  # sqrt(2 / m) cos(omega_j' u + b_j), b_j ~ U[0, 2 pi)


def _ndim(value) -> int | None:
    """np.ndim, None for a ragged nesting."""
    try:
        return np.ndim(value)
    except ValueError:
        return None


def _real_tuple(value, name: str) -> tuple[float, ...]:
    """A sequence of real numbers as a tuple of floats; refuses scalars, strings, bools."""
    if isinstance(value, (str, bytes)) or _ndim(value) != 1:
        raise ArgumentTypeError(f"{name} must be a sequence of real numbers, got {describe(value)}")
    return tuple(concrete_real(v, f"{name}[{i}]") for i, v in enumerate(np.asarray(value, dtype=object)))


def _checked_init_D(value, n_in: int, name: str) -> float | tuple[tuple[float, ...], ...]:
    """init_D as a positive float or an (n_in, n_in) symmetric positive definite nested tuple."""
    if _ndim(value) == 0:
        return option_float(name, value, 0.0, lo_open=True)
    if isinstance(value, (str, bytes)):
        raise ArgumentTypeError(f"{name} must be a number or an ({n_in}, {n_in}) matrix, got {describe(value)}")
    rows = [_real_tuple(row, f"{name}[{i}]") for i, row in enumerate(value)]
    D = np.asarray(rows, dtype=float) if len({len(r) for r in rows}) == 1 else None
    if D is None or D.shape != (n_in, n_in):
        raise ValueError(f"{name} must be a scalar or ({n_in}, {n_in}), got "
                         f"{'ragged rows' if D is None else D.shape}")
    if not np.all(np.isfinite(D)) or not np.allclose(D, D.T) or np.linalg.eigvalsh(D).min() <= 0.0:
        raise ValueError(f"{name} must be symmetric positive definite")
    return tuple(tuple(float(v) for v in row) for row in D)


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
        def put(field, value):
            object.__setattr__(self, field, value)

        name = "LocalRegressionConfig."
        for field in ("n_in", "n_out", "max_fields", "field_chunk"):
            put(field, option_int(name + field, getattr(self, field), 1))
        put("n_random_features", option_int(name + "n_random_features", self.n_random_features, 0))
        put("seed", option_int(name + "seed", self.seed, -2**63, 2**64 - 1))
        if self.max_fields % self.field_chunk:
            raise ValueError(f"{name}max_fields ({self.max_fields}) must be a multiple of {name}field_chunk "
                             f"({self.field_chunk})")
        put("features", option_enum(name + "features", self.features, RandomFeatures))
        put("field_buckets", option_bool(name + "field_buckets", self.field_buckets))
        for field in ("w_gen", "w_prune"):
            put(field, option_float(name + field, getattr(self, field), 0.0, 1.0, lo_open=True, hi_open=True))
        put("forgetting", option_float(name + "forgetting", self.forgetting, 0.0, 1.0, lo_open=True))
        for field in ("init_P", "feature_scale", "eps"):
            put(field, option_float(name + field, getattr(self, field), 0.0, lo_open=True))
        warmup = concrete_real(self.feature_warmup, name + "feature_warmup")  # inf: features never enabled
        if not warmup >= 0.0:
            raise ValueError(f"{name}feature_warmup must be >= 0 (inf: never), got {warmup!r}")
        put("feature_warmup", warmup)
        put("init_D", _checked_init_D(self.init_D, self.n_in, name + "init_D"))
        if self.norm_in is not None:
            norm_in = _real_tuple(self.norm_in, name + "norm_in")
            if len(norm_in) != self.n_in or not all(0.0 < v < math.inf for v in norm_in):
                raise ValueError(f"{name}norm_in must hold {self.n_in} positive finite numbers (one per input), "
                                 f"got {self.norm_in!r}")
            put("norm_in", norm_in)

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


def _layout(config):
    """Shape and dtype of every state array that ``config`` implies."""
    K, n, d, m, o = config.max_fields, config.n_in, config.n_features, config.n_random_features, config.n_out
    f, i = np.dtype(np.float64), np.dtype(np.int64)
    return {
        "centres": ((K, n), f), "D": ((K, n, n), f), "active": ((K,), np.dtype(bool)),
        "info": ((K, d, d), f), "rhs": ((K, d, o), f), "theta": ((K, d, o), f), "count": ((K,), f),
        "omega": ((n, m), f), "phase": ((m,), f),
        "n_seen": ((), i), "n_rejected": ((), i), "n_dropped_allocations": ((), i), "n_pruned": ((), i),
    }


_EXPECTED = "a learner file is written by vsa_jax.learning.local_regression.save(path, state, config)"


def _check_arrays(arrays, config, source):
    """ValueError naming ``source`` and the key unless every array matches ``config``."""
    for name, (shape, dtype) in _layout(config).items():
        if name not in arrays:
            raise ValueError(f"{source}: no array {name!r} in this learner file (truncated or edited?): "
                             f"{_EXPECTED} and holds the arrays {', '.join(_layout(config))}")
        a = arrays[name]
        if a.shape != shape or a.dtype != dtype:
            raise ValueError(f"{source}: {name!r} has shape {a.shape} and dtype {a.dtype}, but the config "
                             f"(n_in={config.n_in}, n_out={config.n_out}, max_fields={config.max_fields}, "
                             f"n_random_features={config.n_random_features}) needs shape {shape} and dtype {dtype}")


def save(path: str | os.PathLike, state: LocalRegressionState, config: LocalRegressionConfig) -> Path:
    """Write the state's arrays and the config to one file at exactly ``path`` through
    :func:`vsa_jax.io.save` (the argument order of ``io.save(path, obj, metadata)``): lossless
    and atomic (a crash or a concurrent reader sees the old file or the complete new one, never
    a partial one). The state must match ``config``. Returns the path."""
    if isinstance(state, LocalRegressionConfig) and isinstance(config, LocalRegressionState):
        raise ArgumentTypeError("save takes (path, state, config): state and config are swapped")
    if not isinstance(state, LocalRegressionState):
        raise ArgumentTypeError("state must be a LocalRegressionState (from init_state, update or load), got "
                                f"{describe(state)}")
    if not isinstance(config, LocalRegressionConfig):
        raise ArgumentTypeError(f"config must be a LocalRegressionConfig, got {describe(config)}")
    arrays = {name: np.asarray(value) for name, value in state._asdict().items()}
    _check_arrays(arrays, config, "state")
    metadata = {"learner_format_version": _FORMAT_VERSION, "config": json.loads(config.to_json())}
    return io.save(path, {"learner_state": arrays}, metadata=metadata)


def _contents(obj) -> str:
    """What a vsa_jax.io file that is no learner file holds, in a few words."""
    if isinstance(obj, LocalRegressionState):
        return ("a LocalRegressionState written by vsa_jax.io.save, without its config (save it with "
                "local_regression.save(path, state, config))")
    if isinstance(obj, dict):
        keys = sorted(map(str, obj))
        return f"a dict with the keys {keys[:8]}{' ...' if len(keys) > 8 else ''} and no 'learner_state' dict"
    return f"a {type(obj).__name__}"


def _read(path) -> tuple[dict, LocalRegressionConfig]:
    """The arrays and config of a learner file; ValueError naming the file otherwise."""
    def refuse(reason):
        return ValueError(f"{path}: not a learner file: {reason}; {_EXPECTED}")

    try:
        obj, metadata = io.load(path)
    except (ValueError, EOFError, zipfile.BadZipFile, zlib.error) as e:
        raise refuse(str(e).removeprefix(f"{path}: ")) from e
    if not (isinstance(obj, dict) and isinstance(obj.get("learner_state"), dict)):
        raise refuse(f"a vsa_jax.io result file holding {_contents(obj)}")
    version = metadata.get("learner_format_version")
    if version != _FORMAT_VERSION:
        raise refuse(f"learner_format_version {version!r} in its metadata, this vsa_jax reads {_FORMAT_VERSION}")
    if not isinstance(metadata.get("config"), dict):
        raise refuse("its metadata holds no learner config")
    try:
        config = LocalRegressionConfig.from_json(json.dumps(metadata["config"]))
    except (ValueError, TypeError, KeyError) as e:
        raise refuse(f"bad learner config in its metadata ({type(e).__name__}: {e})") from e
    return obj["learner_state"], config


def load(path: str | os.PathLike) -> tuple[LocalRegressionState, LocalRegressionConfig]:
    """Read a file written by :func:`save`: returns (state, config), bit-identical.

    Raises ValueError naming the file if it is not a learner file (not a ``vsa_jax.io``
    file, truncated, no or bad learner metadata), or, naming the key too, if an array is
    missing or its shape or dtype contradicts the stored config; OSError (e.g.
    FileNotFoundError) as usual if it cannot be opened.
    """
    arrays, config = _read(path)
    _check_arrays(arrays, config, str(path))
    state = LocalRegressionState(**{name: jnp.asarray(arrays[name]) for name in LocalRegressionState._fields})
    return state, config
