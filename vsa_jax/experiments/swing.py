"""R3, R4, R6: the single brachiation swing d_L = 0.42 m -> d_R = 0.46 m (thesis 4.4.1).

- R3 (variable stiffness): iLQR over both servo commands with temporal optimisation of
  the swing time T (Algorithm 2, safeguarded Newton on the time scale).
- R4 (fixed stiffness): the pre-tension command is held at a constant c = params["u2"]
  (``hold_u2=True``) and c is optimised as well, jointly with T and u1.
- R6: fixed-T sweep T = 0.70 .. 0.90 s next to the optimum, with cost, peak spring
  tension and peak elbow stiffness.

Method and assumptions
----------------------
- Discretisation: explicit Euler, N = 400 steps (dt ~ 2 ms at T ~ 0.8 s).
- Start state: ``models.brachiation.start_state``: at rest, elbow below the
  bars, motors at qm = [clip(q2(0)), 0] (u1 saturated at -pi/2), zero motor velocity.
- Multi-start: iLQR is local (one start can end in a worse local minimum than another),
  so the fixed-T solve at the initial T = 0.8 s is started from several command
  sequences — all zeros, a linear ramp of u1 across its range (the elbow swings from the
  rear to the front bar), and smooth random perturbations of zeros (seeded NumPy RNG, knots
  linearly interpolated) — and the best converged solution starts the temporal
  optimisation. The count is in the settings' ``starts``. The starts are solved one after
  another with the solver program that the temporal optimisation needs anyway
  (``tasks.brachiation.best_of``); a batched solve would compile a second program.
- Optimising the constant pre-tension c (R4): J*(c) = min over (u1, T) is a 1-D
  function on the bounded interval [0, pi/2]. It can have several local minima, so a
  coarse grid brackets the best c (each grid point: temporal optimisation, warm
  started from its left neighbour, the R3 optimum and zeros, then again from its right
  neighbour, keeping the best); then a few safeguarded secant steps refine it inside the
  bracket of the best grid point (the outer loop :func:`vsa_jax.outer.minimise`,
  ``SECANT``). The steps use the envelope argument: at a fixed point of iLQR and of the
  duration loop, dJ*/dc equals the partial derivative of the closed-loop policy cost
  with respect to params["u2"] (autodiff through the rollout, policy held fixed). The
  first curvature is the policy cost's second derivative, which bounds J*''(c) from
  above (J_policy(c) >= J*(c) with equality at the expansion point), so the first step
  is conservative; later ones take the secant of the envelope gradients. A step is kept
  only if the re-optimised cost does not increase.
- Sweep (R6): each fixed T is solved from the R3 optimum's commands (the policy is
  step-indexed, so they time-scale) and from the best multi-start guess; the lower
  cost is kept.
- Saved solutions (``swing_solutions.npz``) hold the commands as applied: the R4 swing's
  pre-tension column is the constant c, so every one replays open loop to its cost.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from ..plotting import brachiation as plots
from ..tasks import brachiation as bt
from ..tasks.brachiation import T_BOUNDS, best_of, swing_problem, swing_starts
from ..timing import TimingMethod
from . import framework
from .framework import Quantity, SavedSolution, saved_solution

NAME = "swing"
TASK = "vsa_jax.tasks.brachiation:swing_task"
THESIS = {"variable": {"T": 0.806, "cost": 2.979, "torque_start_end_Nm": "~0"},
          "fixed_stiffness": {"T": 0.723, "cost": 9.528},
          "sweep": "larger tension, stiffness and cost away from the optimal T"}


@dataclasses.dataclass(frozen=True)
class SwingSettings:
    """The settings of R3, R4 and R6 (defaults: the full run; :func:`settings`).

    Attributes:
        num_steps: Euler steps N of the swing.
        max_iter: iLQR iterations per solve.
        num_random_starts: smooth random initial command sequences besides zeros and the u1 ramp.
        max_outer: outer iterations of the temporal optimisation (Algorithm 2).
        c_grid: the constant pre-tension commands c (rad) of R4's coarse grid.
        newton_steps: envelope-gradient (secant) steps in c after the grid (R4).
        sweep_T: the fixed swing times of R6 (s).
        T_init: the swing time the multi-start is solved at and the temporal optimisation starts from (s).
        seed: seed of the random initial command sequences.
        d_L: distance of the bars the swing starts from (m), recorded.
        d_R: distance of the target bar (m), recorded.
        starts: number of initial command sequences, derived.
        start_names: their names, derived.
        integrator: the discretisation, recorded.
        T_bounds: bounds of the swing time in the temporal optimisation (s), recorded.
        timing_method: the temporal optimisation's step rule, recorded.
        fixed_stiffness_search: how R4 searches c, recorded.
    """

    num_steps: int = 400
    max_iter: int = 500
    num_random_starts: int = 2
    max_outer: int = 30
    c_grid: tuple[float, ...] = tuple(np.linspace(0.0, np.pi / 2, 7))
    newton_steps: int = 3
    sweep_T: tuple[float, ...] = (0.70, 0.75, 0.80, 0.85, 0.90)
    T_init: float = bt.SWING_T
    seed: int = 0
    d_L: float = dataclasses.field(default=bt.SWING_D_L, init=False)
    d_R: float = dataclasses.field(default=bt.SWING_D_R, init=False)
    starts: int = dataclasses.field(init=False)
    start_names: tuple[str, ...] = dataclasses.field(init=False)
    integrator: str = dataclasses.field(default="euler", init=False)
    T_bounds: tuple[float, float] = dataclasses.field(default=T_BOUNDS, init=False)
    timing_method: str = dataclasses.field(default=TimingMethod.NEWTON.value, init=False)
    fixed_stiffness_search: str = dataclasses.field(default="c grid + envelope-gradient secant steps", init=False)

    def __post_init__(self) -> None:
        names = tuple(n for n, _ in swing_starts(self.num_steps, self.num_random_starts, self.seed))
        object.__setattr__(self, "starts", len(names))
        object.__setattr__(self, "start_names", names)


def settings(quick: bool, seed: int) -> SwingSettings:
    """The full settings, or the quick ones (a coarse grid, for tests)."""
    if quick:
        return SwingSettings(num_steps=100, max_iter=100, num_random_starts=0, max_outer=4, c_grid=(0.0, 0.8),
                             newton_steps=0, sweep_T=(0.70, 0.80, 0.90), seed=seed)
    return SwingSettings(seed=seed)


def study(s: SwingSettings) -> bt.SwingStudy:
    """The :class:`~vsa_jax.tasks.brachiation.SwingStudy` every solve of the run shares."""
    return bt.swing_study(num_steps=s.num_steps, max_iter=s.max_iter, max_outer=s.max_outer,
                          num_random_starts=s.num_random_starts, seed=s.seed)


def saved(sw: bt.SwingStudy, result, cost: float, hold_u2: bool = False, params=None) -> SavedSolution:
    """A solution (u, x, durations of ``result``) as applied, for replay."""
    params = sw.params if params is None else params
    return saved_solution(TASK, {"num_steps": sw.num_steps, "hold_u2": hold_u2}, sw.x0,
                          bt.applied_controls(result.u, params, hold_u2), params, result.durations, cost, result.x)


def peak_profiles(x, robot) -> dict:
    """Peak spring tension and elbow stiffness, and the elbow torque at start, end and peak."""
    prof = plots.actuator_profiles(x, robot)
    return {"peak_tension_N": float(np.max(np.abs(prof["tension"]))),
            "peak_stiffness_Nm_per_rad": float(np.max(np.abs(prof["stiffness"]))),
            "torque_start_Nm": float(prof["torque"][0]),
            "torque_end_Nm": float(prof["torque"][-1]),
            "peak_torque_Nm": float(np.max(np.abs(prof["torque"])))}


def _final_miss(solution, params) -> float:
    return float(bt.miss_distance(solution.x, solution.x_pre, params)[-1])


def variable_stiffness(s: SwingSettings, sw: bt.SwingStudy, progress):
    """R3: the multi-start at T_init, then temporal optimisation from the best start.

    Returns (TimingResult, best start's Solution, table of the starts)."""
    problem = swing_problem(sw.num_steps)
    with progress.stage("R3 variable stiffness"):
        sol0, table = best_of(problem, sw.x0, sw.starts, sw.params, jnp.array([s.T_init]),
                              sw.options, "R3 starts", progress)
        r3 = bt.optimise_at(problem, sw.x0, sol0.u, sw.params, s.T_init, sw.timing, progress)
    return r3, sol0, table


def fixed_stiffness(s: SwingSettings, sw: bt.SwingStudy, u_inits, T0: float, progress):
    """R4: the constant pre-tension c, u1 and T optimised jointly (grid, then secant steps in c).

    Returns (best {"c", "T", "cost", "result"}, the grid's table, the params at c)."""
    problem = swing_problem(sw.num_steps, hold_u2=True)
    with progress.stage("R4 constant pre-tension"):
        best, grid = bt.optimise_pretension(problem, sw.x0, sw.params, u_inits, T0, sw.timing,
                                            s.c_grid, s.newton_steps, progress)
    return best, grid, bt.at_pretension(sw.params, best["c"])


def sweep(s: SwingSettings, sw: bt.SwingStudy, u_inits, progress) -> list:
    """R6: every fixed T solved from each of ``u_inits``, the lower cost kept: [(T, Solution)]."""
    problem = swing_problem(sw.num_steps)
    out = []
    for T in progress.bar(s.sweep_T, "R6 sweep"):
        sol, _ = best_of(problem, sw.x0, u_inits, sw.params, jnp.array([T]), sw.options)
        out.append((float(T), sol))
    return out


def comparison(variable: dict, fixed: dict, sweep_rows: list) -> tuple[Quantity, ...]:
    tv, tf = THESIS["variable"], THESIS["fixed_stiffness"]
    torque = f"{variable['torque_start_Nm']:.3f}/{variable['torque_end_Nm']:.3f}"
    return (Quantity("R3 T", variable["T"], tv["T"], "s"),
            Quantity("R3 J", variable["cost"], tv["cost"]),
            Quantity("R3 miss", variable["miss_m"], None, "m"),
            Quantity("R3 torque start/end", torque, tv["torque_start_end_Nm"], "N m"),
            Quantity("R4 T", fixed["T"], tf["T"], "s"),
            Quantity("R4 J", fixed["cost"], tf["cost"]),
            Quantity("R4 u2", fixed["u2"], None, "rad"),
            Quantity("R4 miss", fixed["miss_m"], None, "m"),
            Quantity("R4 / R3 cost", fixed["cost"] / variable["cost"], tf["cost"] / tv["cost"]),
            *(Quantity(f"R6 J at T = {r['T']:.2f} s", r["cost"], None) for r in sweep_rows))


def figures(sw: bt.SwingStudy, solutions: dict, summary: dict) -> dict:
    """The swing with variable and with fixed stiffness (fig. 4.6 style), and the R6 sweep."""
    robot, N = sw.params["robot"][0], sw.num_steps
    v, f = summary["variable"], summary["fixed_stiffness"]
    titles = {"variable": f"R3 variable stiffness: T = {v['T']:.3f} s, J = {v['cost']:.3f}",
              "fixed_stiffness": f"R4 constant u2 = {f['u2']:.3f} rad: T = {f['T']:.3f} s, J = {f['cost']:.3f}"}

    def swing_figure(key):
        s = solutions[key]
        return lambda path: plots.plot_swing(path, s.x, s.u, [N], s.durations, [robot], [bt.SWING_D_R],
                                             d_rear=bt.SWING_D_L, title=titles[key])

    return {f"{NAME}_variable.png": swing_figure("variable"),
            f"{NAME}_fixed_stiffness.png": swing_figure("fixed_stiffness"),
            f"{NAME}_sweep.png": lambda path: plots.plot_sweep(path, summary["sweep"], v["T"], v["cost"])}


def compute(s: SwingSettings, progress) -> framework.ExperimentResult:
    sw = study(s)
    robot = sw.params["robot"][0]
    r3, sol0, start_table = variable_stiffness(s, sw, progress)
    variable = {"T": float(r3.durations[0]), "cost": r3.cost, "miss_m": _final_miss(r3.solution, sw.params),
                "outer_iterations": r3.outer_iterations, "converged": bool(r3.converged),
                **peak_profiles(r3.solution.x, robot)}
    r4, c_table, params_c = fixed_stiffness(s, sw, [sol0.u, sw.starts[0][1]], variable["T"], progress)
    r4_sol = r4["result"].solution
    fixed = {"T": r4["T"], "cost": r4["cost"], "u2": r4["c"], "miss_m": _final_miss(r4_sol, params_c),
             **peak_profiles(r4_sol.x, robot)}
    swept = sweep(s, sw, [("R3 optimum", r3.solution.u), ("best start", sol0.u)], progress)
    sweep_rows = [{"T": T, "cost": float(sol.cost), "miss_m": _final_miss(sol, sw.params),
                   **peak_profiles(sol.x, robot)} for T, sol in swept]
    solutions = {"variable": saved(sw, r3.solution, r3.cost),
                 "fixed_stiffness": saved(sw, r4_sol, r4["cost"], hold_u2=True, params=params_c),
                 **{f"sweep_T{T:.2f}": saved(sw, sol, float(sol.cost)) for T, sol in swept}}
    summary = {"variable": variable, "fixed_stiffness": fixed, "sweep": sweep_rows,
               "fixed_stiffness_grid": c_table, "starts": start_table}
    return framework.ExperimentResult(
        summary=summary, comparison=comparison(variable, fixed, sweep_rows), solutions=solutions,
        arrays={"x0": np.asarray(sw.x0), "fixed_stiffness_u2": r4["c"]},
        figures=figures(sw, solutions, summary))


EXPERIMENT = framework.Experiment(
    name=NAME, settings=settings, compute=compute, thesis=THESIS)


def run(out_dir, quick: bool = False, seed: int = 0) -> dict:
    """Run R3, R4 and R6 and write their files to ``out_dir``; returns the JSON data."""
    return framework.run(EXPERIMENT, out_dir, quick=quick, seed=seed)
