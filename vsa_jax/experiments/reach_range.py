"""R5: the range of bar distances d_R reachable from d_L = 0.42 m (thesis 4.4.1, fig. 4.9).

A target counts as reached when the optimised swing ends with the gripper within 1 cm of
the bar (``miss_distance`` < 0.01 m). Targets go in 1 cm steps outwards from the nominal
d_R = 0.46 m, in both directions, until the first target that is missed (then the range
is the contiguous reached interval around 0.46 m).

Method and assumptions
----------------------
- Each target: temporal optimisation (Algorithm 2) of the swing time, N = 400 steps,
  the start state and initial command sequences of the single swing (R3) at the first
  target (0.46 m). Neighbouring targets warm start from each other's solution (commands
  and T; targets are traced, nothing recompiles). A target missed from the warm start is
  retried from the standard guesses (zeros, u1 ramp) before it is declared out of reach.
- Variable stiffness: both servo commands optimised.
- Constant stiffness: the pre-tension held constant (``hold_u2=True``) with the constant
  c re-optimised *per target* (envelope-gradient Newton steps in c, see
  ``tasks.brachiation.optimise_pretension``, starting from the neighbour's c; the first
  target brackets c with a coarse grid on [0, pi/2]). This is the most favourable
  constant stiffness for each bar, so its range is an upper bound on the range of any
  single constant (such as the R4 optimum).

Several processes
-----------------
The sweep is four independent chains, (variable, constant) x (outwards, inwards), each
starting from its mode's swing to 0.46 m. Under ``jax.distributed`` (``vsa-bench
reach-range --processes N``, or the processes of a SLURM job step) the chains, in that
order, are cut into N consecutive shares and process i solves share i, with the first
target of each of its modes (two processes: one mode each, so each compiles only its own
mode's solver; beyond four processes the others wait). The processes then exchange their
chains, so every process ends with the whole sweep: the same solves in the same order as
on one process, hence the same numbers. Process 0 writes the files.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io as stdio
import tempfile

import jax
import jax.numpy as jnp
import numpy as np

from .. import distributed
from ..models import brachiation as br
from ..plotting import brachiation as plots
from ..tasks import brachiation as bt
from . import framework
from .framework import Quantity, SavedSolution

NAME = "reach_range"
TOLERANCE = bt.REACH_TOLERANCE
THESIS = {"variable": {"min_m": 0.39, "max_m": 0.59}, "fixed_stiffness": {"min_m": 0.42, "max_m": 0.52}}
MODES = ("variable", "fixed_stiffness")
#: The independent chains of the sweep: (mode, direction from the nominal bar).
CHAINS = tuple((mode, sign) for mode in MODES for sign in (+1, -1))
TASK = "vsa_jax.tasks.brachiation:swing_task"


@dataclasses.dataclass(frozen=True)
class ReachRangeSettings:
    """The settings of R5 (defaults: the full run; :func:`settings`).

    Attributes:
        num_steps: Euler steps N of each swing.
        max_iter: iLQR iterations per solve.
        max_outer: outer iterations of each target's temporal optimisation.
        step_m: spacing of the targets (m).
        max_steps_each_side: most targets tried on each side of the nominal bar.
        c_grid: the constant pre-tension commands c (rad) bracketing c at the first target.
        newton_steps: envelope-gradient Newton steps in c per target.
        num_random_starts: smooth random initial command sequences besides zeros and the u1 ramp.
        T_init: the swing time the first target is solved at (s).
        seed: seed of the random initial command sequences.
        d_L: distance of the bars the swing starts from (m), recorded.
        d_start: the first target, where both directions start (m).
        tolerance_m: a target is reached when the gripper misses it by less (m), recorded.
        starts: number of initial command sequences, derived.
        start_names: their names, derived.
        fixed_stiffness_mode: how the constant stiffness is chosen, recorded.
        processes: number of ``jax.distributed`` processes sharing the sweep, recorded.
    """

    num_steps: int = 400
    max_iter: int = 500
    max_outer: int = 15
    step_m: float = 0.01
    max_steps_each_side: int = 25
    c_grid: tuple[float, ...] = (0.0, np.pi / 4, np.pi / 2)
    newton_steps: int = 2
    num_random_starts: int = 0
    T_init: float = bt.SWING_T
    seed: int = 0
    d_L: float = dataclasses.field(default=bt.SWING_D_L, init=False)
    d_start: float = bt.SWING_D_R
    tolerance_m: float = dataclasses.field(default=TOLERANCE, init=False)
    starts: int = dataclasses.field(init=False)
    start_names: tuple[str, ...] = dataclasses.field(init=False)
    fixed_stiffness_mode: str = dataclasses.field(default="constant u2 re-optimised per target", init=False)
    processes: int = dataclasses.field(init=False)

    def __post_init__(self) -> None:
        names = tuple(n for n, _ in bt.swing_starts(self.num_steps, self.num_random_starts, self.seed))
        object.__setattr__(self, "starts", len(names))
        object.__setattr__(self, "start_names", names)
        object.__setattr__(self, "processes", jax.process_count())


def settings(quick: bool, seed: int) -> ReachRangeSettings:
    """The full settings, or the quick ones (one target each side, for tests)."""
    if quick:
        return ReachRangeSettings(num_steps=100, max_iter=100, max_outer=3, step_m=0.02, max_steps_each_side=1,
                                  c_grid=(0.0,), newton_steps=0, seed=seed)
    return ReachRangeSettings(seed=seed)


def target_params(params: dict, d_R: float, **changes) -> dict:
    """The swing's parameters with the bar at d_R (and ``changes``)."""
    return dict(params, target=br.target(d_R)[None], **changes)


def _row(d_R: float, result, params: dict, miss: float, hold_u2: bool, **extra) -> dict:
    """One target: the JSON row, and (under ``"solution"``) what was applied."""
    u = np.asarray(result.solution.u)
    solution = {"u": u, "applied_u": bt.applied_controls(u, params, hold_u2), "x": np.asarray(result.solution.x),
                "params": params, "durations": np.asarray(result.durations)}
    return {"d_R": d_R, "T": float(result.durations[0]), "cost": float(result.cost), **extra,
            "miss_m": miss, "solution": solution}


def variable_target(s: ReachRangeSettings, sw: bt.SwingStudy, d_R: float, prev: dict | None) -> dict:
    """Both commands and T optimised; from the neighbour's solution, else the standard guesses."""
    problem = bt.swing_problem(sw.num_steps)
    p = target_params(sw.params, d_R)
    tries = [sw.starts] if prev is None else [[("neighbour", prev["solution"]["u"])], sw.starts]
    T = s.T_init if prev is None else prev["T"]
    best, miss = None, np.inf
    for guesses in tries:
        sol0, _ = bt.best_of(problem, sw.x0, guesses, p, jnp.array([T]), sw.options)
        res = bt.optimise_at(problem, sw.x0, sol0.u, p, T, sw.timing)
        res_miss = float(bt.miss_distance(problem, res.solution, p)[-1])
        if res_miss < miss:
            best, miss = res, res_miss
        if miss < TOLERANCE:
            break
    return _row(d_R, best, p, miss, hold_u2=False)


def constant_target(s: ReachRangeSettings, sw: bt.SwingStudy, d_R: float, prev: dict | None) -> dict:
    """The pre-tension c held constant, c, u1 and T optimised (from the neighbour's c)."""
    problem = bt.swing_problem(sw.num_steps, hold_u2=True)
    grid = s.c_grid if prev is None else [prev["u2"]]
    inits = [u for _, u in sw.starts[:2]] if prev is None else [prev["solution"]["u"]]
    T = s.T_init if prev is None else prev["T"]
    best, _ = bt.optimise_pretension(problem, sw.x0, target_params(sw.params, d_R), inits, T, sw.timing, grid,
                                     s.newton_steps)
    p = bt.at_pretension(target_params(sw.params, d_R), best["c"])
    miss = float(bt.miss_distance(problem, best["result"].solution, p)[-1])
    return _row(d_R, best["result"], p, miss, hold_u2=True, u2=best["c"])


SOLVERS = {"variable": variable_target, "fixed_stiffness": constant_target}


def march(solve_target, s: ReachRangeSettings, sw: bt.SwingStudy, first: dict, sign: int, progress,
          desc: str) -> list[dict]:
    """The targets d_start + sign i step_m, i = 1, 2, ..., each warm started from its
    neighbour, up to and including the first one that is missed."""
    rows, prev = [], first
    for i in progress.bar(range(1, s.max_steps_each_side + 1), desc):
        row = solve_target(s, sw, round(s.d_start + sign * i * s.step_m, 4), prev)
        rows.append(row)
        if row["miss_m"] >= TOLERANCE:
            break
        prev = row
    return rows


def solve_chains(s: ReachRangeSettings, sw: bt.SwingStudy, chains, progress) -> tuple[dict, dict]:
    """(mode -> the first target's row, (mode, sign) -> the rows of each chain in ``chains``)."""
    first, rows = {}, {}
    for mode, sign in chains:
        if mode not in first:
            with progress.stage(f"{mode}: d_R = {s.d_start:.2f} m"):
                first[mode] = SOLVERS[mode](s, sw, s.d_start, None)
        rows[mode, sign] = march(SOLVERS[mode], s, sw, first[mode], sign, progress, f"{mode} {'+-'[sign < 0]}")
    return first, rows


def sweep(s: ReachRangeSettings, sw: bt.SwingStudy, progress) -> dict:
    """mode -> every target's row, sorted by d_R; the chains shared over the processes."""
    i, n = jax.process_index(), jax.process_count()
    mine = CHAINS[i * len(CHAINS) // n:(i + 1) * len(CHAINS) // n]  # one mode per process where it can
    # The first collective sets up the processes' connections and must be reached by all
    # within 30 s: make it now, while they are in step, not when one waits for another's chains.
    distributed.allgather_objects(None)
    first, rows = {}, {}
    for part_first, part_rows in distributed.allgather_objects(solve_chains(s, sw, mine, progress)):
        first.update(part_first)
        rows.update(part_rows)
    return {mode: sorted([first[mode]] + rows[mode, +1] + rows[mode, -1], key=lambda r: r["d_R"]) for mode in MODES}


def saved_solution(sw: bt.SwingStudy, mode: str, row: dict) -> SavedSolution:
    """A target's swing as applied (the constant pre-tension in its u2 column), for replay."""
    sol = row["solution"]
    return framework.saved_solution(TASK, {"num_steps": sw.num_steps, "hold_u2": mode == "fixed_stiffness"}, sw.x0,
                                    sol["applied_u"], sol["params"], sol["durations"], row["cost"], sol["x"])


def comparison(summary: dict) -> tuple[Quantity, ...]:
    label = {"variable": "variable stiffness", "fixed_stiffness": "constant stiffness"}
    return tuple(Quantity(f"R5 {label[mode]}: {end} reachable d_R", summary[mode][f"{end}_m"],
                          THESIS[mode][f"{end}_m"], "m")
                 for mode in MODES for end in ("min", "max"))


def compute(s: ReachRangeSettings, progress) -> framework.ExperimentResult:
    sw = bt.swing_study(num_steps=s.num_steps, max_iter=s.max_iter, max_outer=s.max_outer,
                        num_random_starts=s.num_random_starts, seed=s.seed)
    rows = sweep(s, sw, progress)
    tables = {mode: [{k: v for k, v in r.items() if k != "solution"} for r in rows[mode]] for mode in MODES}
    summary = {}
    for mode in MODES:
        lo, hi = bt.reach_interval(tables[mode], s.d_start)
        summary[mode] = {"min_m": lo, "max_m": hi, "targets": tables[mode]}
    solutions = {f"{mode}_d{r['d_R']:.2f}": saved_solution(sw, mode, r) for mode in MODES for r in rows[mode]}

    def draw(path):
        plots.plot_reach(path, {"variable stiffness": tables["variable"],
                                "constant stiffness": tables["fixed_stiffness"]}, TOLERANCE)

    return framework.ExperimentResult(summary=summary, comparison=comparison(summary), solutions=solutions,
                                      arrays={"x0": np.asarray(sw.x0)}, figures={f"{NAME}.png": draw})


EXPERIMENT = framework.Experiment(
    name=NAME, settings=settings, compute=compute, thesis=THESIS)


def run(out_dir, quick: bool = False, seed: int = 0) -> dict:
    """Run R5 and write its files to ``out_dir``. Under ``jax.distributed`` every process
    calls this; process 0 writes the files, the others work in a scratch folder, silently."""
    if jax.process_index() == 0:
        return framework.run(EXPERIMENT, out_dir, quick=quick, seed=seed)
    with tempfile.TemporaryDirectory() as scratch, contextlib.redirect_stdout(stdio.StringIO()):
        return framework.run(EXPERIMENT, scratch, quick=quick, seed=seed, show_progress=False)
