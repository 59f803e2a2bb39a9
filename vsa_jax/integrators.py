"""Time discretisation of x' = f(x, u, params) : explicit Euler (2.17), RK4, semi-implicit Euler
(with unit quaternions for 3D orientations).

Every integrator is a hashable callable ``step(f, x, u, dt, params) -> x_next`` so that
it can sit in a frozen (static) options object without triggering recompiles. ``dt`` is
always an argument (a traced value), never closed over: that keeps d x_next / d dt
available for temporal optimisation.
"""

from __future__ import annotations

import dataclasses
import operator
from collections.abc import Callable

import jax.numpy as jnp

from .arraytypes import Array, ArrayLike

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

    Orientations. ``quaternion_index`` holds pairs ``(i, j)``: ``x[i:i + 4]`` is a unit
    quaternion (w, x, y, z) and ``x[j:j + 3]`` its angular velocity in the rotated (local,
    body) frame. After the velocity update the quaternion is advanced on the sphere by
    :func:`quaternion_integrate`, q+ = normalize(q ⊗ exp(dt ω+ / 2)) with ω+ the updated
    angular velocity: MuJoCo's Euler integrator (``mj_integratePos``) for ball and free
    joints when the model has no joint damping to treat implicitly. The four entries of
    ``f`` at ``x[i:i + 4]`` are not used by this step (a model returns its quaternion rate
    there, see :func:`quaternion_rate`, so that :class:`Euler` and :class:`RK4` can step it
    too, leaving the quaternion's norm to drift). Without ``quaternion_index`` (the
    default ``()``) the step is the plain symplectic Euler above.

    Raises:
        ValueError: index tuples of different lengths, or a quaternion block that is not a
            pair of non-negative ints or overlaps a position index or another block.
    """

    position_index: tuple[int, ...]
    velocity_index: tuple[int, ...]
    quaternion_index: tuple[tuple[int, int], ...] = ()

    def __post_init__(self):
        if len(self.position_index) != len(self.velocity_index):
            raise ValueError("position_index and velocity_index must have the same length")
        try:
            blocks = tuple((operator.index(i), operator.index(j)) for i, j in self.quaternion_index)
        except (TypeError, ValueError) as err:
            raise ValueError(f"quaternion_index must be a tuple of (quaternion start, angular velocity start) "
                             f"int pairs, got {self.quaternion_index!r}") from err
        taken = set(self.position_index)
        for i, j in blocks:
            if i < 0 or j < 0:
                raise ValueError(f"quaternion_index: the block ({i}, {j}) has a negative index")
            quaternion = set(range(i, i + 4))
            if quaternion & taken:
                raise ValueError(f"quaternion_index: the quaternion x[{i}:{i + 4}] overlaps a position index "
                                 f"or another quaternion ({sorted(quaternion & taken)})")
            taken |= quaternion
        # Stored as tuples of ints so that equal integrators hash equally.
        object.__setattr__(self, "quaternion_index", blocks)

    def __call__(self, f: Dynamics, x, u, dt, params):
        x_next = x + dt * f(x, u, params)
        # Built from static slices, not a scatter ``x_next.at[pos].set(...)``: XLA:CPU can
        # compile a solver scan step into one kernel only if it holds no scatter.
        velocity_of = dict(zip(self.position_index, self.velocity_index))
        rotation_of = dict(self.quaternion_index)
        parts, i = [], 0
        while i < x.shape[0]:
            if i in rotation_of:
                j = rotation_of[i]
                parts.append(quaternion_integrate(x[i:i + 4], x_next[j:j + 3], dt))
                i += 4
                continue
            parts.append(x[i:i + 1] + dt * x_next[velocity_of[i]:velocity_of[i] + 1] if i in velocity_of
                         else x_next[i:i + 1])
            i += 1
        return jnp.concatenate(parts)


def quaternion_multiply(a: ArrayLike, b: ArrayLike) -> Array:
    """The Hamilton product a ⊗ b of quaternions (w, x, y, z), shape (4,)."""
    a, b = jnp.asarray(a), jnp.asarray(b)
    aw, av = a[0], a[1:]
    bw, bv = b[0], b[1:]
    return jnp.concatenate([jnp.reshape(aw * bw - av @ bv, (1,)), aw * bv + bw * av + jnp.cross(av, bv)])


def quaternion_rate(q: ArrayLike, omega: ArrayLike) -> Array:
    """dq/dt = q ⊗ (0, ω) / 2 of a quaternion q (4,) turning at the angular velocity ω (3,)
    in its rotated (local) frame: MuJoCo's convention for ball and free joints."""
    q, omega = jnp.asarray(q), jnp.asarray(omega)
    return 0.5 * quaternion_multiply(q, jnp.concatenate([jnp.zeros(1, dtype=jnp.result_type(q, omega)), omega]))


# |v|^2 below which exp(v) uses its Taylor series: the neglected terms are ~|v|^6/720 < 1e-26.
_SMALL_ANGLE_SQ = 1e-8


def quaternion_exp(v: ArrayLike) -> Array:
    """exp((0, v)) = (cos|v|, sin|v| v / |v|) for v (3,), a unit quaternion.

    Smooth at v = 0, its derivatives included: below |v| = 1e-4 it is the Taylor series
    in |v|^2, and the square root of the other branch never sees a zero (the double
    ``where`` keeps a NaN out of the gradient).
    """
    v = jnp.asarray(v)
    nn = v @ v
    small = nn < _SMALL_ANGLE_SQ
    n = jnp.sqrt(jnp.where(small, 1.0, nn))
    cos = jnp.where(small, 1.0 - nn / 2.0 + nn * nn / 24.0, jnp.cos(n))
    sinc = jnp.where(small, 1.0 - nn / 6.0 + nn * nn / 120.0, jnp.sin(n) / n)
    return jnp.concatenate([jnp.reshape(cos, (1,)), sinc * v])


def quaternion_integrate(q: ArrayLike, omega: ArrayLike, dt: ArrayLike) -> Array:
    """normalize(q ⊗ exp(dt ω / 2)): the unit quaternion q (4,) turned for dt at the constant
    local angular velocity ω (3,) (MuJoCo's ``mju_quatIntegrate``). The result has unit norm
    whatever the norm of q (exp gives a unit quaternion, so this is normalize(q) ⊗ exp)."""
    turned = quaternion_multiply(q, quaternion_exp(0.5 * dt * jnp.asarray(omega)))
    return turned / jnp.sqrt(turned @ turned)


euler = Euler()
rk4 = RK4()
