"""Constraints on the brachiator: the bar grasp as an exact equality instead of a penalty
weight, motor limits as path inequalities, and gradients through the active constraints
(not a result of the thesis; the solver's constraints are described in docs/constraints.md).

The swing cost (4.42) asks the gripper to arrive at the bar through a weight on its
position: the "grasp" is a soft target, missed by millimetres. Here it is a constraint:

- **(a) the grasp as an equality.** The *penalty* version is the task as the other
  experiments solve it (``tasks.brachiation.swing_task`` / ``multiphase_swing_task``); the
  *constrained* version is :mod:`vsa_jax.tasks.grasp`'s (the position weight dropped, the
  gripper on the bar as a via equality at each handhold change and a terminal equality
  at the last bar, the rest of the cost unchanged).
  Both versions are solved for the single swing 0.42 -> 0.46 m (R3's task at a fixed
  swing time) and for the swing-up and two swings at the R8 switching times (R8's joint
  problem); the single swing also in multiple shooting from a state guess that is not a
  trajectory (a straight line from the start posture to the mirrored posture at the
  target bar).
- **(b) motor limits.** The constrained swing with the servo motor angles limited as path
  inequalities at every step: the equilibrium motor qm1 = x[4] <= qm1_max and the
  pre-tension motor qm2 = x[5] <= qm2_max (the spring's pre-tension is r_d qm2 of cable,
  kappa_s r_d qm2 of force at alpha = 0). The limits are below what the optimum without
  them uses (qm1 up to about pi/2, qm2 up to about 1.4 rad), so they are active; their
  lower sides are the command bounds (u1 >= -pi/2, u2 >= 0), which the critically damped
  servos never overshoot, and which the start state sits on, so they are not imposed. Two
  sets, ``moderate`` and ``tight``. The active set is where the multiplier is positive.
- **(c) gradients through the active constraints.** dJ*/dtheta for the MACCEPA's
  parameters (kappa_s, B, C, r_d, the design of ``experiments.codesign``) and the swing
  time T, by ``jax.grad`` through the constrained solve (the implicit gradient at the KKT
  point), against central differences of re-solves (relative step ``fd_rel_step`` = 1e-5,
  each side warm started from the point's controls); on the grasp-constrained swing and
  on the swing with the moderate motor limits as well (kappa_s and T). The step is small
  on purpose: the commands sit on their box bounds at about half the steps, and that
  active set changes within +-1e-4 of T, a kink of J*(T) that a step of 1e-4 T straddles
  (0.6 % off at N = 400) and one of 1e-5 T does not. Then a short co-design of the MACCEPA
  and T with the grasp as a constraint (projected Adam in log design and log T, as
  ``experiments.codesign`` but on the constrained J*), its end re-solved from the
  standard starts with the swing's options.

Method and choices
------------------
- Penalty rho: one scalar for all constraints (metres and radians). For the grasp it
  starts at ``penalty_init`` = 2e4, which makes the first augmented-Lagrangian
  subproblem the penalty task itself (rho / 2 |h|^2 = 1e4 |h|^2, the dropped weight), so
  that its first multiplier update lambda = rho h starts from the penalty solution's miss.
  From rho = 1 (the solver's default) the swing converges too, in more iterations, and
  the three-phase task did not within 3000 iterations in the quick setting: the grasp
  barely weighs at first and the subproblems wander far from the bars. The motor limits
  start from rho = 1 (``limits_penalty_init``): a path constraint adds one term per step,
  not per second, so at N = 400 steps of 2 ms a rho that suits one terminal equality
  weighs the limits some 500 times more than the running cost. From 2e4 the tight limits
  converge from the command guesses (in fewer iterations), but from the grasp-only
  optimum's controls, which violate both limits, the subproblems stall and rho passes
  ``penalty_max`` within six updates: ``INFEASIBLE``, although the limits are feasible
  (the rows' ``starts`` tables hold every start). The rows named ``rho0 = ...``
  (the penalty_init study) solve the grasp from rho = 1, in single and in multiple
  shooting, and the tight limits from 2e4, so that the JSON holds what the other choice
  does.
- Tolerances: stationarity ``tol`` = 1e-5 (the solver's default) for the single swing;
  1e-4 for the three-phase task, penalty and constrained alike (its slow linear
  convergence needs over 2000 iterations per subproblem at 1e-5, every one of them at
  once the budget of a whole solve). Feasibility ``constraint_tol`` = 1e-8 m or rad. The
  gradient check runs at tol = 1e-8, constraint_tol = 1e-10: finite differences of J*
  need J* accurate well below the step's change of it.
- Starts: the swing from zeros and a u1 ramp (``tasks.brachiation.swing_starts``), the
  better kept by the library's rule (converged first, then the lowest cost), for both
  versions; the three-phase penalty plan is R8's joint solve from the sequential plan of
  ``experiments.multiphase`` (the same procedure), and the constrained one starts from
  the penalty plan's controls. The three-phase penalty task is solved again from the
  constrained plan's controls: if that is cheaper than the first penalty plan, the two
  versions had stopped in different local minima.
- Solve times exclude compiling: when a solve compiled its program, it is run again and
  the second run is timed (wall clock, two CPU cores).
- Saved solutions: every row's plan, on its own task builder (the constrained ones on
  :func:`grasp_swing_task` and :func:`grasp_multiphase_task`); each replays open loop to
  the cost J its row reports (the objective without the augmented-Lagrangian terms).
"""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..ilqr import ILQROptions, Solution, Status, compile_count, constraint_values, solve, status_name
from ..ilqr.selection import best_solution
from ..models import brachiation as br
from ..plotting import brachiation as brachiation_plots
from ..plotting import constraints as plots
from ..problem import HybridProblem
from ..tasks import Task
from ..tasks import brachiation as bt
from ..tasks.grasp import grasp_multiphase_task, grasp_swing_task, interpolated_states
from . import design_gradient as dg
from . import framework, multiphase
from .common import comparison_table
from .framework import Quantity, saved_solution

NAME = "constraints"
THESIS = {"swing": {"T": 0.806, "cost": 2.979, "miss_m": "< 0.01"},
          "multiphase_fixed_times_joint": {"cost": 50.228, "miss_m": "all < 0.01"}}
PENALTY_TASKS = {"swing": "vsa_jax.tasks.brachiation:swing_task",
                 "multiphase": "vsa_jax.tasks.brachiation:multiphase_swing_task"}
GRASP_TASKS = {"swing": "vsa_jax.tasks.grasp:grasp_swing_task",
               "multiphase": "vsa_jax.tasks.grasp:grasp_multiphase_task"}
#: Misses the constrained plans must stay below (m).
MISS_TOL = 1e-6
GRADIENT_VARIABLES = (*dg.DESIGN_NAMES, "T")
#: Scale of log T in the co-design's variable (the swing time moves 10 times less per step).
LOG_T_SCALE = 10.0


# --------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ConstraintsSettings:
    """The settings of the constraints experiment (defaults: the full run; :func:`settings`).

    Attributes:
        swing_steps: Euler steps N of the single swing.
        swing_T: the single swing's fixed duration (s), R3's optimum (``vsa-bench swing``).
        max_iter: iterations of a penalty solve of the swing.
        constrained_max_iter: iterations of a constrained solve of the swing (all its
            augmented-Lagrangian subproblems together).
        tol: stationarity tolerance of the swing solves (``ILQROptions.tol``).
        constraint_tol: feasibility and complementarity tolerance (m, rad).
        penalty_init: the first penalty rho of the grasp-constrained problems (module docstring).
        limits_penalty_init: the first rho of the problems with the motor limits.
        limits_max_iter: iterations of a solve with the motor limits.
        multiphase_max_iter: iterations of a penalty solve of the three-phase task.
        multiphase_constrained_max_iter: iterations of its constrained solve.
        multiphase_tol: stationarity tolerance of the three-phase solves.
        limits: named motor-limit sets (qm1_max, qm2_max), rad, of part (b).
        gradient_tol: stationarity tolerance of the gradient check's solves.
        gradient_constraint_tol: their feasibility tolerance.
        gradient_max_iter: their iteration budget.
        fd_rel_step: relative step h of the central differences.
        codesign_iterations: Adam steps of the constrained co-design.
        codesign_lr: Adam's step size on (log design, 10 log T).
        seed: seed of the random initial command sequences (none are drawn: recorded) and
            of the three-phase task's sequential plan.
        quick_multiphase: take the quick settings of ``experiments.multiphase`` (its coarse
            grid) for the three-phase task.
        d_L, d_R: the single swing's bar distances (m), recorded.
        multiphase_steps: Euler steps of the swing-up and the two swings, derived.
        multiphase_durations: the R8 durations the three-phase task is solved at (s), recorded.
        grasp: how the constrained tasks impose the grasp, recorded.
        penalty_weight_removed: the Q_T entries the constrained tasks drop, recorded.
    """

    swing_steps: int = 400
    swing_T: float = 0.81
    max_iter: int = 500
    constrained_max_iter: int = 3000
    tol: float = 1e-5
    constraint_tol: float = 1e-8
    penalty_init: float = 2e4
    limits_penalty_init: float = 1.0
    limits_max_iter: int = 12000
    multiphase_max_iter: int = 3000
    multiphase_constrained_max_iter: int = 8000
    multiphase_tol: float = 1e-4
    limits: tuple[tuple[str, float, float], ...] = (("moderate", 1.5, 1.3), ("tight", 1.4, 1.2))
    gradient_tol: float = 1e-8
    gradient_constraint_tol: float = 1e-10
    gradient_max_iter: int = 3000
    fd_rel_step: float = 1e-5
    codesign_iterations: int = 15
    codesign_lr: float = 0.05
    seed: int = 0
    quick_multiphase: bool = False
    d_L: float = dataclasses.field(default=bt.SWING_D_L, init=False)
    d_R: float = dataclasses.field(default=bt.SWING_D_R, init=False)
    multiphase_steps: tuple[int, ...] = dataclasses.field(init=False)
    multiphase_durations: tuple[float, ...] = dataclasses.field(default=bt.MULTI_DURATIONS, init=False)
    grasp: str = dataclasses.field(default="gripper_position(x-_j) - bar_j = 0 at every phase end (m)", init=False)
    penalty_weight_removed: str = dataclasses.field(default="Q_T[0, 0] = Q_T[1, 1] = 1e4 (gripper position)",
                                                    init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "multiphase_steps", tuple(self.multiphase().steps))

    def multiphase(self) -> multiphase.MultiphaseSettings:
        """The settings of ``experiments.multiphase`` whose R8 sequential plan starts the
        three-phase solves."""
        return multiphase.settings(self.quick_multiphase, self.seed)

    def options(self, constrained: bool, shooting: str = "single", limits: bool = False,
                penalty_init: float | None = None) -> ILQROptions:
        """The swing's solver options (``penalty_init`` overrides the settings' one)."""
        if limits:
            rho = self.limits_penalty_init if penalty_init is None else penalty_init
            return ILQROptions(max_iter=self.limits_max_iter, tol=self.tol, constraint_tol=self.constraint_tol,
                               penalty_init=rho, shooting=shooting)
        if constrained:
            rho = self.penalty_init if penalty_init is None else penalty_init
            return ILQROptions(max_iter=self.constrained_max_iter, tol=self.tol, constraint_tol=self.constraint_tol,
                               penalty_init=rho, shooting=shooting)
        return ILQROptions(max_iter=self.max_iter, tol=self.tol, shooting=shooting)

    def multiphase_options(self, constrained: bool) -> ILQROptions:
        if constrained:
            return ILQROptions(max_iter=self.multiphase_constrained_max_iter, tol=self.multiphase_tol,
                               constraint_tol=self.constraint_tol, penalty_init=self.penalty_init)
        return ILQROptions(max_iter=self.multiphase_max_iter, tol=self.multiphase_tol)

    def gradient_options(self, limits: bool = False) -> ILQROptions:
        return ILQROptions(max_iter=self.limits_max_iter if limits else self.gradient_max_iter, tol=self.gradient_tol,
                           constraint_tol=self.gradient_constraint_tol,
                           penalty_init=self.limits_penalty_init if limits else self.penalty_init)


def settings(quick: bool, seed: int) -> ConstraintsSettings:
    """The full settings, or the quick ones (N = 100, the quick three-phase grid, for tests)."""
    if quick:
        return ConstraintsSettings(swing_steps=100, multiphase_constrained_max_iter=4000, codesign_iterations=4,
                                   seed=seed, quick_multiphase=True)
    return ConstraintsSettings(seed=seed)


# --------------------------------------------------------------------------------------
# Solving and reporting
# --------------------------------------------------------------------------------------


class Entry(NamedTuple):
    """One solve of the experiment: its row, its Solution and what saves it (the task
    builder ``"module:function"``, its keyword arguments, the start state and parameters
    the problem was solved with)."""

    row: dict
    solution: Solution
    task: str
    task_kwargs: dict
    x0: jax.Array
    params: dict


def _rho(options: ILQROptions, constrained: bool) -> dict:
    """The first penalty of a constrained solve, for its row (nothing for a penalty solve)."""
    return {"penalty_init": options.penalty_init} if constrained else {}


def _builder(kind: str, constrained: bool) -> str:
    return GRASP_TASKS[kind] if constrained else PENALTY_TASKS[kind]


def timed_solve(problem: HybridProblem, x0, u_init, params, durations, options: ILQROptions,
                **kwargs) -> tuple[Solution, float]:
    """(Solution, solve seconds): a solve that compiled its program is run again and the
    second run timed, so that the seconds exclude compiling."""
    def once():
        t0 = time.perf_counter()
        sol = jax.block_until_ready(solve(problem, x0, u_init, params, durations, options=options, **kwargs))
        return sol, time.perf_counter() - t0

    before = compile_count()
    sol, seconds = once()
    if compile_count() != before:
        sol, seconds = once()
    return sol, seconds


def best_start(problem, x0, starts, params, durations, options, progress, desc: str):
    """The best of the solves from every (name, u_init), by the library's rule, with its
    start's name and solve time, and a table of every start ({"start", "status",
    "iterations", "cost", "constraint_violation"}): (Solution, name, seconds, table)."""
    solved = []
    for name, u in progress.bar(starts, desc):
        sol, seconds = timed_solve(problem, x0, u, params, durations, options)
        solved.append((sol, name, seconds))
    i, _ = best_solution([s for s, _, _ in solved])
    table = [{"start": name, "status": status_name(sol.status), "iterations": int(sol.iterations),
              "cost": float(sol.cost), "constraint_violation": float(sol.constraint_violation)}
             for sol, name, _ in solved]
    return (*solved[max(i, 0)], table)


def active_steps(problem: HybridProblem, sol: Solution, params, names=("qm1", "qm2")) -> dict:
    """Per limit: the steps with a positive multiplier (the active set), those on the limit
    (|g| <= 1e-6 rad) and the largest value of g (rad)."""
    mu = np.asarray(sol.multipliers.inequality[0])
    g = np.asarray(constraint_values(problem, sol.x, sol.x_pre, sol.u, params).inequality[0])
    return {name: {"active_steps": int(np.sum(mu[:, i] > 0)), "on_limit_steps": int(np.sum(np.abs(g[:, i]) <= 1e-6)),
                   "max_g_rad": float(np.max(g[:, i])), "max_multiplier": float(np.max(mu[:, i]))}
            for i, name in enumerate(names)}


def row(name: str, constraint: str, shooting: str, sol: Solution, seconds: float, params, **extra) -> dict:
    """One row of the table (the JSON's ``rows``)."""
    misses = bt.miss_distance(sol.x, sol.x_pre, params)
    durations = np.asarray(sol.durations, np.float64)
    return {"name": name, "constraint": constraint, "shooting": shooting, "iterations": int(sol.iterations),
            "solve_s": float(seconds), "cost": float(sol.cost), "constraint_violation": float(sol.constraint_violation),
            "miss_m": float(np.max(misses)), "T": float(np.sum(durations)), "status": status_name(sol.status),
            "misses_m": misses.tolist(), "durations": durations.tolist(), "stationarity": float(sol.stationarity),
            "max_gap": float(sol.max_gap), **extra}


def single_swing(s: ConstraintsSettings, progress):
    """(a) for the single swing: penalty and grasp equality, single shooting from the
    standard starts and multiple shooting from the interpolated state guess.

    Returns ({key: (row, Solution, task, task kwargs)}, the state guess)."""
    N, T = s.swing_steps, jnp.array([s.swing_T])
    penalty, grasp = bt.swing_task(N), grasp_swing_task(N)
    starts = bt.swing_starts(N, 0, s.seed)
    out = {}
    with progress.stage("(a) single swing, single shooting"):
        for key, task, constrained in (("swing_penalty", penalty, False), ("swing_equality", grasp, True)):
            sol, start, seconds, tried = best_start(
                task.problem, task.x0, starts, task.params, T, s.options(constrained), progress,
                "constrained starts" if constrained else "penalty starts")
            label = "equality" if constrained else "penalty"
            out[key] = Entry(row("swing", label, "single", sol, seconds, task.params, start=start, starts=tried,
                                 **_rho(s.options(constrained), constrained)), sol,
                             _builder("swing", constrained), {"num_steps": N}, task.x0, task.params)
    guess = interpolated_states(penalty.x0, penalty.params["robot"][0], bt.SWING_D_R, N)
    with progress.stage("(a) single swing, multiple shooting from a state guess"):
        for key, task, constrained in (("swing_penalty_ms", penalty, False), ("swing_equality_ms", grasp, True)):
            sol, seconds = timed_solve(task.problem, task.x0, starts[0][1], task.params, T,
                                       s.options(constrained, "multiple"), x_init=guess)
            label = "equality" if constrained else "penalty"
            out[key] = Entry(row("swing", label, "multiple", sol, seconds, task.params, start="interpolated states",
                                 **_rho(s.options(constrained), constrained)),
                             sol, _builder("swing", constrained), {"num_steps": N}, task.x0, task.params)
    return out, guess


def three_phases(s: ConstraintsSettings, progress):
    """(a) for the swing-up and two swings at the R8 durations: the penalty plan (R8's
    joint solve from the sequential plan), the constrained plan from its controls, and
    the penalty task again from the constrained plan.

    Returns {key: (row, Solution, task, task kwargs)}."""
    ms = s.multiphase()
    penalty, grasp = bt.multiphase_swing_task(ms.steps), grasp_multiphase_task(ms.steps)
    d = jnp.asarray(bt.MULTI_DURATIONS)
    kwargs = {"steps": list(ms.steps)}
    with progress.stage("(a) three phases: R8 sequential plan"):
        seq, _ = multiphase.sequential(ms, penalty.x0, penalty.params, ILQROptions(max_iter=ms.max_iter), progress)
    out = {}
    with progress.stage("(a) three phases: penalty"):
        pen, seconds = timed_solve(penalty.problem, penalty.x0, seq.u, penalty.params, d, s.multiphase_options(False))
        out["multiphase_penalty"] = Entry(row("multiphase", "penalty", "single", pen, seconds, penalty.params,
                                              start="R8 sequential plan"), pen, PENALTY_TASKS["multiphase"], kwargs,
                                          penalty.x0, penalty.params)
    with progress.stage("(a) three phases: grasp equality"):
        con, seconds = timed_solve(grasp.problem, grasp.x0, pen.u, grasp.params, d, s.multiphase_options(True))
        out["multiphase_equality"] = Entry(
            row("multiphase", "equality", "single", con, seconds, grasp.params, start="penalty plan",
                penalty_init=s.penalty_init),
            con, GRASP_TASKS["multiphase"], kwargs, grasp.x0, grasp.params)
    with progress.stage("(a) three phases: penalty from the constrained plan"):
        back, seconds = timed_solve(penalty.problem, penalty.x0, con.u, penalty.params, d,
                                    s.multiphase_options(False))
        out["multiphase_penalty_from_equality"] = Entry(row("multiphase", "penalty", "single", back, seconds,
                                                            penalty.params, start="constrained plan"), back,
                                                        PENALTY_TASKS["multiphase"], kwargs, penalty.x0,
                                                        penalty.params)
    return out


def limits_row(task: Task, label: str, qm1_max: float, qm2_max: float, sol: Solution, seconds: float,
               start: str, options: ILQROptions, tried: list, name: str | None = None) -> dict:
    """The row of a swing with motor limits: the limits, and per limit its active steps."""
    active = active_steps(task.problem, sol, task.params)
    mac = br.BrachiationParams().maccepa
    limits = {"qm1_max_rad": qm1_max, "qm2_max_rad": qm2_max, "pretension_cable_max_m": qm2_max * float(mac.r_d),
              "pretension_force_max_N": qm2_max * float(mac.r_d) * float(mac.kappa_s)}
    return row(name or f"swing, {label} motor limits", "equality+inequality", "single", sol, seconds, task.params,
               start=start, starts=tried, penalty_init=options.penalty_init, limits=limits,
               active_steps={k: v["active_steps"] for k, v in active.items()}, limit_details=active)


def limited_swings(s: ConstraintsSettings, u_inits, progress):
    """(b) the constrained swing with each set of motor limits, from ``u_inits`` (the
    constrained swing's solution and the standard starts), the best kept.

    Returns {key: Entry}."""
    N, T = s.swing_steps, jnp.array([s.swing_T])
    out = {}
    options = s.options(True, limits=True)
    for label, qm1_max, qm2_max in progress.bar(s.limits, "(b) motor limits"):
        task = grasp_swing_task(N, limits=True, qm1_max=qm1_max, qm2_max=qm2_max)
        sol, start, seconds, tried = best_start(task.problem, task.x0, u_inits, task.params, T, options, progress,
                                                f"{label} limits starts")
        out[f"swing_limits_{label}"] = Entry(
            limits_row(task, label, qm1_max, qm2_max, sol, seconds, start, options, tried), sol,
            GRASP_TASKS["swing"],
            {"num_steps": N, "limits": True, "qm1_max": qm1_max, "qm2_max": qm2_max}, task.x0, task.params)
    return out


def penalty_study(s: ConstraintsSettings, u_inits, guess, progress):
    """Where the first penalty rho matters: the grasp-constrained swing from rho = 1 (the
    solver's default) in single shooting from the standard starts and in multiple shooting
    from the state guess, and the tightest motor limits from the grasp problems' rho.

    Returns {key: Entry}."""
    N, T = s.swing_steps, jnp.array([s.swing_T])
    grasp = grasp_swing_task(N)
    starts = bt.swing_starts(N, 0, s.seed)
    out = {}
    with progress.stage("penalty_init study"):
        for key, shooting in (("swing_equality_rho1", "single"), ("swing_equality_ms_rho1", "multiple")):
            options = s.options(True, shooting, penalty_init=1.0)
            if shooting == "single":
                sol, start, seconds, tried = best_start(grasp.problem, grasp.x0, starts, grasp.params, T, options,
                                                        progress, "rho = 1 starts")
            else:
                start, tried = "interpolated states", None
                sol, seconds = timed_solve(grasp.problem, grasp.x0, starts[0][1], grasp.params, T, options,
                                           x_init=guess)
            out[key] = Entry(row("swing, rho0 = 1", "equality", shooting, sol, seconds, grasp.params, start=start,
                                 starts=tried, penalty_init=options.penalty_init),
                             sol, GRASP_TASKS["swing"], {"num_steps": N}, grasp.x0, grasp.params)
        label, qm1_max, qm2_max = s.limits[-1]
        task = grasp_swing_task(N, limits=True, qm1_max=qm1_max, qm2_max=qm2_max)
        options = s.options(True, limits=True, penalty_init=s.penalty_init)
        sol, start, seconds, tried = best_start(task.problem, task.x0, u_inits, task.params, T, options, progress,
                                                f"{label} limits, rho0 = {s.penalty_init:g} starts")
        out[f"swing_limits_{label}_rho{s.penalty_init:g}"] = Entry(
            limits_row(task, label, qm1_max, qm2_max, sol, seconds, start, options, tried,
                       name=f"swing, {label} motor limits, rho0 = {s.penalty_init:g}"),
            sol, GRASP_TASKS["swing"], {"num_steps": N, "limits": True, "qm1_max": qm1_max, "qm2_max": qm2_max},
            task.x0, task.params)
    return out


# --------------------------------------------------------------------------------------
# (c) gradients through the constrained solve, and a constrained co-design
# --------------------------------------------------------------------------------------


def gradient_check(ev: dg.Evaluator, u_init, T: float, rel_step: float, variables=GRADIENT_VARIABLES) -> tuple:
    """dJ*/dtheta at the thesis' design and ``T``, solved from ``u_init``, by the implicit
    gradient against central differences of re-solved J*
    (:func:`~vsa_jax.experiments.design_gradient.gradient_check`). Returns (the point,
    its rows)."""
    p = ev(np.zeros(len(dg.DESIGN_NAMES)), np.log(T), u_init)
    return p, dg.gradient_check(ev, p, rel_step, variables)


def constrained_codesign(ev: dg.Evaluator, start: dg.Point, s: ConstraintsSettings, progress):
    """Projected Adam on theta = (z, 10 log T) of the grasp-constrained J*
    (:func:`~vsa_jax.experiments.design_gradient.design_path`; a step is accepted if its
    solve converged and J* did not rise, else halved), z within the co-design's bounds and
    T within ``tasks.brachiation.T_BOUNDS``.

    Returns (last accepted point, number of accepted steps, the outer loop's status name)."""
    adam = optax.adam(optax.cosine_decay_schedule(s.codesign_lr, max(s.codesign_iterations, 1), alpha=0.1))
    res = dg.design_path(ev, start, adam, s.codesign_iterations, 3, progress, log_T_scale=LOG_T_SCALE)
    accepted = sum(1 for tried in res.history["candidates"] if tried and tried[-1]["accepted"])
    return res.evaluation.data, accepted, status_name(res.status)


def gradients(s: ConstraintsSettings, u_equality, u_limited, progress) -> dict:
    """(c): the gradient checks and the constrained co-design."""
    N = s.swing_steps
    out = {}
    with progress.stage("(c) gradient through the grasp equality"):
        params = grasp_swing_task(N).params
        ev = dg.Evaluator(dg.cost_and_gradient(grasp_swing_task, s.gradient_options(), num_steps=N), params)
        point, checks = gradient_check(ev, u_equality, s.swing_T, s.fd_rel_step)
        out["equality"] = {"checks": checks, "point": point, "params": params}
    with progress.stage("(c) gradient through the moderate motor limits"):
        name, qm1_max, qm2_max = s.limits[0]
        limited = grasp_swing_task(N, True, qm1_max, qm2_max)
        params_l = limited.params
        program_l = dg.cost_and_gradient(grasp_swing_task, s.gradient_options(limits=True), num_steps=N, limits=True)
        point_l, checks_l = gradient_check(dg.Evaluator(program_l, params_l), u_limited, s.swing_T, s.fd_rel_step,
                                           variables=("kappa_s", "T"))
        out["limits"] = {"checks": checks_l, "point": point_l, "params": params_l, "limits": name,
                         "active": active_steps(limited.problem, point_l.solution, params_l)}
    with progress.stage("(c) co-design with the grasp as a constraint"):
        final, accepted, status = constrained_codesign(ev, point, s, progress)
        out["codesign"] = {"initial": point, "final": final, "accepted_steps": accepted, "status": status,
                           "params": params}
    return out


# --------------------------------------------------------------------------------------
# The experiment
# --------------------------------------------------------------------------------------

TABLE_HEADER = ("name", "constraint", "shooting", "status", "iterations", "solve (s)", "J", "T (s)", "violation",
                "miss (m)")


def table(rows) -> str:
    return comparison_table([(r["name"], r["constraint"], r["shooting"], r["status"], r["iterations"], r["solve_s"],
                              r["cost"], r["T"], r["constraint_violation"], r["miss_m"]) for r in rows],
                            header=TABLE_HEADER)


def gradient_table(grad: dict) -> str:
    rows = [(f"dJ*/d{c['variable']} ({c['unit']}), {where}", c["ad"], c["fd"], c["rel_err"])
            for where, key in (("grasp equality", "equality"), ("moderate motor limits", "limits"))
            for c in grad[key]["checks"]]
    return comparison_table(rows, header=("gradient", "implicit AD", "central FD", "rel. error"))


def comparison(entries: dict, grad: dict) -> tuple[Quantity, ...]:
    r = {k: e.row for k, e in entries.items()}
    sw, mp = THESIS["swing"], THESIS["multiphase_fixed_times_joint"]
    q = [Quantity("swing J, penalty (T fixed)", r["swing_penalty"]["cost"], sw["cost"]),
         Quantity("swing miss, penalty", r["swing_penalty"]["miss_m"], sw["miss_m"], "m"),
         Quantity("swing J, grasp equality", r["swing_equality"]["cost"]),
         Quantity("swing miss, grasp equality", r["swing_equality"]["miss_m"], None, "m"),
         Quantity("swing J, grasp equality, multiple shooting", r["swing_equality_ms"]["cost"]),
         Quantity("three phases J, penalty (R8 times)", r["multiphase_penalty"]["cost"], mp["cost"]),
         Quantity("three phases max miss, penalty", r["multiphase_penalty"]["miss_m"], mp["miss_m"], "m"),
         Quantity("three phases J, grasp equality", r["multiphase_equality"]["cost"]),
         Quantity("three phases max miss, grasp equality", r["multiphase_equality"]["miss_m"], None, "m")]
    for v in r.values():
        if "active_steps" in v:
            q.append(Quantity(f"{v['name']} J", v["cost"]))
            q.append(Quantity(f"{v['name']} active steps qm1/qm2",
                              f"{v['active_steps']['qm1']}/{v['active_steps']['qm2']}"))
    for where, key in (("the grasp equality", "equality"), ("the motor limits", "limits")):
        c = next(c for c in grad[key]["checks"] if c["variable"] == "kappa_s")
        q.append(Quantity(f"dJ*/dkappa_s through {where}, AD / FD (rel. error)",
                          f"{c['ad']:.6e} / {c['fd']:.6e} ({c['rel_err']:.1e})", None, c["unit"]))
    cd = grad["codesign"]
    q.append(Quantity("co-design with the grasp equality: J* thesis design -> co-designed",
                      f"{cd['initial'].cost:.4f} -> {r['swing_equality_codesigned']['cost']:.4f}"))
    return tuple(q)


def figures(s: ConstraintsSettings, entries: dict) -> dict:
    r = {k: e.row for k, e in entries.items()}
    sol = {k: e.solution for k, e in entries.items()}
    robot = bt.swing_task(s.swing_steps).params["robot"][0]
    N = s.swing_steps
    limited = [f"swing_limits_{label}" for label, _, _ in s.limits]

    def grasp_png(path):
        plots.plot_grasp(path, {f"penalty (J = {r['swing_penalty']['cost']:.3f})": sol["swing_penalty"].x,
                                f"grasp equality (J = {r['swing_equality']['cost']:.3f})": sol["swing_equality"].x},
                         robot, bt.SWING_D_R, list(r.values()), MISS_TOL,
                         title=f"Bar grasp as a penalty weight vs as an equality (single swing 0.42 -> 0.46 m, "
                               f"T = {s.swing_T} s, N = {N})")

    def limits_png(path):
        curves = {"grasp equality, no motor limits": sol["swing_equality"].x}
        curves.update({r[k]["name"]: sol[k].x for k in limited})
        plots.plot_motor_limits(path, curves, np.linspace(0.0, s.swing_T, N + 1),
                                {r[k]["name"]: (r[k]["limits"]["qm1_max_rad"], r[k]["limits"]["qm2_max_rad"])
                                 for k in limited},
                                {r[k]["name"]: np.asarray(sol[k].multipliers.inequality[0]) > 0 for k in limited},
                                title=f"Swing 0.42 -> 0.46 m at T = {s.swing_T} s with the motor angles limited "
                                      "(grasp as an equality)")

    def swing_png(path):
        x = sol["swing_equality"]
        brachiation_plots.plot_swing(path, x.x, x.u, [N], x.durations, [robot], [bt.SWING_D_R], d_rear=bt.SWING_D_L,
                                     title=f"Swing with the grasp as an equality: T = {s.swing_T} s, "
                                           f"J = {r['swing_equality']['cost']:.3f}, "
                                           f"miss {r['swing_equality']['miss_m']:.1e} m")

    return {f"{NAME}_grasp.png": grasp_png, f"{NAME}_motor_limits.png": limits_png,
            f"{NAME}_swing_equality.png": swing_png}


def codesigned_swing(s: ConstraintsSettings, final: dg.Point, params, progress) -> Entry:
    """The co-designed robot's constrained swing at its T, re-solved with the swing's
    options from the co-design's controls and the standard starts (the best kept)."""
    task = grasp_swing_task(s.swing_steps)
    # Python floats, as in the thesis' robot: the same compiled program as the other swings
    p = dict(params, robot=(dg.robot_with([float(v) for v in final.design], params["robot"][0]),))
    starts = [("co-design", np.asarray(final.solution.u))] + bt.swing_starts(s.swing_steps, 0, s.seed)
    sol, start, seconds, tried = best_start(task.problem, task.x0, starts, p, jnp.array([final.T]), s.options(True),
                                            progress, "co-designed swing starts")
    return Entry(row("swing, co-designed MACCEPA and T", "equality", "single", sol, seconds, p, start=start,
                     starts=tried,
                     design=dict(zip(dg.DESIGN_NAMES, final.design.tolist()))),
                 sol, GRASP_TASKS["swing"], {"num_steps": s.swing_steps}, task.x0, p)


def compute(s: ConstraintsSettings, progress) -> framework.ExperimentResult:
    entries, guess = single_swing(s, progress)
    entries.update(three_phases(s, progress))
    eq = entries["swing_equality"].solution
    u_inits = [("grasp-equality solution", eq.u)] + bt.swing_starts(s.swing_steps, 0, s.seed)
    entries.update(limited_swings(s, u_inits, progress))
    entries.update(penalty_study(s, u_inits, guess, progress))
    grad = gradients(s, eq.u, entries[f"swing_limits_{s.limits[0][0]}"].solution.u, progress)
    cd = grad["codesign"]
    entries["swing_equality_codesigned"] = codesigned_swing(s, cd["final"], cd["params"], progress)
    solutions = {k: saved_solution(e.task, e.task_kwargs, e.x0, e.solution, e.params) for k, e in entries.items()}
    rows = [e.row for e in entries.values()]
    point = lambda p: {"design": p.design.tolist(), "T": p.T, "cost": p.cost,  # noqa: E731
                       "status": status_name(p.status), "iterations": int(p.solution.iterations)}
    summary = {
        "rows": rows,
        "gradient_check": {"equality": grad["equality"]["checks"], "limits": grad["limits"]["checks"],
                           "limits_set": grad["limits"]["limits"], "limits_active": grad["limits"]["active"],
                           "equality_point": point(grad["equality"]["point"]),
                           "limits_point": point(grad["limits"]["point"])},
        "codesign": {"design_names": list(dg.DESIGN_NAMES), "initial": point(cd["initial"]),
                     "final": point(cd["final"]), "accepted_steps": cd["accepted_steps"],
                     "outer_status": cd["status"], "resolved": entries["swing_equality_codesigned"].row},
    }
    not_converged = [f"{r['name']} ({r['constraint']}, {r['shooting']}): {r['status']}" for r in rows
                     if r["status"] != status_name(Status.CONVERGED)]
    return framework.ExperimentResult(
        summary=summary, comparison=comparison(entries, grad), solutions=solutions,
        arrays={"state_guess": np.asarray(guess)}, figures=figures(s, entries),
        tables=(table(rows), gradient_table(grad)), records={"not_converged": not_converged})


EXPERIMENT = framework.Experiment(name=NAME, settings=settings, compute=compute, thesis=THESIS)


def run(out_dir, quick: bool = False, seed: int = 0) -> dict:
    """Run the constraints experiment and write its files to ``out_dir``; returns the JSON data."""
    return framework.run(EXPERIMENT, out_dir, quick=quick, seed=seed)
