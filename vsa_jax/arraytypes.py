"""Type aliases of the public API.

- :data:`Array`: what the functions return, a ``jax.Array``.
- :data:`ArrayLike`: what they accept as an array argument (``jax.typing.ArrayLike``):
  JAX arrays, NumPy arrays and scalars, Python scalars.
- :data:`PyTree`: a pytree of arrays, e.g. the parameters handed to the problem functions.

Importing this module starts no JAX backend.
"""

from __future__ import annotations

from typing import Any, TypeAlias

import jax
from jax.typing import ArrayLike

__all__ = ["Array", "ArrayLike", "PyTree"]

Array: TypeAlias = jax.Array
PyTree: TypeAlias = Any
