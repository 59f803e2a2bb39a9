"""Bad inputs to the receding-horizon controller: each gets an error naming the argument
(and its field) before anything is compiled, and a value that is only known inside a
caller's jit gives ``Status.INVALID_INPUT`` instead of a plan of clamped inputs."""

import jax
import jax.numpy as jnp
import pytest

from vsa_jax import HybridProblem, ILQROptions, Phase, Status, mpc

N, T = 40, 2.0
PROBLEM = HybridProblem((Phase(lambda x, u, p: jnp.array([x[1], u[0] / p["mass"]]), N,
                               lambda x, u, p: 1e-2 * u @ u, -2.0, 2.0),),
                        lambda x, p: 100.0 * jnp.sum((x - p["target"]) ** 2), 2, 1)
OTHER = HybridProblem((Phase(lambda x, u, p: jnp.array([x[1], u[0]]), 7, lambda x, u, p: u @ u),),
                      lambda x, p: x @ x, 2, 1)
MODEL = {"mass": jnp.asarray(1.0), "target": jnp.array([1.0, 0.0])}
OPTIONS = mpc.MPCOptions(ilqr=ILQROptions(max_iter=5))
REF = mpc.Reference(jnp.zeros((N, 1)), jnp.array([T]))
START = mpc.Measurement(jnp.zeros(2), 0, 0.0)


def _plan():
    return mpc.start_plan(PROBLEM, REF, options=OPTIONS)


@pytest.mark.parametrize("measurement, match", [
    (mpc.Measurement(jnp.zeros(2), -1, 0.0), r"measurement\.phase must be an absolute phase number in \[0, 0\]"),
    (mpc.Measurement(jnp.zeros(2), 1, 0.0), r"measurement\.phase must be an absolute phase number in \[0, 0\]"),
    (mpc.Measurement(jnp.zeros(2), 0.5, 0.0), r"measurement\.phase must be an integer"),
    (mpc.Measurement(jnp.zeros(2), 0, -0.5), r"measurement\.elapsed must be a finite time >= 0"),
    (mpc.Measurement(jnp.zeros(2), 0, float("nan")), r"measurement\.elapsed must be a finite time >= 0"),
    (mpc.Measurement(jnp.zeros(3), 0, 0.0), r"measurement\.x must have shape \(2,\), got \(3,\)"),
    ((jnp.zeros(2), 0, 0.0), r"measurement must be a vsa_jax\.mpc\.Measurement"),
])
def test_a_bad_measurement_is_named(measurement, match):
    with pytest.raises(ValueError, match=match):
        mpc.replan(PROBLEM, _plan(), REF, measurement, MODEL, options=OPTIONS)


@pytest.mark.parametrize("reference, match", [
    (mpc.Reference(jnp.zeros((20, 1)), jnp.array([T])), r"reference\.u has 20 steps, fewer than the window's 40"),
    (mpc.Reference(jnp.zeros((N, 2)), jnp.array([T])), r"reference\.u must have shape \(40, 1\)"),
    (mpc.Reference(jnp.zeros((N, 1)), jnp.array([0.0])), r"reference\.durations must be positive"),
    (mpc.Reference(jnp.zeros((N, 1)), jnp.array([T, T])), r"reference\.durations must have shape \(1,\)"),
])
def test_a_reference_that_does_not_cover_the_window_is_named(reference, match):
    with pytest.raises(ValueError, match=match):
        mpc.start_plan(PROBLEM, reference, options=OPTIONS)
    with pytest.raises(ValueError, match=match):
        mpc.replan(PROBLEM, _plan(), reference, START, MODEL, options=OPTIONS)


def test_a_plan_of_another_problem_is_refused():
    other = mpc.start_plan(OTHER, mpc.Reference(jnp.zeros((7, 1)), jnp.array([1.0])))
    with pytest.raises(ValueError, match=r"plan\.u must have shape \(40, 1\), got \(7, 1\) \(a plan of another"):
        mpc.replan(PROBLEM, other, REF, START, MODEL, options=OPTIONS)
    with pytest.raises(ValueError, match=r"plan\.gains must have shape \(40, 1, 2\)"):
        mpc.replan(PROBLEM, _plan()._replace(gains=jnp.zeros((N, 2, 2))), REF, START, MODEL, options=OPTIONS)


def test_counts_options_and_plants_are_named():
    plant = mpc.time_based_plant(PROBLEM, 5, T / N)
    state = mpc.TimedPlantState(jnp.zeros(2), jnp.asarray(0, jnp.int32), jnp.asarray(0.0))
    pp = {"params": MODEL, "durations": jnp.array([T])}
    kw = dict(plant=plant, plant_state=state, plant_params=pp, options=OPTIONS)
    with pytest.raises(TypeError, match=r"num_replans must be an int, got 2\.5"):
        mpc.run(PROBLEM, REF, START, MODEL, num_replans=2.5, **kw)
    for bad in (0, -3):
        with pytest.raises(ValueError, match=r"num_replans must be an int in \[1, inf\]"):
            mpc.run(PROBLEM, REF, START, MODEL, num_replans=bad, **kw)
    with pytest.raises(TypeError, match="options must be an MPCOptions, got an ILQROptions: pass MPCOptions"):
        mpc.run(PROBLEM, REF, START, MODEL, num_replans=2, **dict(kw, options=ILQROptions()))
    with pytest.raises(ValueError, match=r"plant_state\.x must have shape \(2,\), got \(3,\)"):
        mpc.run(PROBLEM, REF, START, MODEL, num_replans=2, **dict(kw, plant_state=state._replace(x=jnp.zeros(3))))
    with pytest.raises(TypeError, match="plant must be a function"):
        mpc.run(PROBLEM, REF, START, MODEL, num_replans=2, **dict(kw, plant="plant"))
    with pytest.raises(ValueError, match=r"replan_every must be an int in \[1, inf\]"):
        mpc.time_based_plant(PROBLEM, 0, T / N)
    with pytest.raises(TypeError, match="dt must be a concrete number"):
        jax.jit(lambda dt: mpc.time_based_plant(PROBLEM, 5, dt))(0.05)
    with pytest.raises(ValueError, match=r"segments must be an int in \[1, inf\]"):
        mpc.execute(plant, _plan(), state, pp, 0)


def test_a_traced_measurement_out_of_range_gives_invalid_input():
    plan = _plan()
    replan = jax.jit(lambda phase, elapsed: mpc.replan(PROBLEM, plan, REF, mpc.Measurement(jnp.zeros(2), phase,
                                                                                           elapsed), MODEL,
                                                       options=OPTIONS).status)
    assert int(replan(0, 0.0)) != int(Status.INVALID_INPUT)
    for phase, elapsed in [(-1, 0.0), (1, 0.0), (0, -0.5), (0, float("inf"))]:
        assert int(replan(phase, elapsed)) == int(Status.INVALID_INPUT)
