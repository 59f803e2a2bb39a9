"""`vsa-bench speed`'s timing of one problem, on a small problem."""

import jax.numpy as jnp
import numpy as np

from vsa_jax import HybridProblem, ILQROptions, Phase, solve
from vsa_jax.experiments import speed


def pendulum(x, u, p):
    return jnp.array([x[1], -9.81 * jnp.sin(x[0]) - 0.1 * x[1] + u[0]])


PROBLEM = HybridProblem(
    (Phase(pendulum, 60, lambda x, u, p: 1e-2 * u @ u, -5.0, 5.0),),
    lambda x, p: 100.0 * ((x[0] - p["target"]) ** 2 + 0.1 * x[1] ** 2), 2, 1)
PARAMS = {"target": jnp.asarray(np.pi)}


def test_time_problem_reports_the_solve_and_the_time_to_a_reference_cost():
    options = ILQROptions(max_iter=80)
    full = solve(PROBLEM, jnp.zeros(2), jnp.zeros((60, 1)), PARAMS, 2.0, options=options)
    history = np.asarray(full.history.cost)[: int(full.iterations)]
    reference = {"iterations": 7, "cost": float(history[3])}  # what "another solver" stopped at
    row = speed.time_problem("pendulum", PROBLEM, jnp.zeros(2), jnp.zeros((60, 1)), PARAMS, 2.0, options,
                             bounded=True, repeats=1, batch_sizes=(1, 2), reference=reference)
    assert row["iterations"] == int(full.iterations)
    assert row["cost"] == float(full.cost)
    ref = row["to_reference"]
    # The first iterate at least as good as the reference: iteration 4 (or earlier), and a
    # solve stopped there really reaches it.
    assert ref["iterations"] <= 4 and ref["cost"] <= reference["cost"]
    assert ref["solve_s"] > 0 and row["per_iteration_ms"] > 0
    assert [b["B"] for b in row["batch"]] == [1, 2]
    assert all(b["strategy"] == "map" for b in row["batch"])  # CPU default
    unreachable = speed.time_problem("pendulum", PROBLEM, jnp.zeros(2), jnp.zeros((60, 1)), PARAMS, 2.0,
                                     options, bounded=True, repeats=1, batch_sizes=(1,),
                                     reference={"iterations": 1, "cost": 0.0})
    assert "iterations" not in unreachable["to_reference"]
    assert speed.reference_cell(unreachable["to_reference"]).startswith("not reached")


def test_rows_say_their_shooting_and_time_a_multiple_shooting_solve_from_a_state_guess():
    options = ILQROptions(max_iter=80, shooting="multiple")
    guess = jnp.linspace(0.0, 1.0, 61)[:, None] * jnp.array([np.pi, 0.0])
    row = speed.time_problem("pendulum", PROBLEM, jnp.zeros(2), jnp.zeros((60, 1)), PARAMS, 2.0, options,
                             bounded=True, repeats=1, batch_sizes=(1,), x_init=guess, start="a line")
    sol = solve(PROBLEM, jnp.zeros(2), jnp.zeros((60, 1)), PARAMS, 2.0, options=options, x_init=guess)
    assert row["shooting"] == "multiple" and row["start"] == "a line"
    assert row["iterations"] == int(sol.iterations) and row["cost"] == float(sol.cost)
    assert row["status"] == "converged" and row["max_gap"] == 0.0 and row["feasible_at"] >= 1
    assert row["vjp_finite"] and row["backward_ms"] > 0
    single = speed.time_problem("pendulum", PROBLEM, jnp.zeros(2), jnp.zeros((60, 1)), PARAMS, 2.0,
                                ILQROptions(max_iter=80), bounded=True, repeats=1, batch_sizes=(1,))
    assert single["shooting"] == "single" and single["max_gap"] == 0.0 and single["feasible_at"] == 0
