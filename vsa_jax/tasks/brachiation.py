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

The tasks (:class:`vsa_jax.tasks.Task`, one problem object per structure):
:func:`swing_task`, the single swing 0.42 -> 0.46 m (R3-R6), and
:func:`multiphase_swing_task`, the swing-up and two swings (4.46) (R7, R8);
:func:`single_swing` and :func:`multiphase_task` give their (problem, x0, params).
Below them, what solving a swing takes: the initial command sequences, the multi-start
(:func:`best_of`), temporal optimisation (:func:`optimise_at`) and the constant
pre-tension search (:func:`optimise_pretension`), and :func:`miss_distance`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import io
from ..actuators import MaccepaParams
from ..arraytypes import Array, ArrayLike, ProgressReporter, PyTree
from ..envelope import envelope_derivatives
from ..ilqr import ILQROptions, Solution, Status, solve
from ..ilqr.selection import best_solution
from ..models import brachiation as br
from ..multistart import smooth_noise
from ..outer import Evaluation, OuterMethod, OuterOptions, minimise
from ..problem import HybridProblem, Phase
from ..timing import TimingOptions, TimingResult, optimise_durations
from . import Task

Q_T = np.diag([1e4, 1e4, 10.0, 10.0])
R1 = np.diag([1e-4, 1e-4])
R2 = 0.01
Q2_LIMIT = np.deg2rad(100.0)

SWING_D_L, SWING_D_R = 0.42, 0.46
#: The single swing's nominal duration (s): where its temporal optimisation starts.
SWING_T = 0.8
#: Bounds (s) of the single swing's duration in temporal optimisation.
T_BOUNDS = (0.3, 2.0)
#: A swing reaches its bar when the final gripper miss is below this (m).
REACH_TOLERANCE = 0.01
MULTI_BARS = (0.40, 0.42, 0.46)
#: The multi-phase task's nominal durations (s): the thesis' fixed switching times
#: T1 = 5.2, T2 = 5.9, T_f = 6.7 s (R8), and the bounds of its temporal optimisation (R7).
MULTI_DURATIONS = (5.2, 0.7, 0.8)
MULTI_DURATION_MIN = (2.0, 0.3, 0.3)
MULTI_DURATION_MAX = (10.0, 2.0, 2.0)

# The robot's parameter types sit in the tasks' params, so saved solutions hold them.
for _cls in (br.BrachiationParams, br.LinkParams, MaccepaParams):
    io.register(_cls)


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


def gripper_cost(x: ArrayLike, prm: dict, j: int) -> Array:
    """(y - y*_j)' Q_T (y - y*_j) with y = [r, r'] of the gripper (4.42)."""
    e = br.gripper_state(x, prm["robot"][j]) - prm["target"][j]
    return e @ Q_T @ e


def _time_cost(durations, prm):
    return jnp.sum(prm["w_T"] * durations)


def task_problem(steps: Sequence[int], *, hold_u2: bool = False, swing_up_first: bool = False,
                 time_cost: bool = False) -> HybridProblem:
    """A chain of swings (with a swing-up first if ``swing_up_first``).

    Built once per structure: the solver compiles per problem object, and targets,
    durations, x0 and the pre-tension are traced, so every caller asking for the same
    structure shares one compiled solver."""
    return _task_problem(tuple(int(n) for n in steps), bool(hold_u2), bool(swing_up_first), bool(time_cost))


@functools.cache
def _task_problem(steps: tuple, hold_u2: bool, swing_up_first: bool, time_cost: bool) -> HybridProblem:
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
                w_T: ArrayLike = 0.0, w_q2: float = 0.0) -> dict:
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


def swing_task(num_steps: int = 400, *, hold_u2: bool = False, d_L: float = SWING_D_L,
               d_R: float = SWING_D_R, robot: br.BrachiationParams | None = None) -> Task:
    """The single swing d_L -> d_R (R3-R6) at the nominal duration :data:`SWING_T`.

    hold_u2: the pre-tension command is held at ``params["u2"]`` (R4)."""
    problem = task_problem((num_steps,), hold_u2=hold_u2)
    params = task_params((d_R,), robot)
    return Task(problem, br.start_state(d_L, params["robot"][0]), params, jnp.array([SWING_T]))


def single_swing(num_steps: int = 400, d_L: float = SWING_D_L, d_R: float = SWING_D_R,
                 hold_u2: bool = False, robot: br.BrachiationParams | None = None) -> tuple[HybridProblem, Array, dict]:
    """(problem, x0, params) of :func:`swing_task`."""
    return tuple(swing_task(num_steps, hold_u2=hold_u2, d_L=d_L, d_R=d_R, robot=robot))[:3]


def multiphase_swing_task(steps: Sequence[int] = (2000, 300, 300), *, bars: Sequence[float] = MULTI_BARS,
                          w_T: float = 1.0, w_q2: float = 1e3, robot: br.BrachiationParams | None = None) -> Task:
    """Swing-up from hanging still to bars[0], then swings to bars[1], bars[2] (4.46), at
    the nominal durations :data:`MULTI_DURATIONS`. The time cost w_T T_1 applies to the
    swing-up only; w_q2 weighs its elbow-limit penalty."""
    problem = task_problem(steps, swing_up_first=True, time_cost=True)
    w = np.zeros(len(steps))
    w[0] = w_T
    params = task_params(bars, robot, w_T=w, w_q2=w_q2)
    return Task(problem, jnp.zeros(8), params, jnp.asarray(MULTI_DURATIONS))


def multiphase_task(steps: Sequence[int] = (2000, 300, 300), bars: Sequence[float] = MULTI_BARS,
                    w_T: float = 1.0, w_q2: float = 1e3,
                    robot: br.BrachiationParams | None = None) -> tuple[HybridProblem, Array, dict]:
    """(problem, x0, params) of :func:`multiphase_swing_task`."""
    return tuple(multiphase_swing_task(steps, bars=bars, w_T=w_T, w_q2=w_q2, robot=robot))[:3]


def miss_distance(x: ArrayLike | HybridProblem, x_pre: ArrayLike | Solution, params: dict) -> np.ndarray:
    """Gripper-to-bar distance (m) at the end of each phase, shape (K+1,).

    x: (N+1, n) states, x_pre: (K, n) pre-transition states (the layout of
    :class:`vsa_jax.Solution`): phase j < K ends in x_pre[j], before its handhold
    change, the last phase in x[-1]. The call ``miss_distance(problem, solution, params)``
    reads both from the solution."""
    if isinstance(x, HybridProblem):
        x, x_pre = x_pre.x, x_pre.x_pre
    ends = jnp.concatenate([jnp.reshape(jnp.asarray(x_pre), (-1, 8)), jnp.asarray(x)[-1:]])
    return np.asarray(_gripper_misses(ends, tuple(params["robot"]), params["target"]))


@jax.jit
def _gripper_misses(ends, robots, targets):
    # One robot per phase (links swapped at every handhold change): K+1 <= a few phases.
    r = jnp.stack([br.gripper_position(ends[j], robot) for j, robot in enumerate(robots)])
    return jnp.linalg.norm(r - targets[:, :2], axis=1)


def swing_problem(num_steps: int, hold_u2: bool = False) -> HybridProblem:
    """The single-swing problem (one per structure, shared by every experiment)."""
    return task_problem((num_steps,), hold_u2=hold_u2)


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


class SwingStudy(NamedTuple):
    """What every solve of a study of the single swing shares: its step count, the start
    state and parameters of :func:`swing_task`, the iLQR and timing options, and the
    initial command sequences of :func:`swing_starts`. Built by :func:`swing_study`."""

    num_steps: int
    x0: Array
    params: dict
    options: ILQROptions
    timing: TimingOptions
    starts: list[tuple[str, np.ndarray]]


def swing_study(*, num_steps: int, max_iter: int, max_outer: int, num_random_starts: int, seed: int) -> SwingStudy:
    """The :class:`SwingStudy` of the single swing with ``num_steps`` steps: ``max_iter``
    iLQR iterations per solve, ``max_outer`` temporal-optimisation steps, and the initial
    command sequences of :func:`swing_starts` with ``num_random_starts`` random ones drawn
    with ``seed``."""
    task = swing_task(num_steps)
    options = ILQROptions(max_iter=max_iter)
    return SwingStudy(num_steps, task.x0, task.params, options, TimingOptions(ilqr=options, max_outer=max_outer),
                      swing_starts(num_steps, num_random_starts, seed))


def applied_controls(u: ArrayLike, params: dict, hold_u2: bool) -> np.ndarray:
    """The commands a swing problem applies: ``u``, with the pre-tension column replaced by
    ``params["u2"]`` where the problem holds it (``hold_u2``)."""
    applied = np.array(u, dtype=np.float64)
    if hold_u2:
        applied[:, 1] = float(params["u2"])
    return applied


@jax.jit
def _hanging_jacobian(robot):
    return jax.jacfwd(lambda x: br.dynamics(x, jnp.zeros(2), robot))(jnp.zeros(8))


def natural_frequency(robot: br.BrachiationParams) -> float:
    """Lowest oscillation frequency (rad/s) of the passive robot hanging still (x = 0)."""
    ev = np.linalg.eigvals(np.asarray(_hanging_jacobian(robot)))
    return float(np.min(np.abs(ev.imag[np.abs(ev.imag) > 1e-6])))


def pumping_starts(num_steps: int, T: float, omega: float, amplitudes: Iterable[float],
                   phases: Sequence[float]) -> list[tuple[str, np.ndarray]]:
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


def best_of(problem: HybridProblem, x0: ArrayLike, starts: Iterable[tuple[str, ArrayLike]], params: PyTree,
            durations: ArrayLike, options: ILQROptions, desc: str = "starts",
            progress: ProgressReporter | None = None) -> tuple[Solution | None, list[dict]]:
    """Solve from every (name, u_init) and keep the best by the library's best-start rule
    (:func:`vsa_jax.ilqr.selection.best_solution`: converged first, then the lowest finite
    cost; None if no solve is usable).

    The starts are solved one after another by :func:`vsa_jax.solve`, which runs the one
    compiled program every other solve of this problem uses (a batched solve would compile
    a program per batch size, more than the few starts of a swing save). ``progress``: a
    :class:`~vsa_jax.arraytypes.ProgressReporter` such as the experiments' ``Progress``
    (or None). Returns (best Solution, list of {"start", "cost", "iterations", "status"})."""
    solutions, table = [], []
    for name, u in _counted(starts, progress, desc):
        sol = solve(problem, x0, u, params, durations, options=options)
        solutions.append(sol)
        table.append({"start": name, "cost": float(sol.cost), "iterations": int(sol.iterations),
                      "status": int(sol.status)})
    return best_solution(solutions)[1], table


def _with_pretension(c, params, durations):
    return at_pretension(params, c), durations


def optimise_at(problem: HybridProblem, x0: ArrayLike, u_init: ArrayLike, params: PyTree, T0: float,
                timing: TimingOptions, progress: ProgressReporter | None = None) -> TimingResult:
    """Temporal optimisation of a one-phase swing from u_init within :data:`T_BOUNDS`;
    returns the TimingResult. ``progress``: a framework Progress (or None) that counts the
    outer iterations."""
    return optimise_durations(problem, x0, u_init, params, [T0], duration_min=T_BOUNDS[0],
                              duration_max=T_BOUNDS[1], options=timing,
                              progress=None if progress is None else progress.callback("outer iterations"))


#: Where the pre-tension refinement stops: a step of c below this (rad).
PRETENSION_TOL = 1e-4


def optimise_pretension(problem: HybridProblem, x0: ArrayLike, params: dict, u_inits: Sequence[ArrayLike], T0: float,
                        timing: TimingOptions, c_grid: Iterable[float], newton_steps: int = 3,
                        progress: ProgressReporter | None = None) -> tuple[dict, list[dict]]:
    """Jointly optimise (u1, T, c) of a hold_u2 swing (R4).

    J*(c) = min over (u1, T) is a 1-D function on [0, pi/2] with possibly several local
    minima: :func:`vsa_jax.outer.minimise` (``SECANT``) brackets the best c on a coarse
    grid (each point: temporal optimisation warm started from its left neighbour, then
    again from its right neighbour, keeping the better by the best-start rule), then
    refines it by ``newton_steps`` safeguarded steps on dJ*/dc from the envelope theorem
    (:mod:`vsa_jax.envelope`: the policy cost's derivative in params["u2"]); the first
    step's curvature is the policy cost's second derivative (an upper bound of J*''(c),
    so the step is conservative), later ones the secant of the gradients. Steps stay in
    the bracket and are accepted by the outer loop's rule (:func:`vsa_jax.outer.acceptable`).

    Every evaluation at c first solves at the warm start's T (T0 without one) from the
    warm start's controls and ``u_inits`` (the best kept), then optimises T from there.
    Returns (best {"c", "T", "cost", "result"}, the grid's table of {"c", "T", "cost"}).
    """
    J = functools.partial(_pretension_evaluation, problem, jnp.asarray(x0), params, list(u_inits), T0, timing)
    options = OuterOptions(method=OuterMethod.SECANT, max_iter=newton_steps, tol=PRETENSION_TOL, max_step=None,
                           sweep_back=True)
    res = minimise(J, options=options, lower=float(br.U_MIN[1]), upper=float(br.U_MAX[1]),
                   grid=[float(c) for c in c_grid],
                   progress=None if progress is None else progress.callback("pre-tension evaluations"))
    return _grid_point(res.evaluation), [{k: v for k, v in _grid_point(e).items() if k != "result"}
                                         for e in res.history["grid"]]


def at_pretension(params: dict, c: ArrayLike) -> dict:
    """The swing's parameters with the constant pre-tension command u2 = c, a float64 array
    (not a weakly typed Python float, which would compile a second solver program)."""
    return dict(params, u2=jnp.asarray(c, jnp.float64))


def _grid_point(e: Evaluation) -> dict:
    res = e.data
    return {"c": float(e.theta), "T": float(res.durations[0]), "cost": res.cost, "result": res}


def _pretension_evaluation(problem, x0, params, u_inits, T0, timing: TimingOptions, c: float,
                           warm: Evaluation | None) -> Evaluation:
    """J*(c) = min over (u1, T), with dJ*/dc and the policy's d2J/dc2 (envelope theorem,
    computed when asked for): the best of the warm start's controls and ``u_inits`` at the
    warm start's T, then temporal optimisation from it."""
    p = at_pretension(params, c)
    starts = list(u_inits) if warm is None else [warm.data.solution.u] + list(u_inits)
    T = T0 if warm is None else float(warm.data.durations[0])
    sol0, _ = best_of(problem, x0, [(str(i), u) for i, u in enumerate(starts)], p, jnp.array([T]), timing.ilqr)
    if sol0 is None:
        return Evaluation(math.nan, status=Status.NON_FINITE)
    res = optimise_at(problem, x0, sol0.u, p, T, timing)

    @functools.cache
    def derivatives():  # computed only where the refinement needs them
        return envelope_derivatives(problem, res.solution, x0, p, jnp.asarray(res.durations), vary=_with_pretension,
                                    theta=p["u2"])

    return Evaluation(res.cost, lambda: float(derivatives()[1]), lambda: float(derivatives()[2]), res.solution,
                      Status(res.status), res)


def reach_interval(rows: Iterable[Mapping[str, float]], d0: float,
                   tolerance: float = REACH_TOLERANCE) -> tuple[float | None, float | None]:
    """(min, max) of the contiguous reached bar distances around d0 (None, None if d0 is
    missed); rows: dicts with "d_R" (m) and "miss_m", reached when the miss is below
    ``tolerance``."""
    ok = {round(r["d_R"], 4): r["miss_m"] < tolerance for r in rows}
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
