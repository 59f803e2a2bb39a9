"""Receding-horizon control (``vsa_jax.mpc``) on the hopper under large pushes and on the
brachiation swing with a wrong model.

Hopper
------
The monopod of R9-R11 hops on the event-based simulator (``models.hopper.simulate``,
1 ms RK4 steps) and is pushed harder than in R11: 400 N instead of +150 N / -250 N, with
R11's timing convention (pushes of 0.05 s at given times from the first lift-off).
Quick runs: one push, -400 N at 1.0 s, 3 s simulated. Full runs, 8 s each: no push;
R11's pair made larger (+400 N at 1.0 s, -400 N at 2.0 s); and single pushes of +400 N
and -400 N at 1.0 s (the start of a flight), 1.2 s (its apex), 1.42 s (early in the
stance that follows) and 1.46 s (mid-stance), each on an otherwise undisturbed run.
Three controllers:

- ``periodic_gains``: R11's controller, the plan with the gains of the event-switched
  cycle repeated for ever (``tasks.hopper.cycle_gains``), executed by R11's rule
  (``tasks.hopper.run_controller``);
- ``ilqr_gains``: the same plan with its one-cycle iLQR gains, same execution;
- ``mpc``: re-plans every ``hopper_replan_every`` control periods (10 ms) from the
  measured state, with at most ``max_iter`` = 10 iterations per re-plan.

The MPC's window is the cycle problem of R9 (flight, touch-down map, stance) with its
costs (5.9)-(5.11); as a periodic task (period 2: flight, stance) the window starts in
the phase the robot is in: in flight it plans the rest of the flight and the stance, in
stance the rest of the stance (the done flight drops out), each up to the next lift-off.
A window that ends at the next lift-off is myopic: it would buy a low periodicity cost
at that lift-off with a state that ruins the next cycle (the full run's
``mpc_without_cost_to_go`` falls after 5 of its 9 pushed runs, the MPC with the term
after 1; with the perturbed copies 26 and 7 of 45). Its terminal cost therefore adds the
value of the cycles after it, the quadratic cost-to-go 1/2 dx' Xi' S0 Xi dx of the
periodic Riccati solution (``PeriodicGains.S0``, Xi the saltation matrix of the lift-off,
dx the deviation from the nominal end of the cycle): the MPC's window is one cycle, its
tail the LQR of the repeated cycle (``tasks.hopper.cost_to_go_problem``). The simulator's
events re-index the plan at once (an early touch-down switches the controller to the
plan's stance part), and the next re-plan starts in the new phase
(``tasks.hopper.event_plant``).

All three start from one nominal plan: the cycle at R9's optimal durations (T1 = 0.409 s,
T_f - T1 = 0.090 s, the temporal optimum of ``vsa-bench hopper``) on the MPC's grid of
41 flight steps (10 ms) and 18 stance steps (5 ms), solved by repeating the MPC's own
solve from the lift-off state until it converges (no further solver program is
compiled). R11 runs its controllers on a grid of about 1 ms; in a diagnostic run on a
2.5 ms grid (164 + 32 steps; not part of this experiment, mpc.json does not hold it) the
periodic-gain controller survived fewer of these pushes than on this one, not more.
Hops = lift-offs before a fall (``models.hopper.FallLimits``) or the end of the run (a
robot about to fall may bounce several short hops first); success = no fall during the
run; recovered = success and the mean forward speed of the last three cycles within 10 %
of the nominal cycle's. One run says little about a case near the edge of what a
controller survives, so every pushed case also runs a family of perturbed copies
(``hopper_push_perturbations``: each push 5 ms earlier and later, its force 5 % smaller
and larger); ``success_rate`` is the share of the case and its copies without a fall.
The closed loop does not read the clock (the budget is iterations), and on one machine it
is bitwise repeatable, whatever the load, the cores or the number of CPU devices; another
CPU or XLA build changes the last bits, and a case near the edge can then fall where it
hopped on (docs/mpc.md; ``settings.machine`` records what the programs were built for).

Swing
-----
The single swing of R3 (d_L = 0.42 m to d_R = 0.46 m, cost (4.42)) at the fixed swing
time T = 0.806 s (the temporal optimum of R3), planned on the nominal model and executed
on a plant whose link-1 mass is 20 % off (+20 %; the full run adds -20 %), integrated
like the planner (explicit Euler at T / N, N = 100 quick, 400 full). Controllers: ``open_loop`` (the nominal
commands), ``ilqr_gains`` (the nominal plan's time-indexed feedback law) and ``mpc``
(shrinking horizon: each re-plan covers the time left to T with the same N steps, one
re-plan every 4 control periods, at most 10 iterations each).
Success: the gripper ends within 4 cm of the bar, the tolerance eps_T of the thesis'
experiments with model error (R12-R15); the miss (m) is reported for every run, and
``within_1cm`` the stricter reach criterion of R5.

Rows
----
``mpc.json`` holds ``rows``: one per controller and case with ``controller``, ``case``,
``success``, ``hops`` (hopper) or ``miss_m`` (swing), ``compute_ms_per_step``,
``real_time_factor`` and ``cost``: for the swing the executed cost (4.42) on the plant,
for the hopper the effort integral of u' R u (R9's running cost) up to the end of the
run or the fall. MPC rows add the re-plan count, their mean and largest wall time, the
mean iterations and the share of re-plans that converged within the budget. Every row
has ``success_rate`` and ``perturbations``: the outcomes (``time_shift_s``,
``force_scale``, ``success``, ``hops``, ``fall_time``, ``recovered``) of its perturbed runs,
which are not timed; the other keys are the unperturbed run's. The swing and the
unpushed hopper have no perturbed runs (rate 0 or 1).

Compute time
------------
``compute_ms_per_step`` is the controller's computation per control period on this CPU:
for the MPC the wall time of its re-plans (each timed on its own, after compilation,
dispatch included) divided by the control periods, plus the cost of one evaluation of
the feedback law; for the other controllers the feedback law alone (timed in a compiled
loop over the run's states). ``real_time_factor`` = simulated time / that compute time
(above 1: faster than real time). Both depend on the machine and its load.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import os
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import mpc
from ..ilqr import ILQROptions, Status, status_name
from ..models import brachiation as br
from ..models import hopper as hp
from ..problem import HybridProblem
from ..tasks import brachiation as tb
from ..tasks import hopper as ht
from . import framework
from .common import comparison_table, machine_record

NAME = "mpc"
SWING_T = 0.806
SWING_CASES = {"link1_mass+20%": 1.2, "link1_mass-20%": 0.8}
SWING_TOLERANCE = 0.04
HOPPER_DURATIONS = (0.409, 0.090)
HOPPER_DT = 1e-3
PUSH_DURATION = 0.05
#: The perturbed members of every pushed hopper case's family: (shift of each push's start
#: (s), scale of its force); the case itself is the family's first member.
PUSH_PERTURBATIONS = ((-0.005, 1.0), (0.005, 1.0), (0.0, 0.95), (0.0, 1.05))


def _push_cases(forces, times) -> dict:
    return {f"push {f:+.0f} N at {t:.2f} s": [[t, PUSH_DURATION, f]] for f in forces for t in times}


def _full_hopper_cases() -> dict:
    pair = {"push +400 N at 1.00 s, -400 N at 2.00 s": [[1.0, PUSH_DURATION, 400.0], [2.0, PUSH_DURATION, -400.0]]}
    return {"no push": [], **pair, **_push_cases((400.0, -400.0), (1.0, 1.2, 1.42, 1.46))}


@dataclasses.dataclass(frozen=True)
class MPCSettings:
    """The settings of both cases (defaults: the full run; :func:`settings`).

    Attributes:
        seed: recorded only (the experiment is deterministic).
        hopper_steps: the hopper window's flight and stance steps.
        hopper_replan_every: simulator steps (control periods) between the hopper's re-plans.
        swing_replan_every: control periods between the swing's re-plans.
        max_iter: iLQR iterations per re-plan.
        tol: iLQR's stationarity tolerance (``ILQROptions.tol``) of every re-plan.
        mu_init: iLQR's initial regularisation.
        min_remaining: shortest phase duration a window keeps (s).
        swing_T: the swing's fixed duration (s).
        hopper_durations: the nominal cycle's (flight, stance) durations (s), recorded.
        hopper_dt: the hopper simulator's step and control period (s).
        hopper_figure_case: the push case the hopper figure shows.
        swing_steps: Euler steps N of the swing.
        swing_cases: the swing's plant cases (link-1 mass errors).
        hopper_t_final: length of each hopper run (s).
        hopper_mpc_without_cost_to_go: also run the MPC without its cost-to-go.
        hopper_cases: case name -> push rows [t_start (s), duration (s), force (N)].
        hopper_push_perturbations: (time shift (s), force scale) of the perturbed runs of
            every pushed case (:func:`perturbed_pushes`); the success rate is over the
            case and these.
    """

    seed: int
    hopper_steps: tuple[int, int] = (41, 18)
    hopper_replan_every: int = 10
    swing_replan_every: int = 4
    max_iter: int = 10
    tol: float = 1e-5
    mu_init: float = 1e-2
    min_remaining: float = 0.01
    swing_T: float = SWING_T
    hopper_durations: tuple[float, float] = dataclasses.field(default=HOPPER_DURATIONS, init=False)
    hopper_dt: float = HOPPER_DT
    hopper_figure_case: str = "push -400 N at 1.00 s"
    swing_steps: int = 400
    swing_cases: tuple[str, ...] = tuple(SWING_CASES)
    hopper_t_final: float = 8.0
    hopper_mpc_without_cost_to_go: bool = True
    hopper_cases: dict = dataclasses.field(default_factory=_full_hopper_cases)
    hopper_push_perturbations: tuple[tuple[float, float], ...] = PUSH_PERTURBATIONS


def settings(quick: bool, seed: int) -> MPCSettings:
    """The full settings, or the quick ones (one swing case, one push, 3 s of hopping, its
    family the push and the push 5 ms earlier and later)."""
    if quick:
        return MPCSettings(seed, swing_steps=100, swing_cases=("link1_mass+20%",), hopper_t_final=3.0,
                           hopper_mpc_without_cost_to_go=False, hopper_cases=_push_cases((-400.0,), (1.0,)),
                           hopper_push_perturbations=PUSH_PERTURBATIONS[:2])
    return MPCSettings(seed)


def _mpc_options(s: MPCSettings, **kw) -> mpc.MPCOptions:
    ilqr = ILQROptions(max_iter=s.max_iter, tol=s.tol, mu_init=s.mu_init)
    return mpc.MPCOptions(ilqr=ilqr, min_remaining=s.min_remaining, **kw)


def _converge(problem, reference, measurement, params, options, max_calls: int = 60) -> mpc.Plan:
    """The offline plan: the MPC's own solve repeated from one state (each call warm
    starts from the last) until it reports convergence."""
    plan = mpc.start_plan(problem, reference, measurement.phase, measurement.elapsed, options=options)
    for _ in range(max_calls):
        plan = mpc.replan(problem, plan, reference, measurement, params, options=options)
        if int(plan.status) == Status.CONVERGED:
            break
    return plan


def _seconds_per_call(fn, batch, repeats: int = 3) -> float:
    """Time of one call of ``fn`` on a row of ``batch`` (a pytree with a leading axis), in
    a compiled sequential loop over the rows (best of ``repeats``)."""
    f = jax.jit(lambda b: jax.lax.map(fn, b))
    jax.block_until_ready(f(batch))
    rows = jax.tree_util.tree_leaves(batch)[0].shape[0]
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(batch))
        best = min(best, time.perf_counter() - t0)
    return best / rows


def _timing(replan_seconds, periods: int, feedback_s: float, dt: float) -> dict:
    """compute_ms_per_step and real_time_factor (module docstring)."""
    per_step = float(np.sum(replan_seconds)) / max(periods, 1) + feedback_s
    out = {"compute_ms_per_step": 1e3 * per_step, "real_time_factor": dt / per_step if per_step > 0 else None}
    if len(replan_seconds):
        out.update({"replans": int(len(replan_seconds)), "replan_ms_mean": 1e3 * float(np.mean(replan_seconds)),
                    "replan_ms_max": 1e3 * float(np.max(replan_seconds))})
    return out


# --------------------------------------------------------------------------------------
# Swing
# --------------------------------------------------------------------------------------


def _with_link1_mass(robot: br.BrachiationParams, scale: float) -> br.BrachiationParams:
    m = np.array(robot.links.m, dtype=np.float64)
    m[0] *= scale
    return robot._replace(links=robot.links._replace(m=m))


@functools.partial(jax.jit, static_argnums=0)
def _swing_end(problem, x_end, params):
    """(gripper-to-bar distance, terminal cost) of the swing's final state."""
    gap = br.gripper_position(x_end, params["robot"][0]) - params["target"][0][:2]
    return jnp.sqrt(gap @ gap), problem.terminal_cost(x_end, params)


def _swing_outcome(problem, x_end, cost_rates, params, dt) -> dict:
    """Miss (m) and executed cost (4.42) of a swing ending in x_end on the plant params."""
    miss, terminal = (float(v) for v in _swing_end(problem, x_end, params))
    cost = float(np.sum(cost_rates) * dt) + terminal
    return {"miss_m": miss, "success": miss < SWING_TOLERANCE, "within_1cm": miss < tb.REACH_TOLERANCE, "cost": cost}


class SwingSetup(NamedTuple):
    """Everything the swing runs share: the problem, the nominal plan, the plant."""

    problem: HybridProblem
    params: dict
    x0: jax.Array
    options: mpc.MPCOptions
    nominal: mpc.Plan
    reference: mpc.Reference
    plant: object
    start: mpc.TimedPlantState
    dt: float


def prepare_swing(s: MPCSettings) -> SwingSetup:
    """The nominal swing plan (the MPC's solve repeated at t = 0 from zeros) and one plant
    segment run, so that both programs are compiled before anything is timed."""
    N, r, T = s.swing_steps, s.swing_replan_every, s.swing_T
    problem, x0, params, _ = tb.swing_task(N)
    options = _mpc_options(s)
    reference = mpc.Reference(np.zeros((N, 2)), np.array([T]))
    nominal = _converge(problem, reference, mpc.Measurement(x0, 0, 0.0), params, options)
    plant = mpc.time_based_plant(problem, r, T / N)
    start = mpc.TimedPlantState(jnp.asarray(x0, jnp.float64), jnp.asarray(0, jnp.int32), jnp.asarray(0.0, jnp.float64))
    mpc.execute(plant, nominal, start, {"params": params, "durations": np.array([T])}, 1)
    return SwingSetup(problem, params, x0, options, nominal, mpc.Reference(nominal.u, reference.durations), plant,
                      start, T / N)


def run_swing(s: MPCSettings, setup: SwingSetup, say=None) -> tuple[list, dict]:
    """The swing cases on the plants with the wrong link-1 mass: (rows, data for the
    figures)."""
    N, r, T, dt = s.swing_steps, s.swing_replan_every, s.swing_T, setup.dt
    problem, x0, nominal = setup.problem, setup.x0, setup.nominal
    robot = setup.params["robot"][0]
    meas0 = mpc.Measurement(x0, 0, 0.0)
    open_loop = nominal._replace(gains=jnp.asarray(np.zeros(nominal.gains.shape)))

    def feedback_seconds(plan, xs):
        return _seconds_per_call(lambda row: mpc.feedback(problem, plan, row[0], 0, row[1]),
                                 (xs, np.arange(xs.shape[0]) * dt))

    rows, paths = [], {}
    for case in s.swing_cases:
        true = tb.task_params((tb.SWING_D_R,), _with_link1_mass(robot, SWING_CASES[case]))
        pp = {"params": true, "durations": np.array([T])}
        paths[case] = {}
        for name, plan in (("open_loop", open_loop), ("ilqr_gains", nominal)):
            state, _, logs = mpc.execute(setup.plant, plan, setup.start, pp, N // r)
            xs = logs["x"].reshape(-1, 8)
            rows.append({"controller": name, "case": case,
                         **_swing_outcome(problem, state.x, logs["cost_rate"], true, dt),
                         **_timing([], N, feedback_seconds(plan, xs), dt)})
            paths[case][name] = np.concatenate([np.asarray(x0)[None], xs])
        res = mpc.run(problem, setup.reference, meas0, setup.params, plant=setup.plant, plant_state=setup.start,
                      plant_params=pp, num_replans=N // r, options=setup.options, plan=nominal)
        xs = res.logs["x"].reshape(-1, 8)
        rows.append({"controller": "mpc", "case": case,
                     **_swing_outcome(problem, res.state.x, res.logs["cost_rate"], true, dt),
                     **_timing(res.replan_seconds, N, feedback_seconds(res.plan, xs), dt),
                     "replan_iterations_mean": float(np.mean(res.iterations)),
                     "replans_converged": float(np.mean(res.status == Status.CONVERGED))})
        paths[case]["mpc"] = np.concatenate([np.asarray(x0)[None], xs])
        paths[case]["replan_ms"] = 1e3 * res.replan_seconds
        if say is not None:
            say("  swing " + case + ": " + ", ".join(f"{r_['controller']} miss {100 * r_['miss_m']:.1f} cm"
                                                     for r_ in rows if r_["case"] == case))
    data = {"paths": paths, "robot": robot, "nominal_cost": float(nominal.cost), "dt": dt, "replan_every": r}
    return [with_success_rate(row, []) for row in rows], data


# --------------------------------------------------------------------------------------
# Hopper
# --------------------------------------------------------------------------------------


def _hopper_outcome(t, x, u, mode, hops, fallen, fall_time, nominal_speed) -> dict:
    recovered, v_end = ht.recovered(fallen, ht.mode_cycle_speeds(t, x, mode), nominal_speed)
    R = np.asarray(ht.R_DIAG)
    alive = t[:-1] < (fall_time if fallen else np.inf)
    effort = float(np.sum((u[alive] ** 2) @ R) * (t[1] - t[0]))
    return {"hops": int(hops), "success": not fallen, "fallen": bool(fallen),
            "fall_time": float(fall_time) if fallen else None, "recovered": bool(recovered),
            "speed_end": v_end, "cost": effort}


class HopperSetup(NamedTuple):
    """Everything the hopper runs share: the problems, the nominal cycle, its gains, the
    controllers and the plant."""

    problem: HybridProblem
    params: dict
    x0: jax.Array
    options: mpc.MPCOptions
    nominal: mpc.Plan
    reference: mpc.Reference
    gains: object
    controllers: dict
    plant: object
    nominal_speed: float


def _hopper_options(s: MPCSettings) -> mpc.MPCOptions:
    return _mpc_options(s, period=2, phase_offset=hp.FLIGHT)


def prepare_hopper(s: MPCSettings, before_gains=None) -> HopperSetup:
    """The nominal cycle (the MPC's solve repeated at the lift-off from ``U_GUESS``), its
    periodic gains and cost-to-go, and the controllers of R11 built from it.
    ``before_gains``: called (if given) before the gains are computed (to wait for
    another thread compiling them)."""
    steps = tuple(s.hopper_steps)
    problem = ht.cost_to_go_problem(steps)
    cycle = ht.cycle(*steps)
    params = ht.cost_to_go_params()
    x0 = params["x0"]
    options = _hopper_options(s)
    reference = mpc.Reference(np.asarray(ht.initial_controls(problem), np.float64), np.asarray(HOPPER_DURATIONS))
    nominal = _converge(problem, reference, mpc.Measurement(x0, 0, 0.0), params, options)
    if before_gains is not None:
        before_gains()
    gains = ht.cycle_gains(cycle.problem, nominal, cycle.params)
    xi, nominal_x = np.asarray(gains.saltations[-1]), np.asarray(nominal.x)
    params = ht.cost_to_go_params(xi.T @ np.asarray(gains.S0) @ xi, nominal_x[-1])
    ctrls = {"periodic_gains": ht.controller(cycle.problem, nominal, gains.gains),
             "ilqr_gains": ht.controller(cycle.problem, nominal)}
    speed = float((nominal_x[-1, 0] - nominal_x[0, 0]) / np.sum(HOPPER_DURATIONS))
    return HopperSetup(problem, params, x0, options, nominal, mpc.Reference(nominal.u, reference.durations), gains,
                       ctrls, ht.event_plant(problem, s.hopper_replan_every, s.hopper_dt), speed)


def _zero_plan(problem: HybridProblem) -> mpc.Plan:
    """A plan of zeros with the shapes and dtypes of ``problem``'s plans (for compiling)."""
    n, m, N, K1 = problem.state_dim, problem.control_dim, problem.num_steps, problem.num_phases
    return mpc.Plan(u=np.zeros((N, m)), x=np.zeros((N + 1, n)), x_pre=np.zeros((K1 - 1, n)),
                    gains=np.zeros((N, m, n)), durations=np.asarray(HOPPER_DURATIONS), active=np.ones(K1),
                    current=np.int32(0), elapsed=0.0, origin=np.int32(0), cost=0.0, status=np.int32(0),
                    iterations=np.int32(0))


def warm_up_hopper(s: MPCSettings) -> None:
    """Compile the hopper's programs other than the re-plan (the periodic gains, R11's
    controllers' simulator and the MPC's segments) on plans of zeros with the shapes of
    the real ones (their results are discarded)."""
    steps = tuple(s.hopper_steps)
    problem = ht.cost_to_go_problem(steps)
    cycle = ht.cycle(*steps)
    zeros = _zero_plan(problem)
    ht.cycle_gains(cycle.problem, zeros, cycle.params)
    x0, robot = cycle.params["x0"], cycle.params["robot"]
    ht.run_controller(ht.controller(cycle.problem, zeros), x0, robot, s.hopper_t_final, s.hopper_dt, None)
    plant = ht.event_plant(problem, s.hopper_replan_every, s.hopper_dt)
    mpc.segment(plant, ht.plant_state(x0), zeros, {"robot": robot, "push": ht.padded_pushes([])})


def _hopper_gain_runs(s: MPCSettings, setup: HopperSetup, case: str, push, feedback_s: dict) -> tuple[list, dict]:
    """One push case under each fixed-gain controller: (rows, runs)."""
    dt, t_final, x0 = s.hopper_dt, s.hopper_t_final, setup.x0
    cycle_time = float(np.sum(HOPPER_DURATIONS))
    rows, runs = [], {}
    for name, ctrl in setup.controllers.items():
        sim = ht.run_controller(ctrl, x0, setup.params["robot"], t_final, dt, push if push else None)
        t, x, u, mode = (np.asarray(a) for a in (sim.t, sim.x, sim.u, sim.mode))
        if name not in feedback_s:
            feedback_s[name] = _seconds_per_call(
                lambda row, ctrl=ctrl: ht.phase_indexed_policy(row[0], row[1], row[2], ctrl),
                (x[:-1], mode[:-1], np.mod(t[:-1], cycle_time)))
        out = _hopper_outcome(t, x, u, mode, int(sim.n_hops), bool(sim.fallen), float(sim.fall_time),
                              setup.nominal_speed)
        rows.append({"controller": name, "case": case, **out,
                     **_timing([], int(round(t_final / dt)), feedback_s[name], dt)})
        runs[name] = {"t": t, "x": x, "mode": mode, "fallen": out["fallen"], "fall_time": out["fall_time"]}
    return rows, runs


def _hopper_mpc_runs(s: MPCSettings, setup: HopperSetup, case: str, push, feedback_s: dict) -> tuple[list, dict]:
    """One push case under the MPC (and, if asked, the MPC without its cost-to-go): (rows, runs)."""
    r, dt, x0 = s.hopper_replan_every, s.hopper_dt, setup.x0
    cycle_time = float(np.sum(HOPPER_DURATIONS))
    variants = {"mpc": setup.params}
    if s.hopper_mpc_without_cost_to_go:
        variants["mpc_without_cost_to_go"] = ht.cost_to_go_params(None, None)
    rows, runs = [], {}
    for name, params in variants.items():
        res = mpc.run(setup.problem, setup.reference, mpc.Measurement(x0, 0, 0.0), params, plant=setup.plant,
                      plant_state=ht.plant_state(x0),
                      plant_params={"robot": setup.params["robot"], "push": ht.padded_pushes(push)},
                      num_replans=int(round(s.hopper_t_final / dt)) // r, options=setup.options,
                      plan=setup.nominal, stop=lambda st: bool(st.fallen))
        x = np.concatenate([np.asarray(x0)[None], res.logs["x"].reshape(-1, 10)])
        mode = np.concatenate([[hp.FLIGHT], res.logs["mode"].reshape(-1)])
        u = res.logs["u"].reshape(-1, 4)
        t = np.arange(x.shape[0]) * dt
        if "mpc" not in feedback_s:
            policy = ht.segment_policy(setup.problem)
            pp = {"plan": res.plan, "mode0": res.state.mode, "phase0": res.state.phase, "elapsed0": 0.0}
            feedback_s["mpc"] = _seconds_per_call(lambda row: policy(row[0], row[1], row[2], pp),
                                                  (x[:-1], mode[:-1], np.mod(t[:-1], cycle_time)))
        out = _hopper_outcome(t, x, u, mode, int(res.state.hops), bool(res.state.fallen),
                              float(res.state.fall_time), setup.nominal_speed)
        rows.append({"controller": name, "case": case, **out,
                     **_timing(res.replan_seconds, len(res.replan_seconds) * r, feedback_s["mpc"], dt),
                     "replan_iterations_mean": float(np.mean(res.iterations)),
                     "replans_converged": float(np.mean(res.status == Status.CONVERGED))})
        runs[name] = {"t": t, "x": x, "mode": mode, "fallen": out["fallen"], "fall_time": out["fall_time"],
                      "replan_ms": 1e3 * res.replan_seconds}
    return rows, runs


def perturbed_pushes(push, perturbations) -> list:
    """The push rows of a case's perturbed runs: for each (shift, scale) of
    ``perturbations``, every push of ``push`` (rows t_start, duration, force) starting
    ``shift`` s later with its force times ``scale``. None for a case without pushes."""
    if not len(push):
        return []
    return [[[t + shift, d, f * scale] for t, d, f in push] for shift, scale in perturbations]


_FAMILY_KEYS = ("success", "hops", "fall_time", "recovered")


def _family_outcomes(s: MPCSettings, setup: HopperSetup, case: str, push, feedback_s: dict) -> dict:
    """controller -> the outcomes of one case's perturbed runs (untimed: their compute time
    is not recorded)."""
    out = {}
    for (shift, scale), pushed in zip(s.hopper_push_perturbations,
                                      perturbed_pushes(push, s.hopper_push_perturbations)):
        rows = (_hopper_gain_runs(s, setup, case, pushed, feedback_s)[0]
                + _hopper_mpc_runs(s, setup, case, pushed, feedback_s)[0])
        for row in rows:
            out.setdefault(row["controller"], []).append(
                {"time_shift_s": shift, "force_scale": scale, **{k: row[k] for k in _FAMILY_KEYS}})
    return out


def with_success_rate(row: dict, perturbed: list) -> dict:
    """``row`` with ``perturbations`` (the outcomes of its perturbed runs, each with a
    ``success``) and ``success_rate``: the share of successes over the row's run and those."""
    wins = int(bool(row["success"])) + sum(int(bool(p["success"])) for p in perturbed)
    return {**row, "success_rate": wins / (1 + len(perturbed)), "perturbations": list(perturbed)}


def _rate_text(row: dict) -> str:
    n = 1 + len(row["perturbations"])
    return f"{round(row['success_rate'] * n)}/{n}"


def run_hopper(s: MPCSettings, setup: HopperSetup, say=None) -> tuple[list, dict]:
    """The hopper cases, each with its perturbed runs: (rows, data for the figures; the
    figures' runs are the unperturbed ones)."""
    rows, runs, feedback_s = [], {}, {}
    for case, push in s.hopper_cases.items():
        gain_rows, gain_runs = _hopper_gain_runs(s, setup, case, push, feedback_s)
        mpc_rows, mpc_runs = _hopper_mpc_runs(s, setup, case, push, feedback_s)
        family = _family_outcomes(s, setup, case, push, feedback_s)
        case_rows = [with_success_rate(row, family.get(row["controller"], [])) for row in gain_rows + mpc_rows]
        rows += case_rows
        runs[case] = {**gain_runs, **mpc_runs}
        if say is not None:
            say(f"  hopper {case}: " + ", ".join(
                f"{row['controller']} {row['hops']} hops"
                + (f" (fell at {row['fall_time']:.2f} s)" if row["fallen"] else "")
                + f", success {_rate_text(row)}" for row in case_rows))
    data = {"runs": runs, "nominal_speed": setup.nominal_speed, "nominal_cost": float(setup.nominal.cost),
            "periodic_gains_converged": bool(setup.gains.converged), "replan_every": s.hopper_replan_every,
            "dt": s.hopper_dt}
    return rows, data


# --------------------------------------------------------------------------------------
# The experiment
# --------------------------------------------------------------------------------------


def _prepare(s: MPCSettings) -> tuple[HopperSetup, SwingSetup]:
    """The nominal plans, compiled on two threads (XLA compiles outside the GIL): the
    hopper's solver (and its nominal plan) on one, the hopper's other programs and the
    swing on the other. The problems are built first, here, so that both threads use the
    same objects; nothing is timed until both are done."""
    ht.cost_to_go_problem(tuple(s.hopper_steps))
    ht.cycle(*s.hopper_steps)
    tb.swing_task(s.swing_steps)
    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
        warm = pool.submit(warm_up_hopper, s)
        swing_job = pool.submit(lambda: (warm.result(), prepare_swing(s))[1])
        hop_setup = prepare_hopper(s, before_gains=warm.result)
        return hop_setup, swing_job.result()


def _figures(s: MPCSettings, hop: dict, hop_rows: list, swing: dict, swing_rows: list) -> dict:
    from ..plotting import mpc as plots

    case = s.hopper_figure_case
    figures = {"mpc_hopper_push.png": _drawing(plots.plot_hopper_runs, hop["runs"][case], s.hopper_cases[case],
                                               title=f"hopper, {case}"),
               "mpc_hopper_success_rates.png": _drawing(plots.plot_success_rates, hop_rows, title=_family_title(s))}
    for c in s.swing_cases:
        runs = {k: v for k, v in swing["paths"][c].items() if k != "replan_ms"}
        misses = {r_["controller"]: r_["miss_m"] for r_ in swing_rows if r_["case"] == c}
        figures[f"mpc_swing_{_slug(c)}.png"] = _drawing(
            plots.plot_swing_paths, runs, swing["robot"], tb.SWING_D_L, tb.SWING_D_R, misses, SWING_TOLERANCE,
            title=f"swing 0.42 -> 0.46 m on a plant with {c}")
    figures["mpc_replan_times.png"] = _drawing(plots.plot_replan_times, {
        "hopper": (hop["runs"][case]["mpc"]["replan_ms"], hop["replan_every"] * hop["dt"]),
        "swing": (swing["paths"][s.swing_cases[0]]["replan_ms"], swing["replan_every"] * swing["dt"])})
    return figures


def _family_title(s: MPCSettings) -> str:
    members = ", ".join(" and ".join(([f"start {1e3 * shift:+g} ms"] if shift else [])
                                     + ([f"force x{scale:g}"] if scale != 1.0 else [])) or "again"
                        for shift, scale in s.hopper_push_perturbations)
    return f"hopper: runs without a fall, of the push and its perturbed copies ({members})"


def _drawing(plot, *args, **kwargs):
    """A figure the framework draws: ``plot(path, *args, **kwargs)``."""
    return lambda path: plot(path, *args, **kwargs)


def _table(rows: list) -> str:
    table = []
    for r_ in rows:
        if "hops" in r_:
            outcome = f"{r_['hops']} hops" + (f", fell at {r_['fall_time']:.2f} s" if r_.get("fallen") else "")
        else:
            outcome = f"miss {100 * r_['miss_m']:.2f} cm"
        table.append((f"{r_['case']}: {r_['controller']}", r_["success"], _rate_text(r_), outcome,
                      r_["compute_ms_per_step"], r_["real_time_factor"]))
    return comparison_table(table, header=("case: controller", "success", "success rate", "outcome",
                                           "compute (ms/step)", "real-time factor"))


def compute(s: MPCSettings, progress) -> framework.ExperimentResult:
    """Both cases: one row per controller and case, the closed-loop trajectories, figures."""
    t_start = time.perf_counter()
    with progress.stage("nominal plans (compiles the hopper's and the swing's programs)"):
        hop_setup, swing_setup = _prepare(s)
    t_prepare = time.perf_counter() - t_start
    progress.write(f"hopper nominal cycle J = {float(hop_setup.nominal.cost):.4f}, periodic gains: "
                   f"{status_name(hop_setup.gains.status)}; swing nominal J = {float(swing_setup.nominal.cost):.4f}")
    t0 = time.perf_counter()
    with progress.stage("hopper under 400 N pushes: periodic gains, one-cycle iLQR gains, MPC"):
        hop_rows, hop = run_hopper(s, hop_setup, say=progress.write)
    t_hop = time.perf_counter() - t0
    t0 = time.perf_counter()
    with progress.stage("brachiation swing with a wrong link-1 mass: open loop, iLQR gains, MPC"):
        swing_rows, swing = run_swing(s, swing_setup, say=progress.write)
    rows = hop_rows + swing_rows
    records = {"hopper_cost_to_go": "1/2 dx' Xi' S0 Xi dx (periodic Riccati solution, lift-off saltation)",
               "swing_tolerance_m": SWING_TOLERANCE, "swing_tolerance_source": "eps_T of the thesis' R12-R15",
               "reach_tolerance_m": tb.REACH_TOLERANCE, "push_duration_s": PUSH_DURATION,
               "recovery_speed_tolerance": ht.RECOVERY_SPEED_TOLERANCE,
               "hopper_nominal_speed": hop["nominal_speed"], "hopper_nominal_cost": hop["nominal_cost"],
               "hopper_periodic_gains_converged": hop["periodic_gains_converged"],
               "swing_nominal_cost": swing["nominal_cost"], "swing_dt": swing["dt"],
               "outer_loop": "Python loop over re-plans; each re-plan and each plant segment one jitted call",
               "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
               "machine": machine_record(),
               "seconds": {"compile_and_nominal_plans": t_prepare, "hopper": t_hop,
                           "swing": time.perf_counter() - t0}}
    arrays = {**{f"hopper_{_slug(c)}_{k}_x": v["x"] for c, d in hop["runs"].items() for k, v in d.items()},
              **{f"swing_{_slug(c)}_{k}_x": v for c, d in swing["paths"].items() for k, v in d.items()
                 if k != "replan_ms"}}
    return framework.ExperimentResult(summary={"rows": rows}, arrays=arrays,
                                      figures=_figures(s, hop, hop_rows, swing, swing_rows), tables=(_table(rows),),
                                      records=records)


EXPERIMENT = framework.Experiment(name=NAME, settings=settings, compute=compute)


def run(out_dir, quick: bool = False, seed: int = 0) -> dict:
    """Run both cases; print the table, write mpc.json, mpc_solutions.npz and the figures."""
    return framework.run(EXPERIMENT, out_dir, quick=quick, seed=seed)


def _slug(text: str) -> str:
    keep = "".join(c if c.isalnum() else "_" for c in text.replace("+", "plus").replace("-", "minus"))
    return "_".join(p for p in keep.split("_") if p)
