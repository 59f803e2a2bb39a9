"""Batch multi-start solves, sharding over devices, and save/load."""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsa_jax import (
    HybridProblem,
    ILQROptions,
    Phase,
    io,
    optimise_durations,
    random_initial_controls,
    solve,
    solve_batch,
)
from vsa_jax.multistart import take


def pendulum(x, u, p):
    return jnp.array([x[1], -9.81 * jnp.sin(x[0]) - 0.1 * x[1] + u[0]])


PROBLEM = HybridProblem(
    (Phase(pendulum, 60, lambda x, u, p: 1e-2 * u @ u, -5.0, 5.0),),
    lambda x, p: 100.0 * ((x[0] - p["target"]) ** 2 + 0.1 * x[1] ** 2), 2, 1)
OPTIONS = ILQROptions(max_iter=80)


@pytest.mark.parametrize("strategy", ["vmap", "map"])
def test_batch_equals_individual_solves_and_picks_the_best(strategy):
    u0 = random_initial_controls(3, 4, PROBLEM, amplitude=2.0)
    assert u0.shape == (4, 60, 1) and np.all(u0 == np.clip(u0, -5, 5))
    assert np.all(u0[0] == 0.0)
    params = {"target": jnp.asarray(np.pi)}
    res = solve_batch(PROBLEM, jnp.zeros(2), u0, params, 2.0, options=OPTIONS, strategy=strategy)
    costs = []
    for i in range(4):
        single = solve(PROBLEM, jnp.zeros(2), u0[i], params, 2.0, options=OPTIONS)
        member = take(res.solutions, i)
        if strategy == "map":  # the single-solve program, member by member: the same bits
            np.testing.assert_array_equal(member.u, single.u)
        np.testing.assert_allclose(member.u, single.u, rtol=1e-9, atol=1e-10)
        assert int(member.iterations) == int(single.iterations)
        costs.append(float(single.cost))
    assert res.best_index == int(np.argmin(costs))
    assert float(res.best.cost) == pytest.approx(min(costs), rel=1e-9)


@pytest.mark.parametrize("strategy", ["vmap", "map"])
def test_batched_targets_and_durations(strategy):
    targets = jnp.array([1.0, 2.0, 3.0])
    u0 = np.zeros((3, 60, 1))
    res = solve_batch(PROBLEM, jnp.zeros(2), u0, {"target": targets}, jnp.array([[1.5], [2.0], [2.5]]),
                      options=OPTIONS, batch_params=True, batch_durations=True, strategy=strategy)
    final = np.asarray(res.solutions.x[:, -1, 0])
    np.testing.assert_allclose(final, targets, atol=0.05)


def test_batch_input_errors():
    with pytest.raises(ValueError, match=r"u_init must have shape \(B, N, m\)"):
        solve_batch(PROBLEM, jnp.zeros(2), np.zeros((60, 1)), {"target": 1.0}, 2.0)
    with pytest.raises(ValueError, match=r"^params\['target'\] has shape \(\), but batch_params=True needs a "
                                         r"leading batch axis of length B = 2"):
        solve_batch(PROBLEM, jnp.zeros(2), np.zeros((2, 60, 1)), {"target": 1.0}, 2.0, batch_params=True)
    for x0 in (jnp.zeros(2), jnp.zeros((3, 2))):  # unbatched, or a batch of another size
        with pytest.raises(ValueError, match=rf"^x0 has shape \({x0.shape[0]},( 2)?\), but batch_x0=True needs a "
                                             r"leading batch axis of length B = 2 .* pass batch_x0=False"):
            solve_batch(PROBLEM, x0, np.zeros((2, 60, 1)), {"target": 1.0}, 2.0, batch_x0=True)
    with pytest.raises(ValueError, match=r"^x_init has shape \(61, 2\), but one guess per member needs a leading "
                                         r"batch axis of length B = 2"):
        solve_batch(PROBLEM, jnp.zeros(2), np.zeros((2, 60, 1)), {"target": 1.0}, 2.0,
                    options=ILQROptions(shooting="multiple"), x_init=np.zeros((61, 2)))
    with pytest.raises(ValueError, match="strategy must be a BatchStrategy or one of"):
        solve_batch(PROBLEM, jnp.zeros(2), np.zeros((2, 60, 1)), {"target": 1.0}, 2.0, strategy="pmap")
    with pytest.raises(ValueError, match="x0 contains non-finite"):
        solve_batch(PROBLEM, jnp.array([[0.0, 0.0], [np.nan, 0.0]]), np.zeros((2, 60, 1)),
                    {"target": 1.0}, 2.0, batch_x0=True)


SHARDED_SCRIPT = textwrap.dedent("""
    import sys, numpy as np, jax, jax.numpy as jnp
    sys.path.insert(0, {tests!r})
    from test_multistart import PROBLEM, OPTIONS
    from vsa_jax import solve_batch, random_initial_controls
    assert len(jax.devices()) == 2, jax.devices()
    u0 = random_initial_controls(1, 4, PROBLEM, amplitude=2.0)
    us = []
    for strategy in ("vmap", "map"):
        res = solve_batch(PROBLEM, jnp.zeros(2), u0, {{"target": jnp.asarray(np.pi)}}, 2.0, options=OPTIONS,
                          strategy=strategy)
        assert len(res.solutions.u.sharding.device_set) == 2
        us.append(np.asarray(res.solutions.u))
    np.save(sys.argv[1], np.stack(us))
""")


def test_sharded_over_two_cpu_devices_equals_single_device(tmp_path):
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
    out = tmp_path / "u.npy"
    script = SHARDED_SCRIPT.format(tests=os.path.dirname(__file__))
    proc = subprocess.run([sys.executable, "-c", script, str(out)], env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    u0 = random_initial_controls(1, 4, PROBLEM, amplitude=2.0)
    sharded = np.load(out)
    for k, strategy in enumerate(("vmap", "map")):
        res = solve_batch(PROBLEM, jnp.zeros(2), u0, {"target": jnp.asarray(np.pi)}, 2.0, options=OPTIONS,
                          strategy=strategy)
        np.testing.assert_allclose(sharded[k], np.asarray(res.solutions.u), rtol=1e-9, atol=1e-10)


def test_solution_and_timing_result_round_trip_bit_identical(tmp_path):
    sol = solve(PROBLEM, jnp.zeros(2), np.zeros((60, 1)), {"target": 2.0}, 2.0, options=ILQROptions(max_iter=20))
    path = io.save(tmp_path / "sol.npz", sol, {"settings": {"N": 60}})
    back, meta = io.load(path)
    assert type(back).__name__ == "Solution" and meta["settings"] == {"N": 60}
    assert meta["vsa_jax_version"]
    for a, b in zip(jax.tree_util.tree_leaves(sol), jax.tree_util.tree_leaves(back)):
        a = np.asarray(a)
        assert a.dtype == b.dtype and a.shape == b.shape
        assert np.array_equal(a, b, equal_nan=True)
    res = optimise_durations(PROBLEM, jnp.zeros(2), np.zeros((60, 1)), {"target": 2.0}, 2.0,
                             options=__import__("vsa_jax").TimingOptions(max_outer=2, ilqr=ILQROptions(max_iter=20)))
    back, _ = io.load(io.save(tmp_path / "timing", res))
    assert type(back).__name__ == "TimingResult"
    assert back.cost == res.cost and back.converged == res.converged
    assert np.array_equal(back.durations, res.durations)
    assert np.array_equal(np.asarray(back.solution.gains), np.asarray(res.solution.gains))
    assert back.history["stopped"] == res.history["stopped"]


# --------------------------------------------------------------------------------------
# The batch is the single solve repeated: gradients, transformations, guesses
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("strategy", ["vmap", "map"])
def test_gradient_through_a_batch_equals_the_members_gradients(strategy):
    """jax.grad of a loss on every member of a batch (targets and durations batched) is
    the gradient of the same loss summed over single solves, inside jax.jit too."""
    targets = jnp.array([2.6, 3.0, 3.1])
    durations = jnp.array([[2.0], [2.2], [2.4]])
    u0 = np.zeros((3, 60, 1))
    opts = ILQROptions(max_iter=200)

    def batch_loss(t, d):
        res = solve_batch(PROBLEM, jnp.zeros(2), u0, {"target": t}, d, options=opts, batch_params=True,
                          batch_durations=True, strategy=strategy)
        return jnp.sum(res.solutions.cost) + jnp.sum(res.solutions.x[:, -1, 1] ** 2)

    def single_loss(t, d):
        return sum(solve(PROBLEM, jnp.zeros(2), u0[i], {"target": t[i]}, d[i], options=opts).cost
                   + solve(PROBLEM, jnp.zeros(2), u0[i], {"target": t[i]}, d[i], options=opts).x[-1, 1] ** 2
                   for i in range(3))

    got = jax.grad(batch_loss, argnums=(0, 1))(targets, durations)
    want = jax.grad(single_loss, argnums=(0, 1))(targets, durations)
    for g, w in zip(got, want):
        assert np.all(np.isfinite(np.asarray(g)))
        np.testing.assert_allclose(g, w, rtol=1e-8, atol=1e-10)
    jitted = jax.jit(jax.grad(batch_loss, argnums=(0, 1)))(targets, durations)
    for g, w in zip(jitted, want):
        np.testing.assert_allclose(g, w, rtol=1e-8, atol=1e-10)


def test_batch_inside_jit_and_vmap_picks_the_best_by_the_one_rule():
    params = {"target": jnp.asarray(np.pi)}
    u0 = random_initial_controls(1, 3, PROBLEM, amplitude=2.0)
    eager = solve_batch(PROBLEM, jnp.zeros(2), u0, params, 2.0, options=OPTIONS)
    traced = jax.jit(lambda t: solve_batch(PROBLEM, jnp.zeros(2), u0, {"target": t}, 2.0, options=OPTIONS))(np.pi)
    assert int(traced.best_index) == eager.best_index
    np.testing.assert_allclose(traced.best.u, eager.best.u, rtol=1e-12)
    assert int(traced.status) == eager.status == int(eager.best.status)
    costs = jax.vmap(lambda t: solve_batch(PROBLEM, jnp.zeros(2), u0, {"target": t}, 2.0,
                                           options=OPTIONS).best.cost)(jnp.array([2.5, np.pi]))
    assert float(costs[1]) == pytest.approx(float(eager.best.cost), rel=1e-10)


def test_converged_members_win_over_cheaper_unconverged_ones():
    from vsa_jax.ilqr.selection import best_index

    assert int(best_index(np.array([1.0, 0.5, 2.0]), np.array([1, 2, 1]))) == 0  # 0.5 did not converge
    assert int(best_index(np.array([1.0, 0.5]), np.array([2, 6]))) == 1  # none converged: the cheapest
    assert int(best_index(np.array([0.1, 0.5]), np.array([5, 6]))) == 1  # an invalid input never wins
    assert int(best_index(np.array([np.nan, 0.5]), np.array([1, 4]))) == -1  # NaN cost, non-finite solve


def test_a_batch_takes_state_guesses_and_warm_starts():
    """Multiple shooting from one state guess per member, and a warm start from a previous
    batch (which then converges at once)."""
    ms = ILQROptions(max_iter=300, shooting="multiple")
    guess = jnp.linspace(0.0, 1.0, 61)[:, None] * jnp.array([np.pi, 0.0])
    x_init = jnp.stack([guess, 0.5 * guess])
    params = {"target": jnp.asarray(np.pi)}
    res = solve_batch(PROBLEM, jnp.zeros(2), None, params, 2.0, options=ms, x_init=x_init)
    for i in range(2):
        single = solve(PROBLEM, jnp.zeros(2), None, params, 2.0, options=ms, x_init=x_init[i])
        np.testing.assert_allclose(take(res.solutions, i).u, single.u, rtol=1e-9, atol=1e-10)
    again = solve_batch(PROBLEM, jnp.zeros(2), None, params, 2.0, options=ms, warm_start=res.solutions)
    assert np.all(np.asarray(again.solutions.status) == 1)
    assert np.all(np.asarray(again.solutions.iterations) <= 2)
    with pytest.raises(ValueError, match="either u_init or warm_start"):
        solve_batch(PROBLEM, jnp.zeros(2), np.zeros((2, 60, 1)), params, 2.0, options=ms, warm_start=res.solutions)
    with pytest.raises(ValueError, match=r"x_init must have shape \(61, 2\)"):
        solve_batch(PROBLEM, jnp.zeros(2), None, params, 2.0, options=ms, x_init=x_init[:, :10])
