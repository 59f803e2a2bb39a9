"""Iterative LQR for hybrid systems with time-based switching.

Building blocks, each usable and tested on its own:

- :func:`rollout` / :func:`closed_loop_rollout` — simulate the discretised phases with
  their transition maps, returning states and the composite cost (4.9);
- :func:`linearize` — A_k = d x_{k+1}/d x_k, B_k = d x_{k+1}/d u_k (4.12), the transition
  Jacobians Gamma_j (4.13) and the cost derivatives, all by ``jax.jacfwd``/``jax.hessian``
  vmapped over the horizon;
- :func:`backward_pass` — the Riccati recursion (4.18)-(4.22) in one ``lax.scan`` per
  phase with the transition update (4.23)-(4.24) between phases, Levenberg-Marquardt
  regularisation with the eigenvalue clamp (2.30) and either box-constrained QP steps
  (default) or the thesis' clamp-and-zero-gains;
- :func:`line_search` — the forward pass for a batch of step sizes alpha;
- :func:`defects` — the gaps F(x_k, u_k) - x_{k+1} and Delta_j(x^-_j) - x^+_{j+1} of a
  trajectory whose states are not the rollout of its controls;
(``rollout``, ``closed_loop_rollout``, ``trajectory_cost``, ``linearize`` and ``defects``
are jitted with the problem static, so they are fast to call directly.)

- :func:`solve` — the whole algorithm (Algorithm 1 of the thesis with the adaptive
  regularisation schedule of Tassa et al.), one ``lax.while_loop`` under ``jax.jit``.
  ``ILQROptions(shooting="multiple")`` makes the node states decision variables too
  (feasibility-driven DDP, Mastalli et al. 2020): the backward pass and the line search
  carry the defects, which a full step closes, and a solve can start from a state guess
  (``x_init``).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
import weakref
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import xla_tuning
from .arraytypes import Array, ArrayLike, PyTree
from .boxqp import solve_box_qp
from .problem import ArgumentTypeError, HybridProblem, ProblemFunctionError, _describe, _is_int
from .smallmat import clamp_eigenvalues, inverse_spd


class Status(enum.IntEnum):
    """Why the solver stopped (``Solution.status``).

    ``INVALID_INPUT`` is the run-time form of the value checks :func:`solve` makes on
    concrete inputs, for inputs that are only known inside a caller's ``jit``, ``vmap`` or
    ``grad``: a non-finite entry of x0 or u_init, a non-finite or non-positive duration,
    or a non-finite floating-point leaf of params. (Shapes and dtypes, options and the
    shapes the problem functions return are checked while tracing, so those raise even
    under a transformation.) Such a solve runs no iteration and returns the inputs'
    rollout.
    """

    RUNNING = 0
    CONVERGED = 1
    MAX_ITER = 2
    REGULARISATION_LIMIT = 3
    NON_FINITE = 4
    INVALID_INPUT = 5


class BoundsMode(enum.Enum):
    """How control bounds enter the backward pass."""

    BOX_QP = "box_qp"  # box QP per step (active-set Newton), gains on the free subspace
    CLAMP = "clamp"  # the thesis: unconstrained step, clamp u, zero gains of clamped u


class Shooting(enum.Enum):
    """What the decision variables are.

    ``SINGLE``: the controls; the states are always the rollout of the controls from x0.
    ``MULTIPLE``: the controls and the states of every node (feasibility-driven DDP, as
    Crocoddyl's FDDP): the states may start as any guess, with defects between a node's
    step and the next node (and across every transition map) that the iterations close.
    """

    SINGLE = "single"
    MULTIPLE = "multiple"


# Largest defect (absolute, any component) at which a multiple-shooting trajectory counts
# as dynamically feasible; after a full step (alpha = 1) the defects are exactly zero.
GAP_TOL = 1e-10


# --------------------------------------------------------------------------------------
# Checks of option fields (shared with vsa_jax.timing)
# --------------------------------------------------------------------------------------

_MAX_ITER_LIMIT = 1_000_000  # History holds max_iter entries per field
_MAX_QP_ITERATIONS = 1000


def _concrete_real(value, name: str):
    """A real number from a Python/NumPy scalar or a 0-d real array; refuses bools,
    strings, complex numbers and traced values (options are static)."""
    if isinstance(value, jax.core.Tracer):
        raise ArgumentTypeError(f"{name} must be a concrete number (options are static, part of the "
                                "compiled program), got a traced value")
    if isinstance(value, (bool, np.bool_)):
        raise ArgumentTypeError(f"{name} must be a real number, got the bool {value!r}")
    if isinstance(value, (int, float, np.integer, np.floating)):
        return float(value)
    if isinstance(value, (np.ndarray, jax.Array)) and value.shape == () and value.dtype.kind in "iuf":
        return float(value)
    raise ArgumentTypeError(f"{name} must be a real number, got {_describe(value)}")


def _interval(lo, hi, lo_open, hi_open) -> str:
    left = "(" if lo_open else "["
    right = ")" if hi_open else "]"
    lo_s = "-inf" if lo is None else f"{lo:g}"
    hi_s = "inf" if hi is None else f"{hi:g}"
    return f"{left}{lo_s}, {hi_s}{right}"


def _option_float(name: str, value, lo=None, hi=None, *, lo_open=False, hi_open=False) -> float:
    """``value`` as a finite float in the interval given (None: unbounded on that side)."""
    v = _concrete_real(value, name)
    rng = _interval(lo, hi, lo_open, hi_open)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number in {rng}, got {v!r}")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise ValueError(f"{name} must lie in {rng}, got {v!r}")
    if hi is not None and (v > hi or (hi_open and v == hi)):
        raise ValueError(f"{name} must lie in {rng}, got {v!r}")
    return v


def _option_int(name: str, value, lo: int, hi: int | None = None) -> int:
    """``value`` as an int in [lo, hi]; a bool, a float (even 10.0) or a string is refused."""
    if not _is_int(value):
        raise ArgumentTypeError(f"{name} must be an int, got {_describe(value)}")
    v = int(value)
    if v < lo or (hi is not None and v > hi):
        raise ValueError(f"{name} must be an int in [{lo}, {'inf' if hi is None else hi}], got {v}")
    return v


def _option_bool(name: str, value) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ArgumentTypeError(f"{name} must be True or False, got {_describe(value)}")
    return bool(value)


def _option_enum(name: str, value, enum_cls):
    """An ``enum_cls`` member, given as one or as its string value (case-insensitive)."""
    if isinstance(value, enum_cls):
        return value
    allowed = ", ".join(repr(e.value) for e in enum_cls)
    if isinstance(value, str):
        key = value.strip().lower()
        for member in enum_cls:
            if key in (str(member.value).lower(), member.name.lower()):
                return member
        raise ValueError(f"{name} must be a {enum_cls.__name__} or one of {allowed}, got {value!r}")
    raise ArgumentTypeError(f"{name} must be a {enum_cls.__name__} or one of {allowed}, got {_describe(value)}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class ILQROptions:
    """Solver settings (static: a new value compiles a new program).

    Every field is checked at construction; an error names the field and the values it
    accepts. Numbers are converted to Python ``int``/``float``/``bool`` (so that equal
    settings hash equally), ``bounds`` may be given as its string value.

    Attributes:
        max_iter: iteration limit, an int in [1, 1e6].
        tol: stop when an accepted step changes the cost by less than ``tol`` relative,
            or when the expected reduction of a full step is below ``tol`` relative;
            in [0, 1) (0: run until ``max_iter`` or the regularisation limit).
        bounds: :class:`BoundsMode`, or its value ``"box_qp"`` / ``"clamp"``.
        mu_init, mu_min, mu_max, mu_factor: Levenberg-Marquardt regularisation
            mu of (2.30) and its schedule (decrease on success, increase on failure;
            below mu_min it is set to 0; above mu_max the solver stops with
            ``REGULARISATION_LIMIT``). All finite: mu_init, mu_min >= 0,
            mu_max > 0 with mu_min <= mu_max and mu_init <= mu_max (a large
            mu_max such as 1e30 practically disables the limit; inf is refused: the
            solver could then never stop for regularisation while mu overflows to inf),
            mu_factor > 1.
        alphas: step sizes tried by the line search (the forward pass), in the order
            given (largest first by convention; duplicates are harmless); a non-empty
            tuple of numbers in (0, 1] whose largest is at least ``alpha_decrease``
            (otherwise no step could ever lower the regularisation).
        parallel_line_search: evaluate all alphas at once with ``vmap`` and keep the
            lowest acceptable cost (one program for all step sizes, for where a rollout is
            latency-bound, e.g. on a GPU); otherwise (the default) backtrack from the
            first alpha and take the first acceptable one (Tassa et al., Crocoddyl),
            which on CPU is usually a single rollout per iteration and, on the acrobot and
            swing benchmarks, also needs fewer iterations.
        accept_ratio: minimum ratio of actual to expected cost reduction (sufficient
            decrease condition), in [0, 1).
        alpha_decrease, alpha_increase: an accepted step of at least ``alpha_decrease``
            lowers mu; one of at most ``alpha_increase`` raises it (between:
            unchanged). alpha_decrease in (0, 1], alpha_increase in [0, alpha_decrease).
        qp_iterations: active-set Newton iterations of the box QP (3+ controls), an int in [1, 1000].
        final_gains: after convergence recompute the gains at the final trajectory, so
            that the feedback law u_opt + L (x - x_opt) is expanded about x_opt itself.
        shooting: :class:`Shooting`, or its value ``"single"`` (default) / ``"multiple"``.
            Multiple shooting takes the node states as decision variables too, so that
            :func:`solve` can start from a state guess ``x_init`` (docs/concepts.md,
            "Multiple shooting"); it converges only to a dynamically feasible trajectory.
        gap_accept_ratio: multiple shooting, while the defects are not closed: a step
            whose model predicts a cost *increase* (closing defects can cost) is accepted
            when the actual increase is at most ``gap_accept_ratio`` times the predicted
            one (Crocoddyl's ``th_acceptNegStep``); finite, >= 1. Unused in single
            shooting and once the trajectory is feasible.
    """

    max_iter: int = 100
    tol: float = 1e-7
    bounds: BoundsMode = BoundsMode.BOX_QP
    mu_init: float = 1.0
    mu_min: float = 1e-6
    mu_max: float = 1e10
    mu_factor: float = 1.6
    alphas: tuple = (1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125, 0.01, 0.001)
    parallel_line_search: bool = False
    accept_ratio: float = 1e-4
    alpha_decrease: float = 0.5
    alpha_increase: float = 0.01
    qp_iterations: int = 8
    final_gains: bool = True
    shooting: Shooting = Shooting.SINGLE
    gap_accept_ratio: float = 2.0

    def __post_init__(self):
        def put(field, value):
            object.__setattr__(self, field, value)

        name = "ILQROptions."
        put("max_iter", _option_int(name + "max_iter", self.max_iter, 1, _MAX_ITER_LIMIT))
        put("tol", _option_float(name + "tol", self.tol, 0.0, 1.0, hi_open=True))
        put("bounds", _option_enum(name + "bounds", self.bounds, BoundsMode))
        put("mu_init", _option_float(name + "mu_init", self.mu_init, 0.0))
        put("mu_min", _option_float(name + "mu_min", self.mu_min, 0.0))
        put("mu_max", _option_float(name + "mu_max", self.mu_max, 0.0, lo_open=True))
        put("mu_factor", _option_float(name + "mu_factor", self.mu_factor, 1.0, lo_open=True))
        if self.mu_min > self.mu_max:
            raise ValueError(f"ILQROptions.mu_min ({self.mu_min:g}) must not exceed "
                             f"ILQROptions.mu_max ({self.mu_max:g})")
        if self.mu_init > self.mu_max:
            raise ValueError(f"ILQROptions.mu_init ({self.mu_init:g}) must not exceed "
                             f"ILQROptions.mu_max ({self.mu_max:g})")
        put("parallel_line_search", _option_bool(name + "parallel_line_search", self.parallel_line_search))
        put("accept_ratio", _option_float(name + "accept_ratio", self.accept_ratio, 0.0, 1.0, hi_open=True))
        put("alpha_decrease", _option_float(name + "alpha_decrease", self.alpha_decrease, 0.0, 1.0,
                                           lo_open=True))
        put("alpha_increase", _option_float(name + "alpha_increase", self.alpha_increase, 0.0, 1.0,
                                           hi_open=True))
        if not self.alpha_increase < self.alpha_decrease:
            raise ValueError(f"ILQROptions.alpha_increase ({self.alpha_increase:g}) must be smaller than "
                             f"ILQROptions.alpha_decrease ({self.alpha_decrease:g})")
        put("qp_iterations", _option_int(name + "qp_iterations", self.qp_iterations, 1, _MAX_QP_ITERATIONS))
        put("final_gains", _option_bool(name + "final_gains", self.final_gains))
        put("shooting", _option_enum(name + "shooting", self.shooting, Shooting))
        put("gap_accept_ratio", _option_float(name + "gap_accept_ratio", self.gap_accept_ratio, 1.0))
        put("alphas", self._checked_alphas(self.alphas))

    def _checked_alphas(self, alphas) -> tuple:
        name = "ILQROptions.alphas"
        if isinstance(alphas, np.ndarray) and alphas.ndim == 1:
            alphas = alphas.tolist()
        if not isinstance(alphas, (tuple, list)):
            raise ArgumentTypeError(f"{name} must be a non-empty tuple of step sizes in (0, 1], "
                                    f"got {_describe(alphas)}")
        if not alphas:
            raise ValueError(f"{name} must be a non-empty tuple of step sizes in (0, 1], got ()")
        out = tuple(_option_float(f"{name}[{i}]", a, 0.0, 1.0, lo_open=True) for i, a in enumerate(alphas))
        if max(out) < self.alpha_decrease:
            raise ValueError(f"the largest of ILQROptions.alphas ({max(out):g}) must be at least "
                             f"ILQROptions.alpha_decrease ({self.alpha_decrease:g}): with shorter steps "
                             "only, the regularisation could never decrease")
        return out


class History(NamedTuple):
    """Per-iteration record, fixed size ``max_iter`` (NaN after the last iteration)."""

    cost: jax.Array  # cost after the iteration
    mu: jax.Array  # regularisation used in the iteration
    alpha: jax.Array  # accepted step size (NaN if rejected)
    expected: jax.Array  # expected reduction of the accepted (or best) step
    actual: jax.Array  # actual reduction
    accepted: jax.Array  # bool
    max_gap: jax.Array = 0.0  # largest defect after the iteration (0 in single shooting)


class Solution(NamedTuple):
    """Result of :func:`solve` (a pytree: it vmaps and saves).

    u: (N, m) optimal controls. x: (N+1, n) states (post-transition at phase starts).
    x_pre: (K, n) pre-transition states. gains: (N, m, n) feedback gains L. feedforward:
    (N, m) last feedforward step l. cost: J (4.9) of (x, x_pre, u). status:
    :class:`Status` code. iterations: iterations run. mu: final regularisation.
    durations: (K+1,) phase durations used. history: :class:`History`. max_gap: the
    largest defect |F(x_k, u_k) - x_{k+1}| or |Delta_j(x^-_j) - x^+_{j+1}| of the
    returned trajectory (any component; 0 in single shooting, where x is the rollout
    of u, and below :data:`GAP_TOL` whenever a multiple-shooting solve converged).
    """

    u: jax.Array
    x: jax.Array
    x_pre: jax.Array
    gains: jax.Array
    feedforward: jax.Array
    cost: jax.Array
    status: jax.Array
    iterations: jax.Array
    mu: jax.Array
    durations: jax.Array
    history: History
    max_gap: jax.Array = 0.0


class Derivatives(NamedTuple):
    """Local model of the problem about a trajectory (all flat over the N steps)."""

    A: jax.Array  # (N, n, n)
    B: jax.Array  # (N, n, m)
    lx: jax.Array  # (N, n)     running-cost derivatives, already multiplied by dt
    lu: jax.Array  # (N, m)
    lxx: jax.Array  # (N, n, n)
    luu: jax.Array  # (N, m, m)
    lux: jax.Array  # (N, m, n)
    Gamma: jax.Array  # (K, n, n)  transition Jacobians (4.13)
    psi_x: jax.Array  # (K, n)     via-point cost derivatives at x^-
    psi_xx: jax.Array  # (K, n, n)
    phi_x: jax.Array  # (n,)       terminal cost derivatives
    phi_xx: jax.Array  # (n, n)


# --------------------------------------------------------------------------------------
# Trace-time checks of the problem functions and of array arguments
# --------------------------------------------------------------------------------------

# problem -> the params signatures (tree structure, leaf shapes and dtypes) its functions
# have been checked with; weak keys, so a problem that is no longer used is forgotten.
_FUNCTIONS_CHECKED: weakref.WeakKeyDictionary[HybridProblem, set] = weakref.WeakKeyDictionary()


def _params_signature(params):
    """A hashable summary of what the problem functions see of ``params`` (None if the
    tree cannot be hashed, which only disables the cache)."""
    leaves, treedef = jax.tree_util.tree_flatten(params)
    sig = []
    for leaf in leaves:
        weak = isinstance(leaf, (bool, int, float, complex))
        sig.append((tuple(np.shape(leaf)), str(jnp.result_type(leaf)), weak))
    key = (treedef, tuple(sig))
    try:
        hash(key)
    except TypeError:
        return None
    return key


def _struct_text(struct) -> str:
    return f"{struct.dtype}[{', '.join(str(d) for d in struct.shape)}]"


def _check_output(name: str, out, expected: tuple) -> None:
    want = "a scalar ()" if expected == () else f"an array of shape {expected}"
    if out is None:
        raise ProblemFunctionError(f"{name} returned None, expected {want}")
    if not isinstance(out, jax.ShapeDtypeStruct):
        raise ProblemFunctionError(
            f"{name} returned a {type(out).__name__}, expected {want}, a single array "
            "(build arrays with jnp.array / jnp.stack)")
    dtype = out.dtype
    if not jnp.issubdtype(dtype, jnp.floating):
        if jnp.issubdtype(dtype, jnp.complexfloating):
            hint = "complex values are not supported"
        elif jnp.issubdtype(dtype, jnp.bool_):
            hint = "a comparison instead of a number?"
        elif jnp.issubdtype(dtype, jnp.integer):
            hint = "write 0.0 rather than 0"
        else:
            hint = "not a number"
        what = "scalar" if expected == () else f"array of shape {expected}"
        raise ProblemFunctionError(
            f"{name} returned dtype {dtype}, expected a real floating-point {what} ({hint})")
    if tuple(out.shape) != tuple(expected):
        if expected == ():
            raise ProblemFunctionError(f"{name} returned shape {tuple(out.shape)}, expected a scalar ()")
        raise ProblemFunctionError(f"{name} returned shape {tuple(out.shape)}, expected {expected}")


def _trace_call(name: str, fn, args: tuple, arg_text: str, expected: tuple) -> None:
    try:
        out = jax.eval_shape(fn, *args)
    except ProblemFunctionError:
        raise
    except Exception as err:  # noqa: BLE001 - re-raised with the function named
        raise ProblemFunctionError(
            f"{name} raised {type(err).__name__}: {err} (traced with {arg_text})") from err
    _check_output(name, out, expected)


def check_problem_functions(problem: HybridProblem, params: PyTree) -> None:
    """Trace every function of ``problem`` once on abstract inputs and check what it returns.

    Dynamics, transitions and the integrator must return a real floating-point (n,)
    array, the running, via, terminal and duration costs a real floating-point scalar.
    ``jax.eval_shape`` runs no computation, and the result is cached per problem and
    per tree structure, shapes and dtypes of ``params``, so repeated solves pay only a
    dictionary look-up. It works on traced ``params`` too (only shapes are used).

    Raises:
        ProblemFunctionError: (a ``ValueError``) naming the function, e.g.
            ``phases[1].dynamics returned shape (1,), expected (2,)``; an exception raised
            inside a function while it is traced is chained to one naming it.
    """
    key = _params_signature(params)
    seen = _FUNCTIONS_CHECKED.setdefault(problem, set())
    if key is not None and key in seen:
        return
    n, m, K1 = problem.state_dim, problem.control_dim, problem.num_phases
    f64 = jnp.float64
    x = jax.ShapeDtypeStruct((n,), f64)
    u = jax.ShapeDtypeStruct((m,), f64)
    dt = jax.ShapeDtypeStruct((), f64)
    T = jax.ShapeDtypeStruct((K1,), f64)
    xs, us, ts = _struct_text(x), _struct_text(u), _struct_text(T)
    for j, phase in enumerate(problem.phases):
        at = f"phases[{j}]"
        _trace_call(f"{at}.dynamics", phase.dynamics, (x, u, params),
                    f"x: {xs}, u: {us} and params", (n,))
        _trace_call(f"integrator (stepping {at}.dynamics)",
                    lambda x_, u_, dt_, p_, f=phase.dynamics: problem.integrator(f, x_, u_, dt_, p_),
                    (x, u, dt, params), f"f, x: {xs}, u: {us}, dt: float64[] and params", (n,))
        _trace_call(f"{at}.running_cost", phase.running_cost, (x, u, params),
                    f"x: {xs}, u: {us} and params", ())
        if phase.via_cost is not None:
            _trace_call(f"{at}.via_cost", phase.via_cost, (x, params), f"x: {xs} and params", ())
        if phase.transition is not None:
            _trace_call(f"{at}.transition", phase.transition, (x, params), f"x: {xs} and params", (n,))
    _trace_call("terminal_cost", problem.terminal_cost, (x, params), f"x: {xs} and params", ())
    if problem.duration_cost is not None:
        _trace_call("duration_cost", problem.duration_cost, (T, params), f"durations: {ts} and params", ())
    if key is not None:
        seen.add(key)


def _check_problem(problem) -> None:
    if not isinstance(problem, HybridProblem):
        raise ArgumentTypeError(f"problem must be a HybridProblem, got {type(problem).__name__}")


def _check_array_arg(name: str, value, shapes: tuple) -> None:
    """Trace-time check of an argument of the jitted building blocks: real dtype and one
    of the allowed shapes."""
    dtype = jnp.result_type(value)
    if not (jnp.issubdtype(dtype, jnp.floating) or jnp.issubdtype(dtype, jnp.integer)):
        raise ArgumentTypeError(f"{name} must hold real numbers, got dtype {dtype}")
    shape = tuple(np.shape(value))
    if shape not in shapes:
        want = " or ".join(str(s) for s in shapes)
        raise ValueError(f"{name} must have shape {want}, got {shape}")


def _check_trajectory_args(problem, params, **arrays) -> None:
    """Shapes of x0 (n,), u (N, m), x (N+1, n), x_pre (K, n), gains (N, m, n) and
    durations (K+1,) (or () for one phase), then the problem functions."""
    _check_problem(problem)
    n, m, N, K1 = problem.state_dim, problem.control_dim, problem.num_steps, problem.num_phases
    allowed = {"x0": ((n,),), "u": ((N, m),), "u_bar": ((N, m),), "feedforward": ((N, m),),
               "x": ((N + 1, n),), "x_bar": ((N + 1, n),), "x_pre": ((K1 - 1, n),),
               "gains": ((N, m, n),), "durations": ((K1,), ()) if K1 == 1 else ((K1,),)}
    for name, value in arrays.items():
        if value is not None:
            _check_array_arg(name, value, allowed[name])
    check_problem_functions(problem, params)


# --------------------------------------------------------------------------------------
# Rollouts and the composite cost
# --------------------------------------------------------------------------------------


def phase_dts(problem: HybridProblem, durations: Array) -> Array:
    """dt_j = T_j / N_j for each phase, shape (K+1,)."""
    return durations / jnp.asarray(problem.steps, dtype=durations.dtype)


def _step_fn(problem, phase):
    integrator = problem.integrator

    def step(x, u, dt, params):
        return integrator(phase.dynamics, x, u, dt, params)

    return step


def _run(problem: HybridProblem, x0, params, durations, control_law, defects=None):
    """Shared forward simulation; ``control_law(k, x) -> u`` for the global step k.

    With ``defects`` = (d (N, n), d_t (K, n), c) every step lands at F(x_k, u_k) - c d_k
    and every switch at Delta_j(x^-_j) - c d_t[j] (the multiple-shooting forward pass,
    which leaves these defects open, c a scalar); None is the plain rollout.

    Returns (x (N+1, n), x_pre (K, n), u (N, m), cost).
    """
    dts = phase_dts(problem, durations)
    xs, us, x_pres = [], [], []
    cost = jnp.zeros((), x0.dtype)
    x_start = x0
    for j, phase in enumerate(problem.phases):
        step = _step_fn(problem, phase)
        dt = dts[j]
        ks = problem.offsets[j] + jnp.arange(phase.num_steps)

        def body(carry, inp, step=step, dt=dt, phase=phase):
            k, d = (inp, None) if defects is None else inp
            x, c = carry
            u = control_law(k, x)
            x_next = step(x, u, dt, params)
            if d is not None:
                x_next = x_next - defects[2] * d
            return (x_next, c + phase.running_cost(x, u, params) * dt), (x, u)

        xs_in = ks if defects is None else (ks, defects[0][problem.phase_slice(j)])

        (x_end, cost), (x_phase, u_phase) = jax.lax.scan(body, (x_start, cost), xs_in)
        xs.append(x_phase)
        us.append(u_phase)
        if j < problem.num_phases - 1:
            if phase.via_cost is not None:
                cost = cost + phase.via_cost(x_end, params)
            x_pres.append(x_end)
            x_start = x_end if phase.transition is None else phase.transition(x_end, params)
            if defects is not None:
                x_start = x_start - defects[2] * defects[1][j]
        else:
            if phase.via_cost is not None:
                cost = cost + phase.via_cost(x_end, params)
            cost = cost + problem.terminal_cost(x_end, params)
            xs.append(x_end[None])
    if problem.duration_cost is not None:
        cost = cost + problem.duration_cost(durations, params)
    n = x0.shape[0]
    x_pre = jnp.stack(x_pres) if x_pres else jnp.zeros((0, n), x0.dtype)
    return jnp.concatenate(xs), x_pre, jnp.concatenate(us), cost


@functools.partial(jax.jit, static_argnums=0)
def rollout(problem: HybridProblem, x0: ArrayLike, u: ArrayLike, params: PyTree,
            durations: ArrayLike) -> tuple[Array, Array, Array]:
    """Open-loop rollout of controls u (N, m). Returns (x, x_pre, cost).

    Shapes and dtypes of the arguments and of what the problem functions return are
    checked while tracing (a named ``ValueError``); values are not checked.
    """
    _check_trajectory_args(problem, params, x0=x0, u=u, durations=durations)
    x, x_pre, _, cost = _run(problem, x0, params, durations, lambda k, _x: u[k])
    return x, x_pre, cost


@functools.partial(jax.jit, static_argnums=0)
def closed_loop_rollout(problem: HybridProblem, x0: ArrayLike, u_bar: ArrayLike, x_bar: ArrayLike,
                        gains: ArrayLike, params: PyTree, durations: ArrayLike,
                        feedforward: ArrayLike | None = None,
                        alpha: ArrayLike = 1.0) -> tuple[Array, Array, Array, Array]:
    """Rollout of the feedback law u_k = clip(u_bar_k + alpha l_k + L_k (x_k - x_bar_k)).

    This is the forward pass of iLQR (with ``feedforward`` l) and, with l = None, the
    execution of a time-indexed feedback policy. Returns (x, x_pre, u, cost). Shapes are
    checked while tracing, as for :func:`rollout`.
    """
    _check_trajectory_args(problem, params, x0=x0, u_bar=u_bar, x_bar=x_bar, gains=gains,
                           durations=durations, feedforward=feedforward)
    lower, upper = jnp.asarray(problem.lower), jnp.asarray(problem.upper)

    def law(k, x):
        u = u_bar[k] + gains[k] @ (x - x_bar[k])
        if feedforward is not None:
            u = u + alpha * feedforward[k]
        return jnp.clip(u, lower[k], upper[k])

    return _run(problem, x0, params, durations, law)


@functools.partial(jax.jit, static_argnums=0)
def trajectory_cost(problem: HybridProblem, x: ArrayLike, x_pre: ArrayLike, u: ArrayLike, params: PyTree,
                    durations: ArrayLike) -> Array:
    """The composite cost (4.9) of a given trajectory (no simulation); shapes are checked
    while tracing, as for :func:`rollout`."""
    _check_trajectory_args(problem, params, x=x, x_pre=x_pre, u=u, durations=durations)
    dts = phase_dts(problem, durations)
    cost = jnp.zeros((), x.dtype)
    for j, phase in enumerate(problem.phases):
        sl = problem.phase_slice(j)
        rates = jax.vmap(phase.running_cost, in_axes=(0, 0, None))(x[sl], u[sl], params)
        cost = cost + jnp.sum(rates) * dts[j]
        x_end = x_pre[j] if j < problem.num_phases - 1 else x[-1]
        if phase.via_cost is not None:
            cost = cost + phase.via_cost(x_end, params)
    cost = cost + problem.terminal_cost(x[-1], params)
    if problem.duration_cost is not None:
        cost = cost + problem.duration_cost(durations, params)
    return cost


# --------------------------------------------------------------------------------------
# Defects of a multiple-shooting trajectory
# --------------------------------------------------------------------------------------


def _next_nodes(problem: HybridProblem, x, x_pre):
    """(N, n): the node each step leads to — x[k + 1] inside a phase, the pre-transition
    state x_pre[j] after the last step of phase j < K, x[N] after the last step."""
    parts = []
    for j in range(problem.num_phases):
        sl = problem.phase_slice(j)
        end = x_pre[j] if j < problem.num_phases - 1 else x[-1]
        parts += [x[sl.start + 1:sl.stop], end[None]]
    return jnp.concatenate(parts)


def _post_nodes(problem: HybridProblem, x):
    """(K, n): the post-transition states x^+ that start phases 1..K."""
    idx = np.asarray(problem.offsets[1:], dtype=np.int64)
    return x[idx]


def _defects(problem: HybridProblem, x, x_pre, u, params, durations):
    dts = phase_dts(problem, durations)
    images = []
    for j, phase in enumerate(problem.phases):
        sl = problem.phase_slice(j)
        step = _step_fn(problem, phase)
        images.append(jax.vmap(step, in_axes=(0, 0, None, None))(x[sl], u[sl], dts[j], params))
    gaps = jnp.concatenate(images) - _next_nodes(problem, x, x_pre)
    t_gaps = []
    for j, phase in enumerate(problem.phases[:-1]):
        t_gaps.append(x_pre[j] if phase.transition is None else phase.transition(x_pre[j], params))
    n = problem.state_dim
    transition_gaps = (jnp.stack(t_gaps) - _post_nodes(problem, x) if t_gaps
                       else jnp.zeros((0, n), x.dtype))
    return gaps, transition_gaps


@functools.partial(jax.jit, static_argnums=0)
def defects(problem: HybridProblem, x: ArrayLike, x_pre: ArrayLike, u: ArrayLike, params: PyTree,
            durations: ArrayLike) -> tuple[Array, Array]:
    """The defects (gaps) of a trajectory whose states are not the rollout of its controls.

    Returns (gaps (N, n), transition_gaps (K, n)): gaps[k] = F_j(x_k, u_k) - x_next(k),
    where x_next(k) is x[k + 1], or x_pre[j] after the last step of phase j < K;
    transition_gaps[j] = Delta_j(x_pre[j]) - x^+_{j+1} (identity where a phase has no
    transition), x^+_{j+1} = x[offset of phase j + 1]. Both are zero for a rollout.
    Shapes are checked while tracing, as for :func:`rollout`.
    """
    _check_trajectory_args(problem, params, x=x, x_pre=x_pre, u=u, durations=durations)
    return _defects(problem, x, x_pre, u, params, durations)


def _max_gap(gaps, transition_gaps):
    return jnp.maximum(jnp.max(jnp.abs(gaps), initial=0.0), jnp.max(jnp.abs(transition_gaps), initial=0.0))


# --------------------------------------------------------------------------------------
# Linearisation (4.12)-(4.13)
# --------------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnums=0)
def linearize(problem: HybridProblem, x: ArrayLike, x_pre: ArrayLike, u: ArrayLike, params: PyTree,
              durations: ArrayLike) -> Derivatives:
    """Jacobians of the discrete dynamics and derivatives of the costs along (x, u); shapes
    are checked while tracing, as for :func:`rollout`."""
    _check_trajectory_args(problem, params, x=x, x_pre=x_pre, u=u, durations=durations)
    n = problem.state_dim
    dts = phase_dts(problem, durations)
    parts = {k: [] for k in ("A", "B", "lx", "lu", "lxx", "luu", "lux")}
    gammas, psi_x, psi_xx = [], [], []
    zero_cost = lambda x_, p_: jnp.zeros((), x_.dtype)  # noqa: E731
    for j, phase in enumerate(problem.phases):
        sl = problem.phase_slice(j)
        step = _step_fn(problem, phase)
        jac = jax.jacfwd(step, argnums=(0, 1))
        A, B = jax.vmap(jac, in_axes=(0, 0, None, None))(x[sl], u[sl], dts[j], params)

        def stage(xu, phase=phase):
            return phase.running_cost(xu[:n], xu[n:], params)

        xu = jnp.concatenate([x[sl], u[sl]], axis=1)
        grad = jax.vmap(jax.grad(stage))(xu) * dts[j]
        hess = jax.vmap(jax.hessian(stage))(xu) * dts[j]
        parts["A"].append(A)
        parts["B"].append(B)
        parts["lx"].append(grad[:, :n])
        parts["lu"].append(grad[:, n:])
        parts["lxx"].append(hess[:, :n, :n])
        parts["luu"].append(hess[:, n:, n:])
        parts["lux"].append(hess[:, n:, :n])
        if j < problem.num_phases - 1:
            xm = x_pre[j]
            if phase.transition is None:
                gammas.append(jnp.eye(n, dtype=x.dtype))
            else:
                gammas.append(jax.jacfwd(phase.transition)(xm, params))
            via = phase.via_cost or zero_cost
            psi_x.append(jax.grad(via)(xm, params))
            psi_xx.append(jax.hessian(via)(xm, params))
    last = problem.phases[-1]

    def end_cost(xf):
        c = problem.terminal_cost(xf, params)
        return c if last.via_cost is None else c + last.via_cost(xf, params)

    stack = lambda seq, shape: jnp.stack(seq) if seq else jnp.zeros((0,) + shape, x.dtype)  # noqa: E731
    return Derivatives(
        **{k: jnp.concatenate(v) for k, v in parts.items()},
        Gamma=stack(gammas, (n, n)),
        psi_x=stack(psi_x, (n,)),
        psi_xx=stack(psi_xx, (n, n)),
        phi_x=jax.grad(end_cost)(x[-1]),
        phi_xx=jax.hessian(end_cost)(x[-1]),
    )


# --------------------------------------------------------------------------------------
# Backward pass (4.18)-(4.24)
# --------------------------------------------------------------------------------------


class BackwardResult(NamedTuple):
    """What the line search needs of a backward pass. The gap terms are None in single
    shooting; with gaps the expected change of a step alpha is

        alpha (dV1 + gap1) + alpha^2 dV2 + (2 alpha - alpha^2) gap2
            - (1 - alpha) (sum_k dx_next(k)' Sf_k + sum_j dx^+_j' St_j)

    (dx the deviation of the new trajectory's nodes from the current ones), the change
    of the quadratic model along the step, exact on linear-quadratic problems."""

    feedforward: jax.Array  # l (N, m)
    gains: jax.Array  # L (N, m, n)
    dV1: jax.Array  # sum_k l' g            (expected change is alpha dV1 + alpha^2 dV2)
    dV2: jax.Array  # sum_k 1/2 l' H l
    ok: jax.Array  # all gains finite
    S0: jax.Array  # (n, n) value Hessian at step 0 (after the recursion)
    s0: jax.Array  # (n,)   value gradient at step 0
    gap1: jax.Array | None = None  # sum_k s_{k+1}' f_k + sum_j s^+_j' t_j
    gap2: jax.Array | None = None  # sum_k 1/2 f_k' S_{k+1} f_k + sum_j 1/2 t_j' S^+_j t_j
    Sf: jax.Array | None = None  # (N, n) S_{k+1} f_k, the value Hessian at the next node times the gap
    St: jax.Array | None = None  # (K, n) S^+_j t_j at every switch


def _control_step(H, g, G, lo, hi, l_warm, mu, bounds: BoundsMode, qp_iterations: int):
    """The per-step control update du = l + L dx for one stage."""
    m = H.shape[0]
    H_reg = clamp_eigenvalues(H) + mu * jnp.eye(m, dtype=H.dtype)
    if bounds is BoundsMode.BOX_QP and m == 1:
        # One control: the box QP's solution is the clipped Newton step, and the control
        # is free unless it sits on a bound.
        h = H_reg[0, 0]
        l_free = -g / h
        l = jnp.clip(l_free, lo, hi)
        free = (l_free > lo) & (l_free < hi)
        L = jnp.where(free[:, None], -G / h, 0.0)
    elif bounds is BoundsMode.BOX_QP:
        l, _free, H_inv = solve_box_qp(H_reg, g, lo, hi, l_warm, qp_iterations)
        L = -H_inv @ G
    else:
        H_inv = inverse_spd(H_reg)
        l_free = -H_inv @ g
        l = jnp.clip(l_free, lo, hi)
        clamped = (l_free < lo) | (l_free > hi)
        L = jnp.where(clamped[:, None], 0.0, -H_inv @ G)
    return l, L, H_reg


def _exact_step(H, g, G, lo, hi):
    """The unregularised step on the free subspace {lo < hi} (fixed controls: lo = hi = 0).

    Used for the adjoint problem of :mod:`vsa_jax.adjoint`, where H is the exact
    second-order model: a free block that is not positive definite means the solution is
    not a strict local minimum, and the step is NaN so that no gradient is made from it.
    """
    m = H.shape[0]
    free = lo < hi
    ff = jnp.outer(free, free)
    Hf = jnp.where(ff, 0.5 * (H + H.T), 0.0) + jnp.diag(jnp.where(free, 0.0, 1.0))
    if m == 1:
        positive = Hf[0, 0] > 0
    elif m == 2:
        positive = (Hf[0, 0] > 0) & (Hf[0, 0] * Hf[1, 1] - Hf[0, 1] * Hf[1, 0] > 0)
    else:
        positive = jnp.all(jnp.isfinite(jnp.linalg.cholesky(Hf)))
    H_inv = jnp.where(ff, inverse_spd(Hf), 0.0)
    H_inv = jnp.where(positive, H_inv, jnp.nan)
    return -H_inv @ g, -H_inv @ G, H


def backward_pass(problem: HybridProblem, d: Derivatives, u: ArrayLike, l_warm: Array, mu: ArrayLike,
                  options: ILQROptions, *, exact: bool = False, box: tuple[Array, Array] | None = None,
                  gaps: tuple[Array, Array] | None = None) -> BackwardResult:
    """Riccati recursion with box-constrained steps; the value function is
    v_k(dx) = 1/2 dx' S_k dx + dx' s_k, S_N = phi_xx, s_N = phi_x.

    Across the switch at the end of phase j (going backwards):
    S^- = psi_xx + Gamma' S^+ Gamma, s^- = psi_x + Gamma' s^+ (4.23)-(4.24).

    ``box`` = (lower, upper), each (N, m), replaces the step bounds problem.lower - u and
    problem.upper - u. With ``exact`` the steps are neither regularised nor projected:
    each solves the stage QP exactly on the controls with lower < upper and keeps the
    others at zero (:func:`_exact_step`), as the adjoint problem needs.

    ``gaps`` = (f (N, n), t (K, n)), the defects of a multiple-shooting trajectory
    (:func:`defects`), makes the linear model dx_{k+1} = A dx_k + B du_k + f_k and
    dx^+ = Gamma dx^- + t: a full step closes them. The value at the next node is then
    taken where the step lands, so s_{k+1} becomes s_{k+1} + S_{k+1} f_k in
    g, s_k (and s^+ becomes s^+ + S^+ t at a switch), and the result carries the gap
    terms of the expected change (:class:`BackwardResult`). None (default): single
    shooting.
    """
    if box is None:
        lower = jnp.asarray(problem.lower) - u
        upper = jnp.asarray(problem.upper) - u
    else:
        lower, upper = box
    n, m = problem.state_dim, problem.control_dim
    N = problem.num_steps
    # All per-step inputs travel as one row of a packed (N, P) array and all outputs as
    # one packed row: inside a scan every separate array costs a slice (or an update)
    # kernel per step, which on CPU costs more than the arithmetic of small matrices.
    pieces = [(d.A, (n, n)), (d.B, (n, m)), (d.lx, (n,)), (d.lu, (m,)), (d.lxx, (n, n)),
              (d.luu, (m, m)), (d.lux, (m, n)), (lower, (m,)), (upper, (m,)), (l_warm, (m,))]
    if gaps is not None:
        f, t = gaps
        pieces.append((f, (n,)))
    packed = jnp.concatenate([a.reshape(N, -1) for a, _ in pieces], axis=1)
    offsets = np.cumsum([0] + [int(np.prod(shape)) for _, shape in pieces])

    def unpack(row):
        return [row[offsets[i]:offsets[i + 1]].reshape(shape) for i, (_, shape) in enumerate(pieces)]

    def body(carry, row):
        S, s = carry
        if gaps is None:
            A, B, lx, lu, lxx, luu, lux, lo, hi, lw = unpack(row)
            s_next = s
        else:
            A, B, lx, lu, lxx, luu, lux, lo, hi, lw, fk = unpack(row)
            Sf = S @ fk
            s_next = s + Sf  # the value gradient where the step lands, f_k from x_{k+1}
        SA = S @ A
        SB = S @ B
        H = luu + B.T @ SB
        G = lux + B.T @ SA
        g = lu + B.T @ s_next
        if exact:
            l, L, H_reg = _exact_step(H, g, G, lo, hi)
        else:
            l, L, H_reg = _control_step(H, g, G, lo, hi, lw, mu, options.bounds, options.qp_iterations)
        LH = L.T @ H
        S_new = lxx + A.T @ SA + LH @ L + L.T @ G + G.T @ L
        s_new = lx + A.T @ s_next + LH @ l + L.T @ g + G.T @ l
        S_new = 0.5 * (S_new + S_new.T)
        gap_out = [] if gaps is None else [Sf, (s @ fk)[None], (0.5 * fk @ Sf)[None]]
        out = jnp.concatenate([l, L.reshape(-1), *gap_out, (l @ g)[None], (0.5 * l @ (H_reg @ l))[None]])
        return (S_new, s_new), out

    S, s = d.phi_xx, d.phi_x
    outs, switch = [], []
    for j in reversed(range(problem.num_phases)):
        if j < problem.num_phases - 1:
            Gm = d.Gamma[j]
            if gaps is not None:
                St = S @ t[j]
                switch.insert(0, (St, s @ t[j], 0.5 * t[j] @ St))
                s = s + St
            S = d.psi_xx[j] + Gm.T @ S @ Gm
            s = d.psi_x[j] + Gm.T @ s
        (S, s), out = jax.lax.scan(body, (S, s), packed[problem.phase_slice(j)], reverse=True)
        outs.insert(0, out)
    out = jnp.concatenate(outs)
    l = out[:, :m]
    L = out[:, m:m + m * n].reshape(N, m, n)
    dV1, dV2 = jnp.sum(out[:, -2]), jnp.sum(out[:, -1])
    ok = jnp.all(jnp.isfinite(l)) & jnp.all(jnp.isfinite(L))
    if gaps is None:
        return BackwardResult(l, L, dV1, dV2, ok, S, s)
    o = m + m * n
    zero = jnp.zeros((), out.dtype)
    St = jnp.stack([a for a, _, _ in switch]) if switch else jnp.zeros((0, n), out.dtype)
    gap1 = jnp.sum(out[:, o + n]) + sum((b for _, b, _ in switch), zero)
    gap2 = jnp.sum(out[:, o + n + 1]) + sum((c for _, _, c in switch), zero)
    return BackwardResult(l, L, dV1, dV2, ok, S, s, gap1=gap1, gap2=gap2, Sf=out[:, o:o + n], St=St)


# --------------------------------------------------------------------------------------
# Forward pass with line search
# --------------------------------------------------------------------------------------


class LineSearchResult(NamedTuple):
    x: jax.Array
    x_pre: jax.Array
    u: jax.Array
    cost: jax.Array
    alpha: jax.Array
    expected: jax.Array  # expected reduction (positive) for the chosen alpha
    accepted: jax.Array


def _sanitise(cost):
    return jnp.where(jnp.isfinite(cost), cost, jnp.inf)


def line_search(problem: HybridProblem, x0: Array, x: Array, x_pre: Array, u: Array, bw: BackwardResult,
                cost: Array, params: PyTree, durations: Array, options: ILQROptions, *,
                gaps: tuple[Array, Array] | None = None, max_gap: ArrayLike | None = None) -> LineSearchResult:
    """Forward passes u = u_bar + alpha l + L (x - x_bar) for the alphas of ``options``.

    A step is acceptable when its rollout is finite and the actual reduction is at least
    ``accept_ratio`` times the expected one, -(alpha dV1 + alpha^2 dV2).

    With ``gaps`` (the defects (f, t) the backward pass ``bw`` was computed with) this is
    the multiple-shooting forward pass of :func:`_gapped_line_search` (``max_gap``, the
    largest of them, may be given to save computing it).
    """
    if gaps is not None:
        return _gapped_line_search(problem, x0, x, x_pre, u, bw, cost, params, durations, options, gaps,
                                   max_gap)
    alphas = jnp.asarray(options.alphas, dtype=x.dtype)

    def attempt(alpha):
        xn, xpn, un, cn = closed_loop_rollout(problem, x0, u, x, bw.gains, params, durations,
                                              feedforward=bw.feedforward, alpha=alpha)
        # A rollout that leaves the finite numbers anywhere is rejected, even where the
        # cost happens not to look at the offending component.
        finite = jnp.all(jnp.isfinite(xn)) & jnp.all(jnp.isfinite(xpn))
        return xn, xpn, un, jnp.where(finite, _sanitise(cn), jnp.inf)

    def acceptable(alpha, c_new, _xn, _xpn):
        expected = -(alpha * bw.dV1 + alpha**2 * bw.dV2)
        ratio = (cost - c_new) / jnp.where(expected > 0, expected, 1.0)
        ok = jnp.where(expected > 0, ratio > options.accept_ratio, c_new < cost)
        return ok & jnp.isfinite(c_new), expected

    def cheapest(ok, cs):
        return jnp.argmin(jnp.where(ok, cs, jnp.inf))

    return _choose_step(alphas, attempt, acceptable, cheapest, x, x_pre, u, cost, options)


def _choose_step(alphas, attempt, acceptable, best, x, x_pre, u, cost, options: ILQROptions) -> LineSearchResult:
    """The step-size search both forward passes share: with ``parallel_line_search`` every
    alpha is rolled out at once and ``best(ok, costs)`` picks the index; otherwise
    backtracking from the first alpha takes the first acceptable one (or returns the
    current trajectory, not accepted). ``attempt(alpha) -> (x, x_pre, u, cost)``,
    ``acceptable(alpha, cost, x, x_pre) -> (ok, expected reduction)``."""
    if options.parallel_line_search:
        xs, xps, us, cs = jax.vmap(attempt)(alphas)
        ok, expected = jax.vmap(acceptable)(alphas, cs, xs, xps)
        i = best(ok, cs)
        return LineSearchResult(xs[i], xps[i], us[i], cs[i], alphas[i], expected[i], ok[i])

    def cond(state):
        i, found = state[0], state[1]
        return (~found) & (i < alphas.shape[0])

    def body(state):
        i = state[0]
        xn, xpn, un, cn = attempt(alphas[i])
        ok, expected = acceptable(alphas[i], cn, xn, xpn)
        return (i + 1, ok, LineSearchResult(xn, xpn, un, cn, alphas[i], expected, ok))

    zero = jnp.zeros((), x.dtype)
    init = LineSearchResult(x, x_pre, u, cost, zero, zero, jnp.asarray(False))
    _, _, res = jax.lax.while_loop(cond, body, (0, jnp.asarray(False), init))
    return res


def _gapped_line_search(problem: HybridProblem, x0, x, x_pre, u, bw: BackwardResult, cost, params,
                        durations, options: ILQROptions, gaps, max_gap=None) -> LineSearchResult:
    """The forward pass of multiple shooting (FDDP): for each alpha

        u_k = clip(u_bar_k + alpha l_k + L_k (x_k - x_bar_k)),
        x_{k+1} = F(x_k, u_k) - (1 - alpha) f_k,   x^+ = Delta(x^-) - (1 - alpha) t,

    so the defects shrink by the factor 1 - alpha (a full step closes them exactly). The
    expected reduction is minus the model change of :class:`BackwardResult`. While the
    trajectory is infeasible (a defect of at least :data:`GAP_TOL`) a step is also
    acceptable when the model predicts a cost increase and the actual increase is at most
    ``gap_accept_ratio`` times the predicted one; once feasible the rule is single
    shooting's. Backtracking takes the first acceptable alpha; the parallel line search
    the cheapest acceptable one when feasible, the longest while not (the one that closes
    most of the defects). ``max_gap``: the largest defect, if known (else computed).
    """
    alphas = jnp.asarray(options.alphas, dtype=x.dtype)
    f, t = gaps
    feasible = (_max_gap(f, t) if max_gap is None else max_gap) < GAP_TOL
    lower, upper = jnp.asarray(problem.lower), jnp.asarray(problem.upper)
    ends = problem.switch_steps

    def node_term(xn, xpn):
        # sum_k dx_next(k)' S_{k+1} f_k + sum_j dx^+_j' S^+_j t_j, with the weights laid out
        # like x and x_pre: the node after step k carries S_{k+1} f_k, a post-transition
        # node S^+ t. Zero (and skipped) once the trajectory is feasible.
        w_x = jnp.concatenate([jnp.zeros((1, x.shape[1]), x.dtype), bw.Sf])
        if ends.size:
            w_x = w_x.at[ends + 1].set(bw.St)
        return jnp.vdot(xn - x, w_x) + jnp.vdot(xpn - x_pre, bw.Sf[ends])

    def law(k, xk, alpha):
        return jnp.clip(u[k] + alpha * bw.feedforward[k] + bw.gains[k] @ (xk - x[k]), lower[k], upper[k])

    def attempt(alpha):
        xn, xpn, un, cn = _run(problem, x0, params, durations, lambda k, xk: law(k, xk, alpha),
                               defects=(f, t, 1.0 - alpha))
        finite = jnp.all(jnp.isfinite(xn)) & jnp.all(jnp.isfinite(xpn))
        return xn, xpn, un, jnp.where(finite, _sanitise(cn), jnp.inf)

    def acceptable(alpha, c_new, xn, xpn):
        nodes = jax.lax.cond(feasible, lambda: jnp.zeros((), x.dtype), lambda: node_term(xn, xpn))
        change = (alpha * (bw.dV1 + bw.gap1) + alpha**2 * bw.dV2 + (2.0 * alpha - alpha**2) * bw.gap2
                  - (1.0 - alpha) * nodes)
        expected = -change
        actual = cost - c_new
        ratio = actual / jnp.where(expected > 0, expected, 1.0)
        decrease = ratio > options.accept_ratio
        ok = jnp.where(expected > 0, decrease,
                       jnp.where(feasible, c_new < cost, actual > options.gap_accept_ratio * expected))
        return ok & jnp.isfinite(c_new), expected

    def best(ok, cs):  # the cheapest acceptable step once feasible, the longest before
        return jnp.where(feasible, jnp.argmin(jnp.where(ok, cs, jnp.inf)), jnp.argmax(ok))

    return _choose_step(alphas, attempt, acceptable, best, x, x_pre, u, cost, options)


# --------------------------------------------------------------------------------------
# The solver
# --------------------------------------------------------------------------------------


class _Carry(NamedTuple):
    u: jax.Array
    x: jax.Array
    x_pre: jax.Array
    cost: jax.Array
    l: jax.Array
    L: jax.Array
    mu: jax.Array
    dmu: jax.Array
    it: jax.Array
    status: jax.Array
    pending: jax.Array  # the stop status waiting for the gains at the final trajectory
    history: History
    gaps: jax.Array | None = None  # multiple shooting: (N, n) step defects f_k
    t_gaps: jax.Array | None = None  # multiple shooting: (K, n) transition defects t_j
    max_gap: jax.Array | None = None  # multiple shooting: their largest entry (absolute)


@functools.partial(jax.jit, static_argnums=0)
def _end_states(problem: HybridProblem, x, u, params, durations):
    """(K, n): F_j(x_last, u_last), the state the last step of each phase j < K leads to
    (the derived pre-transition states of a state guess)."""
    dts = phase_dts(problem, durations)
    ends = []
    for j, phase in enumerate(problem.phases[:-1]):
        k = problem.switch_steps[j]
        ends.append(_step_fn(problem, phase)(x[k], u[k], dts[j], params))
    return jnp.stack(ends) if ends else jnp.zeros((0, problem.state_dim), x.dtype)


def _solve(problem: HybridProblem, options: ILQROptions, x0, u_init, params, durations,
           x_init=None, x_pre_init=None):
    dtype = x0.dtype
    multiple = options.shooting is Shooting.MULTIPLE
    n, m, N = problem.state_dim, problem.control_dim, problem.num_steps
    valid = _inputs_valid(x0, u_init, params, durations)
    if multiple and x_init is not None:
        # The start is not a decision variable: node 0 is x0 whatever the guess says.
        x = jnp.concatenate([x0[None], x_init[1:]])
        x_pre = _end_states(problem, x, u_init, params, durations) if x_pre_init is None else x_pre_init
        valid = valid & jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(x_pre))
        cost = trajectory_cost(problem, x, x_pre, u_init, params, durations)
        gaps, t_gaps = _defects(problem, x, x_pre, u_init, params, durations)
        # (x and x_pre are finite where valid: an invalid guess is INVALID_INPUT anyway)
        finite = jnp.isfinite(cost) & jnp.all(jnp.isfinite(gaps)) & jnp.all(jnp.isfinite(t_gaps))
    else:
        x, x_pre, cost = rollout(problem, x0, u_init, params, durations)
        finite = jnp.isfinite(cost) & jnp.all(jnp.isfinite(x))
        gaps = t_gaps = None
        if multiple:  # the rollout of the controls: no defects
            gaps, t_gaps = jnp.zeros((N, n), dtype), jnp.zeros_like(x_pre)
    status0 = jnp.where(valid, jnp.where(finite, Status.RUNNING, Status.NON_FINITE), Status.INVALID_INPUT)
    nan = jnp.full((options.max_iter,), jnp.nan, dtype)
    carry = _Carry(
        u=u_init, x=x, x_pre=x_pre, cost=cost,
        l=jnp.zeros((N, m), dtype), L=jnp.zeros((N, m, n), dtype),
        mu=jnp.asarray(options.mu_init, dtype), dmu=jnp.asarray(1.0, dtype),
        it=jnp.asarray(0), status=status0,
        pending=jnp.asarray(Status.RUNNING),
        history=History(nan, nan, nan, nan, nan, jnp.zeros((options.max_iter,), bool),
                        max_gap=nan if multiple else None),
        gaps=gaps, t_gaps=t_gaps, max_gap=None if gaps is None else _max_gap(gaps, t_gaps),
    )
    f = options.mu_factor

    def raise_mu(mu, dmu):
        dmu_bad = jnp.maximum(dmu * f, f)
        return jnp.maximum(mu * dmu_bad, options.mu_min), dmu_bad

    def iteration(c: _Carry) -> _Carry:
        d = linearize(problem, c.x, c.x_pre, c.u, params, durations)
        gaps = (c.gaps, c.t_gaps) if multiple else None
        bw = backward_pass(problem, d, c.u, c.l, c.mu, options, gaps=gaps)
        if multiple:
            # As in Crocoddyl's FDDP: a backward pass that is not finite (an indefinite
            # model about a state guess far from any trajectory) is repeated at once with
            # mu raised, on the same linearisation and within the same iteration.
            def retry(state):
                mu, dmu, _ = state
                mu, dmu = raise_mu(mu, dmu)
                return mu, dmu, backward_pass(problem, d, c.u, c.l, mu, options, gaps=gaps)

            mu_it, dmu_it, bw = jax.lax.while_loop(
                lambda state: ~state[2].ok & (state[0] <= options.mu_max), retry, (c.mu, c.dmu, bw))
            c = c._replace(mu=jnp.where(c.pending != Status.RUNNING, c.mu, mu_it),
                           dmu=jnp.where(c.pending != Status.RUNNING, c.dmu, dmu_it))
        l_new = jnp.where(bw.ok, bw.feedforward, c.l)
        L_new = jnp.where(bw.ok, bw.gains, c.L)
        finishing = c.pending != Status.RUNNING
        safe = bw._replace(
            feedforward=jnp.where(bw.ok, bw.feedforward, 0.0),
            gains=jnp.where(bw.ok, bw.gains, 0.0),
            dV1=jnp.where(bw.ok, bw.dV1, 0.0), dV2=jnp.where(bw.ok, bw.dV2, 0.0))
        full_expected = -(safe.dV1 + safe.dV2)
        # Only a dynamically feasible trajectory can be a solution; before, every iteration
        # steps (closing defects may have to raise the cost). Single shooting always is.
        feasible = jnp.asarray(True)
        if multiple:
            safe = safe._replace(gap1=jnp.where(bw.ok, bw.gap1, 0.0), gap2=jnp.where(bw.ok, bw.gap2, 0.0),
                                 Sf=jnp.where(bw.ok, bw.Sf, 0.0), St=jnp.where(bw.ok, bw.St, 0.0))
            full_expected = full_expected - (safe.gap1 + safe.gap2)
            feasible = c.max_gap < GAP_TOL
        # Nothing left to gain: the full step promises less than tol relative.
        stationary = feasible & bw.ok & (full_expected < options.tol * jnp.maximum(jnp.abs(c.cost), 1e-12))
        # A finishing iteration only needs the gains at the final trajectory: skip the
        # forward passes (a real branch, except under vmap where both sides run).
        skip = finishing | stationary | ~bw.ok
        no_step = LineSearchResult(c.x, c.x_pre, c.u, c.cost, jnp.zeros((), dtype),
                                   jnp.zeros((), dtype), jnp.asarray(False))
        ls = jax.lax.cond(
            skip, lambda: no_step,
            lambda: line_search(problem, x0, c.x, c.x_pre, c.u, safe, c.cost, params, durations,
                                options, gaps=gaps, max_gap=c.max_gap))
        accepted = ls.accepted & ~skip
        reduction = c.cost - ls.cost
        # Tassa's schedule: shrink mu geometrically faster on repeated success.
        dmu_ok = jnp.minimum(c.dmu / f, 1.0 / f)
        mu_ok = c.mu * dmu_ok
        mu_ok = jnp.where(mu_ok < options.mu_min, 0.0, mu_ok)
        mu_bad, dmu_bad = raise_mu(c.mu, c.dmu)
        # Step-length rules (as in Crocoddyl): only a long accepted step shows the local
        # model is trusted enough to regularise less; a short one asks for more.
        good = stationary | (accepted & (ls.alpha >= options.alpha_decrease))
        bad = ~accepted & ~stationary | (accepted & (ls.alpha <= options.alpha_increase))
        new_mu = jnp.where(good, mu_ok, jnp.where(bad, mu_bad, c.mu))
        new_dmu = jnp.where(good, dmu_ok, jnp.where(bad, dmu_bad, c.dmu))
        new_cost = jnp.where(accepted, ls.cost, c.cost)
        small = reduction < options.tol * jnp.maximum(jnp.abs(c.cost), 1e-12)
        # A small change counts only for a step from a feasible trajectory: closing the last
        # defects may change the cost by little, or raise it.
        converged = stationary | (accepted & small & feasible)
        it = c.it + 1
        stop = jnp.where(
            converged, Status.CONVERGED,
            jnp.where(~accepted & (new_mu > options.mu_max), Status.REGULARISATION_LIMIT,
                      jnp.where(it >= options.max_iter, Status.MAX_ITER, Status.RUNNING)))
        # After an accepted step the gains of this iteration belong to the previous
        # trajectory: defer the stop by one (gains-only) iteration if asked to.
        defer = options.final_gains & accepted & (stop != Status.RUNNING)
        status = jnp.where(finishing, c.pending, jnp.where(defer, Status.RUNNING, stop))
        pending = jnp.where(defer, stop, c.pending)
        new_gaps = new_t_gaps = new_max_gap = None
        if multiple:
            # The forward pass leaves (1 - alpha) of every defect; a full step none. (Scaling
            # by a positive number is monotonic in floating point: the largest entry scales.)
            shrink = jnp.where(accepted, 1.0 - ls.alpha, 1.0)
            new_gaps, new_t_gaps, new_max_gap = shrink * c.gaps, shrink * c.t_gaps, shrink * c.max_gap
        h = c.history
        i = c.it
        record = lambda arr, value: jnp.where(finishing, arr, arr.at[i].set(value))  # noqa: E731
        history = History(
            cost=record(h.cost, new_cost),
            mu=record(h.mu, c.mu),
            alpha=record(h.alpha, jnp.where(accepted, ls.alpha, jnp.nan)),
            expected=record(h.expected, jnp.where(stationary, full_expected, ls.expected)),
            actual=record(h.actual, jnp.where(stationary, 0.0, reduction)),
            accepted=record(h.accepted, accepted),
            max_gap=record(h.max_gap, new_max_gap) if multiple else None,
        )
        pick = lambda new, old: jnp.where(accepted, new, old)  # noqa: E731
        return _Carry(
            u=pick(ls.u, c.u), x=pick(ls.x, c.x), x_pre=pick(ls.x_pre, c.x_pre), cost=new_cost,
            l=l_new, L=L_new, mu=jnp.where(finishing, c.mu, new_mu),
            dmu=jnp.where(finishing, c.dmu, new_dmu), it=jnp.where(finishing, c.it, it),
            status=status, pending=pending, history=history, gaps=new_gaps, t_gaps=new_t_gaps,
            max_gap=new_max_gap)

    c = jax.lax.while_loop(lambda c: c.status == Status.RUNNING, iteration, carry)
    if multiple:
        max_gap, history = c.max_gap, c.history
    else:
        max_gap = jnp.zeros((), dtype)
        history = c.history._replace(max_gap=jnp.where(jnp.arange(options.max_iter) < c.it, 0.0, jnp.nan))
    return Solution(u=c.u, x=c.x, x_pre=c.x_pre, gains=c.L, feedforward=c.l, cost=c.cost,
                    status=c.status, iterations=c.it, mu=c.mu, durations=durations,
                    history=history, max_gap=max_gap)


def _inputs_valid(x0, u_init, params, durations):
    """The value checks of :func:`validate_inputs`, as a traced boolean (for inputs that
    are only known inside a user's ``jit``/``vmap``/``grad``): x0, u_init and durations
    finite, durations positive, floating-point params leaves finite. (Everything else
    :func:`validate_inputs` checks is a shape or dtype and is checked while tracing.)"""
    ok = jnp.all(jnp.isfinite(x0)) & jnp.all(jnp.isfinite(u_init))
    ok = ok & jnp.all(jnp.isfinite(durations)) & jnp.all(durations > 0)
    for leaf in jax.tree_util.tree_leaves(params):
        if jnp.issubdtype(jnp.result_type(leaf), jnp.inexact):
            ok = ok & jnp.all(jnp.isfinite(leaf))
    return ok


_solve_jit = jax.jit(_solve, static_argnums=(0, 1), **xla_tuning.jit_kwargs())


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _solve_implicit(problem, options, x0, u_init, params, durations, x_init, x_pre_init):
    """:func:`_solve` whose reverse-mode derivative is the implicit one of
    :mod:`vsa_jax.adjoint` (no differentiation through the iterations). A converged
    multiple-shooting solution is dynamically feasible, a point of the same kind as a
    single-shooting one, so the same adjoint applies to it."""
    return _solve(problem, options, x0, u_init, params, durations, x_init, x_pre_init)


def _solve_implicit_fwd(problem, options, x0, u_init, params, durations, x_init, x_pre_init):
    sol = _solve(problem, options, x0, u_init, params, durations, x_init, x_pre_init)
    return sol, (sol, x0, params, durations, x_init, x_pre_init)


def _solve_implicit_bwd(problem, options, residuals, cotangent):
    from .adjoint import solution_vjp  # the adjoint builds on this module

    sol, x0, params, durations, x_init, x_pre_init = residuals
    x0_bar, params_bar, durations_bar = solution_vjp(problem, sol, x0, params, durations, cotangent)
    # The initial guesses get zero cotangents: a converged solution does not depend on them locally.
    guess_bar = jax.tree_util.tree_map(jnp.zeros_like, (x_init, x_pre_init))
    return (x0_bar, jnp.zeros_like(sol.u), params_bar, durations_bar, *guess_bar)


_solve_implicit.defvjp(_solve_implicit_fwd, _solve_implicit_bwd)
# Inside a user's transformation: compiler options are for top-level programs only.
_solve_traced = jax.jit(_solve_implicit, static_argnums=(0, 1))


def _under_transformation(tree) -> bool:
    """True inside jit/vmap/grad of user code (any traced input, or an active trace)."""
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(tree)):
        return True
    try:
        from jax._src import core as _core

        return not _core.trace_state_clean()
    except (ImportError, AttributeError):  # pragma: no cover - other jax layouts
        return False


# --------------------------------------------------------------------------------------
# Public entry point with input validation
# --------------------------------------------------------------------------------------


def _check_params(params) -> None:
    """Every params leaf must be a (concrete or traced) array of bools, ints or floats;
    concrete floating-point leaves must be finite. Names the pytree path."""
    for path, leaf in jax.tree_util.tree_leaves_with_path(params):
        where = "params" + jax.tree_util.keystr(path)
        if isinstance(leaf, jax.core.Tracer):
            dtype = leaf.dtype
        else:
            try:
                dtype = leaf.dtype if isinstance(leaf, jax.Array) else np.asarray(leaf).dtype
            except (TypeError, ValueError) as err:
                raise ArgumentTypeError(f"{where} is not an array: {err}") from None
        if jax.dtypes.issubdtype(dtype, jax.dtypes.extended):  # e.g. PRNG keys
            continue
        kind = np.dtype(dtype).kind
        if kind not in "biuf":
            raise ArgumentTypeError(
                f"{where} must be an array of bools, ints or real floats, got {_describe(leaf)} "
                f"of dtype {dtype}")
        if kind == "f" and not isinstance(leaf, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(leaf))):
            raise ValueError(f"{where} contains non-finite values")


def _real_array(value, name):
    """(float64 jax array, its NumPy value or None when traced); refuses non-real dtypes
    (bool, complex, strings, objects) and ragged nestings, naming the argument."""
    traced = isinstance(value, jax.core.Tracer)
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


def validate_inputs(problem: HybridProblem, x0: ArrayLike, u_init: ArrayLike, params: PyTree,
                    durations: ArrayLike, *, u_name: str = "u_init") -> tuple[Array, Array, Array]:
    """Check an argument set of :func:`solve` before anything is compiled; returns the
    cleaned (x0, u_init, durations) as float64 arrays.

    Checked always (also on traced inputs, by shape and dtype): ``problem`` is a
    :class:`~vsa_jax.problem.HybridProblem`; x0 (n,), u_init (N, m) or (m,), durations
    (K+1,) (or a scalar for one phase) hold real numbers (not bools, complex numbers or
    strings); every params leaf is an array of bools, ints or real floats; and the
    problem functions return what they must (:func:`check_problem_functions`, cached).
    Checked on concrete inputs only: x0, u_init, durations and floating-point params
    leaves are finite and the durations positive — traced inputs get the same checks at
    run time (``Status.INVALID_INPUT``). Every error is a ``ValueError`` naming the
    argument (and the pytree path in params). Controls outside the bounds are clipped
    into them (the solver only ever evaluates admissible controls).
    """
    _check_problem(problem)
    n, m, N, K1 = problem.state_dim, problem.control_dim, problem.num_steps, problem.num_phases
    x0, x0_np = _real_array(x0, "x0")
    if x0.shape != (n,):
        raise ValueError(f"x0 must have shape ({n},), got {x0.shape}")
    u_init, u_np = _real_array(u_init, u_name)
    if u_init.ndim == 1 and u_init.shape == (m,):
        u_init = jnp.broadcast_to(u_init, (N, m))
    if u_init.shape != (N, m):
        raise ValueError(f"{u_name} must have shape ({N}, {m}) (or ({m},)), got {u_init.shape}")
    durations, d_np = _real_array(durations, "durations")
    if durations.ndim == 0 and K1 == 1:
        durations = durations[None]
    if durations.shape != (K1,):
        raise ValueError(f"durations must have shape ({K1},), one per phase, got {durations.shape}")
    # Value checks on concrete inputs here; traced ones are checked inside the program
    # (Status.INVALID_INPUT).
    for name, arr in (("x0", x0_np), (u_name, u_np), ("durations", d_np)):
        _refuse_non_finite(name, arr)
    if d_np is not None and np.any(d_np <= 0):
        raise ValueError(f"durations must be positive, got {np.atleast_1d(d_np).tolist()}")
    _check_params(params)
    check_problem_functions(problem, params)
    clipped = jnp.clip(u_init, problem.lower, problem.upper)
    if u_np is None:
        # Traced: clipping would turn -inf/+inf into a bound and hide them from the
        # run-time check (Status.INVALID_INPUT); keep them non-finite.
        clipped = jnp.where(jnp.isfinite(u_init), clipped, jnp.nan)
    return x0, clipped, durations


def _refuse_non_finite(name: str, arr: np.ndarray | None) -> None:
    """Raise naming ``name`` and the first bad index if the concrete ``arr`` holds a NaN or
    an infinity (None: a traced value, checked at run time)."""
    if arr is not None and not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(np.atleast_1d(arr)))[0].tolist()
        raise ValueError(f"{name} contains non-finite values (first at index {tuple(bad)})")


def _validate_state_guess(problem: HybridProblem, options: ILQROptions, x_init, x_pre_init, *,
                          x_name: str = "x_init", x_pre_name: str = "x_pre_init"):
    """Check a multiple-shooting state guess; returns (x_init, x_pre_init) as float64
    arrays (x_pre_init may stay None). Shapes and dtypes are checked always, finiteness on
    concrete values (traced ones at run time, ``Status.INVALID_INPUT``); errors name the
    argument."""
    if x_init is None:
        if x_pre_init is not None:
            raise ValueError(f"{x_pre_name} needs {x_name}: a guess of the pre-transition states alone "
                             "is not used")
        return None, None
    if options.shooting is not Shooting.MULTIPLE:
        raise ValueError(f"{x_name} (a state guess) needs ILQROptions(shooting='multiple'); in single "
                         "shooting the states are always the rollout of the controls")
    n, N, K = problem.state_dim, problem.num_steps, problem.num_phases - 1
    out = []
    for name, value, shape in ((x_name, x_init, (N + 1, n)), (x_pre_name, x_pre_init, (K, n))):
        if value is None:
            out.append(None)
            continue
        arr, arr_np = _real_array(value, name)
        if arr.shape != shape:
            raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
        _refuse_non_finite(name, arr_np)
        out.append(arr)
    return tuple(out)


def _prepare(problem, x0, u_init, params, durations, options, warm_start, x_init, x_pre_init, *,
             derive: bool = True):
    """The checks shared by :func:`solve` and :func:`lower_solve`; returns the cleaned
    (x0, u_init, params, durations, x_init, x_pre_init). With ``derive`` a missing
    x_pre_init is derived from the guess (as the program would do)."""
    _check_problem(problem)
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
    x_init, x_pre_init = _validate_state_guess(problem, options, x_init, x_pre_init, x_name=x_name,
                                               x_pre_name=x_pre_name)
    if u_init is None and x_init is not None:
        u_init = jnp.zeros((problem.num_steps, problem.control_dim))  # clipped into the bounds below
    x0, u_init, durations = validate_inputs(problem, x0, u_init, params, durations, u_name=u_name)
    if derive and x_init is not None and x_pre_init is None:
        # Derived here, so that a solve from a state guess always runs the same program.
        x_pre_init = _end_states(problem, x_init, u_init, params, durations)
    return x0, u_init, params, durations, x_init, x_pre_init


def solve(problem: HybridProblem, x0: ArrayLike, u_init: ArrayLike | None, params: PyTree, durations: ArrayLike,
          *, options: ILQROptions = ILQROptions(), warm_start: Solution | None = None,
          x_init: ArrayLike | None = None, x_pre_init: ArrayLike | None = None) -> Solution:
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
            this solve (in multiple shooting its states x and x_pre too).
        x_init: multiple shooting only (``ILQROptions(shooting="multiple")``; refused in
            single shooting): an (N+1, n) guess of the states x_k, with the layout of
            ``Solution.x`` (post-transition states at phase starts). ``x_init[0]`` is
            replaced by x0. Without it the states start as the rollout of ``u_init``.
        x_pre_init: with ``x_init``, a (K, n) guess of the pre-transition states; if None
            they are F_j(x_last, u_last), the last step of each phase taken from the guess.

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
    args = _prepare(problem, x0, u_init, params, durations, options, warm_start, x_init, x_pre_init)
    if _under_transformation(args):
        try:
            return _solve_traced(problem, options, *args)
        except TypeError as err:
            if "forward-mode" not in str(err):
                raise
            raise ArgumentTypeError(
                "solve is differentiable in reverse mode only (jax.grad, jax.vjp, jax.jacrev), with "
                "the implicit gradient at the solution; forward mode (jax.jvp, jax.jacfwd) is not "
                "supported") from err
    if args[4] is None:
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
    args = _prepare(problem, x0, u_init, params, durations, options, None, x_init, x_pre_init, derive=False)
    used = 4 if args[4] is None else (5 if args[5] is None else 6)
    return _solve_jit.lower(problem, options, *args[:used])


def compile_count() -> int:
    """How many solver programs this process has compiled so far (single and batched
    solves, at the top level and inside a caller's transformation).

    A program is specific to a problem structure, its options and the argument shapes;
    new values (targets, masses, durations, initial states) reuse it. Compare the count
    before and after a call to check that it did not recompile.
    """
    from . import multistart  # builds on this module

    jitted = (_solve_jit, _solve_traced, *multistart._BATCH_PROGRAMS)
    return sum(f._cache_size() for f in jitted)


class StepIndexError(IndexError, ValueError):
    """A step index outside the horizon [0, N) (also a ``ValueError``)."""


def _step_index(k, N: int):
    """A concrete step index checked against [0, N), or a traced integer clamped into it."""
    if isinstance(k, jax.core.Tracer):
        if not jnp.issubdtype(k.dtype, jnp.integer) or k.shape != ():
            raise ArgumentTypeError(f"k must be an integer scalar step index, got a traced "
                                    f"{k.dtype}{list(k.shape)}")
        return jnp.clip(k, 0, N - 1)
    if isinstance(k, (np.ndarray, jax.Array)) and k.shape == () and jnp.issubdtype(k.dtype, jnp.integer):
        k = int(k)
    if not _is_int(k):
        raise ArgumentTypeError(f"k must be an integer step index in [0, {N}), got {_describe(k)}")
    k = int(k)
    if not 0 <= k < N:
        raise StepIndexError(f"k = {k} is outside the horizon: step indices run from 0 to N - 1 = {N - 1} "
                             f"(N = {N} steps)")
    return k


def policy(problem: HybridProblem, solution: Solution, x: ArrayLike, k: int | Array) -> Array:
    """Time-indexed feedback law u = clip(u_opt[k] + L[k] (x - x_opt[k])) at global step k.

    Args:
        problem: the problem ``solution`` solves.
        solution: a (single, not batched) :class:`Solution` of ``problem``.
        x: (n,) the current state (real numbers; a concrete non-finite x is refused).
        k: the global step index, an int in [0, N). A concrete k outside that range
            (negative ones included: no wrap-around) raises :class:`StepIndexError`, an
            ``IndexError`` and ``ValueError``; a traced integer k (inside ``jit``/
            ``vmap``/``scan``) cannot be checked and is clamped into [0, N - 1].

    Shapes are checked while tracing, so ``policy`` stays jittable.
    """
    _check_problem(problem)
    n, m, N = problem.state_dim, problem.control_dim, problem.num_steps
    expect = {"u": (N, m), "x": (N + 1, n), "gains": (N, m, n)}
    for field, shape in expect.items():
        value = getattr(solution, field, None)
        if value is None:
            raise ArgumentTypeError(f"solution must be a Solution, got {type(solution).__name__}")
        if tuple(np.shape(value)) != shape:
            raise ValueError(f"solution.{field} has shape {tuple(np.shape(value))}, expected {shape}: "
                             "solution must be a single (not batched) Solution of this problem")
    x, x_np = _real_array(x, "x")
    if x.shape != (n,):
        raise ValueError(f"x must have shape ({n},), got {x.shape}")
    if x_np is not None and not np.all(np.isfinite(x_np)):
        raise ValueError("x contains non-finite values")
    k = _step_index(k, N)
    u = solution.u[k] + solution.gains[k] @ (x - solution.x[k])
    return jnp.clip(u, jnp.asarray(problem.lower)[k], jnp.asarray(problem.upper)[k])


def status_name(code: int | Array) -> str:
    return Status(int(code)).name.lower()
