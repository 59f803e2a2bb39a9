"""The compiled solver programs and the entry points :func:`solve` and :func:`lower_solve`.

One program per problem structure, options and argument shapes (:func:`compile_count`
counts them): at the top level a ``jax.jit`` of the iterations with the XLA:CPU
compiler options of :mod:`vsa_jax.xla_tuning`; inside a caller's ``jit``, ``vmap`` or
``grad`` a plain ``jax.jit`` of the same iterations wrapped in a ``jax.custom_vjp`` whose
reverse-mode derivative is the implicit one of :mod:`.adjoint` (no differentiation
through the iterations; a second derivative, forward over reverse, differentiates them
in forward mode).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .. import compilation, xla_tuning
from ..arraytypes import Array, ArrayLike, PyTree
from ..checks import ArgumentTypeError, is_traced
from ..problem import HybridProblem, require_problem
from .adjoint import reverse_mode_guard, solution_vjp, warn_if_undefined
from .augmented_lagrangian import iterate_constrained
from .constraints import Multipliers, zero_multipliers
from .loop import iterate
from .options import ILQROptions, Shooting
from .shooting import end_states
from .types import Solution
from .validation import validate_inputs, validate_state_guess

__all__ = ["compile_count", "implicit_solve", "lower_solve", "prepare_arguments", "solve", "solve_iterations",
           "under_transformation", "warm_multipliers"]

_PROGRAMS = ("solve", "solve_batch")


def solve_iterations(problem: HybridProblem, options: ILQROptions, x0: Array, u_init: Array, params: PyTree,
                     durations: Array, x_init: Array | None = None, x_pre_init: Array | None = None,
                     multipliers: Multipliers | None = None) -> Solution:
    """The body of every solver program: the iLQR iterations (:func:`.loop.iterate`), or
    for a problem with path, via or terminal constraints the augmented Lagrangian around
    them (:func:`.augmented_lagrangian.iterate_constrained`, from ``multipliers`` if given)."""
    if problem.constrained:
        return iterate_constrained(problem, options, x0, u_init, params, durations, x_init, x_pre_init, multipliers)
    return iterate(problem, options, x0, u_init, params, durations, x_init, x_pre_init)


_solve_jit = jax.jit(compilation.counted("solve")(solve_iterations), static_argnums=(0, 1),
                     **xla_tuning.jit_kwargs())


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def implicit_solve(problem: HybridProblem, options: ILQROptions, x0: Array, u_init: Array, params: PyTree,
                   durations: Array, x_init: Array | None, x_pre_init: Array | None,
                   multipliers: Multipliers | None = None) -> Solution:
    """The iterations (:func:`solve_iterations`) whose reverse-mode derivative is the implicit
    one of :mod:`.adjoint` (no differentiation through the iterations). A converged
    multiple-shooting solution is dynamically feasible, a point of the same kind as a
    single-shooting one, so the same adjoint applies to it."""
    return solve_iterations(problem, options, x0, u_init, params, durations, x_init, x_pre_init, multipliers)


def _implicit_fwd(problem, options, x0, u_init, params, durations, x_init, x_pre_init, multipliers=None):
    # Differentiated itself only by a second derivative: forward mode runs through the
    # iterations, reverse mode raises a named error (adjoint.SECOND_ORDER_REVERSE).
    sol = reverse_mode_guard(
        solve_iterations(problem, options, x0, u_init, params, durations, x_init, x_pre_init, multipliers))
    return sol, (sol, x0, params, durations, x_init, x_pre_init, multipliers)


def _implicit_bwd(problem, options, residuals, cotangent):
    sol, x0, params, durations, x_init, x_pre_init, multipliers = residuals
    x0_bar, params_bar, durations_bar, code = solution_vjp(problem, sol, x0, params, durations, cotangent,
                                                           options=options, with_check=True)
    jax.debug.callback(warn_if_undefined, code)
    # The initial guesses get zero cotangents: a converged solution does not depend on them locally.
    guess_bar = jax.tree_util.tree_map(jnp.zeros_like, (x_init, x_pre_init, multipliers))
    return (x0_bar, jnp.zeros_like(sol.u), params_bar, durations_bar, *guess_bar)


implicit_solve.defvjp(_implicit_fwd, _implicit_bwd)
# Inside a user's transformation: compiler options are for top-level programs only.
_solve_traced = jax.jit(compilation.counted("solve")(implicit_solve), static_argnums=(0, 1))
_PROBE = np.float64(0.0)


def under_transformation(tree: PyTree) -> bool:
    """True inside a caller's jit/vmap/grad: a leaf of ``tree`` is traced, or a caller's
    ``jit`` is tracing (inside one even an operation on a constant gives a tracer)."""
    if any(is_traced(leaf) for leaf in jax.tree_util.tree_leaves(tree)):
        return True
    return is_traced(jax.lax.neg(_PROBE))


def prepare_arguments(problem: HybridProblem, x0: ArrayLike, u_init: ArrayLike | None, params: PyTree,
                      durations: ArrayLike, options: ILQROptions, warm_start: Solution | None,
                      x_init: ArrayLike | None, x_pre_init: ArrayLike | None, *, derive: bool = True) -> tuple:
    """The checks shared by :func:`solve` and :func:`lower_solve`; returns the cleaned
    (x0, u_init, params, durations, x_init, x_pre_init). With ``derive`` a missing
    x_pre_init is derived from the guess (as the program would do)."""
    require_problem(problem)
    if not isinstance(options, ILQROptions):
        raise ArgumentTypeError(f"options must be an ILQROptions, got {type(options).__name__}")
    u_name, x_name, x_pre_name = "u_init", "x_init", "x_pre_init"
    if warm_start is not None:
        if not isinstance(warm_start, Solution):
            raise ArgumentTypeError(f"warm_start must be a Solution (or None), got {type(warm_start).__name__}")
        if x_init is not None or x_pre_init is not None:
            raise ValueError("give either warm_start or x_init / x_pre_init, not both")
        u_init, u_name = warm_start.u, "warm_start.u"
        if options.shooting is Shooting.MULTIPLE:
            x_init, x_pre_init = warm_start.x, warm_start.x_pre
            x_name, x_pre_name = "warm_start.x", "warm_start.x_pre"
    x_init, x_pre_init = validate_state_guess(problem, options, x_init, x_pre_init, x_name=x_name,
                                               x_pre_name=x_pre_name)
    if u_init is None and x_init is not None:
        u_init = jnp.zeros((problem.num_steps, problem.control_dim))  # clipped into the bounds below
    x0, u_init, durations = validate_inputs(problem, x0, u_init, params, durations, u_name=u_name)
    if derive and x_init is not None and x_pre_init is None:
        # Derived here, so that a solve from a state guess always runs the same program.
        x_pre_init = end_states(problem, x_init, u_init, params, durations)
    return x0, u_init, params, durations, x_init, x_pre_init


def warm_multipliers(problem: HybridProblem, params: PyTree, warm_start: Solution | None,
                     multipliers: Multipliers | None = None) -> Multipliers | None:
    """The multipliers a constrained solve starts from: ``multipliers`` or those of
    ``warm_start`` (checked against the problem's constraints: the same layout and shapes),
    or None (zeros)."""
    name = "multipliers"
    if multipliers is None and warm_start is not None:
        multipliers, name = warm_start.multipliers, "warm_start.multipliers"
    elif multipliers is not None and warm_start is not None and warm_start.multipliers is not None:
        raise ValueError("give either warm_start (with its multipliers) or multipliers, not both")
    if multipliers is None or not problem.constrained:
        return None
    if not isinstance(multipliers, Multipliers):
        raise ArgumentTypeError(f"{name} must be a Multipliers (or None), got {type(multipliers).__name__}")
    want = zero_multipliers(problem, params)
    if jax.tree_util.tree_structure(multipliers) != jax.tree_util.tree_structure(want):
        raise ValueError(f"{name} do not match this problem's constraints (a solution of another problem?)")
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(multipliers), jax.tree_util.tree_leaves(want)):
        if np.shape(a) != np.shape(b):
            raise ValueError(f"{name}{jax.tree_util.keystr(path)} has shape {np.shape(a)}, expected {np.shape(b)}")
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), multipliers)


def solve(problem: HybridProblem, x0: ArrayLike, u_init: ArrayLike | None, params: PyTree, durations: ArrayLike,
          *, options: ILQROptions = ILQROptions(), warm_start: Solution | None = None,
          x_init: ArrayLike | None = None, x_pre_init: ArrayLike | None = None,
          multipliers: Multipliers | None = None) -> Solution:
    """Solve the hybrid optimal-control problem with iLQR.

    Args:
        problem: the static task structure (:class:`~vsa_jax.problem.HybridProblem`).
        x0: (n,) initial state.
        u_init: (N, m) initial controls (or (m,) held constant); ignored if ``warm_start``.
            May be None when ``x_init`` is given: zeros, clipped into the bounds.
        params: the model/cost parameter pytree handed to every problem function (leaves:
            arrays of bools, ints or real floats).
        durations: (K+1,) phase durations T_j in seconds (a scalar for one phase).
        options: :class:`ILQROptions`.
        warm_start: a previous :class:`Solution` of this problem whose controls start
            this solve (in multiple shooting its states x and x_pre too; with constraints
            its multipliers too).
        x_init: multiple shooting only (``ILQROptions(shooting="multiple")``; refused in
            single shooting): an (N+1, n) guess of the states x_k, with the layout of
            ``Solution.x`` (post-transition states at phase starts). ``x_init[0]`` is
            replaced by x0. Without it the states start as the rollout of ``u_init``.
        x_pre_init: with ``x_init``, a (K, n) guess of the pre-transition states; if None
            they are F_j(x_last, u_last), the last step of each phase taken from the guess.
        multipliers: initial estimates of the constraints' multipliers
            (:class:`~vsa_jax.Multipliers`, the layout of ``Solution.multipliers``; e.g.
            shifted from a previous plan, as the MPC does); None: zeros, or those of
            ``warm_start``. Ignored by a problem without constraints.

    Returns:
        :class:`Solution`. ``status`` says why it stopped; the returned iterate is always
        the last one with a finite cost (unless the initial rollout itself was not finite,
        then ``status == Status.NON_FINITE`` and the initial rollout is returned). In
        multiple shooting ``CONVERGED`` also means dynamically feasible (``max_gap`` below
        :data:`GAP_TOL`); an unconverged iterate may still have defects (``max_gap``).

    Raises:
        ValueError: naming the argument, before anything is compiled: for wrong shapes or
            dtypes (bools, complex numbers, strings), non-finite x0 / u_init / x_init /
            x_pre_init / durations / params leaves, non-positive durations, a wrong
            ``options`` or ``warm_start``, a state guess in single shooting, and for
            problem functions that return the wrong shape or dtype or raise while
            traced (:func:`check_problem_functions`, e.g. ``phases[1].dynamics returned
            shape (1,), expected (2,)``).

    Under a transformation (inputs traced by a caller's ``jit``/``vmap``/``grad``) the
    shape, dtype, options and problem-function checks still raise while tracing; the
    value checks cannot, so an input that fails them gives ``Status.INVALID_INPUT``
    (see :class:`Status`) instead of an exception, never ``CONVERGED``. Derivatives are
    reverse-mode (``jax.grad``/``vjp``/``jacrev``); forward mode raises a named error.
    Second derivatives are forward over reverse (``jax.hessian``, ``jax.jacfwd(jax.grad(f))``:
    forward mode through the iterations and the adjoint); reverse over reverse
    (``jax.grad(jax.grad(f))``) raises ``NotImplementedError`` naming them.
    The state guess gets a zero derivative, like ``u_init``.

    Examples:
        >>> import jax.numpy as jnp
        >>> from vsa_jax import Phase, HybridProblem, solve
        >>> f = lambda x, u, p: jnp.array([x[1], u[0]])           # double integrator
        >>> r = lambda x, u, p: 1e-2 * u @ u
        >>> phi = lambda x, p: 100.0 * jnp.sum((x - p["target"]) ** 2)
        >>> prob = HybridProblem((Phase(f, 100, r, -1.0, 1.0),), phi, 2, 1)
        >>> sol = solve(prob, jnp.zeros(2), jnp.zeros((100, 1)), {"target": jnp.array([1.0, 0.0])}, 2.0)
        >>> int(sol.status)
        1
    """
    args = prepare_arguments(problem, x0, u_init, params, durations, options, warm_start, x_init, x_pre_init)
    multipliers = warm_multipliers(problem, args[2], warm_start, multipliers)
    if multipliers is not None:
        args = (*args, multipliers)
    if under_transformation(args):
        try:
            return _solve_traced(problem, options, *args)
        except TypeError as err:
            if "forward-mode" not in str(err):
                raise
            raise ArgumentTypeError(
                "solve is differentiable in reverse mode only (jax.grad, jax.vjp, jax.jacrev), with "
                "the implicit gradient at the solution; forward mode (jax.jvp, jax.jacfwd) is not "
                "supported") from err
    if args[4] is None and multipliers is None:
        return _solve_jit(problem, options, *args[:4])
    return _solve_jit(problem, options, *args)


def lower_solve(problem: HybridProblem, x0: ArrayLike, u_init: ArrayLike | None, params: PyTree,
                durations: ArrayLike, *, options: ILQROptions = ILQROptions(), x_init: ArrayLike | None = None,
                x_pre_init: ArrayLike | None = None) -> jax.stages.Lowered:
    """The program :func:`solve` runs for these arguments, lowered but not run.

    ``.compile()`` gives the executable (call it with ``(x0, u_init, params, durations)``
    to time a solve without any Python-side checks; with a state guess with
    ``(x0, u_init, params, durations, x_init)``, or ``(..., x_init, x_pre_init)`` when
    x_pre_init was given), ``.as_text()`` its HLO and ``.compile().cost_analysis()``
    XLA's estimates. The arguments are validated as by :func:`solve`.
    """
    args = prepare_arguments(problem, x0, u_init, params, durations, options, None, x_init, x_pre_init, derive=False)
    used = 4 if args[4] is None else (5 if args[5] is None else 6)
    return _solve_jit.lower(problem, options, *args[:used])


def compile_count() -> int:
    """How many solver programs this process has compiled so far (single and batched
    solves, at the top level and inside a caller's transformation).

    A program is specific to a problem structure, its options and the argument shapes;
    new values (targets, masses, durations, initial states) reuse it. Compare the count
    before and after a call to check that it did not recompile.
    """
    return sum(compilation.compile_count(group) for group in _PROGRAMS)
