"""Type aliases and protocols of the public API.

- :data:`Array`: what the functions return, a ``jax.Array``.
- :data:`ArrayLike`: what they accept as an array argument (``jax.typing.ArrayLike``):
  JAX arrays, NumPy arrays and scalars, Python scalars.
- :data:`PyTree`: a pytree of arrays, e.g. the parameters handed to the problem functions.
- :class:`ProgressReporter`: what the long-running task-layer routines report their
  progress to; :class:`vsa_jax.experiments.framework.Progress` is one.

Importing this module starts no JAX backend.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any, Protocol, TypeAlias, TypeVar

import jax
from jax.typing import ArrayLike

__all__ = ["Array", "ArrayLike", "ProgressReporter", "PyTree"]

Array: TypeAlias = jax.Array
PyTree: TypeAlias = Any

_T = TypeVar("_T")


class ProgressReporter(Protocol):
    """Counts the steps of a long computation (structural: any object with these methods)."""

    def bar(self, iterable: Iterable[_T], desc: str, total: int | None = None) -> Iterable[_T]:
        """Iterate over ``iterable``, counting ``desc i/total``."""
        ...

    def callback(self, desc: str, total: int | None = None) -> Callable[..., None]:
        """A function to hand to an iterative routine's ``progress=``: each call counts a step."""
        ...
