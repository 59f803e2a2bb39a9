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
- Multi-start: iLQR is local (from u = hold-start-motor it stalls at J ~ 7.3), so the
  fixed-T solve at the initial T = 0.8 s is started from several command sequences —
  all zeros, a linear ramp of u1 across its range (the elbow swings from the rear to
  the front bar), and smooth random perturbations of zeros (seeded NumPy RNG, knots
  linearly interpolated) — and the best converged solution starts the temporal
  optimisation. The count is in ``settings["starts"]``.
- Optimising the constant pre-tension c (R4): J*(c) = min over (u1, T) is a 1-D
  function on the bounded interval [0, pi/2]. It can have several local minima, so a
  coarse grid brackets the best c (each grid point: temporal optimisation, warm
  started from its left neighbour, the R3 optimum and zeros, then again from its right
  neighbour, keeping the best); then a few safeguarded Newton steps refine it. The
  Newton step uses the envelope argument: at a fixed point of iLQR and of the duration
  loop, dJ*/dc equals the partial derivative of the closed-loop policy cost with
  respect to params["u2"] (autodiff through the rollout, policy held fixed). The
  policy cost's second derivative bounds J*''(c) from above (J_policy(c) >= J*(c) with
  equality at the expansion point), so the Newton step is conservative; it is clamped
  to the grid bracket and accepted only if the re-optimised cost decreases.
- Sweep (R6): each fixed T is solved from the R3 optimum's commands (the policy is
  step-indexed, so they time-scale) and from the best multi-start guess; the lower
  cost is kept.
"""

from __future__ import annotations

import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .. import io
from ..ilqr import ILQROptions
from ..plotting import brachiation as plots
from ..tasks import brachiation as bt
from ..tasks.brachiation import (  # noqa: F401  (re-exported)
    T_BOUNDS,
    best_of,
    optimise_at,
    optimise_pretension,
    swing_problem,
    swing_starts,
)
from ..timing import TimingOptions
from .common import comparison_table, progress, write_json

NAME = "swing"
THESIS = {"variable": {"T": 0.806, "cost": 2.979},
          "fixed_stiffness": {"T": 0.723, "cost": 9.528},
          "sweep": "larger tension, stiffness and cost away from the optimal T"}


# --------------------------------------------------------------------------------------
# Helpers shared with reach_range.py and multiphase.py
# --------------------------------------------------------------------------------------


def peak_profiles(x, robot) -> dict:
    prof = plots.actuator_profiles(x, robot)
    return {"peak_tension_N": float(np.max(np.abs(prof["tension"]))),
            "peak_stiffness_Nm_per_rad": float(np.max(np.abs(prof["stiffness"]))),
            "torque_start_Nm": float(prof["torque"][0]),
            "torque_end_Nm": float(prof["torque"][-1]),
            "peak_torque_Nm": float(np.max(np.abs(prof["torque"])))}


def _settings(quick: bool, seed: int) -> dict:
    if quick:
        return {"num_steps": 100, "max_iter": 100, "num_random_starts": 0, "max_outer": 4,
                "c_grid": [0.0, 0.8], "newton_steps": 0, "sweep_T": [0.70, 0.80, 0.90],
                "T_init": 0.8, "seed": seed}
    return {"num_steps": 400, "max_iter": 500, "num_random_starts": 2, "max_outer": 30,
            "c_grid": list(np.linspace(0.0, np.pi / 2, 7)), "newton_steps": 3,
            "sweep_T": [0.70, 0.75, 0.80, 0.85, 0.90], "T_init": 0.8, "seed": seed}


def run(out_dir, quick: bool = False, seed: int = 0) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    s = _settings(quick, seed)
    N = s["num_steps"]
    t_start = time.perf_counter()
    opts = ILQROptions(max_iter=s["max_iter"])
    timing = TimingOptions(ilqr=opts, max_outer=s["max_outer"])
    problem = swing_problem(N)
    _, x0, params = bt.single_swing(N)
    robot = params["robot"][0]
    starts = swing_starts(N, s["num_random_starts"], seed)

    # R3: multi-start at the initial T, then temporal optimisation from the best start.
    sol0, start_table = best_of(problem, x0, starts, params, jnp.array([s["T_init"]]), opts,
                                "R3 starts")
    r3 = optimise_at(problem, x0, sol0.u, params, s["T_init"], timing)
    miss3 = float(bt.miss_distance(problem, r3.solution, params)[-1])
    variable = {"T": float(r3.durations[0]), "cost": r3.cost, "miss_m": miss3,
                "outer_iterations": r3.outer_iterations, "converged": bool(r3.converged),
                **peak_profiles(r3.solution.x, robot)}

    # R4: constant pre-tension c, optimised together with u1 and T.
    problem_c = swing_problem(N, hold_u2=True)
    params_c = params
    r4, c_table = optimise_pretension(problem_c, x0, params_c, [sol0.u, starts[0][1]],
                                      variable["T"], timing, s["c_grid"], s["newton_steps"])
    r4_sol = r4["result"].solution
    params_c = dict(params_c, u2=jnp.asarray(r4["c"]))
    fixed = {"T": r4["T"], "cost": r4["cost"], "u2": r4["c"],
             "miss_m": float(bt.miss_distance(problem_c, r4_sol, params_c)[-1]),
             **peak_profiles(r4_sol.x, robot)}

    # R6: fixed-T sweep.
    sweep, sweep_sols = [], []
    for T in progress(s["sweep_T"], "R6 sweep"):
        sol, _ = best_of(problem, x0, [("R3 optimum", r3.solution.u), ("best start", sol0.u)],
                         params, jnp.array([T]), opts)
        sweep.append({"T": float(T), "cost": float(sol.cost),
                      "miss_m": float(bt.miss_distance(problem, sol, params)[-1]),
                      **peak_profiles(sol.x, robot)})
        sweep_sols.append(sol)

    result = {
        "variable": variable,
        "fixed_stiffness": fixed,
        "sweep": sweep,
        "fixed_stiffness_grid": c_table,
        "starts": start_table,
        "settings": {**s, "d_L": bt.SWING_D_L, "d_R": bt.SWING_D_R, "starts": len(starts),
                     "start_names": [n for n, _ in starts], "integrator": "euler",
                     "T_bounds": T_BOUNDS, "timing_method": timing.method.value,
                     "fixed_stiffness_search": "c grid + envelope-gradient Newton",
                     "wall_time_s": time.perf_counter() - t_start},
        "thesis": THESIS,
    }
    write_json(out_dir, NAME, result)
    sols = {"variable": (r3.solution, r3.durations), "fixed_stiffness": (r4_sol, r4["result"].durations)}
    sols.update({f"sweep_T{T:.2f}": (sol, np.array([T])) for T, sol in zip(s["sweep_T"], sweep_sols)})
    arrays = {"x0": np.asarray(x0), "fixed_stiffness_u2": r4["c"]}
    for k, (sol, dur) in sols.items():
        arrays.update({f"{k}_u": np.asarray(sol.u), f"{k}_x": np.asarray(sol.x),
                       f"{k}_durations": np.asarray(dur)})
    io.save_arrays(out_dir / f"{NAME}_solutions.npz", **arrays)

    plots.plot_swing(out_dir / f"{NAME}_variable.png", r3.solution.x, r3.solution.u, [N],
                     r3.durations, [robot], [bt.SWING_D_R], d_rear=bt.SWING_D_L,
                     title=f"R3 variable stiffness: T = {variable['T']:.3f} s, J = {variable['cost']:.3f}")
    plots.plot_swing(out_dir / f"{NAME}_fixed_stiffness.png", r4_sol.x, r4_sol.u, [N],
                     r4["result"].durations, [robot], [bt.SWING_D_R], d_rear=bt.SWING_D_L,
                     hold_u2=r4["c"],
                     title=f"R4 constant u2 = {r4['c']:.3f}: T = {fixed['T']:.3f} s, J = {fixed['cost']:.3f}")
    plots.plot_sweep(out_dir / f"{NAME}_sweep.png", sweep, variable["T"], variable["cost"])

    rows = [("R3 T (s)", variable["T"], 0.806), ("R3 J", variable["cost"], 2.979),
            ("R3 miss (m)", miss3, None),
            ("R3 torque start/end (N m)", f"{variable['torque_start_Nm']:.3f}/{variable['torque_end_Nm']:.3f}", "~0"),
            ("R4 T (s)", fixed["T"], 0.723), ("R4 J", fixed["cost"], 9.528),
            ("R4 u2 (rad)", fixed["u2"], None), ("R4 miss (m)", fixed["miss_m"], None),
            ("R4 / R3 cost", fixed["cost"] / variable["cost"], 9.528 / 2.979)]
    rows += [(f"R6 J at T = {r['T']:.2f}", r["cost"], None) for r in sweep]
    print(comparison_table(rows))
    return result
