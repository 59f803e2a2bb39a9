"""Brachiation tasks as hybrid problems: the swing cost (4.42) and the multi-phase task (4.46).

Parameters pytree shared by all phases (traced: new targets or masses never recompile):

    {"robot":  tuple of BrachiationParams, one per phase (links swapped after each
               handhold change, see ``models.brachiation.swap_links``),
     "target": (K+1, 4) gripper targets y*_j = [d_j, 0, 0, 0] relative to the handhold
               of phase j,
     "u2":     scalar pre-tension command used when a phase holds u2 constant (R4),
     "w_T":    (K+1,) time-cost weights (w_T T_j; the thesis uses w_T = 1 on the swing-up),
     "w_q2":   scalar weight of the elbow-limit penalty on the swing-up}

Cost of phase j: int (u' R1 u + R2 F^2) dt + (y(T_j^-) - y*_j)' Q_T (y(T_j^-) - y*_j),
no factor 1/2 (that is how the thesis' J = 2.979 for the single swing is reproduced).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..envelope import envelope_derivatives
from ..ilqr import ILQROptions, solve
from ..models import brachiation as br
from ..multistart import smooth_noise
from ..problem import HybridProblem, Phase
from ..timing import TimingOptions, optimise_durations

Q_T = jnp.diag(jnp.array([1e4, 1e4, 10.0, 10.0]))
R1 = jnp.diag(jnp.array([1e-4, 1e-4]))
R2 = 0.01
Q2_LIMIT = np.deg2rad(100.0)

SWING_D_L, SWING_D_R = 0.42, 0.46
#: Bounds (s) of the single swing's duration in temporal optimisation.
T_BOUNDS = (0.3, 2.0)
MULTI_BARS = (0.40, 0.42, 0.46)


def _effective_u(u, prm, hold_u2: bool):
    return u.at[1].set(prm["u2"]) if hold_u2 else u


def swing_phase(j: int, num_steps: int, *, hold_u2: bool = False, q2_limit: bool = False,
                last: bool = False, name: str = "") -> Phase:
    """Phase j of a brachiation task with the swing cost (4.42).

    hold_u2: the pre-tension motor command is the traced parameter ``params["u2"]``
        instead of a decision (R4); u[1] is then ignored.
    q2_limit: add w_q2 (max(|q2| - 100 deg, 0))^2 to the running cost (swing-up, (4.46)).
    last: no via cost or transition (the terminal cost closes the task).
    """

    def dynamics(x, u, prm):
        return br.dynamics(x, _effective_u(u, prm, hold_u2), prm["robot"][j])

    def running(x, u, prm):
        ue = _effective_u(u, prm, hold_u2)
        tension = br.spring_tension(x, prm["robot"][j])
        c = ue @ R1 @ ue + R2 * tension**2
        if q2_limit:
            c = c + prm["w_q2"] * jnp.maximum(jnp.abs(x[1]) - Q2_LIMIT, 0.0) ** 2
        return c

    via = None if last else (lambda x, prm: gripper_cost(x, prm, j))
    transition = None if last else br.handhold_transition
    return Phase(dynamics, num_steps, running, br.U_MIN, br.U_MAX, via, transition, name)


def gripper_cost(x, prm, j: int):
    """(y - y*_j)' Q_T (y - y*_j) with y = [r, r'] of the gripper (4.42)."""
    e = br.gripper_state(x, prm["robot"][j]) - prm["target"][j]
    return e @ Q_T @ e


def _time_cost(durations, prm):
    return jnp.sum(prm["w_T"] * durations)


def task_problem(steps: Sequence[int], *, hold_u2: bool = False, swing_up_first: bool = False,
                 time_cost: bool = False) -> HybridProblem:
    """A chain of swings (with a swing-up first if ``swing_up_first``)."""
    K1 = len(steps)
    phases = tuple(
        swing_phase(j, n, hold_u2=hold_u2, q2_limit=swing_up_first and j == 0, last=j == K1 - 1,
                    name=("swing-up" if swing_up_first and j == 0 else f"swing {j}"))
        for j, n in enumerate(steps))
    terminal = lambda x, prm: gripper_cost(x, prm, K1 - 1)  # noqa: E731
    return HybridProblem(phases, terminal, 8, 2, duration_cost=_time_cost if time_cost else None)


def robots_for_phases(num_phases: int, robot: br.BrachiationParams | None = None) -> tuple:
    """Robot parameters per phase: the links swap roles at every handhold change."""
    robot = br.BrachiationParams() if robot is None else robot
    out = [robot]
    for _ in range(num_phases - 1):
        out.append(br.swap_links(out[-1]))
    return tuple(out)


def task_params(bars: Sequence[float], robot: br.BrachiationParams | None = None, u2: float = 0.0,
                w_T=0.0, w_q2: float = 0.0) -> dict:
    """The parameter pytree for a chain of swings to bars at ``bars`` (m, each measured
    from the current handhold)."""
    K1 = len(bars)
    return {
        "robot": robots_for_phases(K1, robot),
        "target": jnp.stack([br.target(d) for d in bars]),
        "u2": jnp.asarray(u2, jnp.float64),
        "w_T": jnp.broadcast_to(jnp.asarray(w_T, jnp.float64), (K1,)),
        "w_q2": jnp.asarray(w_q2, jnp.float64),
    }


def single_swing(num_steps: int = 400, d_L: float = SWING_D_L, d_R: float = SWING_D_R,
                 hold_u2: bool = False, robot: br.BrachiationParams | None = None):
    """The single swing d_L -> d_R (R3-R6): (problem, x0, params)."""
    problem = task_problem((num_steps,), hold_u2=hold_u2)
    params = task_params((d_R,), robot)
    x0 = br.start_state(d_L, params["robot"][0])
    return problem, x0, params


def multiphase_task(steps: Sequence[int] = (2000, 300, 300), bars: Sequence[float] = MULTI_BARS,
                    w_T: float = 1.0, w_q2: float = 1e3, robot: br.BrachiationParams | None = None):
    """Swing-up from hanging still to bars[0], then swings to bars[1], bars[2] (4.46):
    (problem, x0, params). The time cost w_T T_1 applies to the swing-up only."""
    problem = task_problem(steps, swing_up_first=True, time_cost=True)
    w = np.zeros(len(steps))
    w[0] = w_T
    params = task_params(bars, robot, w_T=w, w_q2=w_q2)
    return problem, jnp.zeros(8), params


def miss_distance(problem: HybridProblem, solution, params) -> np.ndarray:
    """Gripper-to-bar distance at the end of each phase (m), shape (K+1,)."""
    ends = list(np.asarray(solution.x_pre)) + [np.asarray(solution.x[-1])]
    out = []
    for j, x in enumerate(ends):
        r = br.gripper_position(jnp.asarray(x), params["robot"][j])
        out.append(float(jnp.linalg.norm(r - params["target"][j][:2])))
    return np.asarray(out)


@functools.cache
def swing_problem(num_steps: int, hold_u2: bool = False) -> HybridProblem:
    """The single-swing problem, built once per structure: the solver compiles per problem
    object, and targets, T, x0 and c are traced, so every experiment shares this one."""
    return single_swing(num_steps, hold_u2=hold_u2)[0]


def swing_starts(num_steps: int, num_random: int, seed: int) -> list[tuple[str, np.ndarray]]:
    """Initial command sequences for a swing: zeros, a u1 ramp, smooth random ones."""
    rng = np.random.default_rng(seed)
    zeros = np.zeros((num_steps, 2))
    ramp = zeros.copy()
    ramp[:, 0] = np.linspace(-np.pi / 2, np.pi / 2, num_steps)
    starts = [("zeros", zeros), ("ramp_u1", ramp)]
    for i in range(num_random):
        u = smooth_noise(rng, num_steps, 8, (0.5, 0.3))
        u[:, 1] = np.abs(u[:, 1])
        starts.append((f"random_{i}", u))
    return starts


def natural_frequency(robot: br.BrachiationParams) -> float:
    """Lowest oscillation frequency (rad/s) of the passive robot hanging still (x = 0)."""
    A = jax.jacfwd(lambda x: br.dynamics(x, jnp.zeros(2), robot))(jnp.zeros(8))
    ev = np.linalg.eigvals(np.asarray(A))
    return float(np.min(np.abs(ev.imag[np.abs(ev.imag) > 1e-6])))


def pumping_starts(num_steps: int, T: float, omega: float, amplitudes, phases):
    """u1 = A sin(omega t + phi), u2 = 0, for every (A, phi): list of (name, (N, 2))."""
    t = np.arange(num_steps) * T / num_steps
    out = []
    for a in amplitudes:
        for phi in phases:
            u = np.zeros((num_steps, 2))
            u[:, 0] = np.clip(a * np.sin(omega * t + phi), -np.pi / 2, np.pi / 2)
            out.append((f"pump_A{a:.2f}_phi{phi:.2f}", u))
    return out


def phase_params(params: dict, j: int) -> dict:
    """The parameters of phase j of the multi-phase task as a one-phase task."""
    return {"robot": (params["robot"][j],), "target": params["target"][j:j + 1],
            "u2": params["u2"], "w_T": params["w_T"][j:j + 1], "w_q2": params["w_q2"]}


# Solving the swing: multi-starts, temporal optimisation, the constant pre-tension (R4)


def _counted(items, progress, desc: str):
    return items if progress is None else progress.bar(items, desc)


def best_of(problem, x0, starts, params, durations, options: ILQROptions, desc: str = "starts",
            progress=None):
    """Solve from every (name, u_init) and keep the lowest finite cost.

    The starts are solved one after another by :func:`vsa_jax.solve`, which runs the one
    compiled program every other solve of this problem uses (a batched solve would compile
    a program per batch size, more than the few starts of a swing save). ``progress``: a
    :class:`vsa_jax.experiments.framework.Progress` (or None). Returns (best Solution, list
    of {"start", "cost", "iterations", "status"})."""
    best, table = None, []
    for name, u in _counted(starts, progress, desc):
        sol = solve(problem, x0, u, params, durations, options=options)
        c = float(sol.cost)
        table.append({"start": name, "cost": c, "iterations": int(sol.iterations),
                      "status": int(sol.status)})
        if np.isfinite(c) and (best is None or c < float(best.cost)):
            best = sol
    return best, table


def _with_pretension(c, params, durations):
    return dict(params, u2=c), durations


def optimise_at(problem, x0, u_init, params, T0, timing: TimingOptions):
    """Temporal optimisation of a one-phase swing from u_init; returns the TimingResult."""
    return optimise_durations(problem, x0, u_init, params, [T0], duration_min=T_BOUNDS[0],
                              duration_max=T_BOUNDS[1], options=timing)


def optimise_pretension(problem, x0, params, u_inits, T0, timing: TimingOptions, c_grid,
                        newton_steps: int = 3, progress=None):
    """Jointly optimise (u1, T, c) of a hold_u2 swing (R4).

    J*(c) = min over (u1, T) is a 1-D function on [0, pi/2] with possibly several local
    minima: a coarse grid brackets the best c (each point: temporal optimisation warm
    started from its left neighbour and ``u_inits``, then again from its right neighbour,
    keeping the better), then safeguarded Newton steps refine it with dJ*/dc from the
    envelope theorem (:mod:`vsa_jax.envelope`: the policy cost's derivative in params["u2"]),
    clamped to the bracket and accepted only if the re-optimised cost decreases.

    u_inits: command sequences tried at the first grid point (later points warm start
    from the previous point's solution as well). Returns (best dict, grid table).
    """
    grid, prev = [], None
    for c in _counted(list(c_grid), progress, "pretension grid"):
        p = dict(params, u2=jnp.asarray(c, jnp.float64))
        cands = list(u_inits) if prev is None else [prev.solution.u] + list(u_inits)
        T_start = T0 if prev is None else float(prev.durations[0])
        sol0, _ = best_of(problem, x0, [(str(i), u) for i, u in enumerate(cands)], p,
                          jnp.array([T_start]), timing.ilqr)
        res = optimise_at(problem, x0, sol0.u, p, T_start, timing)
        grid.append({"c": float(c), "T": float(res.durations[0]), "cost": res.cost, "result": res})
        prev = res
    # Backward pass: each point warm started from its right neighbour as well (a forward
    # warm start alone can leave the low-c end in a poor local minimum).
    for i in range(len(grid) - 2, -1, -1):
        right = grid[i + 1]["result"]
        p = dict(params, u2=jnp.asarray(grid[i]["c"], jnp.float64))
        res = optimise_at(problem, x0, right.solution.u, p, float(right.durations[0]), timing)
        if res.cost < grid[i]["cost"]:
            grid[i] = {"c": grid[i]["c"], "T": float(res.durations[0]), "cost": res.cost, "result": res}
    i = int(np.argmin([g["cost"] for g in grid]))
    best = dict(grid[i])
    # The bracket around the best grid point (the command bounds at the grid's ends).
    lo = grid[i - 1]["c"] if i > 0 else float(br.U_MIN[1])
    hi = grid[i + 1]["c"] if i + 1 < len(grid) else float(br.U_MAX[1])
    for _ in range(newton_steps):
        res = best["result"]
        p = dict(params, u2=jnp.asarray(best["c"], jnp.float64))
        _, g, h = (float(a) for a in envelope_derivatives(
            problem, res.solution, jnp.asarray(x0), p, jnp.asarray(res.durations), vary=_with_pretension,
            theta=p["u2"]))
        step = -g / h if h > 0 else -np.sign(g) * 0.25 * (hi - lo)
        c_new = float(np.clip(best["c"] + step, lo, hi))
        if abs(c_new - best["c"]) < 1e-4:
            break
        cand = optimise_at(problem, x0, res.solution.u, dict(params, u2=jnp.asarray(c_new)),
                           float(res.durations[0]), timing)
        if not cand.cost < best["cost"]:
            break
        best = {"c": c_new, "T": float(cand.durations[0]), "cost": cand.cost, "result": cand}
    return best, [{k: v for k, v in g.items() if k != "result"} for g in grid]
