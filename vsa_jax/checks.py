"""The shared validation layer: error types and the checks of options and array arguments.

Every public function of the library validates its arguments with these helpers, so that
a bad input gets the same kind of message everywhere: it names the argument (an option
field such as ``ILQROptions.tol``, an argument such as ``x0``, a pytree path such as
``params['robot'].mass``) and says what is accepted.

- :class:`ArgumentTypeError` (a ``TypeError`` and a ``ValueError``) for a value of the
  wrong kind, :class:`ProblemFunctionError` for a problem function that returns the wrong
  shape or dtype;
- the option checkers :func:`option_float`, :func:`option_int`, :func:`option_bool` and
  :func:`option_enum` for the fields of frozen option dataclasses (static values);
- :func:`real_array` and :func:`refuse_non_finite` for array arguments, concrete or traced;
- :func:`str_mapping` for a mapping of str to str (environment variables).

This module sits at the bottom of the package (it imports nothing from it) and starts no
JAX computation.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from typing import TypeVar

import jax
import jax.numpy as jnp
import numpy as np

_E = TypeVar("_E", bound=enum.Enum)

__all__ = [
    "ArgumentTypeError", "ProblemFunctionError", "concrete_real", "describe", "is_int", "is_traced",
    "option_bool", "option_enum", "option_float", "option_int", "real_array", "refuse_non_finite",
    "str_mapping",
]


class ArgumentTypeError(TypeError, ValueError):
    """An argument of the wrong type (a string where a number belongs, a non-callable
    where a function belongs, ...).

    It is both a ``TypeError`` and a ``ValueError``, so that ``except ValueError`` catches
    every invalid input of this library, whichever of the two a caller expects.
    """


class ProblemFunctionError(TypeError, ValueError):
    """A problem function (dynamics, a cost, a transition, the integrator) returned the
    wrong shape or dtype, or raised while being traced; the message names the function
    (``phases[1].dynamics``, ``terminal_cost``, ...). Also a ``ValueError``."""


def is_int(value: object) -> bool:
    """A real integer: Python or NumPy int, not a bool (``True`` is not a step count)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def is_traced(value: object) -> bool:
    """``value`` is a tracer of a JAX transformation (jit, vmap, grad)."""
    return isinstance(value, jax.core.Tracer)


def describe(value: object, limit: int = 60) -> str:
    """``repr(value) (type)``, the repr shortened to ``limit`` characters."""
    text = repr(value)
    if len(text) > limit:
        text = text[:limit - 3] + "..."
    return f"{text} ({type(value).__name__})"


def concrete_real(value: object, name: str) -> float:
    """A real number from a Python/NumPy scalar or a 0-d real array; refuses bools,
    strings, complex numbers and traced values (options are static)."""
    if is_traced(value):
        raise ArgumentTypeError(f"{name} must be a concrete number (options are static, part of the "
                                "compiled program), got a traced value")
    if isinstance(value, (bool, np.bool_)):
        raise ArgumentTypeError(f"{name} must be a real number, got the bool {value!r}")
    if isinstance(value, (int, float, np.integer, np.floating)):
        return float(value)
    if isinstance(value, (np.ndarray, jax.Array)) and value.shape == () and value.dtype.kind in "iuf":
        return float(value)
    raise ArgumentTypeError(f"{name} must be a real number, got {describe(value)}")


def _interval(lo, hi, lo_open, hi_open) -> str:
    left = "(" if lo_open else "["
    right = ")" if hi_open else "]"
    lo_s = "-inf" if lo is None else f"{lo:g}"
    hi_s = "inf" if hi is None else f"{hi:g}"
    return f"{left}{lo_s}, {hi_s}{right}"


def option_float(name: str, value: object, lo: float | None = None, hi: float | None = None, *,
                 lo_open: bool = False, hi_open: bool = False) -> float:
    """``value`` as a finite float in the interval given (None: unbounded on that side)."""
    v = concrete_real(value, name)
    rng = _interval(lo, hi, lo_open, hi_open)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number in {rng}, got {v!r}")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise ValueError(f"{name} must lie in {rng}, got {v!r}")
    if hi is not None and (v > hi or (hi_open and v == hi)):
        raise ValueError(f"{name} must lie in {rng}, got {v!r}")
    return v


def option_int(name: str, value: object, lo: int, hi: int | None = None) -> int:
    """``value`` as an int in [lo, hi]; a bool, a float (even 10.0) or a string is refused."""
    if not is_int(value):
        raise ArgumentTypeError(f"{name} must be an int, got {describe(value)}")
    v = int(value)
    if v < lo or (hi is not None and v > hi):
        raise ValueError(f"{name} must be an int in [{lo}, {'inf' if hi is None else hi}], got {v}")
    return v


def option_bool(name: str, value: object) -> bool:
    """``value`` as a bool; only True/False (Python or NumPy) are accepted."""
    if not isinstance(value, (bool, np.bool_)):
        raise ArgumentTypeError(f"{name} must be True or False, got {describe(value)}")
    return bool(value)


def option_enum(name: str, value: object, enum_cls: type[_E]) -> _E:
    """An ``enum_cls`` member, given as one or as its string value or name (case-insensitive)."""
    if isinstance(value, enum_cls):
        return value
    allowed = ", ".join(repr(e.value) for e in enum_cls)
    if isinstance(value, str):
        key = value.strip().lower()
        for member in enum_cls:
            if key in (str(member.value).lower(), member.name.lower()):
                return member
        raise ValueError(f"{name} must be a {enum_cls.__name__} or one of {allowed}, got {value!r}")
    raise ArgumentTypeError(f"{name} must be a {enum_cls.__name__} or one of {allowed}, got {describe(value)}")


def real_array(value: object, name: str) -> tuple[jax.Array, np.ndarray | None]:
    """(float64 jax array, its NumPy value or None when traced); refuses non-real dtypes
    (bool, complex, strings, objects) and ragged nestings, naming the argument."""
    traced = is_traced(value)
    if value is None:
        raise ArgumentTypeError(f"{name} must be an array of real numbers, got None")
    try:
        dtype = value.dtype if traced or isinstance(value, jax.Array) else np.asarray(value).dtype
    except (TypeError, ValueError) as err:
        raise ArgumentTypeError(f"{name} must be an array of real numbers: {err}") from None
    if jax.dtypes.issubdtype(dtype, jax.dtypes.extended) or not (
            jnp.issubdtype(dtype, jnp.floating) or jnp.issubdtype(dtype, jnp.integer)):
        raise ArgumentTypeError(f"{name} must hold real numbers (int or float), got dtype {dtype}")
    if traced:
        return jnp.asarray(value, jnp.float64), None
    concrete = np.asarray(value, np.float64)
    return jnp.asarray(concrete), concrete


def refuse_non_finite(name: str, arr: np.ndarray | None) -> None:
    """Raise naming ``name`` and the first bad index if the concrete ``arr`` holds a NaN or
    an infinity (None: a traced value, checked at run time)."""
    if arr is not None and not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(np.atleast_1d(arr)))[0].tolist()
        raise ValueError(f"{name} contains non-finite values (first at index {tuple(bad)})")


def str_mapping(name: str, value: object) -> dict[str, str]:
    """``value`` as a dict of str to str (e.g. environment variables): a mapping whose keys
    are non-empty and free of ``=`` and NUL, and whose values are free of NUL; the message
    names the argument, or ``name[key]`` for a bad value."""
    if not isinstance(value, Mapping):
        raise ArgumentTypeError(f"{name} must be a mapping of str to str, got {describe(value)}")
    for key, item in value.items():
        if not isinstance(key, str) or not key or "=" in key or "\0" in key:
            raise ArgumentTypeError(f"{name} keys must be non-empty str without '=' or NUL, got {describe(key)}")
        if not isinstance(item, str) or "\0" in item:
            raise ArgumentTypeError(f"{name}[{key!r}] must be a str without NUL, got {describe(item)}")
    return dict(value)
