"""Brachiation experiments R3-R8 (quick settings) and the duration derivatives of a
multi-phase brachiation task against finite differences."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsa_jax import ILQROptions, duration_derivatives, policy_cost, solve
from vsa_jax.experiments import brachiation_tasks as bt
from vsa_jax.experiments import multiphase, reach_range, swing
from vsa_jax.models import brachiation as br


def _files(out, name):
    assert (out / f"{name}.json").exists()
    assert (out / f"{name}_solutions.npz").exists()
    assert list(out.glob(f"{name}*.png"))
    return json.loads((out / f"{name}.json").read_text())


def test_swing_quick(tmp_path):
    res = swing.run(tmp_path, quick=True)
    assert _files(tmp_path, "swing").keys() == res.keys()
    assert {"variable", "fixed_stiffness", "sweep", "settings", "thesis"} <= res.keys()
    assert {"T", "cost", "miss_m"} <= res["variable"].keys()
    assert {"T", "cost", "u2", "miss_m"} <= res["fixed_stiffness"].keys()
    assert {"T", "cost", "peak_tension_N", "peak_stiffness_Nm_per_rad"} <= res["sweep"][0].keys()
    v, f = res["variable"], res["fixed_stiffness"]
    # R3: a swing near the thesis' optimum that reaches the bar.
    assert 0.7 < v["T"] < 0.9 and v["miss_m"] < 0.01 and v["cost"] < 4.0
    # R4: constant pre-tension costs more; R6: the sweep's ends cost more than the optimum.
    assert f["cost"] > v["cost"]
    assert 0.0 <= f["u2"] <= np.pi / 2
    assert res["sweep"][0]["cost"] > v["cost"] and res["sweep"][-1]["cost"] > v["cost"]
    assert res["settings"]["starts"] >= 2


def test_reach_range_quick(tmp_path):
    res = reach_range.run(tmp_path, quick=True)
    _files(tmp_path, "reach_range")
    for k in ("variable", "fixed_stiffness"):
        assert {"min_m", "max_m"} <= res[k].keys()
        assert len(res[k]["targets"]) == 3
        # the nominal bar 0.46 m is reached in both modes
        assert res[k]["min_m"] <= 0.46 <= res[k]["max_m"]


def test_reach_interval_is_contiguous():
    rows = [{"d_R": d, "miss_m": m} for d, m in
            [(0.40, 0.002), (0.41, 0.02), (0.42, 0.001), (0.43, 0.001), (0.44, 0.003), (0.45, 0.05)]]
    assert reach_range.reach_interval(rows, 0.43) == (0.42, 0.44)
    assert reach_range.reach_interval(rows, 0.45) == (None, None)


def test_multiphase_quick(tmp_path):
    res = multiphase.run(tmp_path, quick=True)
    _files(tmp_path, "multiphase")
    assert {"optimised", "fixed_times", "settings", "thesis"} <= res.keys()
    opt = res["optimised"]
    assert len(opt["T"]) == 3 and np.all(np.diff(opt["T"]) > 0) and len(opt["miss_m"]) == 3
    joint, seq = res["fixed_times"]["joint"], res["fixed_times"]["sequential"]
    assert {"cost", "miss_m"} <= joint.keys() and {"cost", "miss_m"} <= seq.keys()
    # R8: the joint solution starts from the sequential one and can only improve it.
    assert joint["cost"] <= seq["cost"]
    # R7: temporal optimisation does not increase the cost of the fixed-time solution.
    assert opt["cost"] <= joint["cost"] + 1e-9
    assert res["settings"]["swing_up_starts"] >= 2


def test_pumping_frequency_is_the_hanging_mode():
    w = multiphase.natural_frequency(br.BrachiationParams())
    # a compound pendulum of the straight robot: sqrt(m g l_c / I_pivot) ~ 4 rad/s
    assert 3.0 < w < 6.0


def test_duration_gradient_per_phase_matches_finite_differences():
    """dJ/dbeta_j by autodiff through the closed-loop rollout vs central differences of
    the same policy cost, on a three-swing brachiation task with a time cost."""
    steps = (20, 16, 20)
    problem = bt.task_problem(steps, time_cost=True)
    params = bt.task_params((0.46, 0.42, 0.46), w_T=jnp.array([1.0, 0.5, 0.0]))
    x0 = br.start_state(0.42, params["robot"][0])
    durations = jnp.array([0.8, 0.75, 0.8])
    u0 = jnp.zeros((sum(steps), 2)).at[:, 0].set(jnp.linspace(-1.0, 1.0, sum(steps)))
    sol = solve(problem, x0, u0, params, durations, options=ILQROptions(max_iter=10))
    J, _, _ = duration_derivatives(problem, sol, x0, params, durations, hessian=False)
    assert float(J) == pytest.approx(float(sol.cost), rel=1e-9)
    # Controls resting exactly on a bound sit on the kink of the policy's clip, where
    # neither derivative is defined; move the feedforward into the interior so the check
    # compares autodiff and differences of one smooth function.
    sol = sol._replace(u=jnp.clip(sol.u, problem.lower + 0.05, problem.upper - 0.05))
    J, g, _ = duration_derivatives(problem, sol, x0, params, durations, hessian=False)
    assert np.isfinite(float(J))
    cost = jax.jit(lambda b: policy_cost(problem, b, sol, x0, params, durations))
    eps = 1e-6
    for j in range(3):
        e = jnp.zeros(3).at[j].set(eps)
        fd = (cost(1.0 + e) - cost(1.0 - e)) / (2 * eps)
        assert float(g[j]) == pytest.approx(float(fd), rel=1e-5, abs=1e-6)
