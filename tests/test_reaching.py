"""Reaching experiments R1, R2 (one-link MACCEPA-VD) and the settling-time definition."""

import json
import math

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

from vsa_jax.experiments import reaching as R

Q_STAR, E0 = 0.5, 0.5  # oscillators start at q = 0 at rest, target q* = 0.5


def _oscillator(t, omega, zeta):
    """Closed-form q(t), q'(t) of q'' + 2 zeta omega q' + omega^2 (q - q*) = 0 from rest at 0."""
    if zeta < 1.0:
        wd = omega * math.sqrt(1.0 - zeta**2)
        ex = np.exp(-zeta * omega * t)
        e = -E0 * ex * (np.cos(wd * t) + zeta * omega / wd * np.sin(wd * t))
        v = E0 * ex * (omega**2 / wd) * np.sin(wd * t)
    elif zeta == 1.0:
        ex = np.exp(-omega * t)
        e = -E0 * (1.0 + omega * t) * ex
        v = E0 * omega**2 * t * ex
    else:
        s = math.sqrt(zeta**2 - 1.0)
        r1, r2 = -omega * (zeta - s), -omega * (zeta + s)
        c1, c2 = -E0 * r2 / (r2 - r1), E0 * r1 / (r2 - r1)
        e = c1 * np.exp(r1 * t) + c2 * np.exp(r2 * t)
        v = c1 * r1 * np.exp(r1 * t) + c2 * r2 * np.exp(r2 * t)
    return Q_STAR + e, v


def _last_exit(f, t_end):
    """Last time f(t) = |signal| - tol crosses zero (root of the closed form by brentq)."""
    t = np.linspace(0.0, t_end, 200_001)
    vals = f(t)
    idx = np.flatnonzero(vals >= 0.0)
    if idx.size == 0:
        return 0.0
    i = idx[-1]
    assert i < t.size - 1, "not settled within the record"
    return brentq(f, t[i], t[i + 1], xtol=1e-12)


@pytest.mark.parametrize("omega, zeta", [(6.0, 0.3), (6.0, 1.0), (6.0, 2.5), (15.0, 0.1)])
def test_settling_time_matches_closed_form(omega, zeta):
    t_end = 12.0
    ref = max(
        _last_exit(lambda t: np.abs(_oscillator(t, omega, zeta)[0] - Q_STAR) - R.POS_TOL, t_end),
        _last_exit(lambda t: np.abs(_oscillator(t, omega, zeta)[1]) - R.VEL_TOL, t_end),
    )
    dt = 1e-3
    t = np.arange(0.0, t_end, dt)
    q, qd = _oscillator(t, omega, zeta)
    got = R.settling_time(t, q, qd, Q_STAR)
    assert abs(got - ref) < 0.2 * dt, (got, ref)
    # a coarse sampling still lands within one step
    t = np.arange(0.0, t_end, 0.02)
    q, qd = _oscillator(t, omega, zeta)
    assert abs(R.settling_time(t, q, qd, Q_STAR) - ref) < 0.02


def test_settling_time_edge_cases():
    t = np.linspace(0.0, 1.0, 11)
    assert R.settling_time(t, np.full(11, Q_STAR), np.zeros(11), Q_STAR) == 0.0
    q = np.full(11, Q_STAR)
    q[-1] += 0.05
    assert R.settling_time(t, q, np.zeros(11), Q_STAR) == math.inf


def test_coupled_scheme_is_critically_damped_where_not_clipped():
    """Scheme (i): xi = 1 wherever 0 < u3 < 1, b = b_max where the command saturates."""
    N = 200
    problem = R.reaching_problem(N, False)
    prm = R.reaching_params(fixed=(1.0, 1.0, 1.0), coupled=1.0)
    u = jnp.broadcast_to(jnp.array([R.U1_FIXED, R.U2_FIXED, 0.0]), (N, 3))
    x, _, cost = R._rollout(problem, R.initial_state(False), u, prm, jnp.asarray(2.0))
    rec = R._record(problem, x, u, prm, cost, 2.0)
    inside = (rec["u"][:, 2] > 1e-9) & (rec["u"][:, 2] < 1 - 1e-9)
    saturated = rec["u"][:, 2] >= 1 - 1e-9
    assert inside.sum() > N // 2 and saturated.any()  # both regimes occur on this motion
    np.testing.assert_allclose(rec["xi"][inside], 1.0, rtol=1e-10)
    np.testing.assert_allclose(rec["b"][saturated], 0.06, rtol=1e-12)
    assert np.all(rec["xi"][saturated] < 1.0)


def test_fixed_commands_are_held_and_problem_not_rebuilt():
    prm = R.reaching_params(fixed=(1.0, 1.0, 0.0))
    ue = R.applied_controls(jnp.zeros(2), jnp.array([0.9, 0.1, 0.4]), prm)
    np.testing.assert_allclose(ue, [R.U1_FIXED, R.U2_FIXED, 0.4])
    assert R.reaching_problem(50, False) is R.reaching_problem(50, False)


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("reaching")
    return out, R.run(out, quick=True)


def test_quick_experiment_files_and_keys(quick):
    out, _ = quick
    data = json.loads((out / "reaching.json").read_text())
    for k in ("fixed_xi", "fixed_b", "variable_b", "servo", "settings", "thesis"):
        assert k in data
    for k in ("fixed_xi", "fixed_b", "variable_b"):
        assert {"cost", "settling_s"} <= set(data[k])
    assert "u3" in data["fixed_b"] and 0.0 <= data["fixed_b"]["u3"] <= 1.0
    for speed in ("fast", "slow"):
        for k in ("fixed_b", "variable_b"):
            assert {"cost", "settling_s"} <= set(data["servo"][speed][k])
    npz = np.load(out / "reaching_solutions.npz")
    assert npz["r1_variable_b_u"].shape[1] == 3 and "settings_json" in npz
    assert npz["r2_slow_fixed_b_x"].shape[1] == 6
    for name in ("reaching_r1.png", "reaching_r2.png"):
        assert (out / name).stat().st_size > 10_000


def test_quick_experiment_orderings(quick):
    """The thesis' qualitative results: R1 fixed xi = 1 worst, variable damping best (cost
    and settling); R2 variable damping never worse, and its advantage larger with slow
    servos than with fast ones."""
    _, res = quick
    assert res["fixed_xi"]["cost"] > res["fixed_b"]["cost"] > res["variable_b"]["cost"]
    assert res["variable_b"]["settling_s"] < min(res["fixed_xi"]["settling_s"],
                                                 res["fixed_b"]["settling_s"])
    for speed in ("fast", "slow"):
        s = res["servo"][speed]
        assert s["variable_b"]["cost"] <= s["fixed_b"]["cost"]
    slow, fast = res["servo"]["slow"], res["servo"]["fast"]
    assert slow["fixed_cost_worse_pct"] > fast["fixed_cost_worse_pct"]
    # slow servos cost more than ideal ones
    assert slow["variable_b"]["cost"] > fast["variable_b"]["cost"]
