"""The static structure of a hybrid optimal-control task.

A task is a known sequence of phases j = 0..K. Phase j has its own continuous dynamics
x' = f_j(x, u, params), N_j time steps, a running cost r_j(x, u, params) (integrated as
r dt), box bounds on u and, at its end (j < K), a via-point cost psi_j(x^-) and a
transition (impact) map x^+ = Delta_j(x^-). The last phase ends with the terminal cost
phi(x(T_f)). The composite cost (4.9) is

    J = phi(x(T_f)) + sum_{j<K} psi_j(x(T_j^-)) + sum_j int r_j dt + c_T(T_0..T_K)

where the optional ``duration_cost`` c_T expresses time costs such as w_T T_1.

What is *static* here (hashable, part of the compiled program): the functions, step
counts, bounds and the integrator. What is *traced* (changes never recompile): the
model parameters pytree, the initial state, the initial controls and the phase
durations, which are all arguments of :func:`vsa_jax.ilqr.solve`.

Layout of trajectories: controls ``u`` have shape (N, m) with N = sum_j N_j; states ``x``
have shape (N + 1, n), where ``x[k]`` is the state at the start of step k — at the first
step of a phase that is the post-transition state x^+ — and ``x[N]`` is the final state.
The pre-transition states x^-_j (j < K) are kept separately as ``x_pre`` (K, n).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np

from .arraytypes import ArrayLike
from .checks import ArgumentTypeError, ProblemFunctionError, describe, is_int
from .integrators import euler

__all__ = ["CONSTRAINT_FIELDS", "ArgumentTypeError", "HybridProblem", "Phase", "ProblemFunctionError",
           "require_problem", "single_phase_problem", "time_grid"]


#: The constraint functions a :class:`Phase` may have (each optional).
CONSTRAINT_FIELDS = ("equality", "inequality", "via_equality", "via_inequality")


def _check_callable(value, name: str, optional: bool = False) -> None:
    if value is None and optional:
        return
    if not callable(value):
        what = "a callable or None" if optional else "a callable"
        raise ArgumentTypeError(f"{name} must be {what}, got {describe(value)}")


def _as_bounds(value, m: int, name: str) -> np.ndarray:
    """A control bound as a read-only float64 (m,) array.

    Accepts a real scalar or a real (m,) array; +-inf means "no bound". Refuses NaN,
    booleans, complex numbers, strings, other shapes.
    """
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError) as err:
        raise ArgumentTypeError(f"{name} must be a real number or an array of shape ({m},): {err}") from None
    if raw.dtype.kind not in "iuf":
        raise ArgumentTypeError(
            f"{name} must hold real numbers (int or float), got {describe(value)} of dtype {raw.dtype}")
    if raw.shape not in ((), (m,)):
        raise ValueError(f"{name} must be a scalar or have shape ({m},) (one per control), "
                         f"got shape {raw.shape}")
    arr = np.broadcast_to(raw.astype(np.float64), (m,)).copy()
    if np.any(np.isnan(arr)):
        raise ValueError(f"{name} must not contain NaN, got {arr.tolist()}")
    arr.setflags(write=False)
    return arr


@dataclasses.dataclass(frozen=True, eq=False)
class Phase:
    """One phase of a hybrid task.

    Args:
        dynamics: ``f(x, u, params) -> xdot``, shapes (n,), (m,) -> (n,).
        num_steps: N_j >= 1, the number of time steps of this phase (an int, not a bool
            or a float).
        running_cost: ``r(x, u, params) -> scalar`` cost *rate*; a step costs r dt.
        u_min, u_max: control bounds, real scalars or shape (m,) (-inf / +inf for none;
            ``u_min = +inf`` or ``u_max = -inf`` admit no control and are refused).
        via_cost: ``psi(x_minus, params) -> scalar`` at the end of the phase (4.9).
        transition: ``Delta(x_minus, params) -> x_plus`` at the end of the phase; None
            means identity (continuous state across the switch).
        name: for reports.
        equality: ``h(x, u, params) -> (q,)``, path equality constraints h = 0 imposed at
            every step k of the phase on (x_k, u_k) (:mod:`vsa_jax.ilqr.constraints`).
        inequality: ``g(x, u, params) -> (r,)``, path inequality constraints g <= 0 at
            every step of the phase.
        via_equality, via_inequality: ``(x_minus, params) -> (q,)``, constraints on the
            state at the end of the phase, where ``via_cost`` sits (the pre-transition
            state x^-_j; for the last phase the final state).

    The arguments are checked here (types) and in :class:`HybridProblem` (bounds against
    the control dimension); the shapes and dtypes the functions return are checked once
    per problem and parameter structure when :func:`vsa_jax.solve` first sees them.

    Identity, not value, decides equality: two phases are the same compiled program only
    if they are the same object, which keeps hashing cheap and well defined.
    """

    dynamics: Callable
    num_steps: int
    running_cost: Callable
    u_min: object = -np.inf
    u_max: object = np.inf
    via_cost: Callable | None = None
    transition: Callable | None = None
    name: str = ""
    equality: Callable | None = None
    inequality: Callable | None = None
    via_equality: Callable | None = None
    via_inequality: Callable | None = None

    def __post_init__(self):
        _check_callable(self.dynamics, "Phase.dynamics")
        _check_callable(self.running_cost, "Phase.running_cost")
        _check_callable(self.via_cost, "Phase.via_cost", optional=True)
        _check_callable(self.transition, "Phase.transition", optional=True)
        for field in CONSTRAINT_FIELDS:
            _check_callable(getattr(self, field), f"Phase.{field}", optional=True)
        if not is_int(self.num_steps):
            raise ArgumentTypeError(
                f"Phase.num_steps must be a positive int, got {describe(self.num_steps)}")
        if self.num_steps < 1:
            raise ValueError(f"Phase.num_steps must be a positive int, got {self.num_steps}")
        if not isinstance(self.name, str):
            raise ArgumentTypeError(f"Phase.name must be a str, got {describe(self.name)}")
        object.__setattr__(self, "num_steps", int(self.num_steps))


@dataclasses.dataclass(frozen=True, eq=False)
class HybridProblem:
    """A sequence of phases with a terminal cost.

    Args:
        phases: the phases in order (a tuple or list of :class:`Phase`); all share the
            state and control dimensions.
        terminal_cost: ``phi(x_final, params) -> scalar``.
        state_dim, control_dim: n and m (positive ints, not bools).
        duration_cost: optional ``c(durations, params) -> scalar`` (time costs, e.g.
            w_T * T_1 on a swing-up), durations of shape (K+1,).
        integrator: a hashable ``step(f, x, u, dt, params)`` from
            :mod:`vsa_jax.integrators`; explicit Euler (2.17) by default.
        terminal_equality, terminal_inequality: ``(x_final, params) -> (q,)``, constraints
            h = 0 and g <= 0 on the final state x_N.

    Errors name the offending argument, for phases with their index
    (``phases[1].u_min``).
    """

    phases: tuple
    terminal_cost: Callable
    state_dim: int
    control_dim: int
    duration_cost: Callable | None = None
    integrator: Callable = euler
    terminal_equality: Callable | None = None
    terminal_inequality: Callable | None = None

    def __post_init__(self):
        if isinstance(self.phases, Phase):
            raise ArgumentTypeError("phases must be a tuple of Phase objects, got a single Phase "
                                    "(write phases=(phase,))")
        if not isinstance(self.phases, (tuple, list)):
            raise ArgumentTypeError(
                f"phases must be a tuple of Phase objects, got {type(self.phases).__name__}")
        phases = tuple(self.phases)
        if not phases:
            raise ValueError("phases must hold at least one Phase")
        for j, ph in enumerate(phases):
            if not isinstance(ph, Phase):
                raise ArgumentTypeError(f"phases[{j}] is not a Phase, got {type(ph).__name__}")
            for field in ("dynamics", "running_cost"):
                _check_callable(getattr(ph, field), f"phases[{j}].{field}")
            for field in ("via_cost", "transition", *CONSTRAINT_FIELDS):
                _check_callable(getattr(ph, field), f"phases[{j}].{field}", optional=True)
        if phases[-1].transition is not None:
            raise ValueError(f"phases[{len(phases) - 1}].transition must be None: the last phase "
                             "cannot have a transition, it ends with terminal_cost")
        object.__setattr__(self, "phases", phases)
        _check_callable(self.terminal_cost, "terminal_cost")
        _check_callable(self.duration_cost, "duration_cost", optional=True)
        _check_callable(self.integrator, "integrator")
        _check_callable(self.terminal_equality, "terminal_equality", optional=True)
        _check_callable(self.terminal_inequality, "terminal_inequality", optional=True)
        for name in ("state_dim", "control_dim"):
            v = getattr(self, name)
            if not is_int(v):
                raise ArgumentTypeError(f"{name} must be a positive int, got {describe(v)}")
            if v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
            object.__setattr__(self, name, int(v))
        m = self.control_dim
        lower, upper = [], []
        for j, ph in enumerate(phases):
            lo = _as_bounds(ph.u_min, m, f"phases[{j}].u_min")
            hi = _as_bounds(ph.u_max, m, f"phases[{j}].u_max")
            if np.any(lo == np.inf):
                raise ValueError(f"phases[{j}].u_min must not be +inf (no control would be admissible), "
                                 f"got {lo.tolist()}")
            if np.any(hi == -np.inf):
                raise ValueError(f"phases[{j}].u_max must not be -inf (no control would be admissible), "
                                 f"got {hi.tolist()}")
            if np.any(lo > hi):
                bad = np.flatnonzero(lo > hi).tolist()
                raise ValueError(
                    f"phases[{j}]: u_min > u_max in control component(s) {bad} "
                    f"(u_min={lo.tolist()}, u_max={hi.tolist()})"
                )
            lower.append(np.broadcast_to(lo, (ph.num_steps, m)))
            upper.append(np.broadcast_to(hi, (ph.num_steps, m)))
        object.__setattr__(self, "_lower", np.concatenate(lower))
        object.__setattr__(self, "_upper", np.concatenate(upper))

    @property
    def constrained(self) -> bool:
        """Whether any phase or the final state has a constraint (beyond the box on u)."""
        return (self.terminal_equality is not None or self.terminal_inequality is not None
                or any(getattr(ph, f) is not None for ph in self.phases for f in CONSTRAINT_FIELDS))

    # --- static layout -----------------------------------------------------------------
    @property
    def num_phases(self) -> int:
        return len(self.phases)

    @property
    def steps(self) -> tuple:
        """N_j of every phase."""
        return tuple(ph.num_steps for ph in self.phases)

    @property
    def num_steps(self) -> int:
        """N = sum_j N_j."""
        return sum(self.steps)

    @property
    def offsets(self) -> tuple:
        """Index of the first step of each phase in the flat (N, ...) arrays."""
        return tuple(int(o) for o in np.concatenate([[0], np.cumsum(self.steps)[:-1]]))

    @property
    def switch_steps(self) -> np.ndarray:
        """Index of the last step of each phase j < K, the step that ends at its switch,
        shape (K,)."""
        return np.asarray(self.offsets[1:], np.int64) - 1

    @property
    def lower(self) -> np.ndarray:
        """Per-step lower control bounds, shape (N, m)."""
        return self._lower

    @property
    def upper(self) -> np.ndarray:
        """Per-step upper control bounds, shape (N, m)."""
        return self._upper

    @property
    def phase_of_step(self) -> np.ndarray:
        """Phase index of every step, shape (N,)."""
        return np.repeat(np.arange(self.num_phases), self.steps)

    def phase_slice(self, j: int) -> slice:
        o = self.offsets[j]
        return slice(o, o + self.steps[j])

    def switching_times(self, durations) -> np.ndarray:
        """T_0 .. T_K: the end time of each phase (T_K = T_f) (4.31)-(4.32)."""
        return np.cumsum(np.asarray(durations, dtype=np.float64))

    def time_grid(self, durations) -> np.ndarray:
        """Time (s) at the start of every step and at the end, shape (N + 1,): :func:`time_grid`
        of this problem's steps."""
        return time_grid(self.steps, durations)


def require_problem(value: object, name: str = "problem") -> HybridProblem:
    """``value`` if it is a :class:`HybridProblem`, else an :class:`ArgumentTypeError` naming ``name``."""
    if not isinstance(value, HybridProblem):
        raise ArgumentTypeError(f"{name} must be a HybridProblem, got {type(value).__name__}")
    return value


def single_phase_problem(
    dynamics: Callable,
    num_steps: int,
    running_cost: Callable,
    terminal_cost: Callable,
    state_dim: int,
    control_dim: int,
    u_min: ArrayLike = -np.inf,
    u_max: ArrayLike = np.inf,
    integrator: Callable = euler,
) -> HybridProblem:
    """Shorthand for the common one-phase case."""
    phase = Phase(dynamics, num_steps, running_cost, u_min, u_max)
    return HybridProblem((phase,), terminal_cost, state_dim, control_dim, integrator=integrator)


def time_grid(steps: Sequence[int], durations: ArrayLike) -> np.ndarray:
    """Times (s) of the N+1 state nodes of a plan whose phases have ``steps`` steps and
    ``durations`` seconds: within phase j the nodes are T_0 + ... + T_{j-1} + k T_j / N_j;
    the last node is at the total duration. (At a switch the node holds the
    post-transition state, at the switching time.)"""
    durations = np.atleast_1d(np.asarray(durations, np.float64))
    steps = [int(n) for n in steps]
    if len(steps) != durations.shape[0]:
        raise ValueError(f"time_grid: {len(steps)} phases in steps but {durations.shape[0]} durations")
    starts = np.concatenate([[0.0], np.cumsum(durations)])
    t = [starts[j] + np.arange(n) * durations[j] / n for j, n in enumerate(steps)]
    return np.concatenate(t + [starts[-1:]])
