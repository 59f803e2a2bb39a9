"""Multiple shooting: the node layout of a trajectory and its defects (gaps).

In multiple shooting the states of every node are decision variables next to the
controls. The trajectory need not be a rollout of its controls: each step has a defect
f_k = F(x_k, u_k) - x_next(k) and each switch a transition defect
t_j = Delta_j(x^-_j) - x^+_{j+1}, which the iterations close (``ILQROptions(shooting=
"multiple")``; docs/concepts.md, "Multiple shooting").
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..arraytypes import Array, ArrayLike, PyTree
from ..problem import HybridProblem
from .rollout import phase_dts, phase_step, transition_of
from .validation import check_trajectory_args

__all__ = ["defects", "end_states", "gaps_of", "max_gap", "next_nodes", "post_nodes"]


def next_nodes(problem: HybridProblem, x: Array, x_pre: Array) -> Array:
    """(N, n): the node each step leads to — x[k + 1] inside a phase, the pre-transition
    state x_pre[j] after the last step of phase j < K, x[N] after the last step."""
    parts = []
    for j in range(problem.num_phases):
        sl = problem.phase_slice(j)
        end = x_pre[j] if j < problem.num_phases - 1 else x[-1]
        parts += [x[sl.start + 1:sl.stop], end[None]]
    return jnp.concatenate(parts)


def post_nodes(problem: HybridProblem, x: Array) -> Array:
    """(K, n): the post-transition states x^+ that start phases 1..K."""
    idx = np.asarray(problem.offsets[1:], dtype=np.int64)
    return x[idx]


def gaps_of(problem: HybridProblem, x: Array, x_pre: Array, u: Array, params: PyTree,
            durations: Array) -> tuple[Array, Array]:
    """:func:`defects` without the argument checks (for use inside the solver's programs)."""
    dts = phase_dts(problem, durations)
    images = []
    for j, phase in enumerate(problem.phases):
        sl = problem.phase_slice(j)
        step = phase_step(problem, phase)
        images.append(jax.vmap(step, in_axes=(0, 0, None, None))(x[sl], u[sl], dts[j], params))
    gaps = jnp.concatenate(images) - next_nodes(problem, x, x_pre)
    t_gaps = []
    for j, phase in enumerate(problem.phases[:-1]):
        t_gaps.append(transition_of(phase)(x_pre[j], params))
    n = problem.state_dim
    transition_gaps = (jnp.stack(t_gaps) - post_nodes(problem, x) if t_gaps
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
    check_trajectory_args(problem, params, x=x, x_pre=x_pre, u=u, durations=durations)
    return gaps_of(problem, x, x_pre, u, params, durations)


def max_gap(gaps: Array, transition_gaps: Array) -> Array:
    """The largest defect (absolute, any component; 0 when there is none)."""
    return jnp.maximum(jnp.max(jnp.abs(gaps), initial=0.0), jnp.max(jnp.abs(transition_gaps), initial=0.0))


@functools.partial(jax.jit, static_argnums=0)
def end_states(problem: HybridProblem, x: ArrayLike, u: ArrayLike, params: PyTree, durations: ArrayLike) -> Array:
    """(K, n): F_j(x_last, u_last), the state the last step of each phase j < K leads to
    (the derived pre-transition states of a state guess)."""
    dts = phase_dts(problem, durations)
    ends = []
    for j, phase in enumerate(problem.phases[:-1]):
        k = problem.switch_steps[j]
        ends.append(phase_step(problem, phase)(x[k], u[k], dts[j], params))
    return jnp.stack(ends) if ends else jnp.zeros((0, problem.state_dim), x.dtype)
