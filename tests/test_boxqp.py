"""The box QP of the backward pass (vsa_jax.boxqp) against an independent reference.

    minimise 1/2 x'Hx + g'x  subject to  lo <= x <= hi,   H symmetric positive definite.

The reference enumerates the 3^m faces of the box in numpy (every control free, at its lower
or at its upper bound), solves each face's equality-constrained problem with
``numpy.linalg.solve`` and keeps the best feasible point: the global minimiser of the convex
QP. It is checked against scipy's L-BFGS-B. ``solve_box_qp`` enumerates faces itself for
m <= ENUMERATE_MAX and runs active-set Newton for m >= 3, the path of robots with three or more
controls (the hopper has four).
"""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.optimize import minimize

import vsa_jax as vj
from vsa_jax.boxqp import ENUMERATE_MAX, free_subspace_inverse, solve_box_qp

NEWTON_SIZES = (3, 4, 6)
ALL_SIZES = (1, 2) + NEWTON_SIZES
solve_jit = jax.jit(solve_box_qp, static_argnames="iterations")
free_inverse_jit = jax.jit(free_subspace_inverse)


def reference_box_qp(H, g, lo, hi):
    """(x, free) of the global minimiser by enumeration of the faces of the box."""
    m = len(g)
    best, best_value, best_free = None, np.inf, None
    for face in itertools.product((0, 1, 2), repeat=m):  # 0 free, 1 at lo, 2 at hi
        face = np.array(face)
        free = face == 0
        fixed = np.where(face == 1, lo, np.where(face == 2, hi, 0.0))
        if not np.all(np.isfinite(fixed[~free])):
            continue
        x = np.where(free, 0.0, fixed)
        if free.any():
            rhs = g[free] + H[np.ix_(free, ~free)] @ x[~free]
            x[free] = np.linalg.solve(H[np.ix_(free, free)], -rhs)
        if np.all(x >= lo - 1e-12) and np.all(x <= hi + 1e-12):
            value = g @ x + 0.5 * x @ H @ x
            if value < best_value:
                best, best_value, best_free = x, value, free
    return best, best_free


def objective(H, g, x):
    return float(g @ x + 0.5 * x @ H @ x)


def random_spd(rng, m, cond):
    q, _ = np.linalg.qr(rng.normal(size=(m, m)))
    return (q * np.logspace(0.0, np.log10(cond), m)) @ q.T


def random_problem(rng, m, cond=100.0):
    """Bounds of random widths around 0 and a gradient large enough to push some controls
    onto them; about half the controls end up on a bound."""
    H = random_spd(rng, m, cond)
    g = 3.0 * rng.normal(size=m)
    lo, hi = -rng.uniform(0.1, 1.5, size=m), rng.uniform(0.1, 1.5, size=m)
    return H, g, lo, hi


def solve(H, g, lo, hi, x0=None, iterations=8):
    x0 = np.zeros(len(g)) if x0 is None else x0
    x, free, H_inv = solve_jit(*(jnp.asarray(a, jnp.float64) for a in (H, g, lo, hi, x0)), iterations=iterations)
    return np.asarray(x), np.asarray(free), np.asarray(H_inv)


def assert_kkt(H, g, lo, hi, x, tol):
    """Feasible, zero gradient on the free controls, the gradient pushing outwards on the bound ones."""
    grad = g + H @ x
    assert np.all(x >= lo) and np.all(x <= hi)
    at_lo, at_hi = x <= lo, x >= hi  # both where lo = hi: no condition on the gradient there
    free = ~(at_lo | at_hi)
    scale = tol * (1.0 + np.max(np.abs(g)))
    assert np.all(np.abs(grad[free]) <= scale), grad
    assert np.all(grad[at_lo & ~at_hi] >= -scale) and np.all(grad[at_hi & ~at_lo] <= scale), grad


def embedded_inverse(H, free):
    out = np.zeros_like(H)
    if free.any():
        out[np.ix_(free, free)] = np.linalg.inv(H[np.ix_(free, free)])
    return out


def test_the_sizes_cover_both_methods():
    assert ENUMERATE_MAX == 2 and min(NEWTON_SIZES) > ENUMERATE_MAX


def test_reference_agrees_with_scipy():
    rng = np.random.default_rng(0)
    for m in (3, 6):
        for _ in range(5):
            H, g, lo, hi = random_problem(rng, m)
            x_ref, _ = reference_box_qp(H, g, lo, hi)
            res = minimize(lambda x: objective(H, g, x), np.zeros(m), jac=lambda x: g + H @ x, method="L-BFGS-B",
                           bounds=list(zip(lo, hi)), options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 1000})
            np.testing.assert_allclose(res.x, x_ref, atol=1e-6)
            assert objective(H, g, x_ref) <= res.fun + 1e-12


@pytest.mark.parametrize("m", ALL_SIZES)
def test_matches_the_reference(m):
    """Random SPD H with cond up to 1e3 and bounds that are active and inactive."""
    rng = np.random.default_rng(m)
    active = free_count = 0
    for trial in range(40):
        H, g, lo, hi = random_problem(rng, m, cond=10.0 ** rng.uniform(0.0, 3.0))
        x_ref, free_ref = reference_box_qp(H, g, lo, hi)
        x, free, H_inv = solve(H, g, lo, hi)
        np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-9, err_msg=f"trial {trial}")
        assert objective(H, g, x) <= objective(H, g, x_ref) + 1e-12
        grad = g + H @ x_ref
        if np.all(np.abs(grad[~free_ref]) > 1e-8):  # strictly complementary: the free set is unique
            np.testing.assert_array_equal(free, free_ref)
            np.testing.assert_allclose(H_inv, embedded_inverse(H, free_ref), rtol=1e-10, atol=1e-12)
        active += int(np.sum(~free_ref))
        free_count += int(np.sum(free_ref))
    assert active > 0.2 * 40 * m and free_count > 0.2 * 40 * m  # both kinds were exercised


@pytest.mark.parametrize("m", NEWTON_SIZES)
def test_kkt_conditions_at_the_result(m):
    rng = np.random.default_rng(10 + m)
    for _ in range(30):
        H, g, lo, hi = random_problem(rng, m, cond=10.0 ** rng.uniform(0.0, 3.0))
        x, free, _ = solve(H, g, lo, hi)
        assert_kkt(H, g, lo, hi, x, tol=1e-10)
        grad = g + H @ x
        clamped = ~free
        # The free set is the complement of the bound controls whose gradient pushes outwards.
        pushing_out = ((x <= lo) & (grad > 0)) | ((x >= hi) & (grad < 0))
        np.testing.assert_array_equal(clamped, pushing_out)


@pytest.mark.parametrize("m", NEWTON_SIZES)
def test_warm_start(m):
    rng = np.random.default_rng(20 + m)
    for _ in range(20):
        H, g, lo, hi = random_problem(rng, m, cond=10.0 ** rng.uniform(0.0, 3.0))
        x_ref, _ = reference_box_qp(H, g, lo, hi)
        # From anywhere, also outside the box (the start is projected onto it first).
        for x0 in (rng.normal(size=m) * 3.0, np.where(rng.random(m) < 0.5, lo, hi), x_ref + 0.01 * rng.normal(size=m)):
            np.testing.assert_allclose(solve(H, g, lo, hi, x0)[0], x_ref, rtol=0, atol=1e-9)
        # At the solution an iteration is a no-op: one iteration returns it unchanged.
        x_again = solve(H, g, lo, hi, x_ref, iterations=1)[0]
        np.testing.assert_allclose(x_again, x_ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("m", NEWTON_SIZES)
def test_a_near_solution_warm_start_converges_in_fewer_iterations(m):
    rng = np.random.default_rng(30 + m)
    H, g, lo, hi = random_problem(rng, m)
    x_ref, _ = reference_box_qp(H, g, lo, hi)
    cold = solve(H, g, lo, hi, np.zeros(m), iterations=1)[0]
    warm = solve(H, g, lo, hi, x_ref + 1e-3 * rng.normal(size=m), iterations=2)[0]
    assert np.max(np.abs(warm - x_ref)) < 1e-9
    assert np.max(np.abs(cold - x_ref)) > np.max(np.abs(warm - x_ref))


@pytest.mark.parametrize("m", ALL_SIZES)
def test_infinite_bounds(m):
    rng = np.random.default_rng(40 + m)
    H = random_spd(rng, m, 50.0)
    g = rng.normal(size=m)
    # None at all: the Newton step -H^-1 g, every control free.
    inf = np.full(m, np.inf)
    x, free, H_inv = solve(H, g, -inf, inf, rng.normal(size=m))
    np.testing.assert_allclose(x, -np.linalg.solve(H, g), rtol=1e-10, atol=1e-12)
    assert free.all()
    np.testing.assert_allclose(H_inv, np.linalg.inv(H), rtol=1e-10, atol=1e-12)
    # One-sided: lower bounds on even controls, upper bounds on odd ones, some of them active.
    for _ in range(10):
        g = 3.0 * rng.normal(size=m)
        lo = np.where(np.arange(m) % 2 == 0, -0.3, -np.inf)
        hi = np.where(np.arange(m) % 2 == 1, 0.3, np.inf)
        x, free, _ = solve(H, g, lo, hi)
        x_ref, _ = reference_box_qp(H, g, lo, hi)
        np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-9)
        assert np.all(np.isfinite(x))
        assert_kkt(H, g, lo, hi, x, tol=1e-10)


@pytest.mark.parametrize("m", ALL_SIZES)
def test_interior_minimiser_is_the_newton_step(m):
    rng = np.random.default_rng(50 + m)
    H = random_spd(rng, m, 100.0)
    x_star = rng.uniform(-0.5, 0.5, size=m)
    g = -H @ x_star
    x, free, H_inv = solve(H, g, -np.ones(m), np.ones(m), iterations=1)
    np.testing.assert_allclose(x, x_star, rtol=0, atol=1e-12)
    assert free.all()


@pytest.mark.parametrize("m", ALL_SIZES)
def test_a_fixed_control(m):
    """lo = hi pins a control (the other controls see its coupling through H)."""
    rng = np.random.default_rng(60 + m)
    H, g, lo, hi = random_problem(rng, m)
    lo[0] = hi[0] = 0.25
    x, free, H_inv = solve(H, g, lo, hi, rng.normal(size=m))
    x_ref, _ = reference_box_qp(H, g, lo, hi)
    assert x[0] == 0.25 and not free[0]
    np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-9)
    assert np.all(H_inv[0] == 0.0) and np.all(H_inv[:, 0] == 0.0)


@pytest.mark.parametrize("m", ALL_SIZES)
def test_under_vmap(m):
    rng = np.random.default_rng(70 + m)
    problems = [random_problem(rng, m) for _ in range(6)]
    H, g, lo, hi = (jnp.asarray(np.stack(p)) for p in zip(*problems))
    xs, frees, H_invs = jax.jit(jax.vmap(solve_box_qp))(H, g, lo, hi, jnp.zeros_like(g))
    for k, (Hk, gk, lok, hik) in enumerate(problems):
        x, free, H_inv = solve(Hk, gk, lok, hik)
        np.testing.assert_allclose(np.asarray(xs[k]), x, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(np.asarray(frees[k]), free)
        np.testing.assert_allclose(np.asarray(H_invs[k]), H_inv, rtol=1e-12, atol=1e-14)


@settings(max_examples=60, deadline=None, derandomize=True, database=None)
@given(data=st.data(), m=st.sampled_from([3, 4, 5, 6]))
def test_property_optimal_and_kkt(data, m):
    entries = st.floats(-2.0, 2.0, allow_nan=False, allow_infinity=False)
    A = data.draw(hnp.arrays(np.float64, (m, m), elements=entries), label="A")
    g = data.draw(hnp.arrays(np.float64, (m,), elements=st.floats(-5.0, 5.0)), label="g")
    width = st.floats(0.0, 2.0, allow_subnormal=False)  # XLA on CPU flushes subnormals to zero
    lo = -data.draw(hnp.arrays(np.float64, (m,), elements=width), label="lo")
    hi = data.draw(hnp.arrays(np.float64, (m,), elements=width), label="hi")
    x0 = data.draw(hnp.arrays(np.float64, (m,), elements=st.floats(-3.0, 3.0)), label="x0")
    H = A @ A.T / m + 0.2 * np.eye(m)  # eigenvalues in [0.2, 0.2 + 4 m]: cond < 150
    x, _, _ = solve(H, g, lo, hi, x0)
    x_ref, _ = reference_box_qp(H, g, lo, hi)
    assert objective(H, g, x) <= objective(H, g, x_ref) + 1e-9 * (1.0 + abs(objective(H, g, x_ref)))
    assert_kkt(H, g, lo, hi, x, tol=1e-8)


def test_ill_conditioned_problem_next_to_a_bound():
    """H = I + 1e5 11' (cond 3e5): the minimiser is (0, -1, 1). From 0 the Newton step
    meets the third control's upper bound at 0.0013 of its length, where a backtracking
    search on the projected arc stalls 2e-3 inside the bound; the ratio test stops there
    and goes on with that control clamped."""
    H = np.eye(3) + 1e5 * np.ones((3, 3))
    g = np.array([0.0, 2.0, -3.0])
    lo, hi = -np.ones(3), np.ones(3)
    x_ref, _ = reference_box_qp(H, g, lo, hi)
    np.testing.assert_allclose(x_ref, [0.0, -1.0, 1.0], atol=1e-9)
    x, _, _ = solve(H, g, lo, hi)
    np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-9)


@pytest.mark.parametrize("m", NEWTON_SIZES)
def test_ill_conditioned_problems_from_interior_and_vertex_starts(m):
    """Condition 1e6, bounds of widths 0.01 to 1.5, half the starts at a vertex of the box
    (every control on a bound, where several released controls can block one another's
    step): 12 iterations reach the global minimiser's value in every problem."""
    rng = np.random.default_rng(1000 + m)
    for _ in range(40):
        H = random_spd(rng, m, 1e6)
        g = 5.0 * rng.normal(size=m)
        lo, hi = -rng.uniform(0.01, 1.5, m), rng.uniform(0.01, 1.5, m)
        x0 = rng.uniform(lo, hi) if rng.uniform() < 0.5 else np.where(rng.uniform(size=m) < 0.5, lo, hi)
        x, _, _ = solve(H, g, lo, hi, x0, iterations=12)
        x_ref, _ = reference_box_qp(H, g, lo, hi)
        value = objective(H, g, x_ref)
        assert objective(H, g, x) <= value + 1e-9 * (1.0 + abs(value))


# --------------------------------------------------------------------------------------
# free_subspace_inverse
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("m", ALL_SIZES)
def test_free_subspace_inverse_against_numpy(m):
    rng = np.random.default_rng(80 + m)
    H = random_spd(rng, m, 1e3)
    for free in itertools.product((False, True), repeat=m):
        free = np.array(free)
        got = np.asarray(free_inverse_jit(jnp.asarray(H), jnp.asarray(free)))
        np.testing.assert_allclose(got, embedded_inverse(H, free), rtol=1e-9, atol=1e-12)
        assert np.all(got[~free] == 0.0) and np.all(got[:, ~free] == 0.0)


def test_free_subspace_inverse_ignores_the_clamped_block():
    """Entries in clamped rows and columns do not matter, even if they would make H indefinite."""
    rng = np.random.default_rng(90)
    H = random_spd(rng, 4, 10.0)
    free = np.array([True, False, True, False])
    spoiled = H.copy()
    spoiled[1, :] = spoiled[:, 1] = -7.0
    np.testing.assert_allclose(np.asarray(free_subspace_inverse(jnp.asarray(spoiled), jnp.asarray(free))),
                               embedded_inverse(H, free), rtol=1e-10, atol=1e-12)


# --------------------------------------------------------------------------------------
# The box QP inside iLQR: three controls
# --------------------------------------------------------------------------------------


N_STEPS, DT = 20, 0.1


MIXING = np.array([[1.0, 0.5, 0.0], [0.0, 1.0, -0.6], [0.4, 0.0, 1.0]])  # couples the controls in H


def point_mass(x, u, p):
    """A 3-D double integrator with a little damping, x = [position (3), velocity (3)],
    driven by three coupled thrusters."""
    return jnp.concatenate([x[3:], jnp.asarray(MIXING) @ u - 0.1 * x[3:]])


def effort(x, u, p):
    return 1e-2 * u @ u + 1e-1 * x[:3] @ x[:3]


def reach(x, p):
    return 50.0 * jnp.sum((x[:3] - p["target"]) ** 2) + 5.0 * x[3:] @ x[3:]


U_MIN = np.array([-1.0, -0.5, -2.0])
U_MAX = np.array([1.0, 2.0, 0.3])


def test_ilqr_with_three_bounded_controls_finds_the_constrained_optimum():
    """Linear dynamics and quadratic costs: the box-constrained problem is a convex QP in the
    controls, whose optimum scipy's L-BFGS-B finds from the rollout cost and its gradient."""
    phase = vj.Phase(point_mass, N_STEPS, effort, u_min=U_MIN, u_max=U_MAX)
    problem = vj.HybridProblem((phase,), reach, state_dim=6, control_dim=3)
    params = {"target": jnp.array([0.8, -0.5, 0.3])}
    x0 = jnp.zeros(6)
    sol = vj.solve(problem, x0, jnp.zeros((N_STEPS, 3)), params, N_STEPS * DT,
                   options=vj.ILQROptions(max_iter=200, tol=1e-13))
    assert vj.status_name(sol.status) == "converged"
    u = np.asarray(sol.u)
    assert np.all(u >= U_MIN - 1e-12) and np.all(u <= U_MAX + 1e-12)

    def cost(flat):
        return vj.rollout(problem, x0, flat.reshape(N_STEPS, 3), params, N_STEPS * DT)[2]

    value_and_grad = jax.jit(jax.value_and_grad(cost))

    def fun(flat):
        v, g = value_and_grad(jnp.asarray(flat))
        return float(v), np.asarray(g)

    bounds = list(zip(np.tile(U_MIN, N_STEPS), np.tile(U_MAX, N_STEPS)))
    ref = minimize(fun, np.zeros(3 * N_STEPS), jac=True, method="L-BFGS-B", bounds=bounds,
                   options={"ftol": 1e-16, "gtol": 1e-12, "maxiter": 5000})
    u_ref = ref.x.reshape(N_STEPS, 3)
    on_bound = np.isclose(u_ref, U_MIN, atol=1e-8) | np.isclose(u_ref, U_MAX, atol=1e-8)
    # The bounds matter, for every control, but not everywhere.
    assert on_bound.any(axis=0).all() and on_bound.sum() >= 10 and (~on_bound).sum() >= 10
    assert float(sol.cost) <= ref.fun + 1e-9 * abs(ref.fun)
    np.testing.assert_allclose(u, u_ref, rtol=0, atol=1e-5)
