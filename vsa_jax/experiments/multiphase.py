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
  q2-limit weight w_q2 = 1e3 on (|q2| - 100 deg)_+^2 (``brachiation_tasks.multiphase_task``).
- Multi-start for the swing-up (local method, many local minima = numbers of pumping
  cycles): u1 = A sin(omega t + phi) pumping at the natural frequency omega of the
  hanging robot (lowest oscillatory eigenvalue of the passive dynamics linearised at
  x = 0), for several amplitudes A and phases phi, u2 = 0, each solved for the
  swing-up phase alone at T1 = 5.2 s with a reduced iteration budget; the best is
  finished with the full budget. The count is in ``settings["swing_up_starts"]``.
  The swings start from zeros and a u1 ramp (``swing.swing_starts``) and keep the best.
- Sequential (R8): phase j's one-phase problem has exactly that phase's running and
  end cost (4.42)/(4.46) and starts from the transition map applied to the previous
  phase's end state; the concatenated commands are rolled out open loop on the
  multi-phase problem, which reproduces the phase trajectories exactly (same dynamics,
  steps and transitions), and that rollout's cost is the reported J.
- Joint at fixed times (R8): multi-phase iLQR warm-started from the sequential commands.
- R7: Algorithm 2 on the multi-phase problem from the R8 joint solution at the R8
  durations, durations bounded to [2, 10] x [0.3, 2] x [0.3, 2] s.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np

from .. import io
from ..ilqr import ILQROptions, rollout, solve
from ..models import brachiation as br
from ..plotting import brachiation as plots
from ..tasks.brachiation import best_of, natural_frequency, phase_params, pumping_starts, swing_starts  # noqa: F401
from ..timing import TimingOptions, optimise_durations
from . import brachiation_tasks as bt
from .common import comparison_table, progress, write_json

NAME = "multiphase"
FIXED_DURATIONS = (5.2, 0.7, 0.8)
DURATION_MIN = (2.0, 0.3, 0.3)
DURATION_MAX = (10.0, 2.0, 2.0)
THESIS = {"optimised": {"T": [5.259, 6.033, 6.835], "durations": [5.259, 0.774, 0.802],
                        "cost": 37.815},
          "fixed_times": {"joint": {"cost": 50.228, "miss_m": "all < 0.01"},
                          "sequential": {"cost": 101.053, "miss_m_final": 0.0697}}}


def _settings(quick: bool, seed: int) -> dict:
    if quick:
        return {"steps": [200, 30, 30], "max_iter": 60, "screen_iter": 20, "max_outer": 2,
                "amplitudes": [1.0], "phases": [0.0, np.pi], "seed": seed}
    return {"steps": [2000, 300, 300], "max_iter": 500, "screen_iter": 150, "max_outer": 12,
            "amplitudes": [0.5, 1.0], "phases": [0.0, np.pi / 2, np.pi, 1.5 * np.pi],
            "seed": seed}


def _misses(problem, x, x_pre, params):
    return bt.miss_distance(problem, SimpleNamespace(x=x, x_pre=x_pre), params)


def sequential(steps, x0, params, durations, opts: ILQROptions, starts_up, screen_iter: int,
               seed: int, show=True):
    """Each phase optimised alone from where the previous ended (after the transition).

    Returns (concatenated controls (N, 2), per-phase table)."""
    up = bt.task_problem((steps[0],), swing_up_first=True, time_cost=True)
    swing = bt.task_problem((steps[1],))
    if steps[2] != steps[1]:
        raise ValueError("the sequential solution shares one swing problem: steps[1] == steps[2]")
    screen = dataclasses.replace(opts, max_iter=screen_iter)
    us, table, x_start = [], [], jnp.asarray(x0)
    for j in range(len(steps)):
        pj = phase_params(params, j)
        T = jnp.array([durations[j]])
        if j == 0:
            sol, starts_table = best_of(up, x_start, starts_up, pj, T, screen, "swing-up starts")
            sol = solve(up, x_start, sol.u, pj, T, options=opts)
            prob = up
        else:
            sol, starts_table = best_of(swing, x_start, swing_starts(steps[j], 0, seed), pj, T, opts)
            prob = swing
        miss = float(bt.miss_distance(prob, sol, pj)[-1])
        table.append({"phase": j, "cost": float(sol.cost), "miss_m": miss, "starts": starts_table})
        us.append(np.asarray(sol.u))
        x_start = br.handhold_transition(sol.x[-1])
    return np.concatenate(us), table


def run(out_dir, quick: bool = False, seed: int = 0) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    s = _settings(quick, seed)
    steps = tuple(s["steps"])
    t_start = time.perf_counter()
    opts = ILQROptions(max_iter=s["max_iter"])
    problem, x0, params = bt.multiphase_task(steps)
    fixed_d = jnp.asarray(FIXED_DURATIONS)
    omega = natural_frequency(params["robot"][0])
    starts_up = pumping_starts(steps[0], FIXED_DURATIONS[0], omega, s["amplitudes"], s["phases"])

    # R8 sequential, then joint from the sequential commands.
    u_seq, seq_table = sequential(steps, x0, params, FIXED_DURATIONS,
                                  opts, starts_up, s["screen_iter"], seed)
    x_seq, xpre_seq, J_seq = rollout(problem, x0, jnp.asarray(u_seq), params, fixed_d)
    miss_seq = _misses(problem, x_seq, xpre_seq, params)
    joint = solve(problem, x0, u_seq, params, fixed_d, options=opts)
    miss_joint = bt.miss_distance(problem, joint, params)

    # R7: temporal optimisation of all three durations from the R8 joint solution.
    timing = TimingOptions(ilqr=opts, max_outer=s["max_outer"])
    bar = progress(range(s["max_outer"]), "R7 duration loop")
    it = iter(bar)
    r7 = optimise_durations(problem, x0, joint.u, params, FIXED_DURATIONS,
                            duration_min=DURATION_MIN, duration_max=DURATION_MAX,
                            options=timing, progress=lambda *a: next(it, None))
    if hasattr(bar, "close"):
        bar.close()
    miss7 = bt.miss_distance(problem, r7.solution, params)

    result = {
        "optimised": {"T": r7.switching_times, "durations": r7.durations, "cost": r7.cost,
                      "miss_m": miss7, "outer_iterations": r7.outer_iterations,
                      "converged": bool(r7.converged), "stopped": r7.history["stopped"]},
        "fixed_times": {"T": np.cumsum(FIXED_DURATIONS), "durations": FIXED_DURATIONS,
                        "joint": {"cost": float(joint.cost), "miss_m": miss_joint,
                                  "iterations": int(joint.iterations), "status": int(joint.status)},
                        "sequential": {"cost": float(J_seq), "miss_m": miss_seq,
                                       "phases": seq_table}},
        "settings": {**s, "bars": bt.MULTI_BARS, "w_T": 1.0, "w_q2": float(params["w_q2"]),
                     "dt_fixed_times": [d / n for d, n in zip(FIXED_DURATIONS, steps)],
                     "natural_frequency_rad_s": omega, "swing_up_starts": len(starts_up),
                     "swing_starts": 2, "duration_min": DURATION_MIN, "duration_max": DURATION_MAX,
                     "integrator": "euler", "wall_time_s": time.perf_counter() - t_start},
        "thesis": THESIS,
    }
    write_json(out_dir, NAME, result)
    arrays = {"x0": np.asarray(x0)}
    for k, (u, x, d) in {"optimised": (r7.solution.u, r7.solution.x, r7.durations),
                         "joint_fixed": (joint.u, joint.x, FIXED_DURATIONS),
                         "sequential_fixed": (u_seq, x_seq, FIXED_DURATIONS)}.items():
        arrays.update({f"{k}_u": np.asarray(u), f"{k}_x": np.asarray(x), f"{k}_durations": np.asarray(d)})
    io.save_arrays(out_dir / f"{NAME}_solutions.npz", **arrays)
    robots = params["robot"]
    for k, (u, x, d, J) in {"optimised": (r7.solution.u, r7.solution.x, r7.durations, r7.cost),
                            "joint_fixed": (joint.u, joint.x, FIXED_DURATIONS, float(joint.cost)),
                            "sequential_fixed": (u_seq, x_seq, FIXED_DURATIONS, float(J_seq))}.items():
        plots.plot_swing(out_dir / f"{NAME}_{k}.png", x, u, steps, d, robots, bt.MULTI_BARS,
                         title=f"{k}: T = {np.round(np.cumsum(d), 3).tolist()} s, J = {J:.3f}")

    T7 = r7.switching_times
    print(comparison_table([
        ("R7 T1 (s)", T7[0], 5.259), ("R7 T2 (s)", T7[1], 6.033), ("R7 Tf (s)", T7[2], 6.835),
        ("R7 J", r7.cost, 37.815), ("R7 max miss (m)", float(np.max(miss7)), "< 0.01"),
        ("R8 joint J", float(joint.cost), 50.228),
        ("R8 joint max miss (m)", float(np.max(miss_joint)), "< 0.01"),
        ("R8 sequential J", float(J_seq), 101.053),
        ("R8 sequential final miss (m)", float(miss_seq[-1]), 0.0697)]))
    return result
