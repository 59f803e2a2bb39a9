"""Path, via and terminal constraints and their augmented-Lagrangian terms.

A constrained hybrid problem adds to the composite cost J (4.9)

- path constraints of phase j: h_j(x_k, u_k) = 0 and g_j(x_k, u_k) <= 0 at every step k of
  the phase (``Phase.equality``, ``Phase.inequality``);
- via constraints at the end of phase j, on the state where the via cost sits (the
  pre-transition state x^-_j; for the last phase the final state):
  ``Phase.via_equality``, ``Phase.via_inequality``;
- terminal constraints on x_N: ``HybridProblem.terminal_equality``,
  ``HybridProblem.terminal_inequality``.

The box on u keeps its own treatment (the backward pass's box QP). Every other
constraint has a multiplier, lambda for an equality and mu >= 0 for an inequality, laid out
as :class:`Multipliers` (one per step for path constraints: the discrete constraint at step
k has its own multiplier, not a rate). The Lagrangian is

    L = J + sum lambda' h + sum mu' g.

The solver (:mod:`.augmented_lagrangian`) minimises, for fixed multipliers and a penalty
rho > 0, the augmented Lagrangian (the Powell-Hestenes-Rockafellar form)

    J + sum [lambda' h + rho/2 |h|^2] + sum 1/(2 rho) [|max(0, mu + rho g)|^2 - |mu|^2],

whose gradient is that of L at the updated multipliers lambda + rho h and
max(0, mu + rho g) (:func:`update_multipliers`). Each term is a function of one step (or
one node), so the iLQR machinery sees an unconstrained problem with extra stage costs
(:class:`Penalty` is threaded through the rollout, the linearisation and the line search).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..arraytypes import Array, PyTree
from ..problem import HybridProblem

__all__ = ["Multipliers", "Penalty", "complementarity", "constraint_values", "largest", "max_violation",
           "node_penalty", "pairing", "path_penalty", "update_multipliers", "zero_multipliers"]


class Multipliers(NamedTuple):
    """Multipliers of a problem's constraints, or the constraint values in the same layout.

    ``equality`` and ``inequality``: one entry per phase, an (N_j, q_j) array (one row per
    step) or None where the phase has no such constraint. ``via_equality`` and
    ``via_inequality``: one entry per phase, a (q,) array or None. ``terminal_equality``
    and ``terminal_inequality``: a (q,) array or None. Inequality multipliers are >= 0.
    """

    equality: tuple
    inequality: tuple
    via_equality: tuple
    via_inequality: tuple
    terminal_equality: Array | None = None
    terminal_inequality: Array | None = None


class Penalty(NamedTuple):
    """The fixed data of one augmented-Lagrangian subproblem: the multiplier estimates and
    the penalty parameter rho (a scalar)."""

    multipliers: Multipliers
    rho: Array


def _eq_term(h: Array, lam: Array, rho: Array) -> Array:
    return jnp.dot(lam, h) + 0.5 * rho * jnp.dot(h, h)


def _ineq_term(g: Array, mu: Array, rho: Array) -> Array:
    shifted = jnp.maximum(mu + rho * g, 0.0)
    return (jnp.dot(shifted, shifted) - jnp.dot(mu, mu)) / (2.0 * rho)


def path_penalty(problem: HybridProblem, j: int, x: Array, u: Array, params: PyTree, lam: Array | None,
                 mu: Array | None, rho: Array) -> Array:
    """The augmented-Lagrangian term of phase j's path constraints at one step, with that
    step's multipliers ``lam`` (q,) and ``mu`` (r,) (None where the phase has none)."""
    phase = problem.phases[j]
    out = jnp.zeros((), x.dtype)
    if phase.equality is not None:
        out = out + _eq_term(phase.equality(x, u, params), lam, rho)
    if phase.inequality is not None:
        out = out + _ineq_term(phase.inequality(x, u, params), mu, rho)
    return out


def node_penalty(problem: HybridProblem, j: int, x: Array, params: PyTree, penalty: Penalty,
                 terminal: bool = False) -> Array:
    """The augmented-Lagrangian term of the constraints on the state ending phase j (its
    via constraints and, with ``terminal``, the terminal ones)."""
    phase, m, rho = problem.phases[j], penalty.multipliers, penalty.rho
    out = jnp.zeros((), x.dtype)
    if phase.via_equality is not None:
        out = out + _eq_term(phase.via_equality(x, params), m.via_equality[j], rho)
    if phase.via_inequality is not None:
        out = out + _ineq_term(phase.via_inequality(x, params), m.via_inequality[j], rho)
    if terminal and problem.terminal_equality is not None:
        out = out + _eq_term(problem.terminal_equality(x, params), m.terminal_equality, rho)
    if terminal and problem.terminal_inequality is not None:
        out = out + _ineq_term(problem.terminal_inequality(x, params), m.terminal_inequality, rho)
    return out


def constraint_values(problem: HybridProblem, x: Array, x_pre: Array, u: Array, params: PyTree) -> Multipliers:
    """Every constraint function evaluated along the trajectory, in the layout of
    :class:`Multipliers`."""
    eq, ineq, v_eq, v_ineq = [], [], [], []
    last = problem.num_phases - 1
    for j, phase in enumerate(problem.phases):
        sl = problem.phase_slice(j)
        along = lambda fn: None if fn is None else jax.vmap(fn, in_axes=(0, 0, None))(x[sl], u[sl], params)  # noqa: E731
        eq.append(along(phase.equality))
        ineq.append(along(phase.inequality))
        end = x[-1] if j == last else x_pre[j]
        v_eq.append(None if phase.via_equality is None else phase.via_equality(end, params))
        v_ineq.append(None if phase.via_inequality is None else phase.via_inequality(end, params))
    t_eq = None if problem.terminal_equality is None else problem.terminal_equality(x[-1], params)
    t_ineq = None if problem.terminal_inequality is None else problem.terminal_inequality(x[-1], params)
    return Multipliers(tuple(eq), tuple(ineq), tuple(v_eq), tuple(v_ineq), t_eq, t_ineq)


def _kinds(tree: Multipliers) -> tuple[list, list]:
    """(equality leaves, inequality leaves) of a :class:`Multipliers`-shaped tree."""
    eqs = [*tree.equality, *tree.via_equality, tree.terminal_equality]
    ineqs = [*tree.inequality, *tree.via_inequality, tree.terminal_inequality]
    return [a for a in eqs if a is not None], [a for a in ineqs if a is not None]


def zero_multipliers(problem: HybridProblem, params: PyTree, dtype: jnp.dtype = jnp.float64) -> Multipliers:
    """Zero multipliers for every constraint of ``problem`` (shapes from tracing the
    constraint functions, nothing is evaluated)."""
    n, m, N, K1 = problem.state_dim, problem.control_dim, problem.num_steps, problem.num_phases
    x = jnp.zeros((N + 1, n), dtype)
    shapes = jax.eval_shape(lambda p: constraint_values(problem, x, jnp.zeros((K1 - 1, n), dtype),
                                                        jnp.zeros((N, m), dtype), p), params)
    return jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, dtype), shapes)


def update_multipliers(values: Multipliers, penalty: Penalty) -> Multipliers:
    """The first-order multiplier update lambda + rho h, max(0, mu + rho g)."""
    rho = penalty.rho

    def update(group, vals, mults):
        if group in ("equality", "via_equality", "terminal_equality"):
            return jax.tree_util.tree_map(lambda h, lam: lam + rho * h, vals, mults)
        return jax.tree_util.tree_map(lambda g, mu: jnp.maximum(mu + rho * g, 0.0), vals, mults)

    return Multipliers(*(update(f, getattr(values, f), getattr(penalty.multipliers, f)) for f in Multipliers._fields))


def max_violation(values: Multipliers) -> Array:
    """The largest |h| and max(g, 0) (0 for a problem without constraints)."""
    eqs, ineqs = _kinds(values)
    parts = [jnp.max(jnp.abs(h), initial=0.0) for h in eqs] + [jnp.max(g, initial=0.0) for g in ineqs]
    return jnp.max(jnp.stack(parts), initial=0.0) if parts else jnp.zeros(())


def pairing(multipliers: Multipliers, values: Multipliers) -> Array:
    """sum lambda' h + sum mu' g: the constraint part of the Lagrangian (a scalar)."""
    return sum((jnp.vdot(a, b) for a, b in zip(jax.tree_util.tree_leaves(multipliers),
                                              jax.tree_util.tree_leaves(values))), jnp.zeros(()))


def largest(tree: Multipliers) -> Array:
    """The largest absolute entry of a :class:`Multipliers`-shaped tree (0 if empty)."""
    parts = [jnp.max(jnp.abs(a), initial=0.0) for a in jax.tree_util.tree_leaves(tree)]
    return jnp.max(jnp.stack(parts), initial=0.0) if parts else jnp.zeros(())


def complementarity(values: Multipliers, multipliers: Multipliers) -> Array:
    """The largest |min(mu, -g)| over the inequalities: zero when every constraint with a
    positive multiplier holds with equality and every strictly satisfied one has mu = 0."""
    _, gs = _kinds(values)
    _, mus = _kinds(multipliers)
    parts = [jnp.max(jnp.abs(jnp.minimum(mu, -g)), initial=0.0) for g, mu in zip(gs, mus)]
    return jnp.max(jnp.stack(parts), initial=0.0) if parts else jnp.zeros(())
