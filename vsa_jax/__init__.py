"""vsa_jax: hybrid iLQR for robots with variable impedance actuators, on JAX.

Importing the package makes two process-wide settings, both on the README's first screen:
it enables float64 (``jax_enable_x64``) and, on CPU, asks XLA to compile small loops into
single kernels (:mod:`vsa_jax.xla_tuning`, which warns once when that came too late and
says how to fix it; ``VSA_JAX_XLA_TUNING=0`` opts out).
"""

import jax

jax.config.update("jax_enable_x64", True)

from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version

try:
    __version__ = _version("vsa_jax")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0"

from . import (  # noqa: E402
    integrators,
    io,
    outer,
    xla_tuning,
)
from .envelope import envelope_derivatives  # noqa: E402
from .ilqr import (  # noqa: E402
    GAP_TOL,
    BoundsMode,
    GradientCheck,
    ILQROptions,
    Multipliers,
    Shooting,
    Solution,
    Status,
    StepIndexError,
    backward_pass,
    check_problem_functions,
    closed_loop_rollout,
    compile_count,
    defects,
    feedback_law,
    gradient_check,
    line_search,
    linearize,
    lower_solve,
    policy,
    rollout,
    solve,
    stationarity,
    status_name,
    status_text,
    trajectory_cost,
)
from .integrators import RK4, Euler, SemiImplicitEuler, euler, rk4  # noqa: E402
from .joining import join_solutions, time_grid  # noqa: E402
from .multistart import BatchResult, BatchStrategy, random_initial_controls, solve_batch  # noqa: E402
from .orbit import PeriodicGains, periodic_gains, saltation_matrix  # noqa: E402
from .problem import ArgumentTypeError, HybridProblem, Phase, ProblemFunctionError, single_phase_problem  # noqa: E402
from .timing import (  # noqa: E402
    STOP_REASONS,
    TimingMethod,
    TimingOptions,
    TimingResult,
    duration_derivatives,
    optimise_durations,
    policy_cost,
)

__all__ = [
    "ArgumentTypeError", "BatchResult", "BatchStrategy", "BoundsMode", "Euler", "GAP_TOL", "GradientCheck",
    "HybridProblem", "ILQROptions", "Multipliers", "PeriodicGains", "Phase", "ProblemFunctionError", "RK4",
    "STOP_REASONS", "SemiImplicitEuler", "Shooting", "Solution", "Status", "StepIndexError", "TimingMethod",
    "TimingOptions", "TimingResult", "__version__", "backward_pass", "check_problem_functions",
    "closed_loop_rollout", "compile_count", "defects", "duration_derivatives", "envelope_derivatives", "euler",
    "feedback_law", "gradient_check", "integrators", "io", "join_solutions", "outer", "line_search", "linearize",
    "lower_solve", "optimise_durations", "periodic_gains", "policy", "policy_cost", "random_initial_controls",
    "rk4", "rollout", "saltation_matrix", "single_phase_problem", "solve", "solve_batch", "stationarity",
    "status_name", "status_text", "time_grid", "trajectory_cost", "xla_tuning"
]
