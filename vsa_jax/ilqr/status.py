"""Why a computation stopped: the one status vocabulary of the library.

Every result type reports a :class:`Status`: a solve (``Solution.status``), temporal
optimisation (``TimingResult.status``), periodic gains (``PeriodicGains.status``), a batch
(``BatchResult.status``) and every re-plan of the receding-horizon controller
(``Plan.status``). ``CONVERGED`` always means that the optimality conditions of that
computation hold to its stated tolerance; every other way of stopping has its own code.
"""

from __future__ import annotations

import enum

import jax.numpy as jnp

from ..arraytypes import Array

__all__ = ["Status", "code_of", "status_name", "status_text"]


class Status(enum.IntEnum):
    """Why a computation stopped.

    - ``RUNNING``: not stopped (only seen inside the solver loop).
    - ``CONVERGED``: the optimality conditions hold to the stated tolerance (for a solve:
      the projected gradient of the cost with respect to the controls is below
      ``ILQROptions.tol``, and in multiple shooting the defects are closed).
    - ``MAX_ITER``: the iteration limit was reached first.
    - ``REGULARISATION_LIMIT``: no step was acceptable even with the largest regularisation.
    - ``NON_FINITE``: the initial rollout (or a derivative the method needs) is not finite.
    - ``INVALID_INPUT``: the run-time form of the value checks :func:`vsa_jax.solve` makes
      on concrete inputs, for inputs that are only known inside a caller's ``jit``,
      ``vmap`` or ``grad``: a non-finite entry of x0 or u_init, a non-finite or
      non-positive duration, or a non-finite floating-point leaf of params. (Shapes and
      dtypes, options and the shapes the problem functions return are checked while
      tracing, so those raise even under a transformation.) Such a solve runs no
      iteration and returns the inputs' rollout.
    - ``STALLED``: steps are still accepted but lower the cost by almost nothing, while the
      optimality conditions do not hold: slow progress, not a solution.
    - ``INFEASIBLE``: a problem with path, via or terminal constraints whose constraints
      could not be met: the augmented-Lagrangian penalty reached ``ILQROptions.penalty_max``
      with a violation above ``constraint_tol``. The least-violating trajectory found is
      returned.
    """

    RUNNING = 0
    CONVERGED = 1
    MAX_ITER = 2
    REGULARISATION_LIMIT = 3
    NON_FINITE = 4
    INVALID_INPUT = 5
    STALLED = 6
    INFEASIBLE = 7


_TEXT = {
    Status.RUNNING: "still running",
    Status.CONVERGED: "converged: the optimality conditions hold to the tolerance",
    Status.MAX_ITER: "stopped at the iteration limit before the optimality conditions held",
    Status.REGULARISATION_LIMIT: "no acceptable step even at the largest regularisation",
    Status.NON_FINITE: "a rollout or a derivative the method needs is not finite",
    Status.INVALID_INPUT: "an input is non-finite or a duration is not positive",
    Status.STALLED: "progress stalled (steps lower the cost by almost nothing) before the optimality "
                    "conditions held",
    Status.INFEASIBLE: "the constraints could not be met (the penalty reached its limit); the least-violating "
                       "trajectory found is returned",
}


def status_name(code: int | Array) -> str:
    """The lower-case name of a status code, e.g. ``"converged"``."""
    return Status(int(code)).name.lower()


def status_text(code: int | Array) -> str:
    """A sentence saying what a status code means."""
    return _TEXT[Status(int(code))]


def code_of(member: enum.IntEnum, like: Array | None = None) -> Array:
    """A status (or any integer enumeration's) code as a JAX scalar of ``like``'s dtype
    (int32 without it), for traced comparisons and selections: an ``IntEnum`` is not a
    weakly typed scalar to every JAX version, and strict dtype promotion refuses the mix."""
    return jnp.asarray(int(member), jnp.int32 if like is None else like.dtype)
