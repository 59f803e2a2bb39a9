"""Counting the programs the library builds, to check that new values never recompile.

A jitted function runs its Python body only when it traces, which happens exactly when
its cache holds no program for the static arguments and the argument shapes and dtypes it
is called with. :func:`counted` wraps a function so that every trace is counted under a
name, and :func:`compile_count` reads the counts: compare them before and after a call to
see whether it built a new program. Only public JAX API is used.
"""

from __future__ import annotations

import collections
import functools
from collections.abc import Callable
from typing import TypeVar

__all__ = ["compile_count", "counted"]

_F = TypeVar("_F", bound=Callable)
_TRACES: collections.Counter[str] = collections.Counter()


def counted(group: str) -> Callable[[_F], _F]:
    """Decorator: count every trace of the decorated function under ``group`` (apply it
    below ``jax.jit``, i.e. ``jax.jit(counted("solve")(f))``)."""
    def wrap(fun: _F) -> _F:
        @functools.wraps(fun)
        def traced(*args, **kwargs):
            _TRACES[group] += 1
            return fun(*args, **kwargs)

        return traced  # type: ignore[return-value]

    return wrap


def compile_count(group: str | None = None) -> int:
    """How many programs of ``group`` (all groups if None) this process has built so far."""
    if group is None:
        return sum(_TRACES.values())
    return _TRACES[group]
