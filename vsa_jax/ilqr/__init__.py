"""Iterative LQR for hybrid systems with time-based switching: the solver package.

One module per stage of the pipeline, in the order a solve runs through them:

- :mod:`.status` — :class:`Status`, the one status vocabulary of the library;
- :mod:`.options` — :class:`ILQROptions` and its enumerations;
- :mod:`.types` — :class:`Solution`, :class:`History` and the intermediate results;
- :mod:`.validation` — the checks of the arguments and of the problem functions;
- :mod:`.rollout` — the hybrid simulator, the feedback law and the composite cost (4.9);
- :mod:`.shooting` — multiple shooting: node layout and defects;
- :mod:`.linearize` — the local model (4.12)-(4.13) by autodiff;
- :mod:`.backward` — the Riccati recursion (4.18)-(4.24) with box-constrained steps;
- :mod:`.line_search` — the forward pass over step sizes;
- :mod:`.regularisation` — the Levenberg-Marquardt schedule of mu;
- :mod:`.stopping` — when to stop, with which status;
- :mod:`.constraints` — path, via and terminal constraints, :class:`Multipliers` and the
  augmented-Lagrangian terms;
- :mod:`.loop` — the iterations (Algorithm 1) in one ``lax.while_loop``;
- :mod:`.augmented_lagrangian` — the outer loop that solves constrained problems with them;
- :mod:`.adjoint` — implicit gradients of a converged solve;
- :mod:`.program` — the compiled programs, :func:`solve` and :func:`lower_solve`;
- :mod:`.batch` — :func:`solve_batch`, many solves in one program.

The building blocks (``rollout``, ``closed_loop_rollout``, ``trajectory_cost``,
``linearize``, ``defects`` are jitted with the problem static) are public and tested on
their own.
"""

from .adjoint import GradientCheck, gradient_check
from .backward import backward_pass
from .batch import BatchResult, BatchStrategy, solve_batch
from .constraints import Multipliers, constraint_values, max_violation
from .line_search import line_search
from .linearize import linearize
from .options import GAP_TOL, BoundsMode, ILQROptions, Shooting
from .program import compile_count, lower_solve, solve
from .rollout import (
    StepIndexError,
    closed_loop_rollout,
    feedback_law,
    phase_dts,
    phase_step,
    policy,
    rollout,
    simulate,
    trajectory_cost,
    transition_of,
)
from .shooting import defects
from .status import Status, status_name, status_text
from .stopping import stationarity
from .types import BackwardResult, Derivatives, History, LineSearchResult, Solution
from .validation import check_problem_functions, validate_inputs

__all__ = [
    "BackwardResult", "BatchResult", "BatchStrategy", "BoundsMode", "Derivatives", "GAP_TOL", "GradientCheck",
    "History", "ILQROptions", "LineSearchResult", "Multipliers", "Shooting", "Solution", "Status", "StepIndexError",
    "backward_pass", "check_problem_functions", "closed_loop_rollout", "compile_count", "constraint_values",
    "defects", "feedback_law", "gradient_check", "line_search", "linearize", "lower_solve", "max_violation",
    "phase_dts", "phase_step", "policy", "rollout", "simulate", "solve", "solve_batch", "stationarity",
    "status_name", "status_text", "trajectory_cost", "transition_of", "validate_inputs"
]
