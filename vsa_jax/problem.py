"""The static structure of a hybrid optimal-control task (SPEC 1.1).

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
from typing import Callable, Optional

import numpy as np

from .integrators import euler


def _as_bounds(value, m: int, name: str) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=np.float64), (m,)).copy()
    if np.any(np.isnan(arr)):
        raise ValueError(f"{name} must not contain NaN")
    arr.setflags(write=False)
    return arr


@dataclasses.dataclass(frozen=True, eq=False)
class Phase:
    """One phase of a hybrid task.

    Args:
        dynamics: ``f(x, u, params) -> xdot``, shapes (n,), (m,) -> (n,).
        num_steps: N_j >= 1, the number of time steps of this phase.
        running_cost: ``r(x, u, params) -> scalar`` cost *rate*; a step costs r dt.
        u_min, u_max: control bounds, shape (m,) or scalars (+-inf for none).
        via_cost: ``psi(x_minus, params) -> scalar`` at the end of the phase (4.9).
        transition: ``Delta(x_minus, params) -> x_plus`` at the end of the phase; None
            means identity (continuous state across the switch).
        name: for reports.

    Identity, not value, decides equality: two phases are the same compiled program only
    if they are the same object, which keeps hashing cheap and well defined.
    """

    dynamics: Callable
    num_steps: int
    running_cost: Callable
    u_min: object = -np.inf
    u_max: object = np.inf
    via_cost: Optional[Callable] = None
    transition: Optional[Callable] = None
    name: str = ""

    def __post_init__(self):
        if not isinstance(self.num_steps, (int, np.integer)) or isinstance(self.num_steps, bool):
            raise ValueError(f"num_steps must be a positive int, got {self.num_steps!r}")
        if self.num_steps < 1:
            raise ValueError(f"num_steps must be a positive int, got {self.num_steps}")
        object.__setattr__(self, "num_steps", int(self.num_steps))


@dataclasses.dataclass(frozen=True, eq=False)
class HybridProblem:
    """A sequence of phases with a terminal cost (SPEC 1.1).

    Args:
        phases: the phases in order; all share the state and control dimensions.
        terminal_cost: ``phi(x_final, params) -> scalar``.
        state_dim, control_dim: n and m.
        duration_cost: optional ``c(durations, params) -> scalar`` (time costs, e.g.
            w_T * T_1 on a swing-up), durations of shape (K+1,).
        integrator: a hashable ``step(f, x, u, dt, params)`` from
            :mod:`vsa_jax.integrators`; explicit Euler (2.17) by default.
    """

    phases: tuple
    terminal_cost: Callable
    state_dim: int
    control_dim: int
    duration_cost: Optional[Callable] = None
    integrator: Callable = euler

    def __post_init__(self):
        phases = tuple(self.phases)
        if not phases:
            raise ValueError("phases must hold at least one Phase")
        for j, ph in enumerate(phases):
            if not isinstance(ph, Phase):
                raise ValueError(f"phases[{j}] is not a Phase")
        if phases[-1].transition is not None:
            raise ValueError("the last phase cannot have a transition: it ends with terminal_cost")
        object.__setattr__(self, "phases", phases)
        for name in ("state_dim", "control_dim"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        m = self.control_dim
        lower, upper = [], []
        for j, ph in enumerate(phases):
            lo = _as_bounds(ph.u_min, m, f"phases[{j}].u_min")
            hi = _as_bounds(ph.u_max, m, f"phases[{j}].u_max")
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
        """Time at the start of every step and at the end, shape (N + 1,)."""
        d = np.asarray(durations, dtype=np.float64)
        dts = np.repeat(d / np.asarray(self.steps), self.steps)
        return np.concatenate([[0.0], np.cumsum(dts)])


def single_phase_problem(
    dynamics: Callable,
    num_steps: int,
    running_cost: Callable,
    terminal_cost: Callable,
    state_dim: int,
    control_dim: int,
    u_min=-np.inf,
    u_max=np.inf,
    integrator: Callable = euler,
) -> HybridProblem:
    """Shorthand for the common one-phase case."""
    phase = Phase(dynamics, num_steps, running_cost, u_min, u_max)
    return HybridProblem((phase,), terminal_cost, state_dim, control_dim, integrator=integrator)
