"""Invalid input is refused with an error naming the argument, everywhere in the public
entry points: problem construction, the problem functions' outputs, solver and timing
options, solve / rollout / policy arguments, and (under jit / vmap) the run-time status
``INVALID_INPUT``. Durations settle honestly: ``converged`` needs a converged inner solve.

The problems are tiny and built once at module level, so every program compiles once.
"""

import re

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vsa_jax import (
    BoundsMode,
    HybridProblem,
    ILQROptions,
    Phase,
    Status,
    TimingMethod,
    TimingOptions,
    closed_loop_rollout,
    duration_derivatives,
    integrators,
    linearize,
    optimise_durations,
    policy,
    rollout,
    solve,
    trajectory_cost,
)
from vsa_jax.ilqr import StepIndexError, check_problem_functions
from vsa_jax.problem import ArgumentTypeError, ProblemFunctionError

N = 10
OPTS = ILQROptions(max_iter=5)


def pendulum(x, u, p):
    return jnp.array([x[1], -p["g"] * jnp.sin(x[0]) + u[0]])


def running(x, u, p):
    return 1e-2 * u @ u


def terminal(x, p):
    return 10.0 * jnp.sum((x - p["target"]) ** 2)


# The swing-up needs more than OPTS.max_iter iterations: its solves stop at MAX_ITER.
PROBLEM = HybridProblem((Phase(pendulum, N, running, -3.0, 3.0),), terminal, 2, 1)
PARAMS = {"g": 9.81, "target": jnp.array([np.pi, 0.0])}
X0 = jnp.zeros(2)
U0 = jnp.zeros((N, 1))
SOLUTION = solve(PROBLEM, X0, U0, PARAMS, 1.0, options=OPTS)


def _good_functions():
    """The functions of a two-phase problem with every optional function present."""
    return dict(
        dyn0=pendulum, dyn1=pendulum, run0=running, run1=running,
        via0=lambda x, p: jnp.sum(x ** 2), via1=lambda x, p: x[0] ** 2,
        tr0=lambda x, p: jnp.array([x[0], -0.5 * x[1]]),
        terminal=terminal, duration=lambda T, p: 0.1 * jnp.sum(T),
        integrator=integrators.euler)


def _two_phase(**override):
    fn = dict(_good_functions(), **override)
    phases = (Phase(fn["dyn0"], 4, fn["run0"], -1.0, 1.0, fn["via0"], fn["tr0"]),
              Phase(fn["dyn1"], 4, fn["run1"], -1.0, 1.0, fn["via1"]))
    return HybridProblem(phases, fn["terminal"], 2, 1, duration_cost=fn["duration"],
                         integrator=fn["integrator"])


def _solve_two_phase(problem):
    return solve(problem, X0, jnp.zeros((8, 1)), PARAMS, jnp.array([0.5, 0.5]), options=OPTS)


def test_the_good_two_phase_problem_passes_the_checks():
    check_problem_functions(_two_phase(), PARAMS)


# --------------------------------------------------------------------------------------
# What the problem functions return
# --------------------------------------------------------------------------------------

def _bad_integrator(f, x, u, dt, p):
    return jnp.concatenate([x + dt * f(x, u, p), x[:1]])


BAD_OUTPUTS = [
    # (override, the function named, what the message says)
    (dict(dyn1=lambda x, u, p: x[:1]), r"phases\[1\]\.dynamics", r"shape \(1,\), expected \(2,\)"),
    (dict(dyn1=lambda x, u, p: x[0]), r"phases\[1\]\.dynamics", r"shape \(\), expected \(2,\)"),
    (dict(dyn0=lambda x, u, p: jnp.ones(3)), r"phases\[0\]\.dynamics", r"shape \(3,\), expected \(2,\)"),
    (dict(dyn0=lambda x, u, p: jnp.outer(x, x)), r"phases\[0\]\.dynamics", r"shape \(2, 2\)"),
    (dict(dyn0=lambda x, u, p: jnp.array([1, 2])), r"phases\[0\]\.dynamics", r"dtype int"),
    (dict(dyn0=lambda x, u, p: x.astype(jnp.complex128) * 1j), r"phases\[0\]\.dynamics", r"dtype complex"),
    (dict(dyn1=lambda x, u, p: x > 0), r"phases\[1\]\.dynamics", r"dtype bool"),
    (dict(dyn0=lambda x, u, p: (x[1], u[0])), r"phases\[0\]\.dynamics", r"returned a tuple"),
    (dict(dyn0=lambda x, u, p: [x[1], u[0]]), r"phases\[0\]\.dynamics", r"returned a list"),
    (dict(dyn0=lambda x, u, p: None), r"phases\[0\]\.dynamics", r"returned None"),
    (dict(run0=lambda x, u, p: u), r"phases\[0\]\.running_cost", r"shape \(1,\), expected a scalar \(\)"),
    (dict(run1=lambda x, u, p: x ** 2), r"phases\[1\]\.running_cost", r"shape \(2,\), expected a scalar"),
    (dict(run0=lambda x, u, p: 0), r"phases\[0\]\.running_cost", r"dtype int"),
    (dict(run0=lambda x, u, p: u[0].astype(jnp.complex128) * 1j), r"phases\[0\]\.running_cost", r"dtype complex"),
    (dict(run1=lambda x, u, p: u[0] > 0), r"phases\[1\]\.running_cost", r"dtype bool"),
    (dict(via0=lambda x, p: x), r"phases\[0\]\.via_cost", r"shape \(2,\), expected a scalar"),
    (dict(via1=lambda x, p: x[:1]), r"phases\[1\]\.via_cost", r"shape \(1,\), expected a scalar"),
    (dict(tr0=lambda x, p: x[0]), r"phases\[0\]\.transition", r"shape \(\), expected \(2,\)"),
    (dict(tr0=lambda x, p: jnp.ones(3)), r"phases\[0\]\.transition", r"shape \(3,\), expected \(2,\)"),
    (dict(tr0=lambda x, p: x.astype(jnp.complex128)), r"phases\[0\]\.transition", r"dtype complex"),
    (dict(terminal=lambda x, p: jnp.ones(3)), r"terminal_cost", r"shape \(3,\), expected a scalar \(\)"),
    (dict(terminal=lambda x, p: jnp.sum(x.astype(jnp.complex128)) * 1j), r"terminal_cost", r"dtype complex"),
    (dict(terminal=lambda x, p: jnp.sum(x) > 0), r"terminal_cost", r"dtype bool"),
    (dict(duration=lambda T, p: T), r"duration_cost", r"shape \(2,\), expected a scalar"),
    (dict(duration=lambda T, p: 1), r"duration_cost", r"dtype int"),
    (dict(integrator=_bad_integrator), r"integrator", r"shape \(3,\), expected \(2,\)"),
]


@pytest.mark.parametrize("override, name, what", BAD_OUTPUTS)
def test_problem_function_outputs_are_checked_and_named(override, name, what):
    problem = _two_phase(**override)
    with pytest.raises(ValueError, match=name) as info:
        _solve_two_phase(problem)
    assert re.search(what, str(info.value)), str(info.value)
    assert isinstance(info.value, ProblemFunctionError)


def _needs_missing_key(x, u, p):
    return pendulum(x, u, p) * p["missing"]


def _python_branch(x, u, p):
    if x[0] > 0:  # a Python branch on a traced value
        return pendulum(x, u, p)
    return -pendulum(x, u, p)


RAISING = [
    (dict(dyn0=_needs_missing_key), r"phases\[0\]\.dynamics raised KeyError"),
    (dict(dyn1=_python_branch), r"phases\[1\]\.dynamics raised"),
    (dict(dyn0=lambda x, p: x), r"phases\[0\]\.dynamics raised TypeError"),  # wrong arity
    (dict(run1=lambda x, u, p: x[0, 1] ** 2), r"phases\[1\]\.running_cost raised IndexError"),
    (dict(via0=lambda x, p: jnp.dot(x, jnp.ones(3))), r"phases\[0\]\.via_cost raised TypeError"),
    (dict(tr0=lambda x, p: x @ jnp.ones((3, 3))), r"phases\[0\]\.transition raised TypeError"),
    (dict(terminal=lambda x, p: p["nope"] * x[0]), r"terminal_cost raised KeyError"),
    (dict(duration=lambda T, p: T[0, 0]), r"duration_cost raised IndexError"),
    (dict(integrator=lambda f, x, u, p: x), r"integrator .*raised TypeError"),
]


@pytest.mark.parametrize("override, match", RAISING)
def test_exceptions_inside_problem_functions_name_the_function(override, match):
    with pytest.raises(ValueError, match=match) as info:
        _solve_two_phase(_two_phase(**override))
    assert info.value.__cause__ is not None  # the original exception is chained


@pytest.mark.parametrize("entry", ["rollout", "closed_loop_rollout", "trajectory_cost", "linearize",
                                   "solve_jit", "solve_vmap"])
def test_function_checks_run_in_every_entry_point(entry):
    problem = HybridProblem((Phase(lambda x, u, p: x[:1], N, running),), terminal, 2, 1)
    d = jnp.array([1.0])
    calls = {
        "rollout": lambda: rollout(problem, X0, U0, PARAMS, d),
        "closed_loop_rollout": lambda: closed_loop_rollout(problem, X0, U0, jnp.zeros((N + 1, 2)),
                                                           jnp.zeros((N, 1, 2)), PARAMS, d),
        "trajectory_cost": lambda: trajectory_cost(problem, jnp.zeros((N + 1, 2)), jnp.zeros((0, 2)), U0,
                                                   PARAMS, d),
        "linearize": lambda: linearize(problem, jnp.zeros((N + 1, 2)), jnp.zeros((0, 2)), U0, PARAMS, d),
        "solve_jit": lambda: jax.jit(lambda x0: solve(problem, x0, U0, PARAMS, 1.0, options=OPTS).cost)(X0),
        "solve_vmap": lambda: jax.vmap(lambda p: solve(problem, X0, U0, p, 1.0, options=OPTS).cost)(
            {"g": jnp.ones(2), "target": jnp.zeros((2, 2))}),
    }
    with pytest.raises(ValueError, match=r"phases\[0\]\.dynamics returned shape \(1,\), expected \(2,\)"):
        calls[entry]()


def test_function_checks_are_cached_per_problem_and_params_structure():
    traces = []

    def dyn(x, u, p):
        traces.append(1)
        return pendulum(x, u, p)

    problem = HybridProblem((Phase(dyn, N, running),), terminal, 2, 1)
    check_problem_functions(problem, PARAMS)
    first = len(traces)
    assert first >= 1
    check_problem_functions(problem, {"g": 1.0, "target": jnp.array([0.0, 1.0])})  # same structure
    assert len(traces) == first
    check_problem_functions(problem, {"g": jnp.ones(()), "target": jnp.zeros(2), "extra": 1.0})
    assert len(traces) > first  # a new structure is checked again


# --------------------------------------------------------------------------------------
# Problem construction
# --------------------------------------------------------------------------------------

def _phase(**kw):
    args = dict(dynamics=pendulum, num_steps=N, running_cost=running)
    args.update(kw)
    return Phase(**args)


BAD_PHASES = [
    (dict(dynamics=3), r"Phase\.dynamics must be a callable"),
    (dict(dynamics=None), r"Phase\.dynamics must be a callable"),
    (dict(running_cost="r"), r"Phase\.running_cost must be a callable"),
    (dict(via_cost=1.0), r"Phase\.via_cost must be a callable or None"),
    (dict(transition=np.eye(2)), r"Phase\.transition must be a callable or None"),
    (dict(num_steps=0), r"Phase\.num_steps must be a positive int"),
    (dict(num_steps=-3), r"Phase\.num_steps must be a positive int"),
    (dict(num_steps=True), r"Phase\.num_steps must be a positive int"),
    (dict(num_steps=10.0), r"Phase\.num_steps must be a positive int"),
    (dict(num_steps="10"), r"Phase\.num_steps must be a positive int"),
    (dict(name=3), r"Phase\.name must be a str"),
]


@pytest.mark.parametrize("kw, match", BAD_PHASES)
def test_bad_phase_arguments_are_named(kw, match):
    with pytest.raises(ValueError, match=match) as info:
        _phase(**kw)
    if "must be a callable" in match or kw.get("num_steps") in (True, 10.0, "10"):
        assert isinstance(info.value, (ArgumentTypeError, TypeError))


BAD_BOUNDS = [
    (dict(u_min=[-1.0, -1.0, -1.0]), r"phases\[0\]\.u_min must be a scalar or have shape \(2,\)"),
    (dict(u_max=[1.0]), r"phases\[0\]\.u_max must be a scalar or have shape \(2,\)"),
    (dict(u_max=np.ones((4, 2))), r"phases\[0\]\.u_max must be a scalar or have shape"),
    (dict(u_min="low"), r"phases\[0\]\.u_min must hold real numbers"),
    (dict(u_min=[True, False]), r"phases\[0\]\.u_min must hold real numbers"),
    (dict(u_max=1.0 + 2j), r"phases\[0\]\.u_max must hold real numbers"),
    (dict(u_max=None), r"phases\[0\]\.u_max must hold real numbers"),
    (dict(u_min=[np.nan, 0.0]), r"phases\[0\]\.u_min must not contain NaN"),
    (dict(u_min=np.inf), r"phases\[0\]\.u_min must not be \+inf"),
    (dict(u_min=[0.0, np.inf]), r"phases\[0\]\.u_min must not be \+inf"),
    (dict(u_max=-np.inf), r"phases\[0\]\.u_max must not be -inf"),
    (dict(u_min=1.0, u_max=[2.0, 0.5]), r"phases\[0\]: u_min > u_max in control component\(s\) \[1\]"),
]


@pytest.mark.parametrize("kw, match", BAD_BOUNDS)
def test_bad_control_bounds_are_named(kw, match):
    def dyn(x, u, p):
        return pendulum(x, u[:1], p)

    with pytest.raises(ValueError, match=match):
        HybridProblem((Phase(dyn, N, running, **kw),), terminal, 2, 2)


def test_infinite_bounds_mean_no_bound():
    problem = HybridProblem((Phase(pendulum, N, running, [-np.inf], [np.inf]),), terminal, 2, 1)
    assert np.all(np.isinf(problem.lower)) and np.all(np.isinf(problem.upper))


BAD_PROBLEMS = [
    (dict(phases=_phase()), r"phases must be a tuple of Phase objects, got a single Phase"),
    (dict(phases=()), r"phases must hold at least one Phase"),
    (dict(phases=(pendulum,)), r"phases\[0\] is not a Phase"),
    (dict(phases=(_phase(), "phase")), r"phases\[1\] is not a Phase"),
    (dict(phases={"a": _phase()}), r"phases must be a tuple of Phase objects"),
    (dict(phases=(_phase(transition=lambda x, p: x),)), r"phases\[0\]\.transition must be None"),
    (dict(terminal_cost=None), r"terminal_cost must be a callable"),
    (dict(terminal_cost=1.0), r"terminal_cost must be a callable"),
    (dict(duration_cost="time"), r"duration_cost must be a callable or None"),
    (dict(integrator="rk4"), r"integrator must be a callable"),
    (dict(state_dim=0), r"state_dim must be a positive int"),
    (dict(state_dim=2.0), r"state_dim must be a positive int"),
    (dict(state_dim=True), r"state_dim must be a positive int"),
    (dict(control_dim="1"), r"control_dim must be a positive int"),
    (dict(control_dim=-1), r"control_dim must be a positive int"),
]


@pytest.mark.parametrize("kw, match", BAD_PROBLEMS)
def test_bad_problem_arguments_are_named(kw, match):
    args = dict(phases=(_phase(),), terminal_cost=terminal, state_dim=2, control_dim=1)
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        HybridProblem(**args)


def test_a_list_of_phases_is_accepted():
    problem = HybridProblem([_phase()], terminal, np.int64(2), 1)
    assert isinstance(problem.phases, tuple) and type(problem.state_dim) is int


# --------------------------------------------------------------------------------------
# Options
# --------------------------------------------------------------------------------------

BAD_ILQR_OPTIONS = [
    (dict(max_iter=0), r"ILQROptions\.max_iter must be an int in \[1,"),
    (dict(max_iter=1.5), r"ILQROptions\.max_iter must be an int"),
    (dict(max_iter=10.0), r"ILQROptions\.max_iter must be an int"),
    (dict(max_iter="10"), r"ILQROptions\.max_iter must be an int"),
    (dict(max_iter=True), r"ILQROptions\.max_iter must be an int"),
    (dict(max_iter=10 ** 9), r"ILQROptions\.max_iter must be an int in"),
    (dict(tol=np.nan), r"ILQROptions\.tol must be a finite number"),
    (dict(tol=np.inf), r"ILQROptions\.tol must be a finite number"),
    (dict(tol=-1e-7), r"ILQROptions\.tol must lie in \[0, 1\)"),
    (dict(tol=1.0), r"ILQROptions\.tol must lie in \[0, 1\)"),
    (dict(tol="1e-7"), r"ILQROptions\.tol must be a real number"),
    (dict(tol=None), r"ILQROptions\.tol must be a real number"),
    (dict(tol=1e-7 + 0j), r"ILQROptions\.tol must be a real number"),
    (dict(stall_tol=-1.0), r"ILQROptions\.stall_tol must lie in \[0, 1\)"),
    (dict(stall_iterations=0), r"ILQROptions\.stall_iterations must be an int in \[1, 1000\]"),
    (dict(stall_iterations=2.0), r"ILQROptions\.stall_iterations must be an int"),
    (dict(bounds="newton"), r"ILQROptions\.bounds must be a BoundsMode or one of 'box_qp', 'clamp'"),
    (dict(bounds=1), r"ILQROptions\.bounds must be a BoundsMode"),
    (dict(bounds=TimingMethod.NEWTON), r"ILQROptions\.bounds must be a BoundsMode"),
    (dict(mu_init=-1.0), r"ILQROptions\.mu_init must lie in \[0, inf\]"),
    (dict(mu_init=np.nan), r"ILQROptions\.mu_init must be a finite number"),
    (dict(mu_init=1e12), r"ILQROptions\.mu_init .* must not exceed ILQROptions\.mu_max"),
    (dict(mu_min=-1e-6), r"ILQROptions\.mu_min must lie in"),
    (dict(mu_min=1e11), r"ILQROptions\.mu_min .* must not exceed ILQROptions\.mu_max"),
    (dict(mu_max=np.inf), r"ILQROptions\.mu_max must be a finite number"),
    (dict(mu_max=0.0), r"ILQROptions\.mu_max must lie in \(0, inf\]"),
    (dict(mu_factor=1.0), r"ILQROptions\.mu_factor must lie in \(1, inf\]"),
    (dict(mu_factor=0.5), r"ILQROptions\.mu_factor must lie in"),
    (dict(mu_factor=np.inf), r"ILQROptions\.mu_factor must be a finite number"),
    (dict(alphas=()), r"ILQROptions\.alphas must be a non-empty tuple"),
    (dict(alphas=0.5), r"ILQROptions\.alphas must be a non-empty tuple"),
    (dict(alphas="1"), r"ILQROptions\.alphas must be a non-empty tuple"),
    (dict(alphas=(1.0, 0.0)), r"ILQROptions\.alphas\[1\] must lie in \(0, 1\]"),
    (dict(alphas=(1.0, -0.5)), r"ILQROptions\.alphas\[1\] must lie in \(0, 1\]"),
    (dict(alphas=(2.0,)), r"ILQROptions\.alphas\[0\] must lie in \(0, 1\]"),
    (dict(alphas=(1.0, np.nan)), r"ILQROptions\.alphas\[1\] must be a finite number"),
    (dict(alphas=(np.inf,)), r"ILQROptions\.alphas\[0\] must be a finite number"),
    (dict(alphas=(1.0, True)), r"ILQROptions\.alphas\[1\] must be a real number"),
    (dict(alphas=(1e-9,)), r"largest of ILQROptions\.alphas .* at least ILQROptions\.alpha_decrease"),
    (dict(parallel_line_search=1), r"ILQROptions\.parallel_line_search must be True or False"),
    (dict(parallel_line_search="yes"), r"ILQROptions\.parallel_line_search must be True or False"),
    (dict(accept_ratio=-0.1), r"ILQROptions\.accept_ratio must lie in \[0, 1\)"),
    (dict(accept_ratio=1.0), r"ILQROptions\.accept_ratio must lie in \[0, 1\)"),
    (dict(accept_ratio=np.nan), r"ILQROptions\.accept_ratio must be a finite number"),
    (dict(alpha_decrease=0.0), r"ILQROptions\.alpha_decrease must lie in \(0, 1\]"),
    (dict(alpha_decrease=1.5), r"ILQROptions\.alpha_decrease must lie in"),
    (dict(alpha_increase=-0.01), r"ILQROptions\.alpha_increase must lie in \[0, 1\)"),
    (dict(alpha_increase=0.6), r"ILQROptions\.alpha_increase .* must be smaller than ILQROptions\.alpha_decrease"),
    (dict(alpha_increase=np.inf), r"ILQROptions\.alpha_increase must be a finite number"),
    (dict(qp_iterations=0), r"ILQROptions\.qp_iterations must be an int in \[1, 1000\]"),
    (dict(qp_iterations=2.0), r"ILQROptions\.qp_iterations must be an int"),
    (dict(qp_iterations=-1), r"ILQROptions\.qp_iterations must be an int in"),
    (dict(final_gains=None), r"ILQROptions\.final_gains must be True or False"),
    (dict(final_gains=0), r"ILQROptions\.final_gains must be True or False"),
]


@pytest.mark.parametrize("kw, match", BAD_ILQR_OPTIONS)
def test_bad_ilqr_options_name_the_field(kw, match):
    with pytest.raises(ValueError, match=match):
        ILQROptions(**kw)


def test_ilqr_options_accept_enum_values_as_strings_and_keep_defaults():
    assert ILQROptions(bounds="box_qp") == ILQROptions()
    assert ILQROptions(bounds="clamp").bounds is BoundsMode.CLAMP
    assert ILQROptions(bounds="CLAMP").bounds is BoundsMode.CLAMP
    opts = ILQROptions(max_iter=np.int64(7), tol=np.float64(1e-6), mu_init=0, alphas=[1, 0.5, 0.5],
                       parallel_line_search=np.bool_(True))
    assert type(opts.max_iter) is int and type(opts.tol) is float and type(opts.mu_init) is float
    assert opts.alphas == (1.0, 0.5, 0.5) and opts.parallel_line_search is True
    hash(opts)
    d = ILQROptions()
    assert (d.max_iter, d.tol, d.bounds, d.mu_init, d.mu_min, d.mu_max, d.mu_factor) == (
        100, 1e-5, BoundsMode.BOX_QP, 1.0, 1e-6, 1e10, 1.6)
    assert (d.stall_tol, d.stall_iterations) == (1e-13, 10)
    assert d.alphas == (1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125, 0.01, 0.001)
    assert (d.accept_ratio, d.alpha_decrease, d.alpha_increase, d.qp_iterations) == (1e-4, 0.5, 0.01, 8)


class _NotAnOptimizer:
    init = None


BAD_TIMING_OPTIONS = [
    (dict(max_outer=0), r"TimingOptions\.max_outer must be an int in \[1,"),
    (dict(max_outer=2.5), r"TimingOptions\.max_outer must be an int"),
    (dict(max_outer=False), r"TimingOptions\.max_outer must be an int"),
    (dict(method="newtonian"), r"TimingOptions\.method must be a TimingMethod or one of 'newton', "
                               r"'gradient', 'optax'"),
    (dict(method=BoundsMode.CLAMP), r"TimingOptions\.method must be a TimingMethod"),
    (dict(method=TimingMethod.OPTAX), r"TimingOptions\.method OPTAX needs TimingOptions\.optimizer"),
    (dict(method="optax"), r"TimingOptions\.method OPTAX needs TimingOptions\.optimizer"),
    (dict(optimizer=_NotAnOptimizer()), r"TimingOptions\.optimizer must be an optax"),
    (dict(optimizer="adam"), r"TimingOptions\.optimizer must be an optax"),
    (dict(eta=0.0), r"TimingOptions\.eta must lie in \(0, inf\]"),
    (dict(eta=-0.1), r"TimingOptions\.eta must lie in"),
    (dict(eta=np.nan), r"TimingOptions\.eta must be a finite number"),
    (dict(eta=np.inf), r"TimingOptions\.eta must be a finite number"),
    (dict(max_step=0.0), r"TimingOptions\.max_step must lie in \(0, 1\)"),
    (dict(max_step=1.0), r"TimingOptions\.max_step must lie in \(0, 1\)"),
    (dict(max_step=np.nan), r"TimingOptions\.max_step must be a finite number"),
    (dict(max_step=1e-9), r"TimingOptions\.max_step .* must be larger than TimingOptions\.tol"),
    (dict(tol=-1e-4), r"TimingOptions\.tol must lie in \[0, 1\)"),
    (dict(tol=np.inf), r"TimingOptions\.tol must be a finite number"),
    (dict(tol="small"), r"TimingOptions\.tol must be a real number"),
    (dict(backtracks=-1), r"TimingOptions\.backtracks must be an int in \[0, 60\]"),
    (dict(backtracks=1.0), r"TimingOptions\.backtracks must be an int"),
    (dict(backtracks=1000), r"TimingOptions\.backtracks must be an int in"),
    (dict(ilqr=None), r"TimingOptions\.ilqr must be an ILQROptions"),
    (dict(ilqr={"max_iter": 5}), r"TimingOptions\.ilqr must be an ILQROptions"),
]


@pytest.mark.parametrize("kw, match", BAD_TIMING_OPTIONS)
def test_bad_timing_options_name_the_field(kw, match):
    with pytest.raises(ValueError, match=match):
        TimingOptions(**kw)


def test_timing_options_accept_enum_values_as_strings():
    assert TimingOptions(method="newton") == TimingOptions()
    assert TimingOptions(method="gradient").method is TimingMethod.GRADIENT
    assert TimingOptions(method="optax", optimizer=optax.adam(0.1)).method is TimingMethod.OPTAX


# --------------------------------------------------------------------------------------
# solve's arguments
# --------------------------------------------------------------------------------------

BAD_SOLVE_ARGS = [
    (dict(x0=jnp.zeros(3)), r"x0 must have shape \(2,\)"),
    (dict(x0=jnp.zeros((1, 2))), r"x0 must have shape \(2,\)"),
    (dict(x0=0.0), r"x0 must have shape \(2,\)"),
    (dict(x0=jnp.zeros(2, dtype=jnp.complex128)), r"x0 must hold real numbers"),
    (dict(x0=np.array([True, False])), r"x0 must hold real numbers"),
    (dict(x0="00"), r"x0 must hold real numbers"),
    (dict(x0=np.array(["a", "b"])), r"x0 must hold real numbers"),
    (dict(x0=None), r"x0 must be an array of real numbers"),
    (dict(x0=[[0.0], [0.0, 1.0]]), r"x0 must be an array of real numbers"),
    (dict(x0=[np.nan, 0.0]), r"x0 contains non-finite"),
    (dict(x0=[0.0, -np.inf]), r"x0 contains non-finite"),
    (dict(u_init=np.zeros((N - 1, 1))), r"u_init must have shape \(10, 1\)"),
    (dict(u_init=np.zeros((N, 2))), r"u_init must have shape \(10, 1\)"),
    (dict(u_init=np.zeros(N)), r"u_init must have shape \(10, 1\)"),
    (dict(u_init=np.zeros((N, 1), bool)), r"u_init must hold real numbers"),
    (dict(u_init=np.zeros((N, 1), complex)), r"u_init must hold real numbers"),
    (dict(u_init=None), r"u_init must be an array of real numbers"),
    (dict(u_init=np.full((N, 1), np.nan)), r"u_init contains non-finite"),
    (dict(durations=[1.0, 1.0]), r"durations must have shape \(1,\)"),
    (dict(durations=np.ones((1, 1))), r"durations must have shape \(1,\)"),
    (dict(durations=-1.0), r"durations must be positive"),
    (dict(durations=0.0), r"durations must be positive"),
    (dict(durations=np.inf), r"durations contains non-finite"),
    (dict(durations=np.nan), r"durations contains non-finite"),
    (dict(durations=True), r"durations must hold real numbers"),
    (dict(durations="1.0"), r"durations must hold real numbers"),
    (dict(durations=1.0 + 0j), r"durations must hold real numbers"),
    (dict(params={"g": np.nan, "target": jnp.zeros(2)}), r"params\['g'\] contains non-finite"),
    (dict(params={"g": 9.81, "target": jnp.array([0.0, np.inf])}), r"params\['target'\] contains non-finite"),
    (dict(params={"g": "9.81", "target": jnp.zeros(2)}), r"params\['g'\] must be an array"),
    (dict(params={"g": 9.81 + 1j, "target": jnp.zeros(2)}), r"params\['g'\] must be an array of bools, ints"),
    (dict(params={"g": 9.81, "target": [0.0, object()]}), r"params\['target'\]\[1\] must be an array"),
    (dict(params={"g": 9.81}), r"terminal_cost raised KeyError"),
    (dict(params={"g": 9.81, "target": jnp.zeros(3)}), r"terminal_cost raised"),
    (dict(problem="pendulum"), r"problem must be a HybridProblem"),
    (dict(options=dict(max_iter=5)), r"options must be an ILQROptions"),
    (dict(options=TimingOptions()), r"options must be an ILQROptions"),
    (dict(warm_start=np.zeros((N, 1))), r"warm_start must be a Solution"),
    (dict(warm_start=SOLUTION._replace(u=jnp.zeros((3, 1)))), r"warm_start\.u must have shape \(10, 1\)"),
    (dict(warm_start=SOLUTION._replace(u=jnp.full((N, 1), np.nan))), r"warm_start\.u contains non-finite"),
]


@pytest.mark.parametrize("kw, match", BAD_SOLVE_ARGS)
def test_bad_solve_arguments_are_named(kw, match):
    args = dict(problem=PROBLEM, x0=X0, u_init=U0, params=PARAMS, durations=1.0, options=OPTS,
                warm_start=None)
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        solve(args["problem"], args["x0"], args["u_init"], args["params"], args["durations"],
              options=args["options"], warm_start=args["warm_start"])


BAD_ROLLOUT_ARGS = [
    (dict(x0=jnp.zeros(3)), r"x0 must have shape \(2,\)"),
    (dict(x0=jnp.zeros(2, complex)), r"x0 must hold real numbers"),
    (dict(u=jnp.zeros((N + 1, 1))), r"u must have shape \(10, 1\)"),
    (dict(u=jnp.zeros((N, 1), bool)), r"u must hold real numbers"),
    (dict(durations=jnp.ones(2)), r"durations must have shape \(1,\)"),
]


@pytest.mark.parametrize("kw, match", BAD_ROLLOUT_ARGS)
def test_bad_rollout_arguments_are_named(kw, match):
    args = dict(x0=X0, u=U0, durations=jnp.ones(1))
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        rollout(PROBLEM, args["x0"], args["u"], PARAMS, args["durations"])


# --------------------------------------------------------------------------------------
# Under jit / vmap: shape and dtype errors still raise, value errors give INVALID_INPUT
# --------------------------------------------------------------------------------------

@jax.jit
def _jit_status(x0, u, params, durations):
    return solve(PROBLEM, x0, u, params, durations, options=OPTS).status


_vmap_status = jax.vmap(lambda x0, u, params, durations: solve(PROBLEM, x0, u, params, durations, options=OPTS).status)


def _batch(good, bad):
    return jax.tree_util.tree_map(lambda a, b: jnp.stack([jnp.asarray(a, jnp.float64),
                                                          jnp.asarray(b, jnp.float64)]), good, bad)


TRACED_VALUE_CASES = [
    dict(x0=jnp.array([np.nan, 0.0])),
    dict(x0=jnp.array([0.0, np.inf])),
    dict(u=U0.at[3, 0].set(-np.inf)),
    dict(durations=jnp.array([-1.0])),
    dict(durations=jnp.array([0.0])),
    dict(durations=jnp.array([np.nan])),
    dict(params={"g": jnp.asarray(np.nan), "target": PARAMS["target"]}),
    dict(params={"g": jnp.asarray(9.81), "target": jnp.array([np.inf, 0.0])}),
]


@pytest.mark.parametrize("case", TRACED_VALUE_CASES)
def test_traced_invalid_values_give_invalid_input(case):
    good = dict(x0=X0, u=U0, params={"g": jnp.asarray(9.81), "target": PARAMS["target"]},
                durations=jnp.array([1.0]))
    args = dict(good, **case)
    assert int(_jit_status(args["x0"], args["u"], args["params"], args["durations"])) == Status.INVALID_INPUT
    b = {k: _batch(good[k], args[k]) for k in good}
    statuses = np.asarray(_vmap_status(b["x0"], b["u"], b["params"], b["durations"]))
    assert statuses[1] == Status.INVALID_INPUT and statuses[0] != Status.INVALID_INPUT


def test_forward_mode_through_solve_is_refused_with_a_named_error():
    with pytest.raises(ValueError, match=r"solve is differentiable in reverse mode only"):
        jax.jacfwd(lambda x0: solve(PROBLEM, x0, U0, PARAMS, 1.0, options=OPTS).cost)(X0)


@pytest.mark.parametrize("kw, match", [
    (dict(x0=jnp.zeros(3)), r"x0 must have shape \(2,\)"),
    (dict(x0=jnp.zeros(2, complex)), r"x0 must hold real numbers"),
    (dict(x0=jnp.zeros(2, bool)), r"x0 must hold real numbers"),
    (dict(u=jnp.zeros((N, 2))), r"u_init must have shape"),
    (dict(durations=jnp.ones(3)), r"durations must have shape \(1,\)"),
    (dict(params={"g": jnp.asarray(9.81 + 0j), "target": jnp.zeros(2)}), r"params\['g'\] must be an array"),
    (dict(params={"g": jnp.asarray(9.81), "target": jnp.zeros(3)}), r"terminal_cost raised"),
])
def test_traced_shape_and_dtype_errors_still_raise(kw, match):
    args = dict(x0=X0, u=U0, params={"g": jnp.asarray(9.81), "target": PARAMS["target"]},
                durations=jnp.array([1.0]))
    args.update(kw)
    fn = jax.jit(lambda x0, u, p, d: solve(PROBLEM, x0, u, p, d, options=OPTS).status)
    with pytest.raises(ValueError, match=match):
        fn(args["x0"], args["u"], args["params"], args["durations"])


# --------------------------------------------------------------------------------------
# policy
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("k", [N, N + 5, -1, -N, 10 ** 6, np.int64(N), jnp.asarray(-1)])
def test_policy_refuses_a_step_outside_the_horizon(k):
    with pytest.raises(StepIndexError, match=r"k = -?\d+ is outside the horizon.*N = 10") as info:
        policy(PROBLEM, SOLUTION, X0, k)
    assert isinstance(info.value, IndexError)
    with pytest.raises(ValueError):  # a StepIndexError is a ValueError too
        policy(PROBLEM, SOLUTION, X0, k)


@pytest.mark.parametrize("k", [1.0, 2.5, True, "3", None, jnp.ones(2, int), jnp.asarray(1.0)])
def test_policy_refuses_a_non_integer_step(k):
    with pytest.raises(ValueError, match=r"^k must be an integer"):
        policy(PROBLEM, SOLUTION, X0, k)


@pytest.mark.parametrize("x, match", [
    (jnp.zeros(3), r"x must have shape \(2,\)"),
    (jnp.zeros(()), r"x must have shape \(2,\)"),
    (jnp.zeros((1, 2)), r"x must have shape \(2,\)"),
    (jnp.zeros(2, complex), r"x must hold real numbers"),
    (np.array([True, False]), r"x must hold real numbers"),
    ("xx", r"x must hold real numbers"),
    (jnp.array([np.nan, 0.0]), r"x contains non-finite"),
])
def test_policy_refuses_a_bad_state(x, match):
    with pytest.raises(ValueError, match=match):
        policy(PROBLEM, SOLUTION, x, 0)


def test_policy_refuses_a_solution_of_another_shape():
    batched = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), SOLUTION)
    with pytest.raises(ValueError, match=r"solution\.u has shape \(2, 10, 1\), expected \(10, 1\)"):
        policy(PROBLEM, batched, X0, 0)
    with pytest.raises(ValueError, match=r"solution must be a Solution"):
        policy(PROBLEM, {"u": SOLUTION.u}, X0, 0)
    with pytest.raises(ValueError, match=r"problem must be a HybridProblem"):
        policy(None, SOLUTION, X0, 0)


def test_policy_with_a_traced_step_is_jittable_and_clamps():
    at = jax.jit(lambda k: policy(PROBLEM, SOLUTION, X0, k))
    np.testing.assert_allclose(at(N + 3), policy(PROBLEM, SOLUTION, X0, N - 1))
    np.testing.assert_allclose(at(-4), policy(PROBLEM, SOLUTION, X0, 0))
    every = jax.vmap(lambda k: policy(PROBLEM, SOLUTION, SOLUTION.x[k], k))(jnp.arange(N))
    np.testing.assert_allclose(every, SOLUTION.u, atol=1e-12)
    with pytest.raises(ValueError, match=r"k must be an integer scalar step index"):
        jax.jit(lambda k: policy(PROBLEM, SOLUTION, X0, k))(1.0)


# --------------------------------------------------------------------------------------
# optimise_durations: arguments and an honest ``converged``
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("kw, match", [
    (dict(durations="1"), r"durations must hold real numbers"),
    (dict(durations=[1.0, 2.0]), r"durations must have shape \(1,\)"),
    (dict(durations=np.nan), r"durations must be finite"),
    (dict(durations=-1.0), r"durations must be positive"),
    (dict(duration_min=[0.1, 0.2]), r"duration_min must have shape \(1,\)"),
    (dict(duration_min=np.nan), r"duration_min must be finite"),
    (dict(duration_min=0.0), r"duration_min must be positive"),
    (dict(duration_max=np.nan), r"duration_max must not be NaN"),
    (dict(duration_max="big"), r"duration_max must hold real numbers"),
    (dict(duration_min=2.0, duration_max=1.0), r"duration_min > duration_max"),
    (dict(fixed=[True, False]), r"fixed must have shape \(1,\)"),
    (dict(fixed=["no"]), r"fixed must be booleans"),
    (dict(fixed=[0.5]), r"fixed must be booleans"),
    (dict(progress=3), r"progress must be callable"),
    (dict(options=OPTS), r"options must be a TimingOptions"),
    (dict(problem=None), r"problem must be a HybridProblem"),
    (dict(x0=jnp.zeros(3)), r"x0 must have shape \(2,\)"),
    (dict(x0=jnp.zeros(2, complex)), r"x0 must hold real numbers"),
])
def test_bad_timing_arguments_are_named(kw, match):
    args = dict(problem=PROBLEM, x0=X0, u_init=U0, params=PARAMS, durations=1.0, duration_min=None,
                duration_max=None, options=TimingOptions(method="gradient", max_outer=2, ilqr=OPTS),
                fixed=None, progress=None)
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        optimise_durations(args.pop("problem"), args.pop("x0"), args.pop("u_init"), args.pop("params"),
                           args.pop("durations"), **args)


@pytest.mark.parametrize("kw, match", [
    (dict(x0=jnp.zeros(3)), r"x0 must have shape \(2,\)"),
    (dict(x0=jnp.zeros(2, complex)), r"x0 must hold real numbers"),
    (dict(durations=jnp.ones(2)), r"durations must have shape \(1,\)"),
    (dict(durations="1"), r"durations must hold real numbers"),
    (dict(solution=SOLUTION._replace(u=jnp.zeros((3, 1)))), r"u_bar must have shape \(10, 1\)"),
    (dict(problem=object()), r"problem must be a HybridProblem"),
])
def test_bad_duration_derivative_arguments_are_named(kw, match):
    args = dict(problem=PROBLEM, solution=SOLUTION, x0=X0, durations=1.0)
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        duration_derivatives(args["problem"], args["solution"], args["x0"], PARAMS, args["durations"],
                             hessian=False)


def test_optimise_durations_refuses_traced_inputs():
    with pytest.raises(ValueError, match=r"x0 is traced: optimise_durations"):
        jax.jit(lambda x0: optimise_durations(PROBLEM, x0, U0, PARAMS, 1.0).cost)(X0)


def test_unconverged_inner_solves_never_report_converged():
    # One iteration cannot swing the pendulum up: every inner solve stops at max_iter, so
    # whatever the outer loop does, the result has not converged.
    one = ILQROptions(max_iter=1)
    res = optimise_durations(PROBLEM, X0, U0, PARAMS, 1.0,
                             options=TimingOptions(method="gradient", max_outer=4, ilqr=one))
    assert not res.converged
    assert res.history["final_status"] == "max_iter"
    assert int(res.solution.status) == Status.MAX_ITER
    assert set(res.history["inner_status"]) == {"max_iter"}
    assert res.history["stopped"] in ("tol", "no_improvement", "candidates_failed", "max_outer")


def _lq_dynamics(x, u, p):
    return jnp.array([x[1], u[0]])


def _lq_duration_cost(T, p):
    """A time cost with a sharp minimum at p['T0'] and, with p['nan'] > 0, NaN anywhere else."""
    away = jnp.abs(T[0] - p["T0"]) > 1e-9
    return p["w"] * (T[0] - p["T0"]) ** 2 + jnp.where((p["nan"] > 0) & away, jnp.nan, 0.0)


LQ = HybridProblem((Phase(_lq_dynamics, N, lambda x, u, p: 0.1 * u @ u),),
                   lambda x, p: 10.0 * jnp.sum((x - jnp.array([1.0, 0.0])) ** 2), 2, 1,
                   duration_cost=_lq_duration_cost)
LQ_TIMING = TimingOptions(method="gradient", max_outer=3, backtracks=2,
                          ilqr=ILQROptions(max_iter=50, mu_init=0.0, mu_min=0.0))


def test_candidates_that_all_fail_are_not_a_local_optimum():
    res = optimise_durations(LQ, X0, U0, {"T0": 1.0, "w": 0.0, "nan": 1.0}, 1.0, options=LQ_TIMING)
    assert res.history["stopped"] == "candidates_failed", res.history
    assert not res.converged
    assert res.durations[0] == 1.0
    tried = res.history["candidates"][-1]
    assert len(tried) == LQ_TIMING.backtracks + 1
    assert all(c["status"] == "non_finite" and not c["accepted"] for c in tried)


def test_a_local_optimum_with_a_converged_inner_solve_is_converged():
    res = optimise_durations(LQ, X0, U0, {"T0": 1.0, "w": 1e6, "nan": 0.0}, 1.0, options=LQ_TIMING)
    assert res.history["stopped"] == "no_improvement", res.history
    assert res.history["final_status"] == "converged"
    assert res.converged


def test_all_fixed_durations():
    res = optimise_durations(LQ, X0, U0, {"T0": 1.0, "w": 0.0, "nan": 0.0}, 1.0, options=LQ_TIMING,
                             fixed=True)
    assert res.history["stopped"] == "all_fixed" and res.converged and res.durations[0] == 1.0


# --------------------------------------------------------------------------------------
# Property: random bad inputs give a named ValueError or, traced, INVALID_INPUT
# --------------------------------------------------------------------------------------

GOOD = dict(x0=np.zeros(2), u=np.zeros((N, 1)), durations=np.ones(1), g=np.asarray(9.81),
            target=np.array([np.pi, 0.0]))
NAMES = {"x0": "x0", "u": "u_init", "durations": "durations", "g": r"params\['g'\]",
         "target": r"params\['target'\]"}


@st.composite
def bad_inputs(draw):
    arg = draw(st.sampled_from(sorted(GOOD)))
    kind = draw(st.sampled_from(["nan", "inf", "-inf", "negative", "zero", "shape", "complex", "bool"]))
    if kind in ("negative", "zero") and arg != "durations":
        kind = "nan"
    if kind in ("shape", "bool") and arg in ("g", "target"):
        kind = "inf"  # params may hold bools, and their shapes are the functions' business
    value = GOOD[arg].copy()
    if kind in ("nan", "inf", "-inf", "negative", "zero"):
        flat = value.reshape(-1)
        i = draw(st.integers(0, flat.size - 1))
        flat[i] = {"nan": np.nan, "inf": np.inf, "-inf": -np.inf, "negative": -draw(
            st.floats(1e-12, 1e6)), "zero": 0.0}[kind]
        value = flat.reshape(GOOD[arg].shape)
    elif kind == "shape":
        shape = tuple(draw(st.lists(st.integers(0, 4), min_size=0, max_size=3)))
        ok = {GOOD[arg].shape} | ({(1,), ()} if arg == "durations" else set()) | (
            {(1,)} if arg == "u" else set())
        if shape in ok:
            shape = shape + (5,)
        value = np.zeros(shape) + 0.5
    elif kind == "complex":
        value = value + 1j
    else:
        value = value > 0
    mode = draw(st.sampled_from(["eager", "jit", "vmap"]))
    return arg, kind, value, mode


def _call(mode, inputs):
    x0, u, d = inputs["x0"], inputs["u"], inputs["durations"]
    params = {"g": inputs["g"], "target": inputs["target"]}
    if mode == "eager":
        return solve(PROBLEM, x0, u, params, d, options=OPTS).status
    if mode == "jit":
        return _jit_status(jnp.asarray(x0), jnp.asarray(u), jax.tree_util.tree_map(jnp.asarray, params),
                           jnp.asarray(d))
    good = {"g": GOOD["g"], "target": GOOD["target"]}
    stack = lambda a, b: jnp.stack([jnp.asarray(a), jnp.asarray(b)])  # noqa: E731
    return _vmap_status(stack(GOOD["x0"], x0), stack(GOOD["u"], u), jax.tree_util.tree_map(stack, good, params),
                        stack(GOOD["durations"], d))[1]


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(bad_inputs())
def test_random_bad_inputs_never_converge_and_are_named(case):
    arg, kind, value, mode = case
    inputs = dict(GOOD, **{arg: value})
    value_error = kind in ("nan", "inf", "-inf", "negative", "zero")
    if mode == "vmap" and not value_error:
        mode = "jit"  # stacking would unify shapes and dtypes; the traced checks are the same
    if mode == "eager" or not value_error:
        with pytest.raises(ValueError, match=NAMES[arg]):
            _call(mode, inputs)
    else:
        assert int(_call(mode, inputs)) == Status.INVALID_INPUT


@pytest.mark.parametrize("u_init", ["abc", [[["a"]]], np.zeros((2, N, 1), complex), None,
                                    np.zeros((2, N, 1), bool)],
                         ids=["string", "nested-strings", "complex", "none", "bool"])
def test_solve_batch_names_a_non_real_u_init(u_init):
    from vsa_jax import solve_batch

    with pytest.raises(ArgumentTypeError, match="u_init"):
        solve_batch(PROBLEM, X0, u_init, PARAMS, 1.0, options=OPTS)
