"""Variable damping in rapid reaching: the one-link MACCEPA-VD results R1 and R2 (ch. 3).

Task (3.18), :mod:`vsa_jax.tasks.one_link`: move the link from rest at q = 0 to
q* = pi/6 and hold it there,

    J = int_0^T (q - q*)^2 + eps u'u dt,   eps = 1e-8,  T = 2 s,

on the one-link model of :mod:`vsa_jax.models.one_link`.

- R1 (Table 3.1): u1 = pi/6 and u2 = pi/8 fixed; three damping schemes
  (i) ``fixed_xi``: damping coupled to the state- and control-dependent stiffness,
  b = 2 xi sqrt(k M) with xi = 1, clipped to the damper's range;
  (ii) ``fixed_b``: the optimal constant damping command u3;
  (iii) ``variable_b``: the optimal time-varying u3(t) (iLQR).
- R2: u1(t) in [-pi/3, pi/3] and u2(t) in [0, pi/4] optimised too, optimal constant vs
  optimal variable damping, with ideal ("fast") servos and with the second-order servo
  model (4.7) at a = 20 rad/s ("slow").

Method
------
One problem per state layout (ideal servos, n = 2; servos, n = 6) serves every scheme:
which commands are held, their values and whether u3 is coupled to the stiffness are
traced parameters (``tasks.one_link.reaching_params``), so one compiled solver per layout
runs the whole experiment. With every command held (R1's schemes (i) and (ii)) nothing is
left to optimise: the solver stops at once and its solution is the rollout of the held
commands, with zero feedback gains.

Optimal constant damping: an outer bounded 1-D search, the library's outer loop
(:func:`vsa_jax.outer.minimise`, ``GOLDEN``: a grid over the whole range [0, 1] of u3,
then golden-section refinement in the bracket of the best grid point, the best solve by
the best-start rule of :mod:`vsa_jax.ilqr.selection`). In
R1 each evaluation is the rollout of the held commands (nothing else is free); in R2 it is
a full iLQR solve of u1(t), u2(t) from the same initial guess, so J*(u3) is a well-defined
function. We prefer this to a gradient step on the envelope gradient dJ*/du3 because
J*(u3) has a one-dimensional, bounded domain (the grid sees the whole range, so a local
minimum or a flat, clipped region cannot trap it) and costs only a few dozen warm compiled
solves; the envelope gradient (:func:`vsa_jax.envelope.envelope_derivatives`: the
closed-loop policy cost differentiated in the held u3, policy fixed) is still computed at
the optimum and reported as a check that it vanishes there (or points out of the range
when the optimum is at a bound).

Settling time: the first time after which |q - q*| < 0.01 rad and
|q'| < 0.02 rad/s for good (:func:`vsa_jax.tasks.one_link.settling_time`).

Assumptions
-----------
- The model assumptions of :mod:`vsa_jax.models.one_link` (kappa_s = 566 N/m,
  M = 0.00545 kg m^2, linear damping b in [0, 0.06] N m s/rad); the experiment also
  reports the sensitivity of the R1 costs to M and kappa_s, the two values the thesis
  does not give.
- Explicit Euler (2.17), dt = 2 ms (quick: 10 ms). The stiffest joint here has
  k <= 0.35 N m/rad (alpha = pi/6, u2 = pi/8; at most ~0.9 at the R2 bounds), so
  omega = sqrt(k/M) <= 13 rad/s and omega dt <= 0.026 (stable, Euler's amplitude drift
  < 1e-4 per step); b/M <= 11 1/s and the servo poles at -a = -20 1/s are far inside
  the Euler stability limit 2/dt. The experiment re-simulates the R1 policies with RK4 at
  dt/4 and reports the change of the cost.
- Start at rest, q = 0; with servos the motors start at rest at qm = (0, 0) (the
  zero-torque state for q = 0 with the least pre-tension).
- R2's fixed-damping scheme keeps u3 constant over the whole horizon; the variable
  scheme starts from the optimal fixed-damping solution, so its cost is never higher.
- "Fixed is 0.52 s slower" (R2 slow servos) is read as: its settling time is 0.52 s.

Known gaps (full run, dt = 2 ms; see ``checks`` in reaching.json)
-----------------------------------------------------------------
- R1 costs match Table 3.1 within 6 %, but the optimal constant damping is
  under-damped near q* (xi ~ 0.7) and settles at 1.63 s, after the xi = 1 scheme
  (1.59 s); the thesis has 1.46 < 1.80. The settling time of an under-damped response
  jumps by half a period with small changes of kappa_s / M (sensitivity check).
- R2 with ideal servos is far cheaper than the thesis' "fast servos" (0.018 vs 0.0368):
  the thesis' fast servos had finite bandwidth — second-order servos at a = 40 rad/s give
  0.034 (``checks.servo_bandwidth``). With u3 = 0 optimal (constant scheme) the lightly
  damped hold keeps a residual oscillation the cost barely sees, so |q'| < 0.02 rad/s is
  not met within T (settling reported as inf / null).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..envelope import envelope_derivatives
from ..ilqr import ILQROptions, Solution, Status, rollout, solve, status_name
from ..joining import time_grid
from ..models import one_link as ol
from ..outer import Evaluation, OuterMethod, OuterOptions, minimise
from ..tasks import one_link as tasks
from ..tasks.one_link import EPS, HORIZON, Q_TARGET, SLOW_SERVO_A, U1_FIXED, U2_FIXED, U_LOWER, U_UPPER
from . import framework
from .common import comparison_table

NAME = "reaching"
TASK = "vsa_jax.tasks.one_link:reaching_task"
POS_TOL = tasks.SETTLING_POS_TOL
VEL_TOL = tasks.SETTLING_VEL_TOL
SCHEMES = tasks.R1_SCHEMES
SPEEDS = {"fast": False, "slow": True}  # R2 servo label -> with the servo model
COST_UNIT = "rad^2 s"

THESIS = {
    "fixed_xi": {"cost": 0.068, "settling_s": 1.80},
    "fixed_b": {"cost": 0.048, "settling_s": 1.46},
    "variable_b": {"cost": 0.042, "settling_s": 1.30},
    "servo": {
        "fast": {"fixed_b": {"cost": 0.0368, "settling_s": 0.42},
                 "variable_b": {"cost": 0.0365, "settling_s": 0.36}},
        "slow": {"fixed_b": {"settling_s": 0.52}, "variable_b": {"settling_s": 0.40},
                 "fixed_cost_worse_pct": 8.7},
    },
}


# --------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------


def _robot_record() -> dict:
    """The robot's parameters as nested dicts (for the JSON)."""
    return {k: (v._asdict() if hasattr(v, "_asdict") else v) for k, v in ol.OneLinkParams()._asdict().items()}


@dataclasses.dataclass(frozen=True)
class ReachingSettings:
    """The discretisation and search settings of R1 and R2 (defaults: the full run;
    :func:`settings`).

    Attributes:
        dt: the Euler step (s).
        max_iter: iLQR iterations per solve.
        tol: iLQR's stationarity tolerance (``ILQROptions.tol``).
        grid: points of the constant-damping search's grid over u3 in [0, 1].
        golden_iters: golden-section steps after the grid.
        horizon: the task's duration T (s).
        servo_a: bandwidth a of R2's slow servos (rad/s).
        num_steps: steps N = horizon / dt, derived.
        integrator: the discretisation, recorded.
        q_target: the target angle q* (rad), recorded.
        u_fixed_r1: R1's held commands (u1, u2) (rad), recorded.
        eps: the control-cost weight of (3.18), recorded.
        u_lower: lower command bounds (rad, rad, duty cycle), recorded.
        u_upper: upper command bounds (rad, rad, duty cycle), recorded.
        pos_tol: the settling band in angle (rad), recorded.
        vel_tol: the settling band in velocity (rad/s), recorded.
        robot: the one-link robot's parameters, recorded.
        run_checks: run the checks of the assumptions (integrator, sensitivity, servo bandwidth).
        seed: recorded only (the experiment is deterministic).
    """

    dt: float = 0.002
    max_iter: int = 200
    tol: float = 1e-5
    grid: int = 6
    golden_iters: int = 12
    horizon: float = HORIZON
    servo_a: float = SLOW_SERVO_A
    num_steps: int = dataclasses.field(init=False)
    integrator: str = dataclasses.field(default="euler", init=False)
    q_target: float = dataclasses.field(default=Q_TARGET, init=False)
    u_fixed_r1: tuple[float, float] = dataclasses.field(default=(U1_FIXED, U2_FIXED), init=False)
    eps: float = dataclasses.field(default=EPS, init=False)
    u_lower: tuple[float, float, float] = dataclasses.field(default=U_LOWER, init=False)
    u_upper: tuple[float, float, float] = dataclasses.field(default=U_UPPER, init=False)
    pos_tol: float = dataclasses.field(default=POS_TOL, init=False)
    vel_tol: float = dataclasses.field(default=VEL_TOL, init=False)
    robot: dict = dataclasses.field(default_factory=_robot_record, init=False)
    run_checks: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "num_steps", int(round(self.horizon / self.dt)))


def settings(quick: bool, seed: int) -> ReachingSettings:
    """The full settings, or the quick ones (dt = 10 ms, a short search, no checks).
    ``seed`` is recorded only (deterministic)."""
    if quick:
        return ReachingSettings(dt=0.01, max_iter=40, grid=3, golden_iters=2, run_checks=False,
                                seed=seed)
    return ReachingSettings(seed=seed)


# --------------------------------------------------------------------------------------
# The constant-damping search
# --------------------------------------------------------------------------------------


def constant_damping_search(solve_at: Callable[[float], Solution], s: ReachingSettings,
                            progress: framework.Progress, desc: str) -> tuple[Solution, float, int]:
    """The optimal constant damping command u3 in [0, 1]: :func:`vsa_jax.outer.minimise`
    (``GOLDEN``), a grid of ``s.grid`` points, then ``s.golden_iters`` golden-section steps
    in the bracket of the best grid point; the best solve by the library's best-start rule
    (:mod:`vsa_jax.ilqr.selection`). ``solve_at(u3)`` solves the scheme at u3.

    Returns (the best Solution, its u3, the number of solves)."""

    def J(u3: float, warm: Evaluation | None) -> Evaluation:
        sol = solve_at(u3)
        return Evaluation(float(sol.cost), solution=sol, status=Status(int(sol.status)))

    res = minimise(J, options=OuterOptions(method=OuterMethod.GOLDEN, max_iter=s.golden_iters), lower=0.0,
                   upper=1.0, grid=np.linspace(0.0, 1.0, s.grid), progress=progress.callback(desc))
    return res.evaluation.solution, float(res.theta), res.history["evaluations"]


def _with_damping_command(u3, params, durations):
    """Where the envelope derivative's theta enters: the held damping command u3."""
    return dict(params, u_fixed=params["u_fixed"].at[2].set(u3)), durations


def envelope_gradient(problem, sol, x0, prm, T) -> float:
    """dJ/du3 of the closed-loop policy of ``sol`` with the held damping command
    prm["u_fixed"][2] (the envelope theorem: the policy is held fixed)."""
    _, grad, _ = envelope_derivatives(problem, sol, x0, prm, T, vary=_with_damping_command,
                                      theta=prm["u_fixed"][2], hessian=False)
    return float(grad)


# --------------------------------------------------------------------------------------
# Records: the numbers of one scheme, its trajectories and its saved solution
# --------------------------------------------------------------------------------------


def _options(s: ReachingSettings) -> ILQROptions:
    return ILQROptions(max_iter=s.max_iter, tol=s.tol)


def _record(task_kwargs: dict, x, u, prm, cost, T, extra: dict | None = None) -> dict:
    """Result of one scheme: scalars for the JSON, trajectories for the plots, and the
    solution (decisions u, which the problem turns into the applied commands) to save."""
    ue, b, k, xi = (np.asarray(a) for a in tasks.actuator_profiles(x, u, prm))
    x = np.asarray(x)
    t = time_grid([x.shape[0] - 1], [T])
    # x[N] lies outside the integral (3.18) (no terminal cost), so the last control is
    # free to kick it: settle on the costed states x[0..N-1].
    settle = tasks.settling_time(t[:-1], x[:-1, 0], x[:-1, 1], float(prm["q_target"]))
    x0 = tasks.initial_state(task_kwargs["servo"])
    saved = framework.saved_solution(TASK, task_kwargs, x0, np.asarray(u), prm, [float(T)], cost, x)
    return {"cost": float(cost), "settling_s": settle, "t": t, "x": x, "u": ue, "b": b, "k": k, "xi": xi,
            "solution": saved, **(extra or {})}


def _solver_stats(sol) -> dict:
    return {"status": status_name(sol.status), "iterations": int(sol.iterations)}


# --------------------------------------------------------------------------------------
# R1: fixed motor commands, three damping schemes
# --------------------------------------------------------------------------------------


def r1(s: ReachingSettings, robot: ol.OneLinkParams, progress: framework.Progress) -> dict:
    """Table 3.1: fixed xi = 1 vs optimal constant b vs optimal variable b(t)."""
    N, T = s.num_steps, s.horizon
    kwargs = {"num_steps": N, "servo": False, "integrator": "euler"}
    task = tasks.reaching_task(**kwargs)

    def solve_scheme(scheme, u3):
        prm = tasks.r1_params(scheme, robot, u3)
        u_init = tasks.held_controls(N, U1_FIXED, U2_FIXED, u3)
        return prm, solve(task.problem, task.x0, u_init, prm, T, options=_options(s))

    prm, sol = solve_scheme("fixed_xi", 0.0)
    out = {"fixed_xi": _record(kwargs, sol.x, sol.u, prm, sol.cost, T)}

    sol, u3, evaluations = constant_damping_search(lambda u3: solve_scheme("fixed_b", u3)[1], s, progress,
                                                   "R1 constant b")
    prm = tasks.r1_params("fixed_b", robot, u3)
    out["fixed_b"] = _record(kwargs, sol.x, sol.u, prm, sol.cost, T, {
        "u3": u3, "b_const": float(ol.damping_coefficient(u3, robot.damping)),
        "dJ_du3": envelope_gradient(task.problem, sol, task.x0, prm, T), "evaluations": evaluations})

    prm, sol = solve_scheme("variable_b", u3)
    out["variable_b"] = _record(kwargs, sol.x, sol.u, prm, sol.cost, T, _solver_stats(sol))
    return out


# --------------------------------------------------------------------------------------
# R2: motor commands optimised too, fast and slow servos
# --------------------------------------------------------------------------------------


def solve_constant_damping(s: ReachingSettings, servo: bool, robot: ol.OneLinkParams, u3: float):
    """R2's constant scheme at damping command u3: iLQR over u1(t), u2(t) from the guess
    u = (q*, pi/8, u3). Returns (Solution with the held u3 in u[:, 2], params)."""
    N, T = s.num_steps, s.horizon
    task = tasks.reaching_task(N, servo)
    prm = tasks.r2_params(robot, u3)
    sol = solve(task.problem, task.x0, tasks.held_controls(N, Q_TARGET, U2_FIXED, u3), prm, T,
                options=_options(s))
    # Store what was applied: u3 is held, so its column is the held value.
    return sol._replace(u=sol.u.at[:, 2].set(u3)), prm


def r2(servo: bool, s: ReachingSettings, robot: ol.OneLinkParams, progress: framework.Progress) -> dict:
    """Optimal constant vs variable damping with u1(t), u2(t) optimised.

    servo=False: ideal ("fast") servos; True: second-order servos at ``s.servo_a``.
    """
    T = s.horizon
    kwargs = {"num_steps": s.num_steps, "servo": servo, "integrator": "euler"}
    task = tasks.reaching_task(**kwargs)
    robot = robot._replace(servo_a=s.servo_a)
    label = "slow" if servo else "fast"

    sol, u3, evaluations = constant_damping_search(lambda u3: solve_constant_damping(s, servo, robot, u3)[0], s,
                                                   progress, f"R2 {label} constant b")
    prm = tasks.r2_params(robot, u3)
    out = {"fixed_b": _record(kwargs, sol.x, sol.u, prm, sol.cost, T, {
        "u3": u3, "b_const": float(ol.damping_coefficient(u3, robot.damping)),
        "dJ_du3": envelope_gradient(task.problem, sol, task.x0, prm, T), "evaluations": evaluations,
        **_solver_stats(sol)})}

    prm = tasks.r2_params(robot)
    sol = solve(task.problem, task.x0, sol.u, prm, T, options=_options(s))
    out["variable_b"] = _record(kwargs, sol.x, sol.u, prm, sol.cost, T, _solver_stats(sol))
    return out


# --------------------------------------------------------------------------------------
# Checks of the assumptions: integrator and the unstated model values
# --------------------------------------------------------------------------------------


_rollout = jax.jit(rollout, static_argnums=0)


def integrator_check(r1_out: dict, s: ReachingSettings, robot: ol.OneLinkParams, refine: int = 4) -> dict:
    """R1 costs and settling times of the same decisions re-simulated with RK4 at dt/refine
    (the coupled scheme keeps its state feedback; the others replay u(t))."""
    T = s.horizon
    kwargs = {"num_steps": s.num_steps * refine, "servo": False, "integrator": "rk4"}
    task = tasks.reaching_task(**kwargs)
    out = {}
    for scheme in SCHEMES:
        prm = tasks.r1_params(scheme, robot, r1_out["fixed_b"]["u3"])
        u = jnp.repeat(jnp.asarray(r1_out[scheme]["solution"].u), refine, axis=0)
        x, _, cost = _rollout(task.problem, task.x0, u, prm, T)
        rec = _record(kwargs, x, u, prm, cost, T)
        out[scheme] = {"cost": rec["cost"], "settling_s": rec["settling_s"],
                       "cost_change_pct": _pct(rec["cost"], r1_out[scheme]["cost"]), "solution": rec["solution"]}
    return out


def sensitivity(s: ReachingSettings, progress: framework.Progress, factors=(0.8, 1.25)) -> list:
    """R1 (costs, settling times) with M or kappa_s scaled — the two values the thesis omits.

    Only kappa_s / M and b / M shape the motion, so scaling M by f is the same as scaling
    kappa_s and the damping range by 1/f.
    """
    base = ol.OneLinkParams()
    cases = [("M", f, base._replace(M=base.M * f)) for f in factors]
    cases += [("kappa_s", f, base._replace(maccepa=base.maccepa._replace(kappa_s=base.maccepa.kappa_s * f)))
              for f in factors]
    out = []
    for name, f, robot in progress.bar(cases, "R1 sensitivity"):
        res = r1(s, robot, progress)
        out.append({"param": name, "factor": f, **{k: _scalars(res[k], ("cost", "settling_s", "solution"))
                                                  for k in SCHEMES}})
    return out


def servo_bandwidth_check(s: ReachingSettings, u3: float, progress: framework.Progress,
                          bandwidths=(40.0, 80.0)) -> list:
    """R2 with constant damping u3 and second-order servos of other bandwidths a: how the
    cost and settling time move between the slow (a = 20) and ideal servos."""
    kwargs = {"num_steps": s.num_steps, "servo": True, "integrator": "euler"}
    out = []
    for a in progress.bar(bandwidths, "servo bandwidths"):
        sol, prm = solve_constant_damping(s, True, ol.OneLinkParams()._replace(servo_a=a), u3)
        rec = _record(kwargs, sol.x, sol.u, prm, sol.cost, s.horizon)
        out.append({"a": a, "u3": u3, "cost": rec["cost"], "settling_s": rec["settling_s"],
                    "solution": rec["solution"]})
    return out


def run_checks(s: ReachingSettings, res1: dict, servo: dict, progress: framework.Progress) -> dict:
    """The checks of the assumptions (full runs only), with their tables printed."""
    checks = {"integrator_rk4": integrator_check(res1, s, ol.OneLinkParams()),
              "sensitivity": sensitivity(s, progress),
              "servo_bandwidth": servo_bandwidth_check(s, servo["fast"]["fixed_b"]["u3"], progress)}
    progress.write("RK4 at dt/4, change of the R1 costs (%): "
                   + str({k: round(v["cost_change_pct"], 3) for k, v in checks["integrator_rk4"].items()}))
    progress.write(comparison_table(
        [(f"{c['param']} x{c['factor']}", *(c[k]["cost"] for k in SCHEMES), *(c[k]["settling_s"] for k in SCHEMES))
         for c in checks["sensitivity"]],
        header=("R1 sensitivity", "J xi=1", "J fixed b", "J var b", "Ts xi=1", "Ts fixed b", "Ts var b")))
    progress.write(comparison_table([(f"a = {c['a']:g} rad/s", c["cost"], c["settling_s"])
                                     for c in checks["servo_bandwidth"]],
                                    header=("R2 fixed b, servo bandwidth", "cost", "settling (s)")))
    return checks


# --------------------------------------------------------------------------------------
# The experiment
# --------------------------------------------------------------------------------------

_SCALARS = ("cost", "settling_s", "u3", "b_const", "dJ_du3", "status", "iterations", "evaluations")


def _scalars(rec: dict, keys=_SCALARS) -> dict:
    return {k: rec[k] for k in keys if k in rec}


def _pct(a, b) -> float:
    return 100.0 * (a / b - 1.0)


def _comparison(res1: dict, servo: dict) -> tuple[framework.Quantity, ...]:
    """Our numbers next to the thesis' (THESIS; None where it gives none)."""
    Q = framework.Quantity
    rows = []
    for name in SCHEMES:
        rows += [Q(f"R1 {name} cost", res1[name]["cost"], THESIS[name]["cost"], COST_UNIT),
                 Q(f"R1 {name} settling", res1[name]["settling_s"], THESIS[name]["settling_s"], "s")]
    for label in SPEEDS:
        ref = THESIS["servo"][label]
        for name in ("fixed_b", "variable_b"):
            rec = servo[label][name]
            rows += [Q(f"R2 {label} {name} cost", rec["cost"], ref[name].get("cost"), COST_UNIT),
                     Q(f"R2 {label} {name} settling", rec["settling_s"], ref[name].get("settling_s"), "s")]
        rows.append(Q(f"R2 {label} fixed cost worse", servo[label]["fixed_cost_worse_pct"],
                      ref.get("fixed_cost_worse_pct"), "%"))
    return tuple(rows)


def _solutions(res1: dict, servo: dict, checks: dict) -> dict:
    """Every solution behind a reported number, by key."""
    out = {f"r1_{k}": res1[k]["solution"] for k in SCHEMES}
    out.update({f"r2_{label}_{k}": servo[label][k]["solution"] for label in servo for k in ("fixed_b", "variable_b")})
    for k, c in checks.get("integrator_rk4", {}).items():
        out[f"rk4_{k}"] = c["solution"]
    for c in checks.get("sensitivity", []):
        out.update({f"sensitivity_{c['param']}_x{c['factor']:g}_{k}": c[k]["solution"] for k in SCHEMES})
    for c in checks.get("servo_bandwidth", []):
        out[f"servo_a{c['a']:g}_fixed_b"] = c["solution"]
    return out


def _strip_solutions(tree):
    """The JSON view of ``checks``: the saved solutions are in the solutions file."""
    if isinstance(tree, dict):
        return {k: _strip_solutions(v) for k, v in tree.items() if k != "solution"}
    if isinstance(tree, list):
        return [_strip_solutions(v) for v in tree]
    return tree


def _trajectories(res1: dict, servo: dict) -> dict:
    """The plotted trajectories: r1_SCHEME_KEY and r2_SPEED_SCHEME_KEY."""
    keys = ("t", "x", "u", "b", "k", "xi")
    out = {f"r1_{n}_{k}": res1[n][k] for n in SCHEMES for k in keys}
    out.update({f"r2_{label}_{n}_{k}": servo[label][n][k] for label in servo for n in ("fixed_b", "variable_b")
                for k in keys})
    return out


def compute(s: ReachingSettings, progress: framework.Progress) -> framework.ExperimentResult:
    """R1, R2 and (full runs) the checks of the assumptions."""
    from ..plotting import reaching as plots

    robot, timings = ol.OneLinkParams(), {}
    t0 = time.perf_counter()
    with progress.stage("R1"):
        res1 = r1(s, robot, progress)
    timings["r1_s"] = time.perf_counter() - t0
    servo = {}
    for label, with_servo in SPEEDS.items():
        t0 = time.perf_counter()
        with progress.stage(f"R2 {label} servos"):
            servo[label] = r2(with_servo, s, robot, progress)
        servo[label]["fixed_cost_worse_pct"] = _pct(servo[label]["fixed_b"]["cost"], servo[label]["variable_b"]["cost"])
        timings[f"r2_{label}_s"] = time.perf_counter() - t0
    checks = {}
    if s.run_checks:
        t0 = time.perf_counter()
        with progress.stage("checks"):
            checks = run_checks(s, res1, servo, progress)
        timings["checks_s"] = time.perf_counter() - t0
    summary = {**{k: _scalars(res1[k]) for k in SCHEMES},
               "servo": {label: {"fixed_b": _scalars(v["fixed_b"]), "variable_b": _scalars(v["variable_b"]),
                                 "fixed_cost_worse_pct": v["fixed_cost_worse_pct"]} for label, v in servo.items()},
               "checks": _strip_solutions(checks), "timings": timings}
    figures = {f"{NAME}_r1.png": functools.partial(plots.plot_r1, res1, q_target=Q_TARGET),
               f"{NAME}_r2.png": functools.partial(plots.plot_r2, servo, q_target=Q_TARGET,
                                                       servo_a=s.servo_a)}
    return framework.ExperimentResult(summary, _comparison(res1, servo), _solutions(res1, servo, checks),
                                      _trajectories(res1, servo), figures)


EXPERIMENT = framework.Experiment(
    name=NAME, settings=settings, compute=compute, thesis=THESIS)


def run(out_dir, quick: bool = False, seed: int = 0) -> dict:
    """R1 and R2: print ours vs the thesis, write reaching.json, reaching_solutions.npz and
    the figures to ``out_dir``."""
    return framework.run(EXPERIMENT, out_dir, quick=quick, seed=seed)
