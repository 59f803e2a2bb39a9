"""Time discretisation of x' = f(x, u, params) : explicit Euler (2.17), RK4, semi-implicit Euler.

Every integrator is a hashable callable ``step(f, x, u, dt, params) -> x_next`` so that
it can sit in a frozen (static) options object without triggering recompiles. ``dt`` is
always an argument (a traced value), never closed over: that keeps d x_next / d dt
available for temporal optimisation.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax.numpy as jnp

Dynamics = Callable  # f(x, u, params) -> xdot


@dataclasses.dataclass(frozen=True)
class Euler:
    """Explicit Euler x_{k+1} = x_k + dt f(x_k, u_k) (2.17), the thesis' default."""

    def __call__(self, f: Dynamics, x, u, dt, params):
        return x + dt * f(x, u, params)


@dataclasses.dataclass(frozen=True)
class RK4:
    """Classical fourth-order Runge-Kutta with u held constant over the step."""

    def __call__(self, f: Dynamics, x, u, dt, params):
        k1 = f(x, u, params)
        k2 = f(x + 0.5 * dt * k1, u, params)
        k3 = f(x + 0.5 * dt * k2, u, params)
        k4 = f(x + dt * k3, u, params)
        return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


@dataclasses.dataclass(frozen=True)
class SemiImplicitEuler:
    """Symplectic Euler for mechanical states: v+ = v + a dt, then q+ = q + v+ dt.

    ``position_index[i]`` is integrated with the *updated* ``velocity_index[i]``; every
    other state (motor states, for instance) gets an explicit Euler step. The indices are
    static tuples, so the integrator stays hashable.
    """

    position_index: tuple[int, ...]
    velocity_index: tuple[int, ...]

    def __post_init__(self):
        if len(self.position_index) != len(self.velocity_index):
            raise ValueError("position_index and velocity_index must have the same length")

    def __call__(self, f: Dynamics, x, u, dt, params):
        x_next = x + dt * f(x, u, params)
        # Built from static slices, not a scatter ``x_next.at[pos].set(...)``: XLA:CPU can
        # compile a solver scan step into one kernel only if it holds no scatter.
        velocity_of = dict(zip(self.position_index, self.velocity_index))
        parts = [x[i:i + 1] + dt * x_next[velocity_of[i]:velocity_of[i] + 1] if i in velocity_of
                 else x_next[i:i + 1] for i in range(x.shape[0])]
        return jnp.concatenate(parts)


euler = Euler()
rk4 = RK4()
