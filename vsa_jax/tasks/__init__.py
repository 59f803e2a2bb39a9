"""The task layer: one module per robot with the tasks the experiments solve.

A task builder returns a :class:`Task`: the problem (static structure, built once per
structure and cached, so that every experiment using it shares one compiled solver), the
start state, the parameter pytree and the nominal phase durations. Experiments and saved
solutions name a task by ``"vsa_jax.tasks.ROBOT:builder"`` and its keyword arguments, which
is what makes a saved solution replayable (:func:`vsa_jax.experiments.framework.replay`).
"""

from __future__ import annotations

from typing import Any, NamedTuple

from ..problem import HybridProblem


class Task(NamedTuple):
    """A problem with everything needed to solve it once.

    problem: the :class:`~vsa_jax.problem.HybridProblem`. x0: (n,) start state. params: the
    parameter pytree. durations: (K+1,) nominal phase durations in seconds (None where the
    task has no nominal durations and the experiment chooses them).
    """

    problem: HybridProblem
    x0: Any
    params: Any
    durations: Any = None


__all__ = ["Task"]
