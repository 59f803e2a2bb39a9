"""General constraints of the hybrid iLQR against independent references.

- linear-quadratic problems with path, via-point and terminal equalities: the dense KKT
  solution (NumPy, the states eliminated by the linear rollout), in single and multiple
  shooting, controls, states and multipliers;
- a small LQ problem with a path inequality on every step: the solution found by
  enumerating all active sets, multipliers of active and inactive constraints;
- contradictory constraints: ``Status.INFEASIBLE``, never ``CONVERGED``;
- a convex three-phase problem with non-identity linear transitions and every kind of
  constraint, alone and all together: the KKT conditions, checked with the solver's own
  multipliers on a rollout of this file's own;
- wrong constraint functions: errors that name them.

Conventions (the interface of the constraint fields of ``Phase`` and ``HybridProblem``):
the Lagrangian is L = J + sum lambda' h + sum mu' g with mu >= 0 for g <= 0, and the
multiplier of a path constraint belongs to the discrete constraint h(x_k, u_k) = 0 of
step k (it is not scaled by dt). Every reference checks its own KKT conditions.
"""

import itertools
import re
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsa_jax import HybridProblem, ILQROptions, Phase, ProblemFunctionError, Status, solve

N_X, N_U = 2, 1
PHASE_FIELDS = ("equality", "inequality", "via_equality", "via_inequality")
TERMINAL_FIELDS = ("terminal_equality", "terminal_inequality")
ALL_FIELDS = PHASE_FIELDS + TERMINAL_FIELDS
EQUALITY_FIELDS = ("equality", "via_equality", "terminal_equality")
TIGHT = dict(tol=1e-10, constraint_tol=1e-10, max_iter=500)


class _Multipliers(NamedTuple):
    """Reference multipliers, laid out like ``Solution.multipliers``."""

    equality: tuple
    inequality: tuple
    via_equality: tuple
    via_inequality: tuple
    terminal_equality: object = None
    terminal_inequality: object = None


# --------------------------------------------------------------------------------------
# This file's own rollout, constraint values and Lagrangian (independent of the solver)
# --------------------------------------------------------------------------------------


def _offsets(problem):
    return np.concatenate([[0], np.cumsum([ph.num_steps for ph in problem.phases])]).astype(np.int64)


def _rollout(problem, x0, u, durations, params):
    """Explicit-Euler rollout of controls u (N, m): (x (N+1, n), x_pre (K, n), J), with the
    layout of ``Solution`` (post-transition states at phase starts)."""
    off = _offsets(problem)
    x = jnp.asarray(x0, jnp.float64)
    u = jnp.asarray(u, jnp.float64)
    xs, x_pre = [], []
    J = jnp.zeros((), jnp.float64)
    last = len(problem.phases) - 1
    for j, ph in enumerate(problem.phases):
        dt = float(durations[j]) / float(ph.num_steps)

        def step(carry, u_k, ph=ph, dt=dt):
            x_k, c = carry
            return (x_k + dt * ph.dynamics(x_k, u_k, params), c + dt * ph.running_cost(x_k, u_k, params)), x_k

        (x, J), x_phase = jax.lax.scan(step, (x, J), u[int(off[j]):int(off[j + 1])])
        xs.append(x_phase)
        if ph.via_cost is not None:
            J = J + ph.via_cost(x, params)
        if j < last:
            x_pre.append(x)
            if ph.transition is not None:
                x = ph.transition(x, params)
    xs.append(x[None])
    J = J + problem.terminal_cost(x, params)
    x_pre = jnp.stack(x_pre) if x_pre else jnp.zeros((0, x.shape[0]), jnp.float64)
    return jnp.concatenate(xs), x_pre, J


def _constraint_values(problem, x, x_pre, u, params):
    """{field: values} laid out like ``Solution.multipliers`` (per phase (N_j, q) path
    values and (q,) via values or None; (q,) terminal values or None)."""
    off = _offsets(problem)
    x, x_pre, u = (jnp.asarray(a, jnp.float64) for a in (x, x_pre, u))
    last = len(problem.phases) - 1
    out = {f: [] for f in PHASE_FIELDS}
    for j, ph in enumerate(problem.phases):
        sl = slice(int(off[j]), int(off[j + 1]))
        x_end = x_pre[j] if j < last else x[-1]
        for f in ("equality", "inequality"):
            fn = getattr(ph, f)
            out[f].append(None if fn is None else jax.vmap(fn, in_axes=(0, 0, None))(x[sl], u[sl], params))
        for f in ("via_equality", "via_inequality"):
            fn = getattr(ph, f)
            out[f].append(None if fn is None else fn(x_end, params))
    out = {f: tuple(v) for f, v in out.items()}
    for f in TERMINAL_FIELDS:
        fn = getattr(problem, f)
        out[f] = None if fn is None else fn(x[-1], params)
    return out


def _pairs(values, mult):
    """[(field, where, value, multiplier)] for every constraint the problem has. The
    multipliers must exist exactly where constraints do, with the constraints' shapes."""
    out = []
    for f in ALL_FIELDS:
        v, m = values[f], getattr(mult, f)
        if f in PHASE_FIELDS:
            assert isinstance(m, tuple) and len(m) == len(v), f"multipliers.{f}: one entry per phase"
            items = [(f"phases[{j}].{f}", vj, mj) for j, (vj, mj) in enumerate(zip(v, m))]
        else:
            items = [(f, v, m)]
        for where, vj, mj in items:
            if vj is None:
                assert mj is None, f"{where}: no constraint, but a multiplier"
            else:
                assert mj is not None, f"{where}: a constraint without a multiplier"
                assert np.shape(mj) == np.shape(vj), f"{where}: multiplier shape {np.shape(mj)} != {np.shape(vj)}"
                out.append((f, where, vj, jnp.asarray(mj, jnp.float64)))
    return out


def _violation(values):
    """max |h| and max(g, 0) over all constraint values."""
    worst = 0.0
    for f in ALL_FIELDS:
        items = values[f] if f in PHASE_FIELDS else (values[f],)
        for v in items:
            if v is None:
                continue
            v = np.asarray(v)
            worst = max(worst, float(np.max(np.abs(v) if f in EQUALITY_FIELDS else np.maximum(v, 0.0))))
    return worst


def _lagrangian(problem, x0, u, durations, params, mult):
    x, x_pre, J = _rollout(problem, x0, u, durations, params)
    values = _constraint_values(problem, x, x_pre, u, params)
    return J + sum(jnp.sum(m * v) for _, _, v, m in _pairs(values, mult))


def _gradients(problem, x0, u, durations, params, mult):
    """(dL/du, dJ/du), both (N, m), with this file's rollout (one compiled program)."""

    @jax.jit
    def both(w, mult):
        gL = jax.grad(lambda v: _lagrangian(problem, x0, v, durations, params, mult))(w)
        gJ = jax.grad(lambda v: _rollout(problem, x0, v, durations, params)[2])(w)
        return gL, gJ

    gL, gJ = both(jnp.asarray(u, jnp.float64), mult)
    return np.asarray(gL), np.asarray(gJ)


def _affine_columns(fn, nvar):
    """(value at 0, matrix) of an affine map of R^nvar (exact, from basis vectors)."""
    v0 = fn(np.zeros(nvar))
    return v0, np.stack([fn(e) - v0 for e in np.eye(nvar)], axis=1)


def _kkt_solve(H, g, E, e0):
    """min 1/2 u'H u + g'u s.t. E u + e0 = 0: (u, lam), L = J + lam'(E u + e0)."""
    nv, nc = H.shape[0], E.shape[0]
    kkt = np.block([[H, E.T], [E, np.zeros((nc, nc))]])
    z = np.linalg.solve(kkt, np.concatenate([-g, -e0]))
    u, lam = z[:nv], z[nv:]
    scale = np.max(np.abs(g)) + np.max(np.abs(H)) * np.max(np.abs(u))
    assert np.max(np.abs(H @ u + g + E.T @ lam)) <= 1e-12 * scale
    assert np.max(np.abs(E @ u + e0), initial=0.0) <= 1e-12 * (1.0 + np.max(np.abs(e0), initial=0.0))
    return u, lam


def _double_integrator(x, u, p):
    return jnp.stack([x[1], u[0]])


def _quadratic(M, r0):
    """(H, g) of J = |M u + r0|^2 = 1/2 u'H u + g'u + const: H = 2 M'M, g = 2 M'r0."""
    return 2.0 * M.T @ M, 2.0 * M.T @ r0


# --------------------------------------------------------------------------------------
# 1, 2. Equality-constrained LQ problem against its dense KKT solution
# --------------------------------------------------------------------------------------

A_DI = np.array([[0.0, 1.0], [0.0, 0.0]])
B_DI = np.array([[0.0], [1.0]])

LQ = dict(
    steps=(8, 4, 8), durations=np.array([0.8, 0.4, 0.8]), x0=np.array([0.0, 0.0]),
    Q=np.diag([0.5, 0.1]), R=np.array([[0.2]]),
    xr=np.array([[0.2, 0.0], [0.6, 0.0], [1.0, 0.0]]),  # running-cost reference of each phase
    W=1.0, v_via=0.5,  # via cost W (x[1] - v_via)^2 at the end of phase 0
    G0=np.array([[1.0, 0.0], [0.2, 0.9]]),  # transition after phase 0 (after phase 1: identity)
    via_C=np.array([[1.0, 0.0]]), via_d=np.array([0.5]),  # phase 0: via equality C x^-_0 - d = 0
    path_C=np.array([[0.0, 0.5]]), path_D=np.array([[1.0]]), path_c=np.array([0.3]),  # phase 1: C x + D u - c = 0
    P=2.0 * np.eye(2), xT=np.array([1.2, 0.1]),  # terminal cost (x - xT)' P (x - xT)
    target=np.array([1.0, 0.0]),  # terminal equality x_N - target = 0
)


def _lq_problem(d):
    Q, R, P = (jnp.asarray(d[k]) for k in ("Q", "R", "P"))

    def f(x, u, p):
        return jnp.asarray(A_DI) @ x + jnp.asarray(B_DI) @ u

    def running(j):
        def r(x, u, p):
            e = x - d["xr"][j]
            return e @ Q @ e + u @ R @ u
        return r

    phases = (
        Phase(f, d["steps"][0], running(0), via_cost=lambda x, p: d["W"] * (x[1] - d["v_via"]) ** 2,
              transition=lambda x, p: jnp.asarray(d["G0"]) @ x,
              via_equality=lambda x, p: jnp.asarray(d["via_C"]) @ x - d["via_d"]),
        Phase(f, d["steps"][1], running(1),
              equality=lambda x, u, p: jnp.asarray(d["path_C"]) @ x + jnp.asarray(d["path_D"]) @ u - d["path_c"]),
        Phase(f, d["steps"][2], running(2)),
    )
    terminal = lambda x, p: (x - d["xT"]) @ P @ (x - d["xT"])  # noqa: E731
    return HybridProblem(phases, terminal, N_X, N_U, terminal_equality=lambda x, p: x - d["target"])


def _lq_numpy(d, u_flat):
    """Plain-NumPy rollout: (x, x_pre, cost residual r with J = |r|^2, equality values in the
    order via (1), path (N_1), terminal (2))."""
    u = u_flat.reshape(-1, N_U)
    x = d["x0"].copy()
    xs, x_pre, res, con = [], [], [], []
    k = 0
    for j, n_j in enumerate(d["steps"]):
        dt = d["durations"][j] / n_j
        for _ in range(n_j):
            xs.append(x)
            res.append(np.sqrt(dt) * np.sqrt(d["Q"]) @ (x - d["xr"][j]))
            res.append(np.sqrt(dt) * np.sqrt(d["R"]) @ u[k])
            if j == 1:
                con.append(d["path_C"] @ x + d["path_D"] @ u[k] - d["path_c"])
            x = x + dt * (A_DI @ x + B_DI @ u[k])
            k += 1
        if j == 0:
            res.append(np.sqrt(d["W"]) * (x[1:] - d["v_via"]))
            con.append(d["via_C"] @ x - d["via_d"])
            x_pre.append(x)
            x = d["G0"] @ x
        elif j == 1:
            x_pre.append(x)
    xs.append(x)
    res.append(np.sqrt(d["P"]) @ (x - d["xT"]))
    con.append(x - d["target"])
    return np.stack(xs), np.stack(x_pre), np.concatenate(res), np.concatenate(con)


def _lq_reference(d, problem):
    """The dense KKT solution (u (N, 1), x, x_pre, J, reference multipliers), checked
    against its own KKT conditions on this file's jax rollout of ``problem``."""
    nvar = sum(d["steps"]) * N_U
    r0, M = _affine_columns(lambda w: _lq_numpy(d, w)[2], nvar)
    c0, E = _affine_columns(lambda w: _lq_numpy(d, w)[3], nvar)
    u, lam = _kkt_solve(*_quadratic(M, r0), E, c0)
    x, x_pre, res, _ = _lq_numpy(d, u)
    n1 = d["steps"][1]
    mult = _Multipliers(
        equality=(None, lam[1:1 + n1].reshape(n1, 1), None), inequality=(None, None, None),
        via_equality=(lam[:1], None, None), via_inequality=(None, None, None),
        terminal_equality=lam[1 + n1:])
    u = u.reshape(-1, N_U)
    # The reference against the problem as the solver sees it (this file's jax rollout).
    xj, x_prej, Jj = _rollout(problem, d["x0"], jnp.asarray(u), d["durations"], {})
    np.testing.assert_allclose(np.asarray(xj), x, atol=1e-13)
    np.testing.assert_allclose(np.asarray(x_prej), x_pre, atol=1e-13)
    np.testing.assert_allclose(float(Jj), res @ res, rtol=1e-13)
    assert _violation(_constraint_values(problem, xj, x_prej, jnp.asarray(u), {})) <= 1e-12
    gL, gJ = _gradients(problem, d["x0"], u, d["durations"], {}, mult)
    assert np.max(np.abs(gJ)) > 1e-2  # the constraints matter
    assert np.max(np.abs(gL)) <= 1e-11 * np.max(np.abs(gJ))
    return u, x, x_pre, float(res @ res), mult


@pytest.mark.parametrize("shooting", ["single", "multiple"])
def test_equality_constrained_lq_matches_dense_kkt_solution(shooting):
    d = LQ
    problem = _lq_problem(d)
    u_ref, x_ref, x_pre_ref, J_ref, m_ref = _lq_reference(d, problem)
    N = problem.num_steps
    sol = solve(problem, d["x0"], np.zeros((N, N_U)), {}, d["durations"],
                options=ILQROptions(**TIGHT, shooting=shooting))
    assert int(sol.status) == Status.CONVERGED
    assert float(sol.constraint_violation) <= 1e-10
    np.testing.assert_allclose(np.asarray(sol.u), u_ref, rtol=1e-8, atol=1e-8 * np.max(np.abs(u_ref)))
    np.testing.assert_allclose(np.asarray(sol.x), x_ref, rtol=1e-8, atol=1e-8 * np.max(np.abs(x_ref)))
    np.testing.assert_allclose(np.asarray(sol.x_pre), x_pre_ref, rtol=1e-8, atol=1e-8 * np.max(np.abs(x_ref)))
    np.testing.assert_allclose(float(sol.cost), J_ref, rtol=1e-9)
    values = _constraint_values(problem, sol.x, sol.x_pre, sol.u, {})
    pairs = {where: m for _, where, _, m in _pairs(values, sol.multipliers)}
    refs = {where: m for _, where, _, m in _pairs(values, m_ref)}
    assert set(pairs) == set(refs) == {"phases[0].via_equality", "phases[1].equality", "terminal_equality"}
    for where, ref in refs.items():
        np.testing.assert_allclose(np.asarray(pairs[where]), np.asarray(ref), rtol=1e-6,
                                   atol=1e-6 * float(jnp.max(jnp.abs(ref))), err_msg=where)
    # The reported violation is that of the returned trajectory.
    assert abs(float(sol.constraint_violation) - _violation(values)) <= 1e-10


# --------------------------------------------------------------------------------------
# 3. A path inequality on every step against the enumeration of all active sets
# --------------------------------------------------------------------------------------

INEQ_STEPS, INEQ_T = 6, 0.6
INEQ_TARGET, INEQ_P, INEQ_R = np.array([1.0, 0.0]), 10.0, 0.1
# g(x, u) = C x + D u - c <= 0 on every step
INEQUALITIES = {
    "control": (np.array([[0.0, 0.0]]), np.array([[1.0]]), np.array([2.0])),
    "mixed": (np.array([[0.0, 0.5]]), np.array([[1.0]]), np.array([2.2])),
    "state": (np.array([[0.0, 1.0]]), np.array([[0.0]]), np.array([1.2])),
}


def _ineq_problem(C, D, c):
    running = lambda x, u, p: INEQ_R * u @ u  # noqa: E731
    terminal = lambda x, p: INEQ_P * jnp.sum((x - INEQ_TARGET) ** 2)  # noqa: E731
    g = lambda x, u, p: jnp.asarray(C) @ x + jnp.asarray(D) @ u - c  # noqa: E731
    return HybridProblem((Phase(_double_integrator, INEQ_STEPS, running, inequality=g),), terminal, N_X, N_U)


def _ineq_numpy(C, D, c, u_flat):
    """(cost residual with J = |r|^2, inequality values (N,))."""
    dt = INEQ_T / INEQ_STEPS
    x = np.zeros(N_X)
    res, con = [], []
    for k in range(INEQ_STEPS):
        res.append(np.sqrt(dt * INEQ_R) * u_flat[k:k + 1])
        con.append(C @ x + D @ u_flat[k:k + 1] - c)
        x = x + dt * (A_DI @ x + B_DI @ u_flat[k:k + 1])
    res.append(np.sqrt(INEQ_P) * (x - INEQ_TARGET))
    return np.concatenate(res), np.concatenate(con)


def _enumerate_active_sets(H, g, G, g0):
    """min 1/2 u'H u + g'u s.t. G u + g0 <= 0 by trying every active set: the one KKT point
    that is primal feasible with non-negative multipliers (unique, strictly complementary)."""
    found = []
    for active in itertools.product((False, True), repeat=G.shape[0]):
        active = np.array(active, dtype=bool)
        E = G[active]
        if E.shape[0] and np.linalg.matrix_rank(E) < E.shape[0]:
            continue  # rows that do not depend on u (the state at step 0) cannot be active
        u, lam = _kkt_solve(H, g, E, g0[active])
        mu = np.zeros(G.shape[0])
        mu[active] = lam
        if np.all(G @ u + g0 <= 1e-12) and np.all(mu >= -1e-12):
            found.append((u, mu, active))
    assert len(found) == 1
    u, mu, active = found[0]
    slack = G @ u + g0
    assert np.all(mu[active] > 1e-3) and np.all(slack[~active] < -1e-3)  # a well-defined active set
    assert 0 < np.sum(active) < G.shape[0]  # some constraints active, some not
    assert np.max(np.abs(H @ u + g + G.T @ mu)) <= 1e-12 * np.max(np.abs(g))
    return u, mu, active


@pytest.mark.parametrize("kind", sorted(INEQUALITIES))
def test_path_inequality_lq_matches_active_set_enumeration(kind):
    C, D, c = INEQUALITIES[kind]
    problem = _ineq_problem(C, D, c)
    r0, M = _affine_columns(lambda w: _ineq_numpy(C, D, c, w)[0], INEQ_STEPS)
    g0, G = _affine_columns(lambda w: _ineq_numpy(C, D, c, w)[1], INEQ_STEPS)
    u_ref, mu_ref, active = _enumerate_active_sets(*_quadratic(M, r0), G, g0)
    u_ref = u_ref.reshape(-1, N_U)
    # The reference is stationary on this file's jax rollout of the problem too.
    mult = _Multipliers((None,), (mu_ref.reshape(-1, 1),), (None,), (None,))
    gL, gJ = _gradients(problem, np.zeros(N_X), u_ref, np.array([INEQ_T]), {}, mult)
    assert np.max(np.abs(gL)) <= 1e-11 * np.max(np.abs(gJ))

    sol = solve(problem, np.zeros(N_X), np.zeros((INEQ_STEPS, N_U)), {}, np.array([INEQ_T]),
                options=ILQROptions(**TIGHT))
    assert int(sol.status) == Status.CONVERGED
    assert float(sol.constraint_violation) <= 1e-10
    np.testing.assert_allclose(np.asarray(sol.u), u_ref, rtol=1e-7, atol=1e-7 * np.max(np.abs(u_ref)))
    m = sol.multipliers
    assert m.equality == (None,) and m.via_equality == (None,) and m.via_inequality == (None,)
    assert m.terminal_equality is None and m.terminal_inequality is None
    mu = np.asarray(m.inequality[0])
    assert mu.shape == (INEQ_STEPS, 1)
    np.testing.assert_allclose(mu[active, 0], mu_ref[active], rtol=1e-6, atol=1e-6 * np.max(mu_ref))
    np.testing.assert_allclose(mu[~active, 0], 0.0, atol=1e-8)
    assert np.all(mu >= 0.0)


# --------------------------------------------------------------------------------------
# 4. Contradictory constraints
# --------------------------------------------------------------------------------------


def test_contradictory_terminal_constraints_are_infeasible():
    problem = HybridProblem(
        (Phase(_double_integrator, 10, lambda x, u, p: 0.1 * u @ u),),
        lambda x, p: jnp.sum(x ** 2), N_X, N_U,
        terminal_equality=lambda x, p: x[:1] - 1.0,  # x_N[0] = 1
        terminal_inequality=lambda x, p: x[:1] - 0.5,  # x_N[0] <= 0.5
    )
    sol = solve(problem, np.zeros(N_X), np.zeros((10, N_U)), {}, np.array([1.0]),
                options=ILQROptions(tol=1e-8, constraint_tol=1e-8, max_iter=500))
    assert int(sol.status) == Status.INFEASIBLE
    assert int(sol.status) != Status.CONVERGED
    # No final state violates both by less than 0.25 (x_N[0] = 0.75).
    assert float(sol.constraint_violation) > 1e-3
    for a in (sol.u, sol.x, sol.x_pre, sol.cost, sol.constraint_violation):
        assert np.all(np.isfinite(np.asarray(a)))
    # The reported violation is that of the returned trajectory.
    reported = _violation(_constraint_values(problem, sol.x, sol.x_pre, sol.u, {}))
    np.testing.assert_allclose(float(sol.constraint_violation), reported, rtol=1e-9)


# --------------------------------------------------------------------------------------
# 5. Every kind of constraint on a convex three-phase problem: the KKT conditions
# --------------------------------------------------------------------------------------

MP_STEPS, MP_DURATIONS = (8, 6, 8), np.array([0.8, 0.6, 1.0])
MP_X0 = np.array([0.0, 0.0])
FLIP = np.diag([1.0, -0.8])  # x^+ = FLIP x^- after phase 0
SHEAR = np.array([[1.0, 0.1], [0.0, 0.9]])  # x^+ = SHEAR x^- after phase 1


def _damped(x, u, p):
    return jnp.stack([x[1], u[0] - 0.2 * x[1]])


# Convex: affine equalities, convex inequalities; each is active at the optimum of the
# problem that has only it, and all of them together are feasible.
MP_CONSTRAINTS = {
    "equality": (1, lambda x, u, p: u[:1] + 0.5 * x[1:] - 0.5),
    "inequality": (2, lambda x, u, p: jnp.stack([u[0] + 0.3 * x[1] - 0.8, -u[0] - 1.5])),
    "via_equality": (0, lambda x, p: x[:1] - 0.5),
    "via_inequality": (1, lambda x, p: jnp.stack([x[0] ** 2 + x[1] ** 2 - 1.0])),
    "terminal_equality": (None, lambda x, p: x[:1] - 1.5),
    "terminal_inequality": (None, lambda x, p: jnp.stack([x[1] - 0.2, -x[1] - 1.0])),
}
ALL_KINDS = tuple(MP_CONSTRAINTS)
MP_BOX = (-6.0, 4.5)  # control bounds of phase 0 where the case has them: both active with ALL_KINDS
# (shooting, constraints, box bounds on phase 0)
MP_CASES = ([("single", (name,), False) for name in MP_CONSTRAINTS]
            + [("single", ALL_KINDS, False), ("multiple", ALL_KINDS, False), ("single", ALL_KINDS, True)])
MP_IDS = [f"{'+'.join(n) if len(n) == 1 else 'all'}-{s}{'-box' if b else ''}" for s, n, b in MP_CASES]


def _mp_problem(names, box=False):
    running = lambda x, u, p: 0.5 * u @ u + 0.1 * x[1] ** 2  # noqa: E731
    kw = [{}, {}, {}]
    top = {}
    for name in names:
        j, fn = MP_CONSTRAINTS[name]
        (top if j is None else kw[j])[name] = fn
    if box:
        kw[0].update(u_min=MP_BOX[0], u_max=MP_BOX[1])
    phases = (
        Phase(_damped, MP_STEPS[0], running, via_cost=lambda x, p: 0.5 * (x[0] - 0.4) ** 2,
              transition=lambda x, p: jnp.asarray(FLIP) @ x, **kw[0]),
        Phase(_damped, MP_STEPS[1], running, transition=lambda x, p: jnp.asarray(SHEAR) @ x, **kw[1]),
        Phase(_damped, MP_STEPS[2], running, **kw[2]),
    )
    terminal = lambda x, p: 5.0 * jnp.sum((x - jnp.array([2.0, 0.5])) ** 2)  # noqa: E731
    return HybridProblem(phases, terminal, N_X, N_U, **top)


@pytest.mark.parametrize("shooting, names, box", MP_CASES, ids=MP_IDS)
def test_every_constraint_kind_satisfies_the_kkt_conditions(shooting, names, box):
    problem = _mp_problem(names, box)
    N = problem.num_steps
    opts = ILQROptions(tol=1e-9, constraint_tol=1e-9, max_iter=500, shooting=shooting)
    sol = solve(problem, MP_X0, np.zeros((N, N_U)), {}, MP_DURATIONS, options=opts)
    assert int(sol.status) == Status.CONVERGED
    assert float(sol.constraint_violation) <= 1e-9
    reported = _constraint_values(problem, sol.x, sol.x_pre, sol.u, {})
    assert _violation(reported) <= 1e-9
    assert abs(float(sol.constraint_violation) - _violation(reported)) <= 1e-10
    # This file's rollout of the returned controls: the same states (multiple shooting: up
    # to the closed defects), feasible.
    x, x_pre, _ = _rollout(problem, MP_X0, sol.u, MP_DURATIONS, {})
    np.testing.assert_allclose(np.asarray(sol.x), np.asarray(x), atol=1e-8)
    values = _constraint_values(problem, x, x_pre, sol.u, {})
    assert _violation(values) <= 1e-8
    # Stationarity of the Lagrangian with the solver's multipliers: zero on the free
    # controls, pushing outwards on those at a bound.
    gL, gJ = _gradients(problem, MP_X0, sol.u, MP_DURATIONS, {}, sol.multipliers)
    assert np.max(np.abs(gJ)) > 1e-2  # the constraints hold the solution away from the free optimum
    tol = 1e-5 * np.max(np.abs(gJ))
    u = np.asarray(sol.u)
    lo = np.full((N, N_U), -np.inf)
    hi = np.full((N, N_U), np.inf)
    if box:
        lo[:MP_STEPS[0]], hi[:MP_STEPS[0]] = MP_BOX
    assert np.all(u >= lo) and np.all(u <= hi)
    at_lo, at_hi = u <= lo + 1e-10, u >= hi - 1e-10
    free = ~(at_lo | at_hi)
    assert np.max(np.abs(gL[free])) <= tol, np.max(np.abs(gL[free]))
    assert np.all(gL[at_lo] >= -tol) and np.all(gL[at_hi] <= tol)
    assert not box or (np.any(at_lo) and np.any(at_hi))
    # Dual feasibility and complementarity of the inequalities; every constraint present is
    # binding (its multipliers are not all zero).
    pairs = _pairs(values, sol.multipliers)
    assert {f for f, *_ in pairs} == set(names)
    for f, where, v, m in pairs:
        v, m = np.asarray(v), np.asarray(m)
        assert np.all(np.isfinite(m)), where
        if f not in EQUALITY_FIELDS:
            assert np.all(m >= 0.0), where
            assert np.max(np.abs(m * v)) <= 1e-7 * max(1.0, float(np.max(m))), where
        if len(names) == 1:
            assert np.max(np.abs(m)) > 1e-3, where


# --------------------------------------------------------------------------------------
# 6. Wrong constraint functions: named errors
# --------------------------------------------------------------------------------------


def _err_problem(phase_kw=((), ()), **top):
    running = lambda x, u, p: 0.1 * u @ u  # noqa: E731
    phases = tuple(Phase(_double_integrator, 4, running, **dict(kw),
                         transition=(lambda x, p: x) if j == 0 else None) for j, kw in enumerate(phase_kw))
    return HybridProblem(phases, lambda x, p: jnp.sum(x ** 2), N_X, N_U, **top)


BAD_CONSTRAINTS = [
    ("phases[1].inequality", dict(phase_kw=((), (("inequality", lambda x, u, p: jnp.ones((2, 2))),)))),
    ("phases[0].equality", dict(phase_kw=((("equality", lambda x, u, p: u[0] - 1.0),), ()))),
    ("phases[0].inequality", dict(phase_kw=((("inequality", lambda x, u, p: jnp.array([1, 2])),), ()))),
    ("phases[1].equality", dict(phase_kw=((), (("equality", lambda x, u, p: x > 0.0),)))),
    ("phases[0].via_equality", dict(phase_kw=((("via_equality", lambda x, p: x[:1] * p["missing"]),), ()))),
    ("phases[0].via_inequality", dict(phase_kw=((("via_inequality", lambda x, p: jnp.outer(x, x)),), ()))),
    ("phases[1].via_inequality", dict(phase_kw=((), (("via_inequality", lambda x, p: x[0]),)))),
    ("phases[1].via_equality", dict(phase_kw=((), (("via_equality", lambda x, p: x @ jnp.ones((3, 1))),)))),
    ("terminal_equality", dict(terminal_equality=lambda x, p: jnp.zeros(2, jnp.int32))),
    ("terminal_equality", dict(terminal_equality=lambda x, p: jnp.sum(x))),
    ("terminal_inequality", dict(terminal_inequality=lambda x, p: x[:, 0])),
    ("terminal_inequality", dict(terminal_inequality=lambda x, p: x < 1.0)),
]


@pytest.mark.parametrize("name, kw", BAD_CONSTRAINTS, ids=[f"{n}-{i}" for i, (n, _) in enumerate(BAD_CONSTRAINTS)])
def test_wrong_constraint_functions_are_named(name, kw):
    problem = _err_problem(**kw)
    with pytest.raises(ValueError, match=re.escape(name)) as info:
        solve(problem, np.zeros(N_X), np.zeros((8, N_U)), {}, np.array([0.5, 0.5]), options=ILQROptions(max_iter=2))
    assert isinstance(info.value, ProblemFunctionError)


@pytest.mark.parametrize("field", PHASE_FIELDS)
def test_non_callable_phase_constraint_is_named(field):
    with pytest.raises(ValueError, match=re.escape(f"Phase.{field}")):
        Phase(_double_integrator, 4, lambda x, u, p: 0.1 * u @ u, **{field: 3.0})


@pytest.mark.parametrize("field", TERMINAL_FIELDS)
def test_non_callable_terminal_constraint_is_named(field):
    phase = Phase(_double_integrator, 4, lambda x, u, p: 0.1 * u @ u)
    with pytest.raises(ValueError, match=re.escape(field)):
        HybridProblem((phase,), lambda x, p: jnp.sum(x ** 2), N_X, N_U, **{field: "x - 1"})
