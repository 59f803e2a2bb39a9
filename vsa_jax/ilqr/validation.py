"""Checks of a solve's arguments and of the problem functions, before anything compiles.

Two tiers, as everywhere in the library: shapes, dtypes and what the problem functions
return are checked while tracing (so they raise also under a caller's ``jit``/``vmap``/
``grad``); values (finiteness, positive durations) are checked on concrete inputs before
compiling, and on traced inputs at run time by :func:`inputs_valid`, which makes the
solve end with ``Status.INVALID_INPUT``.
"""

from __future__ import annotations

import weakref

import jax
import jax.numpy as jnp
import numpy as np

from ..arraytypes import Array, ArrayLike, PyTree
from ..checks import ArgumentTypeError, ProblemFunctionError, describe, is_traced, real_array, refuse_non_finite
from ..problem import HybridProblem, require_problem
from .options import ILQROptions, Shooting

__all__ = ["check_params", "check_problem_functions", "check_trajectory_args", "inputs_valid",
           "validate_inputs", "validate_state_guess"]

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


def _check_output(name: str, out, expected: tuple | None) -> None:
    """``out`` (a ShapeDtypeStruct) must be a real floating-point array of shape
    ``expected``; None: a constraint function's (q,) vector, any q >= 1."""
    if expected is None:
        if isinstance(out, jax.ShapeDtypeStruct) and (len(out.shape) != 1 or out.shape[0] < 1):
            raise ProblemFunctionError(f"{name} returned shape {tuple(out.shape)}, expected a vector (q,) with q >= 1 "
                                       "(one entry per constraint; wrap a single one as jnp.array([...]))")
        expected = tuple(getattr(out, "shape", (1,)))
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
    array, the running, via, terminal and duration costs a real floating-point scalar,
    the constraint functions a real floating-point vector (q,), q >= 1.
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
        for field in ("equality", "inequality"):
            if getattr(phase, field) is not None:
                _trace_call(f"{at}.{field}", getattr(phase, field), (x, u, params),
                            f"x: {xs}, u: {us} and params", None)
        for field in ("via_equality", "via_inequality"):
            if getattr(phase, field) is not None:
                _trace_call(f"{at}.{field}", getattr(phase, field), (x, params), f"x: {xs} and params", None)
    for field in ("terminal_equality", "terminal_inequality"):
        if getattr(problem, field) is not None:
            _trace_call(field, getattr(problem, field), (x, params), f"x: {xs} and params", None)
    _trace_call("terminal_cost", problem.terminal_cost, (x, params), f"x: {xs} and params", ())
    if problem.duration_cost is not None:
        _trace_call("duration_cost", problem.duration_cost, (T, params), f"durations: {ts} and params", ())
    if key is not None:
        seen.add(key)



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


def check_trajectory_args(problem: HybridProblem, params: PyTree, **arrays: ArrayLike | None) -> None:
    """Shapes of x0 (n,), u (N, m), x (N+1, n), x_pre (K, n), gains (N, m, n) and
    durations (K+1,) (or () for one phase), then the problem functions."""
    require_problem(problem)
    n, m, N, K1 = problem.state_dim, problem.control_dim, problem.num_steps, problem.num_phases
    allowed = {"x0": ((n,),), "u": ((N, m),), "u_bar": ((N, m),), "feedforward": ((N, m),),
               "x": ((N + 1, n),), "x_bar": ((N + 1, n),), "x_pre": ((K1 - 1, n),),
               "gains": ((N, m, n),), "durations": ((K1,), ()) if K1 == 1 else ((K1,),)}
    for name, value in arrays.items():
        if value is not None:
            _check_array_arg(name, value, allowed[name])
    check_problem_functions(problem, params)


def check_params(params: PyTree) -> None:
    """Every params leaf must be a (concrete or traced) array of bools, ints or floats;
    concrete floating-point leaves must be finite. Names the pytree path."""
    for path, leaf in jax.tree_util.tree_leaves_with_path(params):
        where = "params" + jax.tree_util.keystr(path)
        if is_traced(leaf):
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
                f"{where} must be an array of bools, ints or real floats, got {describe(leaf)} "
                f"of dtype {dtype}")
        if kind == "f" and not is_traced(leaf) and not np.all(np.isfinite(np.asarray(leaf))):
            raise ValueError(f"{where} contains non-finite values")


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
    require_problem(problem)
    n, m, N, K1 = problem.state_dim, problem.control_dim, problem.num_steps, problem.num_phases
    x0, x0_np = real_array(x0, "x0")
    if x0.shape != (n,):
        raise ValueError(f"x0 must have shape ({n},), got {x0.shape}")
    u_init, u_np = real_array(u_init, u_name)
    if u_init.ndim == 1 and u_init.shape == (m,):
        u_init = jnp.broadcast_to(u_init, (N, m))
    if u_init.shape != (N, m):
        raise ValueError(f"{u_name} must have shape ({N}, {m}) (or ({m},)), got {u_init.shape}")
    durations, d_np = real_array(durations, "durations")
    if durations.ndim == 0 and K1 == 1:
        durations = durations[None]
    if durations.shape != (K1,):
        raise ValueError(f"durations must have shape ({K1},), one per phase, got {durations.shape}")
    # Value checks on concrete inputs here; traced ones are checked inside the program
    # (Status.INVALID_INPUT).
    for name, arr in (("x0", x0_np), (u_name, u_np), ("durations", d_np)):
        refuse_non_finite(name, arr)
    if d_np is not None and np.any(d_np <= 0):
        raise ValueError(f"durations must be positive, got {np.atleast_1d(d_np).tolist()}")
    check_params(params)
    check_problem_functions(problem, params)
    clipped = jnp.clip(u_init, problem.lower, problem.upper)
    if u_np is None:
        # Traced: clipping would turn -inf/+inf into a bound and hide them from the
        # run-time check (Status.INVALID_INPUT); keep them non-finite.
        clipped = jnp.where(jnp.isfinite(u_init), clipped, jnp.nan)
    return x0, clipped, durations


def validate_state_guess(problem: HybridProblem, options: ILQROptions, x_init: ArrayLike | None,
                         x_pre_init: ArrayLike | None, *, x_name: str = "x_init",
                         x_pre_name: str = "x_pre_init") -> tuple[Array | None, Array | None]:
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
        arr, arr_np = real_array(value, name)
        if arr.shape != shape:
            raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
        refuse_non_finite(name, arr_np)
        out.append(arr)
    return tuple(out)


def inputs_valid(x0: Array, u_init: Array, params: PyTree, durations: Array) -> Array:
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
