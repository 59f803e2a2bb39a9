"""The data of receding-horizon control: options, the reference, the plant's measurement,
a plan and a closed-loop run, with their canonical dtypes (one compiled program for every
plan of a problem)."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..checks import ArgumentTypeError, describe, is_int, option_float, option_int
from ..ilqr import ILQROptions, Multipliers

__all__ = ["INDEX_SLACK", "MPCOptions", "MPCRun", "Measurement", "Plan", "Reference", "TimedPlantState",
           "as_measurement", "as_plan", "as_reference"]

INDEX_SLACK = 1e-6
"""In step units: a time on a grid line belongs to the step it starts."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class MPCOptions:
    """Settings of the receding-horizon controller (static: part of the compiled program).

    Attributes:
        ilqr: options of every re-plan's solve; ``max_iter`` is the iteration budget of a
            re-plan (the solve stops earlier when it converges). The default starts with
            a small regulariser (``mu_init`` = 1e-2 instead of 1): the warm start is
            close to the optimum, and with a few iterations a large mu has no time to
            come down.
        min_remaining: the shortest time (s) the current phase is planned for when its
            nominal time is used up (a switch later than planned), finite, > 0.
        period: phases per cycle of a periodic task (None: the task runs through its
            phases once). The window must hold at least one cycle (K + 1 >= period).
        phase_offset: for a periodic task, the absolute phase number (modulo ``period``)
            of the window's first phase; the plant in absolute phase p is at window
            position (p - phase_offset) mod period.
    """

    ilqr: ILQROptions = ILQROptions(max_iter=10, mu_init=1e-2)
    min_remaining: float = 0.01
    period: int | None = None
    phase_offset: int = 0

    def __post_init__(self):
        name = "MPCOptions."
        if not isinstance(self.ilqr, ILQROptions):
            raise ArgumentTypeError(f"{name}ilqr must be an ILQROptions, got {describe(self.ilqr)}")
        object.__setattr__(self, "min_remaining",
                           option_float(name + "min_remaining", self.min_remaining, 0.0, lo_open=True))
        if self.period is not None:
            object.__setattr__(self, "period", option_int(name + "period", self.period, 1))
        if not is_int(self.phase_offset):
            raise ArgumentTypeError(f"{name}phase_offset must be an int, got {describe(self.phase_offset)}")
        object.__setattr__(self, "phase_offset", int(self.phase_offset))


class Reference(NamedTuple):
    """What a re-plan falls back on (traced).

    Attributes:
        u: (N, m) controls in the problem's layout at the nominal durations, e.g. the
            offline plan of the whole task or of one cycle; they seed the steps the
            previous plan does not cover.
        durations: (K + 1,) nominal phase durations (s), the schedule of
            :func:`phase_schedule`.
    """

    u: jax.Array
    durations: jax.Array


class Measurement(NamedTuple):
    """What the plant reports at a re-plan and at every control period (traced).

    Attributes:
        x: (n,) the state.
        phase: () int, the absolute phase the plant is in (switches since the start).
        elapsed: () time since the plant entered that phase (s).
    """

    x: jax.Array
    phase: jax.Array
    elapsed: jax.Array


class Plan(NamedTuple):
    """One re-plan: a solution of :func:`windowed` (problem) and where it sits in the task.

    Attributes:
        u, x, x_pre, gains: the solution in the problem's layout ((N, m), (N + 1, n),
            (K, n), (N, m, n)); entries of done phases are meaningless.
        durations: (K + 1,) the window's phase durations (s).
        active: (K + 1,) 1.0 for the phases still to run, 0.0 for the done ones.
        current: () int, the window position the plan starts in.
        elapsed: () time the plant had spent in that phase when the plan was made (s).
        origin: () int, the absolute phase number of window position 0.
        cost: () the window's cost (4.9). status: () the solver's ``Status`` code.
        iterations: () iterations the solve ran.
        multipliers: the solve's constraint multipliers (:class:`~vsa_jax.Multipliers`,
            no leaves for a problem without constraints); the next re-plan starts from
            them shifted (:func:`shift_multipliers`). None in a plan made by hand stands
            for zeros.
    """

    u: jax.Array
    x: jax.Array
    x_pre: jax.Array
    gains: jax.Array
    durations: jax.Array
    active: jax.Array
    current: jax.Array
    elapsed: jax.Array
    origin: jax.Array
    cost: jax.Array
    status: jax.Array
    iterations: jax.Array
    multipliers: Multipliers | None = None


class MPCRun(NamedTuple):
    """Result of :func:`run` (R re-plans were made).

    Attributes:
        logs: the plant's per-segment logs, stacked (leading axis R), as NumPy arrays.
        state: the plant state after the last segment.
        measurement: the last :class:`Measurement`.
        plan: the last :class:`Plan`.
        replan_seconds: (R,) wall time of every re-plan (the solve with its warm start,
            dispatch included; the plant's simulation is not).
        iterations, status, cost: (R,) of every re-plan's solve.
    """

    logs: object
    state: object
    measurement: Measurement
    plan: Plan
    replan_seconds: np.ndarray
    iterations: np.ndarray
    status: np.ndarray
    cost: np.ndarray


class TimedPlantState(NamedTuple):
    """State of :func:`time_based_plant`: the plant state, its phase and time in phase."""

    x: jax.Array
    phase: jax.Array
    elapsed: jax.Array


_INT_FIELDS = ("current", "origin", "status", "iterations")


def as_plan(plan: Plan) -> Plan:
    """``plan`` with canonical dtypes (int32 counters, float64 arrays): plans made by
    :func:`start_plan` and by the solver then share one compiled program."""
    fields = {k: jnp.asarray(v, jnp.int32 if k in _INT_FIELDS else jnp.float64)
              for k, v in plan._asdict().items() if k != "multipliers"}
    multipliers = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), plan.multipliers)
    return Plan(**fields, multipliers=multipliers)


def as_reference(reference: Reference) -> Reference:
    return Reference(jnp.asarray(reference.u, jnp.float64), jnp.asarray(reference.durations, jnp.float64))


def as_measurement(m: Measurement) -> Measurement:
    return Measurement(jnp.asarray(m.x, jnp.float64), jnp.asarray(m.phase, jnp.int32),
                       jnp.asarray(m.elapsed, jnp.float64))
