"""R7, R8: swing-up from hanging still to a bar at 0.40 m, then swings to 0.42 m and 0.46 m
(thesis 4.4.2, cost (4.46)).

- R7: joint multi-phase iLQR with temporal optimisation of all three durations, time
  cost w_T T_1 (w_T = 1) and the elbow-limit penalty on the swing-up.
- R8: fixed switching times T1 = 5.2, T2 = 5.9, T_f = 6.7 s (durations 5.2, 0.7, 0.8):
  the joint multi-phase solution versus the sequential one (each phase optimised alone
  with its own cost, starting where the previous one ended after the handhold change),
  both evaluated with the composite cost (4.46) of the multi-phase problem.

Method and assumptions
----------------------
- Discretisation: explicit Euler; N = (2000, 300, 300) steps, dt ~ 2.6 ms at the R8
  durations (the thesis does not state its step).
- Start: hanging still by link 1, x = 0 (angles, velocities and motor states);
  q2-limit weight w_q2 = 1e3 on (|q2| - 100 deg)_+^2
  (``tasks.brachiation.multiphase_swing_task``).
- Multi-start for the swing-up (local method, many local minima = numbers of pumping
  cycles): u1 = A sin(omega t + phi) pumping at the natural frequency omega of the
  hanging robot (lowest oscillatory eigenvalue of the passive dynamics linearised at
  x = 0), for several amplitudes A and phases phi, u2 = 0, each solved for the
  swing-up phase alone at T1 = 5.2 s with a reduced iteration budget; the best is
  finished with the full budget. The count is in the settings' ``swing_up_starts``.
  The swings start from zeros and a u1 ramp (``tasks.brachiation.swing_starts``) and
  keep the best. The starts are solved one after another with the solver program each
  phase needs anyway (a batched solve would compile another).
- Sequential (R8): phase j's one-phase problem has exactly that phase's running and
  end cost (4.42)/(4.46) and starts from the transition map applied to the previous
  phase's end state. Joined (``vsa_jax.joining.join_solutions``) they form a plan of the
  multi-phase problem (same dynamics, steps and transitions) whose cost, the sum of the
  phases' costs, is its composite cost (4.46): the reported J, to which its commands
  replay open loop on the multi-phase problem.
- Joint at fixed times (R8): multi-phase iLQR warm-started from the sequential commands.
- R7: Algorithm 2 on the multi-phase problem from the R8 joint solution at the R8
  durations, durations bounded to [2, 10] x [0.3, 2] x [0.3, 2] s.
- Quick mode (``--quick``, for tests) keeps the procedure on a coarse grid: the swing-up
  starts are screened with the full iteration budget (one compiled solver for the
  swing-up instead of two) and R7 takes gradient steps on the durations, which need no
  compiled Hessian through the three-phase rollout (the settings' ``R7_timing_method``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ..ilqr import ILQROptions, solve
from ..joining import join_solutions
from ..models import brachiation as br
from ..plotting import brachiation as plots
from ..tasks import brachiation as bt
from ..tasks.brachiation import natural_frequency, pumping_starts
from ..timing import TimingMethod, TimingOptions, optimise_durations
from . import framework
from .framework import Quantity, saved_solution

NAME = "multiphase"
TASK = "vsa_jax.tasks.brachiation:multiphase_swing_task"
FIXED_DURATIONS = bt.MULTI_DURATIONS
DURATION_MIN = bt.MULTI_DURATION_MIN
DURATION_MAX = bt.MULTI_DURATION_MAX
THESIS = {"optimised": {"T": [5.259, 6.033, 6.835], "durations": [5.259, 0.774, 0.802],
                        "cost": 37.815, "miss_m": "all < 0.01"},
          "fixed_times": {"joint": {"cost": 50.228, "miss_m": "all < 0.01"},
                          "sequential": {"cost": 101.053, "miss_m_final": 0.0697}}}

_handhold_transition = jax.jit(br.handhold_transition)


@dataclasses.dataclass(frozen=True)
class MultiphaseSettings:
    """The settings of R7 and R8 (defaults: the full run; :func:`settings`).

    Attributes:
        steps: Euler steps of the swing-up and the two swings.
        max_iter: iLQR iterations per solve.
        screen_iter: iLQR iterations of each swing-up start before the best is finished.
        max_outer: outer iterations of R7's temporal optimisation.
        amplitudes: amplitudes A of the pumping starts u1 = A sin(omega t + phi) (rad).
        phases: their phases phi (rad).
        R7_timing_method: R7's step rule on the durations (a ``TimingMethod`` value).
        seed: seed of the swings' initial command sequences.
        bars: distances of the three bars, each from the previous handhold (m), recorded.
        w_T: weight of the swing-up's time cost w_T T_1 (1/s), derived from the task.
        w_q2: weight of the swing-up's elbow-limit penalty (1/rad^2), derived from the task.
        dt_fixed_times: step of each phase at the R8 durations (s), derived.
        natural_frequency_rad_s: the hanging robot's natural frequency omega (rad/s), derived.
        swing_up_starts: number of pumping starts, derived.
        swing_starts: number of initial command sequences of each swing, recorded.
        duration_min: lower bounds of R7's durations (s), recorded.
        duration_max: upper bounds of R7's durations (s), recorded.
        integrator: the discretisation, recorded.
    """

    steps: tuple[int, int, int] = (2000, 300, 300)
    max_iter: int = 500
    screen_iter: int = 150
    max_outer: int = 12
    amplitudes: tuple[float, ...] = (0.5, 1.0)
    phases: tuple[float, ...] = (0.0, np.pi / 2, np.pi, 1.5 * np.pi)
    R7_timing_method: str = TimingMethod.NEWTON.value
    seed: int = 0
    bars: tuple[float, float, float] = dataclasses.field(default=bt.MULTI_BARS, init=False)
    w_T: float = dataclasses.field(init=False)
    w_q2: float = dataclasses.field(init=False)
    dt_fixed_times: tuple[float, ...] = dataclasses.field(init=False)
    natural_frequency_rad_s: float = dataclasses.field(init=False)
    swing_up_starts: int = dataclasses.field(init=False)
    swing_starts: int = dataclasses.field(default=2, init=False)
    duration_min: tuple[float, float, float] = dataclasses.field(default=DURATION_MIN, init=False)
    duration_max: tuple[float, float, float] = dataclasses.field(default=DURATION_MAX, init=False)
    integrator: str = dataclasses.field(default="euler", init=False)

    def __post_init__(self) -> None:
        task = bt.multiphase_swing_task(self.steps)
        derived = {"w_T": float(task.params["w_T"][0]), "w_q2": float(task.params["w_q2"]),
                   "dt_fixed_times": tuple(d / n for d, n in zip(FIXED_DURATIONS, self.steps)),
                   "natural_frequency_rad_s": natural_frequency(task.params["robot"][0]),
                   "swing_up_starts": len(self.amplitudes) * len(self.phases)}
        for name, value in derived.items():
            object.__setattr__(self, name, value)


def settings(quick: bool, seed: int) -> MultiphaseSettings:
    """The full settings, or the quick ones (a coarse grid, for tests)."""
    if quick:
        return MultiphaseSettings(steps=(200, 30, 30), max_iter=60, screen_iter=60, max_outer=2, amplitudes=(1.0,),
                                  phases=(0.0, np.pi), R7_timing_method=TimingMethod.GRADIENT.value, seed=seed)
    return MultiphaseSettings(seed=seed)


def _misses(solution, params) -> np.ndarray:
    return bt.miss_distance(solution.x, solution.x_pre, params)


def solve_phase(j: int, s: MultiphaseSettings, x_start, params, options: ILQROptions, progress):
    """Phase j of the task alone (its own running and end cost) from x_start at its R8
    duration, best of its starts: (Solution, table of the starts)."""
    steps, pj, T = s.steps, bt.phase_params(params, j), jnp.array([FIXED_DURATIONS[j]])
    if j > 0:
        return bt.best_of(bt.swing_problem(steps[j]), x_start, bt.swing_starts(steps[j], 0, s.seed), pj, T,
                          options)
    up = bt.task_problem((steps[0],), swing_up_first=True, time_cost=True)
    starts = pumping_starts(steps[0], FIXED_DURATIONS[0], s.natural_frequency_rad_s, s.amplitudes, s.phases)
    screen = dataclasses.replace(options, max_iter=s.screen_iter)
    sol, table = bt.best_of(up, x_start, starts, pj, T, screen, "swing-up starts", progress)
    return solve(up, x_start, sol.u, pj, T, options=options), table


def sequential(s: MultiphaseSettings, x0, params, options: ILQROptions, progress):
    """R8 sequential: each phase optimised alone from where the previous ended (after the
    handhold change), joined into one plan of the multi-phase problem.

    Returns (joined Solution, per-phase table)."""
    parts, table, x_start = [], [], jnp.asarray(x0)
    for j in progress.bar(range(len(s.steps)), "sequential phases"):
        sol, starts_table = solve_phase(j, s, x_start, params, options, progress)
        miss = float(_misses(sol, bt.phase_params(params, j))[-1])
        table.append({"phase": j, "cost": float(sol.cost), "miss_m": miss, "starts": starts_table})
        parts.append(sol)
        x_start = _handhold_transition(sol.x[-1])
    return join_solutions(parts), table


def optimise_all_durations(problem, x0, u_init, params, s: MultiphaseSettings, timing: TimingOptions, progress):
    """R7: Algorithm 2 on all three durations from the R8 durations, within the bounds."""
    with progress.stage("R7 temporal optimisation"):
        return optimise_durations(problem, x0, u_init, params, FIXED_DURATIONS, duration_min=DURATION_MIN,
                                  duration_max=DURATION_MAX, options=timing,
                                  progress=progress.callback("outer iterations", s.max_outer))


def comparison(optimised: dict, joint: dict, seq: dict) -> tuple[Quantity, ...]:
    t7, t8 = THESIS["optimised"], THESIS["fixed_times"]
    T7 = optimised["T"]
    return (Quantity("R7 T1", T7[0], t7["T"][0], "s"), Quantity("R7 T2", T7[1], t7["T"][1], "s"),
            Quantity("R7 Tf", T7[2], t7["T"][2], "s"), Quantity("R7 J", optimised["cost"], t7["cost"]),
            Quantity("R7 max miss", float(np.max(optimised["miss_m"])), t7["miss_m"], "m"),
            Quantity("R8 joint J", joint["cost"], t8["joint"]["cost"]),
            Quantity("R8 joint max miss", float(np.max(joint["miss_m"])), t8["joint"]["miss_m"], "m"),
            Quantity("R8 sequential J", seq["cost"], t8["sequential"]["cost"]),
            Quantity("R8 sequential final miss", float(seq["miss_m"][-1]), t8["sequential"]["miss_m_final"], "m"))


def figures(s: MultiphaseSettings, params, solutions: dict) -> dict:
    """The three plans (fig. 4.10-4.12 style): R7 optimised, R8 joint and sequential."""
    def draw(key):
        sol = solutions[key]
        title = f"{key}: T = {np.round(np.cumsum(sol.durations), 3).tolist()} s, J = {sol.cost:.3f}"
        return lambda path: plots.plot_swing(path, sol.x, sol.u, s.steps, sol.durations, params["robot"],
                                             bt.MULTI_BARS, title=title)

    return {f"{NAME}_{key}.png": draw(key) for key in solutions}


def compute(s: MultiphaseSettings, progress) -> framework.ExperimentResult:
    task = bt.multiphase_swing_task(s.steps)
    problem, x0, params = task.problem, task.x0, task.params
    opts = ILQROptions(max_iter=s.max_iter)
    fixed_d = jnp.asarray(FIXED_DURATIONS)
    with progress.stage("R8 sequential"):
        seq, seq_table = sequential(s, x0, params, opts, progress)
    with progress.stage("R8 joint"):
        joint = solve(problem, x0, seq.u, params, fixed_d, options=opts)
    timing = TimingOptions(ilqr=opts, max_outer=s.max_outer, method=s.R7_timing_method)
    r7 = optimise_all_durations(problem, x0, joint.u, params, s, timing, progress)
    optimised = {"T": r7.switching_times, "durations": r7.durations, "cost": r7.cost,
                 "miss_m": _misses(r7.solution, params), "outer_iterations": r7.outer_iterations,
                 "converged": bool(r7.converged), "stopped": r7.history["stopped"]}
    joint_row = {"cost": float(joint.cost), "miss_m": _misses(joint, params), "iterations": int(joint.iterations),
                 "status": int(joint.status)}
    seq_row = {"cost": float(seq.cost), "miss_m": _misses(seq, params), "phases": seq_table}
    plans = {"optimised": (r7.solution, r7.durations, r7.cost), "joint_fixed": (joint, FIXED_DURATIONS, joint.cost),
             "sequential_fixed": (seq, FIXED_DURATIONS, seq.cost)}
    solutions = {k: saved_solution(TASK, {"steps": list(s.steps)}, x0, sol, params, d, J)
                 for k, (sol, d, J) in plans.items()}
    summary = {"optimised": optimised,
               "fixed_times": {"T": np.cumsum(FIXED_DURATIONS), "durations": FIXED_DURATIONS,
                               "joint": joint_row, "sequential": seq_row}}
    return framework.ExperimentResult(
        summary=summary, comparison=comparison(optimised, joint_row, seq_row), solutions=solutions,
        arrays={"x0": np.asarray(x0)}, figures=figures(s, params, solutions))


EXPERIMENT = framework.Experiment(
    name=NAME, settings=settings, compute=compute, thesis=THESIS)


def run(out_dir, quick: bool = False, seed: int = 0) -> dict:
    """Run R7 and R8 and write their files to ``out_dir``; returns the JSON data."""
    return framework.run(EXPERIMENT, out_dir, quick=quick, seed=seed)
