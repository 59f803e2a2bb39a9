"""Variable damping in rapid reaching: the one-link MACCEPA-VD results R1 and R2 (ch. 3).

Task (3.18): move the link from rest at q = 0 to q* = pi/6 and hold it there,

    J = int_0^T (q - q*)^2 + eps u'u dt,   eps = 1e-8,  T = 2 s,

on the one-link model of ``vsa_jax.models.one_link``.

- R1 (Table 3.1): u1 = pi/6 and u2 = pi/8 fixed; three damping schemes
  (i) ``fixed_xi``: damping coupled to the state- and control-dependent stiffness,
  b = 2 xi sqrt(k M) with xi = 1, clipped to the damper's range;
  (ii) ``fixed_b``: the optimal constant damping command u3;
  (iii) ``variable_b``: the optimal time-varying u3(t) (iLQR).
- R2: u1(t) in [-pi/3, pi/3] and u2(t) in [0, pi/4] optimised too, optimal constant vs
  optimal variable damping, with ideal ("fast") servos and with the second-order servo
  model (4.7) at a = 20 rad/s ("slow").

One ``HybridProblem`` per state layout (ideal servo, n = 2; servo,
n = 6) serves every scheme: which commands are fixed, their values, and whether u3 is
coupled to the stiffness are *traced* parameters (``reaching_params``), so switching
scheme, target or damping value never recompiles. A fixed command replaces the decision
inside the dynamics and cost (like a "hold" parameter); its dead decision variable gets
a tiny quadratic pull to the fixed value (weight eps) so the control Hessian of the
backward pass stays positive definite — it is exactly zero along the solution.

Optimal constant damping: an outer bounded 1-D search (a grid over the whole range
[0, 1] of u3, then golden-section refinement in the bracket of the best grid point). In
R1 each evaluation is a plain rollout (nothing else is free); in R2 it is a full iLQR
solve of u1(t), u2(t) from the same initial guess, so J*(u3) is a well-defined function.
We prefer this to a gradient step on the envelope gradient dJ*/du3 because J*(u3) has a
one-dimensional, bounded domain (the grid sees the whole range, so a local minimum or a
flat, clipped region cannot trap it) and costs only a few dozen warm compiled solves; the
envelope gradient (``jax.grad`` of the closed-loop cost with the policy fixed) is still
computed at the optimum and reported as a check that it vanishes there (or points out of
the range when the optimum is at a bound).

Settling time: the first time after which |q - q*| < 0.01 rad and
|q'| < 0.02 rad/s for good — ``settling_time``.

Assumptions
-----------
- The model assumptions of ``vsa_jax.models.one_link`` (kappa_s = 566 N/m,
  M = 0.00545 kg m^2, linear damping b in [0, 0.06] N m s/rad); the experiment also
  reports the sensitivity of the R1 costs to M and kappa_s, the two values the thesis
  does not give.
- Explicit Euler (2.17), dt = 2 ms (quick: 5 ms). The stiffest joint here has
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

import functools
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import io
from ..ilqr import ILQROptions, closed_loop_rollout, rollout, solve, status_name
from ..integrators import rk4
from ..models import one_link as ol
from ..problem import HybridProblem, Phase
from .common import comparison_table, progress, to_jsonable, write_json

Q_TARGET = math.pi / 6
U1_FIXED = math.pi / 6
U2_FIXED = math.pi / 8
HORIZON = 2.0
EPS = 1e-8
POS_TOL = 0.01
VEL_TOL = 0.02
SLOW_SERVO_A = 20.0
# R2 bounds; R1's fixed commands lie inside them, so one problem serves both.
U_LOWER = (-math.pi / 3, 0.0, 0.0)
U_UPPER = (math.pi / 3, math.pi / 4, 1.0)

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
# Settling time
# --------------------------------------------------------------------------------------


def settling_time(t, q, qd, q_target, pos_tol=POS_TOL, vel_tol=VEL_TOL) -> float:
    """First time after which |q - q*| < pos_tol and |q'| < vel_tol for good.

    The violation measure g = max(|q - q*| / pos_tol, |q'| / vel_tol) - 1 is sampled at
    the times ``t``; the answer is where g crosses zero for the last time, linearly
    interpolated between the last violating sample and the next one.

    Args:
        t: (N,) increasing times (s).
        q: (N,) joint angle (rad).
        qd: (N,) joint velocity (rad/s).
        q_target: q* (rad).

    Returns:
        The settling time in s; ``t[0]`` if the band is never left; ``inf`` if the last
        sample still violates it (not settled within the record).
    """
    t, q, qd = (np.asarray(a, dtype=np.float64) for a in (t, q, qd))
    g = np.maximum(np.abs(q - q_target) / pos_tol, np.abs(qd) / vel_tol) - 1.0
    bad = np.flatnonzero(g >= 0.0)
    if bad.size == 0:
        return float(t[0])
    i = bad[-1]
    if i == t.size - 1:
        return math.inf
    frac = g[i] / (g[i] - g[i + 1])
    return float(t[i] + frac * (t[i + 1] - t[i]))


# --------------------------------------------------------------------------------------
# The problem
# --------------------------------------------------------------------------------------


def reaching_params(robot: ol.OneLinkParams = ol.OneLinkParams(), *, q_target=Q_TARGET,
                    fixed=(0.0, 0.0, 0.0), u_fixed=(U1_FIXED, U2_FIXED, 0.0), coupled=0.0,
                    xi=1.0, eps=EPS) -> dict:
    """The traced parameters of the reaching problem.

    Args:
        robot: ``vsa_jax.models.one_link.OneLinkParams``.
        q_target: q* (rad).
        fixed: (3,) 1 where the command is held at ``u_fixed`` instead of optimised.
        u_fixed: (3,) the held command values.
        coupled: 1 to replace u3 by the xi-coupled command b = 2 xi sqrt(k M) (scheme (i));
            set ``fixed[2] = 1`` with it (the decision u3 is then dead).
        xi: damping ratio of the coupled scheme.
        eps: control-cost weight of (3.18).
    """
    f64 = lambda v: jnp.asarray(v, jnp.float64)  # noqa: E731
    return {"robot": jax.tree_util.tree_map(f64, robot), "q_target": f64(q_target),
            "fixed": f64(fixed), "u_fixed": f64(u_fixed), "coupled": f64(coupled), "xi": f64(xi),
            "eps": f64(eps)}


def applied_controls(x, u, prm):
    """The commands the plant sees: held ones replaced, u3 coupled where asked. (3,)."""
    ue = prm["fixed"] * prm["u_fixed"] + (1.0 - prm["fixed"]) * u
    u3c = ol.coupled_damping_command(x, ue, prm["robot"], prm["xi"])
    return ue.at[2].set(prm["coupled"] * u3c + (1.0 - prm["coupled"]) * ue[2])


def _running_cost(x, u, prm):
    ue = applied_controls(x, u, prm)
    dead = prm["fixed"] * (u - prm["u_fixed"]) ** 2
    return (x[0] - prm["q_target"]) ** 2 + prm["eps"] * (ue @ ue + jnp.sum(dead))


def _terminal_cost(x, prm):
    return jnp.zeros((), x.dtype)


def _ideal_dynamics(x, u, prm):
    return ol.dynamics(x, applied_controls(x, u, prm), prm["robot"])


def _servo_dynamics(x, u, prm):
    return ol.dynamics_servo(x, applied_controls(x, u, prm), prm["robot"])


@functools.cache
def reaching_problem(num_steps: int, servo: bool, integrator: Callable | None = None) -> HybridProblem:
    """The (cached: identity-hashed, so built once per structure) reaching problem.

    servo=False: x = (q, q') (2,); servo=True: x = (q, q', qm1, qm2, qm1', qm2') (6,).
    u = (u1, u2, u3) raw decisions in [U_LOWER, U_UPPER]; see ``applied_controls``.
    """
    f = _servo_dynamics if servo else _ideal_dynamics
    phase = Phase(f, num_steps, _running_cost, np.array(U_LOWER), np.array(U_UPPER), name="reach")
    kwargs = {} if integrator is None else {"integrator": integrator}
    return HybridProblem((phase,), _terminal_cost, 6 if servo else 2, 3, **kwargs)


def initial_state(servo: bool) -> jnp.ndarray:
    """At rest at q = 0; motors (servo model) at rest at qm = (0, 0)."""
    return jnp.zeros(6 if servo else 2)


@functools.partial(jax.jit, static_argnums=0)
def _trajectory_extras(problem, x, u, prm):
    """Applied commands, damping b, stiffness k and damping ratio xi along (x, u)."""
    ue = jax.vmap(applied_controls, in_axes=(0, 0, None))(x[:-1], u, prm)
    robot = prm["robot"]
    b = jax.vmap(lambda v: ol.damping_coefficient(v, robot.damping))(ue[:, 2])
    k = jax.vmap(ol.joint_stiffness, in_axes=(0, 0, None))(x[:-1], ue, robot)
    xi = jax.vmap(ol.damping_ratio, in_axes=(0, 0, None))(x[:-1], ue, robot)
    return ue, b, k, xi


_rollout = jax.jit(rollout, static_argnums=0)


@functools.partial(jax.jit, static_argnums=0)
def _envelope_gradient(problem, u_bar, x_bar, gains, x0, prm, T):
    """dJ/du3 of the closed-loop policy u_bar + L (x - x_bar) with the held damping
    command u3 = prm["u_fixed"][2]; the policy is held fixed (envelope argument)."""
    def cost(u3):
        p = dict(prm, u_fixed=prm["u_fixed"].at[2].set(u3))
        return closed_loop_rollout(problem, x0, u_bar, x_bar, gains, p, T)[3]
    return jax.grad(cost)(prm["u_fixed"][2])


# --------------------------------------------------------------------------------------
# Settings and results
# --------------------------------------------------------------------------------------


class Settings(NamedTuple):
    """Discretisation and search settings (JSON-able)."""

    dt: float = 0.002
    horizon: float = HORIZON
    max_iter: int = 200
    tol: float = 1e-9
    grid: int = 6  # constant-damping grid over [0, 1]
    golden_iters: int = 12  # golden-section refinements in the best grid bracket
    servo_a: float = SLOW_SERVO_A

    @property
    def num_steps(self) -> int:
        return int(round(self.horizon / self.dt))

    @property
    def ilqr(self) -> ILQROptions:
        return ILQROptions(max_iter=self.max_iter, tol=self.tol)


QUICK = Settings(dt=0.01, max_iter=40, tol=1e-7, grid=3, golden_iters=2)


def _record(problem, x, u, prm, cost, T, extra=None) -> dict:
    """Result of one scheme: scalars for the JSON, trajectories for npz and plots."""
    ue, b, k, xi = (np.asarray(a) for a in _trajectory_extras(problem, x, u, prm))
    x = np.asarray(x)
    t = np.linspace(0.0, float(T), x.shape[0])
    q_target = float(prm["q_target"])
    # x[N] lies outside the integral (3.18) (no terminal cost), so the last control is
    # free to kick it: settle on the costed states x[0..N-1].
    settle = settling_time(t[:-1], x[:-1, 0], x[:-1, 1], q_target)
    rec = {"cost": float(cost), "settling_s": settle,
           "t": t, "x": x, "u": ue, "b": b, "k": k, "xi": xi}
    rec.update(extra or {})
    return rec


def golden_section(f: Callable[[float], float], lo: float, hi: float, grid: int, iters: int,
                   desc: str = "", show: bool = True):
    """Minimise f on [lo, hi]: a uniform grid, then golden-section search in the bracket
    of the best grid point. Returns (x_best, f_best, evaluations [(x, f), ...])."""
    xs = np.linspace(lo, hi, grid)
    evals = [(float(x), float(f(x))) for x in progress(xs, f"{desc} grid", enabled=show)]
    i = int(np.argmin([v for _, v in evals]))
    a, c = xs[max(i - 1, 0)], xs[min(i + 1, grid - 1)]
    r = (math.sqrt(5.0) - 1.0) / 2.0
    x1, x2 = c - r * (c - a), a + r * (c - a)
    f1, f2 = f(x1), f(x2)
    evals += [(x1, f1), (x2, f2)]
    for _ in progress(range(iters), f"{desc} golden", enabled=show):
        if f1 <= f2:
            c, x2, f2 = x2, x1, f1
            x1 = c - r * (c - a)
            f1 = f(x1)
            evals.append((x1, f1))
        else:
            a, x1, f1 = x1, x2, f2
            x2 = a + r * (c - a)
            f2 = f(x2)
            evals.append((x2, f2))
    x_best, f_best = min(evals, key=lambda e: e[1])
    return float(x_best), float(f_best), evals


# --------------------------------------------------------------------------------------
# R1: fixed motor commands, three damping schemes
# --------------------------------------------------------------------------------------


def r1(settings: Settings = Settings(), robot: ol.OneLinkParams = ol.OneLinkParams(),
       show: bool = True, integrator: Callable | None = None) -> dict:
    """Table 3.1: fixed xi = 1 vs optimal constant b vs optimal variable b(t)."""
    N, T = settings.num_steps, jnp.asarray(settings.horizon)
    problem = reaching_problem(N, False, integrator)
    x0 = initial_state(False)
    u_base = jnp.broadcast_to(jnp.array([U1_FIXED, U2_FIXED, 0.0]), (N, 3))
    out = {}

    prm = reaching_params(robot, fixed=(1.0, 1.0, 1.0), coupled=1.0, xi=1.0)
    x, _, cost = _rollout(problem, x0, u_base, prm, T)
    out["fixed_xi"] = _record(problem, x, u_base, prm, cost, T)

    def fixed_cost(u3):
        p = reaching_params(robot, fixed=(1.0, 1.0, 1.0), u_fixed=(U1_FIXED, U2_FIXED, u3))
        return float(_rollout(problem, x0, u_base, p, T)[2])

    u3, _, evals = golden_section(fixed_cost, 0.0, 1.0, settings.grid, settings.golden_iters,
                                  "R1 constant b", show)
    prm = reaching_params(robot, fixed=(1.0, 1.0, 1.0), u_fixed=(U1_FIXED, U2_FIXED, u3))
    x, _, cost = _rollout(problem, x0, u_base, prm, T)
    grad = float(_envelope_gradient(problem, u_base, x, jnp.zeros((N, 3, 2)), x0, prm, T))
    out["fixed_b"] = _record(problem, x, u_base, prm, cost, T,
                             {"u3": u3, "b_const": float(ol.damping_coefficient(u3, robot.damping)),
                              "dJ_du3": grad, "evaluations": len(evals)})

    prm = reaching_params(robot, fixed=(1.0, 1.0, 0.0))
    u_init = u_base.at[:, 2].set(u3)
    sol = solve(problem, x0, u_init, prm, T, options=settings.ilqr)
    out["variable_b"] = _record(problem, sol.x, sol.u, prm, sol.cost, T,
                                {"status": status_name(sol.status), "iterations": int(sol.iterations)})
    return out


# --------------------------------------------------------------------------------------
# R2: motor commands optimised too, fast and slow servos
# --------------------------------------------------------------------------------------


def r2(servo: bool, settings: Settings = Settings(), robot: ol.OneLinkParams = ol.OneLinkParams(),
       show: bool = True) -> dict:
    """Optimal constant vs variable damping with u1(t), u2(t) optimised.

    servo=False: ideal ("fast") servos; True: second-order servos at ``settings.servo_a``.
    """
    N, T = settings.num_steps, jnp.asarray(settings.horizon)
    problem = reaching_problem(N, servo)
    robot = robot._replace(servo_a=settings.servo_a)
    x0 = initial_state(servo)
    u_guess = jnp.broadcast_to(jnp.array([Q_TARGET, U2_FIXED, 0.0]), (N, 3))
    opts = settings.ilqr
    label = "slow" if servo else "fast"

    def fixed_params(u3):
        return reaching_params(robot, fixed=(0.0, 0.0, 1.0), u_fixed=(0.0, 0.0, u3))

    def solve_fixed(u3):
        return solve(problem, x0, u_guess.at[:, 2].set(u3), fixed_params(u3), T, options=opts)

    u3, _, evals = golden_section(lambda v: float(solve_fixed(v).cost), 0.0, 1.0, settings.grid,
                                  settings.golden_iters, f"R2 {label} constant b", show)
    prm = fixed_params(u3)
    sol = solve_fixed(u3)
    u_fixed_sol = sol.u.at[:, 2].set(u3)
    out = {"fixed_b": _record(problem, sol.x, u_fixed_sol, prm, sol.cost, T, {
        "u3": u3, "b_const": float(ol.damping_coefficient(u3, robot.damping)),
        "dJ_du3": float(_envelope_gradient(problem, sol.u, sol.x, sol.gains, x0, prm, T)),
        "evaluations": len(evals),
        "status": status_name(sol.status), "iterations": int(sol.iterations)})}

    prm = reaching_params(robot)
    sol = solve(problem, x0, u_fixed_sol, prm, T, options=opts)
    out["variable_b"] = _record(problem, sol.x, sol.u, prm, sol.cost, T,
                                {"status": status_name(sol.status), "iterations": int(sol.iterations)})
    return out


# --------------------------------------------------------------------------------------
# Checks of the assumptions: integrator and the unstated model values
# --------------------------------------------------------------------------------------


def integrator_check(r1_out: dict, settings: Settings, refine: int = 4,
                     robot: ol.OneLinkParams = ol.OneLinkParams()) -> dict:
    """R1 costs and settling times of the same commands re-simulated with RK4 at dt/refine
    (the coupled scheme keeps its state feedback; the others replay u(t))."""
    N, T = settings.num_steps * refine, jnp.asarray(settings.horizon)
    problem = reaching_problem(N, False, rk4)
    x0 = initial_state(False)
    schemes = {
        "fixed_xi": reaching_params(robot, fixed=(1.0, 1.0, 1.0), coupled=1.0),
        "fixed_b": reaching_params(robot, fixed=(1.0, 1.0, 1.0),
                                   u_fixed=(U1_FIXED, U2_FIXED, r1_out["fixed_b"]["u3"])),
        "variable_b": reaching_params(robot, fixed=(1.0, 1.0, 0.0)),
    }
    out = {}
    for name, prm in schemes.items():
        u = jnp.repeat(jnp.asarray(r1_out[name]["u"]), refine, axis=0)
        x, _, cost = _rollout(problem, x0, u, prm, T)
        rec = _record(problem, x, u, prm, cost, T)
        out[name] = {"cost": rec["cost"], "settling_s": rec["settling_s"],
                     "cost_change_pct": 100.0 * (rec["cost"] / r1_out[name]["cost"] - 1.0)}
    return out


def sensitivity(settings: Settings, factors=(0.8, 1.25), show: bool = True) -> dict:
    """R1 (costs, settling times) with M or kappa_s scaled — the two values the thesis omits.

    Only kappa_s / M and b / M shape the motion, so scaling M by f is the same as scaling
    kappa_s and the damping range by 1/f.
    """
    base = ol.OneLinkParams()
    cases = [("M", f, base._replace(M=base.M * f)) for f in factors]
    cases += [("kappa_s", f, base._replace(maccepa=base.maccepa._replace(
        kappa_s=base.maccepa.kappa_s * f))) for f in factors]
    out = []
    for name, f, robot in progress(cases, "R1 sensitivity", enabled=show):
        res = r1(settings, robot, show=False)
        out.append({"param": name, "factor": f, **{
            k: {"cost": res[k]["cost"], "settling_s": res[k]["settling_s"]}
            for k in ("fixed_xi", "fixed_b", "variable_b")}})
    return out


def servo_bandwidth_check(settings: Settings, u3: float, bandwidths=(40.0, 80.0),
                          show: bool = True) -> list:
    """R2 with constant damping u3 and second-order servos of other bandwidths a: how the
    cost and settling time move between the slow (a = 20) and ideal servos."""
    N, T = settings.num_steps, jnp.asarray(settings.horizon)
    problem = reaching_problem(N, True)
    x0 = initial_state(True)
    u_guess = jnp.broadcast_to(jnp.array([Q_TARGET, U2_FIXED, u3]), (N, 3))
    out = []
    for a in progress(bandwidths, "servo bandwidths", enabled=show):
        robot = ol.OneLinkParams()._replace(servo_a=a)
        prm = reaching_params(robot, fixed=(0.0, 0.0, 1.0), u_fixed=(0.0, 0.0, u3))
        sol = solve(problem, x0, u_guess, prm, T, options=settings.ilqr)
        rec = _record(problem, sol.x, sol.u.at[:, 2].set(u3), prm, sol.cost, T)
        out.append({"a": a, "u3": u3, "cost": rec["cost"], "settling_s": rec["settling_s"]})
    return out


# --------------------------------------------------------------------------------------
# The experiment
# --------------------------------------------------------------------------------------

_SCALARS = ("cost", "settling_s", "u3", "b_const", "dJ_du3", "status", "iterations", "evaluations")


def _scalars(rec: dict) -> dict:
    return {k: rec[k] for k in _SCALARS if k in rec}


def _pct(a, b) -> float:
    return 100.0 * (a / b - 1.0)


def run(out_dir, quick: bool = False, seed: int = 0) -> dict:
    """R1 and R2: print ours vs the thesis, write reaching.json, reaching_solutions.npz and
    the figures to ``out_dir``. ``seed`` is recorded only (the experiment is deterministic)."""
    from ..plotting import reaching as plots

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    settings = QUICK if quick else Settings()
    timings = {}
    t0 = time.perf_counter()
    res1 = r1(settings)
    timings["r1_s"] = time.perf_counter() - t0
    servo = {}
    for label, with_servo in (("fast", False), ("slow", True)):
        t0 = time.perf_counter()
        servo[label] = r2(with_servo, settings)
        timings[f"r2_{label}_s"] = time.perf_counter() - t0
    for label in servo:
        fb, vb = servo[label]["fixed_b"]["cost"], servo[label]["variable_b"]["cost"]
        servo[label]["fixed_cost_worse_pct"] = _pct(fb, vb)
    checks = {}
    if not quick:
        t0 = time.perf_counter()
        checks["integrator_rk4"] = integrator_check(res1, settings)
        checks["sensitivity"] = sensitivity(settings)
        checks["servo_bandwidth"] = servo_bandwidth_check(settings, servo["fast"]["fixed_b"]["u3"])
        timings["checks_s"] = time.perf_counter() - t0

    result = {
        **{k: _scalars(res1[k]) for k in ("fixed_xi", "fixed_b", "variable_b")},
        "servo": {label: {"fixed_b": _scalars(s["fixed_b"]), "variable_b": _scalars(s["variable_b"]),
                          "fixed_cost_worse_pct": s["fixed_cost_worse_pct"]}
                  for label, s in servo.items()},
        "settings": {**settings._asdict(), "num_steps": settings.num_steps, "integrator": "euler",
                     "q_target": Q_TARGET, "u_fixed_r1": [U1_FIXED, U2_FIXED], "eps": EPS,
                     "u_lower": U_LOWER, "u_upper": U_UPPER, "pos_tol": POS_TOL, "vel_tol": VEL_TOL,
                     "robot": ol.OneLinkParams()._asdict(), "quick": quick, "seed": seed},
        "thesis": THESIS,
        "checks": checks,
        "timings": timings,
    }
    result["settings"]["robot"] = {k: (v._asdict() if hasattr(v, "_asdict") else v)
                                   for k, v in result["settings"]["robot"].items()}
    write_json(out_dir, "reaching", result)

    arrays = {}
    for name in ("fixed_xi", "fixed_b", "variable_b"):
        for key in ("t", "x", "u", "b", "k", "xi"):
            arrays[f"r1_{name}_{key}"] = res1[name][key]
    for label, s in servo.items():
        for name in ("fixed_b", "variable_b"):
            for key in ("t", "x", "u", "b", "k", "xi"):
                arrays[f"r2_{label}_{name}_{key}"] = s[name][key]
    arrays["settings_json"] = np.asarray(json.dumps(to_jsonable(result["settings"])))
    io.save_arrays(out_dir / "reaching_solutions.npz", **arrays)

    plots.plot_r1(res1, out_dir / "reaching_r1.png", Q_TARGET)
    plots.plot_r2(servo, out_dir / "reaching_r2.png", Q_TARGET)

    th = THESIS
    rows = []
    for name in ("fixed_xi", "fixed_b", "variable_b"):
        rows.append((f"R1 {name} cost", res1[name]["cost"], th[name]["cost"]))
        rows.append((f"R1 {name} settling (s)", res1[name]["settling_s"], th[name]["settling_s"]))
    for label in ("fast", "slow"):
        for name in ("fixed_b", "variable_b"):
            rec, ref = servo[label][name], th["servo"][label][name]
            rows.append((f"R2 {label} {name} cost", rec["cost"], ref.get("cost")))
            rows.append((f"R2 {label} {name} settling (s)", rec["settling_s"], ref.get("settling_s")))
        rows.append((f"R2 {label} fixed cost worse (%)", servo[label]["fixed_cost_worse_pct"],
                     th["servo"]["slow"]["fixed_cost_worse_pct"] if label == "slow" else
                     _pct(th["servo"]["fast"]["fixed_b"]["cost"], th["servo"]["fast"]["variable_b"]["cost"])))
    print(comparison_table(rows), flush=True)
    if checks:
        print("RK4 at dt/4, change of the R1 costs (%):",
              {k: round(v["cost_change_pct"], 3) for k, v in checks["integrator_rk4"].items()})
        print(comparison_table(
            [(f"{c['param']} x{c['factor']}", *(c[k]["cost"] for k in ("fixed_xi", "fixed_b", "variable_b")),
              *(c[k]["settling_s"] for k in ("fixed_xi", "fixed_b", "variable_b"))) for c in checks["sensitivity"]],
            header=("R1 sensitivity", "J xi=1", "J fixed b", "J var b", "Ts xi=1", "Ts fixed b", "Ts var b")))
        print(comparison_table([(f"a = {c['a']:g} rad/s", c["cost"], c["settling_s"])
                                for c in checks["servo_bandwidth"]],
                               header=("R2 fixed b, servo bandwidth", "cost", "settling (s)")))
    return result
