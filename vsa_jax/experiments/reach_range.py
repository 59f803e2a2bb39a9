"""R5: the range of bar distances d_R reachable from d_L = 0.42 m (thesis 4.4.1, fig. 4.9).

A target counts as reached when the optimised swing ends with the gripper within 1 cm of
the bar (``miss_distance`` < 0.01 m). Targets go in 1 cm steps outwards from the nominal
d_R = 0.46 m, in both directions, until the first target that is missed (then the range
is the contiguous reached interval around 0.46 m).

Method and assumptions
----------------------
- Each target: temporal optimisation (Algorithm 2) of the swing time, N = 400 steps,
  the start state and multi-start guesses of ``swing.py`` at the first target (0.46 m).
  Neighbouring targets warm start from each other's solution (commands and T; targets
  are traced, nothing recompiles). A target missed from the warm start is retried from
  the standard guesses (zeros, u1 ramp) before it is declared out of reach.
- Variable stiffness: both servo commands optimised.
- Constant stiffness: the pre-tension held constant (``hold_u2=True``) with the constant
  c re-optimised *per target* (envelope-gradient Newton steps in c, see
  ``swing.optimise_pretension``, starting from the neighbour's c; the first target
  brackets c with a coarse grid on [0, pi/2]). This is the most favourable constant
  stiffness for each bar, so its range is an upper bound on the range of any single
  constant (such as the R4 optimum).
"""

from __future__ import annotations

import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .. import io
from ..ilqr import ILQROptions
from ..models import brachiation as br
from ..plotting import brachiation as plots
from ..timing import TimingOptions
from . import brachiation_tasks as bt
from .common import comparison_table, progress, write_json
from .swing import best_of, optimise_at, optimise_pretension, swing_problem, swing_starts

NAME = "reach_range"
TOLERANCE = 0.01
THESIS = {"variable": {"min_m": 0.39, "max_m": 0.59}, "fixed_stiffness": {"min_m": 0.42, "max_m": 0.52}}


def _settings(quick: bool, seed: int) -> dict:
    if quick:
        return {"num_steps": 100, "max_iter": 100, "max_outer": 3, "step_m": 0.02,
                "max_steps_each_side": 1, "c_grid": [0.0], "newton_steps": 0,
                "num_random_starts": 0, "T_init": 0.8, "seed": seed}
    return {"num_steps": 400, "max_iter": 500, "max_outer": 15, "step_m": 0.01,
            "max_steps_each_side": 25, "c_grid": [0.0, np.pi / 4, np.pi / 2], "newton_steps": 2,
            "num_random_starts": 0, "T_init": 0.8, "seed": seed}


def _target_params(params, d_R):
    return dict(params, target=jnp.stack([br.target(d_R)]))


def _march(solve_target, d0: float, step: float, max_steps: int, desc: str):
    """Solve d0, then outwards in both directions until a target is missed."""
    rows = {}
    first = solve_target(d0, None)
    rows[round(d0, 4)] = first
    for sign in (+1, -1):
        prev = first
        for i in progress(range(1, max_steps + 1), f"{desc} {'+' if sign > 0 else '-'}"):
            d = round(d0 + sign * i * step, 4)
            row = solve_target(d, prev)
            rows[d] = row
            if row["miss_m"] >= TOLERANCE:
                break
            prev = row
    return [rows[d] for d in sorted(rows)]


def reach_interval(rows, d0: float):
    """(min, max) of the contiguous reached targets around d0 (None if d0 is missed)."""
    ok = {round(r["d_R"], 4): r["miss_m"] < TOLERANCE for r in rows}
    ds = sorted(ok)
    i = ds.index(round(d0, 4))
    if not ok[ds[i]]:
        return None, None
    lo = hi = i
    while lo > 0 and ok[ds[lo - 1]]:
        lo -= 1
    while hi + 1 < len(ds) and ok[ds[hi + 1]]:
        hi += 1
    return ds[lo], ds[hi]


def run(out_dir, quick: bool = False, seed: int = 0) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    s = _settings(quick, seed)
    N = s["num_steps"]
    t_start = time.perf_counter()
    opts = ILQROptions(max_iter=s["max_iter"])
    timing = TimingOptions(ilqr=opts, max_outer=s["max_outer"])
    starts = swing_starts(N, s["num_random_starts"], seed)
    d0 = bt.SWING_D_R
    saved = {}

    problem = swing_problem(N)
    _, x0, params = bt.single_swing(N)

    def variable_target(d, prev):
        p = _target_params(params, d)
        guesses = starts if prev is None else [("neighbour", prev["u"])] + starts
        tries = [guesses] if prev is None else [guesses[:1], guesses[1:]]
        T = s["T_init"] if prev is None else prev["T"]
        res, miss = None, np.inf
        for tr in tries:
            sol0, _ = best_of(problem, x0, tr, p, jnp.array([T]), opts)
            cand = optimise_at(problem, x0, sol0.u, p, T, timing)
            cand_miss = float(bt.miss_distance(problem, cand.solution, p)[-1])
            if cand_miss < miss:
                res, miss = cand, cand_miss
            if miss < TOLERANCE:
                break
        saved[f"variable_d{d:.2f}"] = (res.solution, res.durations)
        return {"d_R": d, "T": float(res.durations[0]), "cost": res.cost, "miss_m": miss,
                "u": np.asarray(res.solution.u)}

    problem_c, params_c = swing_problem(N, hold_u2=True), params

    def constant_target(d, prev):
        p = _target_params(params_c, d)
        grid = s["c_grid"] if prev is None else [prev["u2"]]
        inits = [u for _, u in starts[:2]] if prev is None else [prev["u"]]
        T = s["T_init"] if prev is None else prev["T"]
        best, _ = optimise_pretension(problem_c, x0, p, inits, T, timing, grid, s["newton_steps"])
        p = dict(p, u2=jnp.asarray(best["c"]))
        sol = best["result"].solution
        miss = float(bt.miss_distance(problem_c, sol, p)[-1])
        saved[f"fixed_stiffness_d{d:.2f}"] = (sol, best["result"].durations)
        return {"d_R": d, "T": best["T"], "cost": best["cost"], "u2": best["c"], "miss_m": miss,
                "u": np.asarray(sol.u)}

    tables = {
        "variable": _march(variable_target, d0, s["step_m"], s["max_steps_each_side"], "variable"),
        "fixed_stiffness": _march(constant_target, d0, s["step_m"], s["max_steps_each_side"],
                                  "constant"),
    }
    tables = {k: [{c: v for c, v in r.items() if c != "u"} for r in rows] for k, rows in tables.items()}
    result = {}
    for k, rows in tables.items():
        lo, hi = reach_interval(rows, d0)
        result[k] = {"min_m": lo, "max_m": hi, "targets": rows}
    result["settings"] = {**s, "d_L": bt.SWING_D_L, "d_start": d0, "tolerance_m": TOLERANCE,
                          "starts": len(starts), "start_names": [n for n, _ in starts],
                          "fixed_stiffness_mode": "constant u2 re-optimised per target",
                          "wall_time_s": time.perf_counter() - t_start}
    result["thesis"] = THESIS
    write_json(out_dir, NAME, result)
    arrays = {"x0": np.asarray(x0)}
    for k, (sol, dur) in saved.items():
        arrays.update({f"{k}_u": np.asarray(sol.u), f"{k}_x": np.asarray(sol.x),
                       f"{k}_durations": np.asarray(dur)})
    io.save_arrays(out_dir / f"{NAME}_solutions.npz", **arrays)
    plots.plot_reach(out_dir / f"{NAME}.png", {"variable stiffness": tables["variable"],
                                               "constant stiffness": tables["fixed_stiffness"]},
                     TOLERANCE)
    print(comparison_table([
        ("variable min d_R (m)", result["variable"]["min_m"], 0.39),
        ("variable max d_R (m)", result["variable"]["max_m"], 0.59),
        ("constant min d_R (m)", result["fixed_stiffness"]["min_m"], 0.42),
        ("constant max d_R (m)", result["fixed_stiffness"]["max_m"], 0.52)]))
    return result
