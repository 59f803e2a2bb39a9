"""The checks of the controller's arguments, made before anything is compiled.

Shapes, dtypes and types are checked always (also on values traced by a caller's
``jit``); values (counts, phases, times, durations) where they are concrete. A traced
value that fails them cannot raise: the re-plan then reports ``Status.INVALID_INPUT``
(:func:`measurement_valid`), never a plan made from silently clamped inputs. Every error
names the argument and, for a field, the field (``measurement.phase``,
``reference.durations``, ``plan.gains``).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..arraytypes import Array
from ..checks import ArgumentTypeError, describe, real_array, refuse_non_finite
from ..ilqr import ILQROptions
from ..problem import HybridProblem
from .types import Measurement, MPCOptions, Plan, Reference, TimedPlantState

__all__ = ["check_measurement", "check_options", "check_phase_time", "check_plan", "check_plant_state",
           "check_reference", "measurement_valid"]


def check_options(options: object, name: str = "options") -> MPCOptions:
    if isinstance(options, ILQROptions):
        raise ArgumentTypeError(f"{name} must be an MPCOptions, got an ILQROptions: pass "
                                "MPCOptions(ilqr=ILQROptions(...)) (the solver's options are its ilqr field)")
    if not isinstance(options, MPCOptions):
        raise ArgumentTypeError(f"{name} must be an MPCOptions, got {describe(options)}")
    return options


def _field(name: str, value: object, shape: tuple, *, integer: bool = False,
           values: bool = True) -> np.ndarray | None:
    """Check one array field's dtype and shape; its NumPy value (None when traced, or
    without ``values``: a shape check only, with no copy to the host)."""
    dtype = value.dtype if hasattr(value, "dtype") else np.asarray(value).dtype
    if values or not jnp.issubdtype(dtype, jnp.number) or jnp.issubdtype(dtype, jnp.complexfloating):
        arr, concrete = real_array(value, name)
    else:
        arr, concrete = value, None
    if integer and not np.issubdtype(dtype, np.integer):
        raise ArgumentTypeError(f"{name} must be an integer, got {describe(value)}")
    if tuple(arr.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(arr.shape)}")
    return concrete


def _named_tuple(value: object, cls: type, name: str):
    if not isinstance(value, cls):
        raise ArgumentTypeError(f"{name} must be a vsa_jax.mpc.{cls.__name__}, got {describe(value)}")
    return value


def check_reference(problem: HybridProblem, reference: object, name: str = "reference") -> None:
    """u (N, m): one control per step of the whole window; durations (K + 1,) finite, > 0."""
    reference = _named_tuple(reference, Reference, name)
    N, m, K1 = problem.num_steps, problem.control_dim, problem.num_phases
    if np.ndim(reference.u) == 2 and np.shape(reference.u)[0] < N:
        raise ValueError(f"{name}.u has {np.shape(reference.u)[0]} steps, fewer than the window's {N}: a reference "
                         "must cover at least one horizon")
    refuse_non_finite(f"{name}.u", _field(f"{name}.u", reference.u, (N, m)))
    durations = _field(f"{name}.durations", reference.durations, (K1,))
    refuse_non_finite(f"{name}.durations", durations)
    if durations is not None and np.any(durations <= 0):
        raise ValueError(f"{name}.durations must be positive (the nominal phase durations, s), got "
                         f"{durations.tolist()}")


def check_phase_time(problem: HybridProblem, options: MPCOptions, phase: object, elapsed: object,
                     name: str) -> None:
    """An absolute phase (an int >= 0, at most K for a task that runs once) and a time in
    it (finite, >= 0)."""
    p = _field(f"{name}phase", phase, (), integer=True)
    if p is not None:
        last = problem.num_phases - 1
        if p < 0 or (options.period is None and p > last):
            span = "[0, inf)" if options.period is not None else f"[0, {last}]"
            raise ValueError(f"{name}phase must be an absolute phase number in {span}, got {int(p)}")
    t = _field(f"{name}elapsed", elapsed, ())
    if t is not None and not (np.isfinite(t) and t >= 0):
        raise ValueError(f"{name}elapsed must be a finite time >= 0 (s) since the plant entered its phase, got "
                         f"{float(t)!r}")


def check_measurement(problem: HybridProblem, options: MPCOptions, measurement: object,
                      name: str = "measurement") -> None:
    measurement = _named_tuple(measurement, Measurement, name)
    refuse_non_finite(f"{name}.x", _field(f"{name}.x", measurement.x, (problem.state_dim,)))
    check_phase_time(problem, options, measurement.phase, measurement.elapsed, f"{name}.")


def check_plan(problem: HybridProblem, plan: object, name: str = "plan") -> None:
    """Every field has the shape of a plan of ``problem`` (a plan of another problem is
    refused); the multipliers have the layout of its constraints (checked by the solve)."""
    plan = _named_tuple(plan, Plan, name)
    n, m, N, K1 = problem.state_dim, problem.control_dim, problem.num_steps, problem.num_phases
    shapes = {"u": (N, m), "x": (N + 1, n), "x_pre": (K1 - 1, n), "gains": (N, m, n), "durations": (K1,),
              "active": (K1,), "current": (), "elapsed": (), "origin": (), "cost": (), "status": (),
              "iterations": ()}
    for field, shape in shapes.items():
        try:
            _field(f"{name}.{field}", getattr(plan, field), shape, values=False)
        except ValueError as err:
            raise ValueError(f"{err} (a plan of another problem?)") from None


def check_plant_state(problem: HybridProblem, state: object, name: str = "plant_state") -> None:
    """A :class:`TimedPlantState` of the problem's state size (other plants' states are
    theirs to check)."""
    if isinstance(state, TimedPlantState):
        _field(f"{name}.x", state.x, (problem.state_dim,))
        _field(f"{name}.phase", state.phase, (), integer=True)
        _field(f"{name}.elapsed", state.elapsed, ())


def measurement_valid(problem: HybridProblem, options: MPCOptions, measurement: Measurement,
                      reference: Reference) -> Array:
    """The value checks of :func:`check_measurement` and :func:`check_reference` as a
    traced boolean, for values known only inside a caller's transformation."""
    phase, elapsed = measurement.phase, measurement.elapsed
    ok = (phase >= 0) & jnp.isfinite(elapsed) & (elapsed >= 0) & jnp.all(jnp.isfinite(measurement.x))
    if options.period is None:
        ok = ok & (phase <= problem.num_phases - 1)
    return ok & jnp.all(jnp.isfinite(reference.durations) & (reference.durations > 0)) & jnp.all(
        jnp.isfinite(reference.u))
