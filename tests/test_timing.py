"""Temporal optimisation: autodiff duration derivatives and Algorithm 2."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from vsa_jax import (
    STOP_REASONS,
    HybridProblem,
    ILQROptions,
    Phase,
    Status,
    TimingMethod,
    TimingOptions,
    duration_derivatives,
    io,
    optimise_durations,
    policy_cost,
    rk4,
    solve,
)


def oscillator(x, u, p):
    return jnp.array([x[1], -p["w"] ** 2 * x[0] + u[0]])


def _oscillator_problem(N=200):
    r = lambda x, u, p: 1e-2 * u @ u  # noqa: E731
    phi = lambda x, p: 100.0 * ((x[0] + 1.0) ** 2 + x[1] ** 2)  # noqa: E731
    return HybridProblem((Phase(oscillator, N, r),), phi, 2, 1, integrator=rk4)


@pytest.mark.parametrize("method", [TimingMethod.NEWTON, TimingMethod.OPTAX])
def test_finds_the_natural_half_period(method):
    """From x = 1 at rest to x = -1 at rest costs (almost) nothing exactly at T = pi / w."""
    w = 2.0
    res = optimise_durations(
        _oscillator_problem(), jnp.array([1.0, 0.0]), jnp.zeros((200, 1)), {"w": w}, 1.2,
        options=TimingOptions(method=method, optimizer=optax.adam(0.05), max_outer=40))
    assert res.converged
    # Adam's fixed step size ends on "no_improvement": settled, but STALLED rather than CONVERGED.
    assert res.history["stopped"] == ("tol" if method is TimingMethod.NEWTON else "no_improvement")
    assert res.status == (Status.CONVERGED if method is TimingMethod.NEWTON else Status.STALLED)
    assert abs(res.durations[0] - np.pi / w) < 5e-3 * np.pi / w
    assert res.cost < 1e-5
    assert res.switching_times[-1] == pytest.approx(res.durations[0])


def _three_phase_problem():
    def f(x, u, p):
        return jnp.array([x[1], -p["k"] * jnp.sin(x[0]) - 0.2 * x[1] + u[0]])

    r = lambda x, u, p: 0.1 * u @ u + 0.5 * x[0] ** 2  # noqa: E731
    via = lambda x, p: 5.0 * (x[0] - 0.5) ** 2  # noqa: E731
    reset = lambda x, p: jnp.array([x[0] - 0.3 * jnp.sin(x[0]), -0.6 * x[1]])  # noqa: E731
    phases = (Phase(f, 30, r, -2.0, 2.0, via, reset), Phase(f, 20, r, -2.0, 2.0, via, reset),
              Phase(f, 25, r, -2.0, 2.0))
    time_cost = lambda T, p: 0.3 * T[0] + 0.1 * jnp.sum(T) ** 2  # noqa: E731
    return HybridProblem(phases, lambda x, p: 10.0 * (x[0] - 1.0) ** 2 + x[1] ** 2, 2, 1,
                         duration_cost=time_cost)


def test_duration_gradient_and_hessian_match_finite_differences():
    problem = _three_phase_problem()
    params = {"k": 4.0}
    x0 = jnp.array([0.2, 0.0])
    durations = jnp.array([0.6, 0.4, 0.5])
    sol = solve(problem, x0, jnp.zeros((75, 1)), params, durations, options=ILQROptions(max_iter=30))
    J, g, H = duration_derivatives(problem, sol, x0, params, durations)
    assert float(J) == pytest.approx(float(sol.cost), rel=1e-10)
    eps = 1e-5
    cost = jax.jit(lambda b: policy_cost(problem, b, sol, x0, params, durations))
    for j in range(3):
        e = jnp.zeros(3).at[j].set(eps)
        jp, jm = cost(1.0 + e), cost(1.0 - e)
        assert float(g[j]) == pytest.approx(float((jp - jm) / (2 * eps)), rel=1e-5, abs=1e-8)
    # Hessian columns by differencing the autodiff gradient of J(beta) around beta = 1.
    grad = jax.jit(jax.grad(cost))
    for j in range(3):
        e = jnp.zeros(3).at[j].set(eps)
        col = (grad(1.0 + e) - grad(1.0 - e)) / (2 * eps)
        np.testing.assert_allclose(H[:, j], col, rtol=1e-4, atol=1e-6)


def test_multiphase_temporal_optimisation_lowers_the_cost_and_respects_bounds():
    problem = _three_phase_problem()
    params = {"k": 4.0}
    x0 = jnp.array([0.2, 0.0])
    lo, hi = np.array([0.3, 0.3, 0.3]), np.array([0.55, 1.0, 1.0])
    res = optimise_durations(problem, x0, jnp.zeros((75, 1)), params, [0.5, 0.4, 0.5], duration_min=lo, duration_max=hi,
                             options=TimingOptions(max_outer=15, ilqr=ILQROptions(max_iter=50)))
    start = solve(problem, x0, jnp.zeros((75, 1)), params, jnp.array([0.5, 0.4, 0.5]),
                  options=ILQROptions(max_iter=50))
    assert res.cost < float(start.cost)
    assert np.all(res.durations >= lo - 1e-12) and np.all(res.durations <= hi + 1e-12)
    assert np.all(np.diff(res.history["cost"]) <= 1e-12)
    np.testing.assert_allclose(res.switching_times, np.cumsum(res.durations))
    assert res.history["stopped"] in STOP_REASONS
    expected = {"tol": res.solution.status, "no_improvement": Status.STALLED, "max_outer": Status.MAX_ITER}
    assert res.status == expected[res.history["stopped"]]


def test_fixed_phases_keep_their_duration():
    problem = _three_phase_problem()
    res = optimise_durations(problem, jnp.array([0.2, 0.0]), jnp.zeros((75, 1)), {"k": 4.0},
                             [0.5, 0.4, 0.5], fixed=[True, False, True],
                             options=TimingOptions(max_outer=5, ilqr=ILQROptions(max_iter=40)))
    assert res.durations[0] == 0.5 and res.durations[2] == 0.5


def test_bad_duration_inputs():
    problem = _three_phase_problem()
    with pytest.raises(ValueError, match="durations must have shape"):
        optimise_durations(problem, jnp.zeros(2), jnp.zeros((75, 1)), {"k": 1.0}, [0.5, 0.5])
    with pytest.raises(ValueError, match="durations must be positive"):
        optimise_durations(problem, jnp.zeros(2), jnp.zeros((75, 1)), {"k": 1.0}, [0.5, -0.5, 0.5])
    with pytest.raises(ValueError, match="duration_min > duration_max"):
        optimise_durations(problem, jnp.zeros(2), jnp.zeros((75, 1)), {"k": 1.0}, [0.5, 0.5, 0.5],
                           duration_min=[0.6, 0.1, 0.1], duration_max=[0.5, 1.0, 1.0])


def test_difference_hessian_matches_autodiff():
    """TimingOptions(hessian="differences") (no Hessian program) agrees with autodiff."""
    problem = _three_phase_problem()
    params, x0, durations = {"k": 4.0}, jnp.array([0.2, 0.0]), jnp.array([0.6, 0.4, 0.5])
    sol = solve(problem, x0, jnp.zeros((75, 1)), params, durations, options=ILQROptions(max_iter=30))
    _, g, H = duration_derivatives(problem, sol, x0, params, durations)
    _, g_d, H_d = duration_derivatives(problem, sol, x0, params, durations, hessian="differences")
    np.testing.assert_allclose(g_d, g, rtol=1e-12)
    np.testing.assert_allclose(H_d, H, rtol=1e-6, atol=1e-9 * float(np.max(np.abs(H))))
    res = optimise_durations(problem, x0, jnp.zeros((75, 1)), params, durations,
                             options=TimingOptions(max_outer=5, ilqr=ILQROptions(max_iter=40),
                                                   hessian="differences"))
    assert np.all(np.isfinite(res.durations)) and res.cost <= float(sol.cost) + 1e-9
    with pytest.raises(ValueError, match="TimingOptions.hessian"):
        TimingOptions(hessian="exact")


def test_stalled_inner_solves_count_like_unconverged_ones():
    """Inner solves that never reach the (here unreachable) tolerance and stall: the
    candidates are accepted like ones stopped at max_iter, so the durations still improve;
    the result is settled but, its inner solve not converged, neither converged nor
    CONVERGED."""
    inner = ILQROptions(max_iter=50, tol=1e-14, stall_tol=1e-4, stall_iterations=1)
    res = optimise_durations(_oscillator_problem(), jnp.array([1.0, 0.0]), jnp.zeros((200, 1)), {"w": 2.0}, 1.2,
                             options=TimingOptions(max_outer=6, ilqr=inner))
    assert set(res.history["inner_status"]) == {"stalled"}
    tried = [c for its in res.history["candidates"] for c in its]
    assert tried and all(c["status"] == "stalled" for c in tried) and any(c["accepted"] for c in tried)
    assert res.cost < 1e-3 * res.history["cost"][0]
    assert not res.converged and res.status != Status.CONVERGED


def test_results_saved_before_the_status_field_load(tmp_path):
    problem = _three_phase_problem()
    res = optimise_durations(problem, jnp.array([0.2, 0.0]), jnp.zeros((75, 1)), {"k": 4.0}, [0.5, 0.4, 0.5],
                             options=TimingOptions(max_outer=1, ilqr=ILQROptions(max_iter=20)))
    assert res.status == Status.MAX_ITER and res.history["stopped"] == "max_outer"
    path = io.save(tmp_path / "new.npz", res)
    back, _ = io.load(path)
    assert back.status == res.status and back.history["stopped"] == "max_outer"
    # The same file as an older version wrote it, without the field.
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    key = next(k for k, v in arrays.items() if v.dtype == np.uint8)
    header = json.loads(bytes(arrays[key]).decode())
    del header["structure"]["fields"]["status"]
    arrays[key] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    np.savez(tmp_path / "old.npz", **arrays)
    old, _ = io.load(tmp_path / "old.npz")
    assert old.status is None and old.cost == res.cost and old.converged == res.converged
