"""R9-R11: one hopping cycle of the VSA monopod, joint vs individual phases, pushes (ch. 5).

The task, :mod:`vsa_jax.tasks.hopper`: one cycle runs lift-off to lift-off, a flight phase
that ends in the touch-down map with the via cost Q1 y_foot^2 + Q2 mu^2 (5.9)-(5.11), then
a stance phase that ends with the periodicity cost (5.10). Phase durations (flight T1 and
stance T_f - T1) are optimised by Algorithm 2.

- R9 ("joint"): both phases in one hybrid problem.
- R10 ("individual"): the flight alone (its via cost as its only end cost), then the
  stance alone from the touch-down state the flight plan reaches, each with its own
  duration optimisation. Both are the cycle problem with the other phase masked out
  (``tasks.hopper.FLIGHT_ONLY``, ``STANCE_ONLY``), so one compiled solver serves R9 and
  R10. The joined plan's cost is the sum of the two phases' costs (the same weights).
- Both plans run as feedback controllers u = u_opt + L (x - x_opt) on the event-based
  simulator (``hopper.simulate``) for up to ``MAX_HOPS`` hops; R11 pushes the joint one.
  L are the periodic gains of the plan repeated with event switching (``vsa_jax.orbit``,
  see Assumptions); the plans' own one-cycle iLQR gains are run as a diagnostic. The
  closed-loop return map at lift-off is iterated to its fixed point and its multipliers
  reported (:func:`vsa_jax.tasks.hopper.return_map_multipliers`).

Why these stiffness weights (``tasks.hopper.R_DIAG``, one choice for all controllers):
in diagnostic runs outside this experiment (``hopper.json`` holds only the chosen weights'
results), lighter weights on the stiffness commands, e.g. (1e-4, 1e-8), made the stance
plan's leg stiffness bang-bang between its bounds (and the hip stiffness sit on its lower
bound), and the periodic-gain controller then fell after the -250 N push. Heavier ones,
e.g. (1e-2, 1e-6), survived the pushes but pinned the hip stiffness at its lower bound
throughout (no hip impedance modulation left) and stretched the stance well beyond the
thesis' timing. With (1e-3, 1e-7) the leg stiffness is on its lower bound only at the two
ends of the stance (21 % of its steps; the hip stiffness is on its lower bound for the
whole stance and 56 % of the flight, ``commands_on_bounds``), the cycle timing is close to
the thesis' and the controller survives both pushes.

Assumptions
-----------
- The lift-off state and the initial guess of ``tasks.hopper`` (thesis: x' = 2.0 m/s,
  theta = -6 deg; the rest from a passive, loss-free run).
- Both the planner and the event-based simulator integrate with RK4 (dt about 1 ms).
- The stance must end at lift-off: r(T_f) = r0 is part of the periodicity cost and
  r'(T_f) >= 0 a one-sided penalty.
- Horizontal position: dynamics and costs are invariant to x, so the x column of the
  optimal gains is zero to round-off; the controller zeroes it explicitly, i.e. x is
  excluded from the feedback (no cycle offset needed).
- Execution rule of the feedback law (``tasks.hopper.EXECUTION_RULE``, the same for every
  controller; ``phase_indexed_policy``): the contact mode the simulator is in (the events,
  not the clock) selects the flight or stance part of the plan, and the step is k =
  floor(tau / dt_part) with tau the time since the last event, clipped to the part (a
  longer phase holds its last reference and gain until the event).
- Gains (``tasks.hopper.GAINS``): the one-cycle iLQR gains are those of *time-based*
  switching with a cycle that ends at T_f; the robot's switches are events and the cycle
  repeats. The gains used are the fixed point of the backward pass around the repeated
  cycle, with the saltation matrices of touch-down and lift-off for the execution rule's
  clock reset (``vsa_jax.orbit.periodic_gains``). Evidence (``vsa-bench hopper``, the
  diagnostic runs ``*_one_cycle_gains``): with the periodic gains the return map's largest
  multiplier is 0.14 and the robot hops on, through both pushes; with the one-cycle gains
  the joint controller hops on as well (100 hops, pushed and unpushed), but its return
  map contracts less (largest multiplier 0.37), and in ``vsa-bench mpc``'s 400 N pushes
  the one-cycle gains fall after every single push. Re-indexing the flight by a predicted
  time to touch-down, or the stance by the leg's compression phase, would be inconsistent
  with the saltation linearisation (whose clock restarts at the event), and such rules
  also recover worse from the pushes.
- R10 with a free flight time (each phase optimised alone, its duration free) does not
  give the thesis' near-joint cost: the flight alone sees only its touch-down cost and
  effort, which keep falling as the flight gets longer, and from that later, lower
  touch-down the stance cannot close the cycle (its duration runs to its 0.2 s bound and
  the cost explodes). The same sequence with the flight time held at the joint plan's T1
  ("individual_fixed_T1") costs a few per cent more than the joint plan (thesis: 1.686 vs
  1.624), and its controller hops on like the joint one instead of falling after 25 hops
  as in the thesis.
- Hops survived = lift-offs before a fall (``hopper.FallLimits`` defaults), at most
  ``MAX_HOPS`` (the run lasts long enough for 20 % more).
- Recovery after the pushes (R11, ``tasks.hopper.push_recovery``): no fall, and the mean
  forward speed over the last three cycles of the run within 10 % of the unpushed run's.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..ilqr import ILQROptions, Solution
from ..joining import join_solutions
from ..models import hopper as hp
from ..problem import HybridProblem
from ..tasks import hopper as ht
from ..timing import TimingOptions, TimingResult, optimise_durations
from . import framework
from .framework import Quantity, saved_solution

NAME = "hopper"
TASK = "vsa_jax.tasks.hopper:cycle"
THESIS = {
    "joint": {"T1": 0.410, "Tf": 0.490, "cost": 1.624, "hops_survived": "runs on"},
    "individual": {"cost": 1.686, "hops_survived": 25},
    "push": {"recovered": True},
}
MAX_HOPS = ht.MAX_HOPS
QUICK_MAX_HOPS = 10  # quick runs (``--quick``, tests): 6 s simulated, both pushes inside
SIM_DT = 1e-3
PLANS = ("joint", "individual", "individual_fixed_T1")


# --------------------------------------------------------------------------------------
# R9, R10: the plans
# --------------------------------------------------------------------------------------


class PhaseSequence(NamedTuple):
    """R10: the flight alone, the stance alone from its touch-down, and the two joined.

    flight, stance: the :class:`~vsa_jax.timing.TimingResult` of each (the cycle problem
    with the other phase masked out). plan: the joined plan in the cycle's layout."""

    flight: TimingResult
    stance: TimingResult
    plan: Solution


@dataclasses.dataclass(frozen=True)
class HopperTimingSettings:
    """Algorithm 2's settings of every plan (defaults: the full run).

    Attributes:
        max_outer: outer iterations on the durations.
        tol: the outer loop's tolerance on the duration step.
        ilqr_max_iter: iLQR iterations per inner solve.
        ilqr_tol: iLQR's stationarity tolerance (``ILQROptions.tol``).
        hessian: how the Newton curvature is taken ("autodiff", or "differences" of the gradient).
        max_step: the largest step on the log duration scale.
    """

    max_outer: int = 30
    tol: float = 1e-4
    ilqr_max_iter: int = 200
    ilqr_tol: float = 1e-7
    hessian: str = "autodiff"
    max_step: float = 0.1


def _weights_record() -> dict:
    return {"R": list(ht.R_DIAG), "Q1": ht.Q1, "Q2": ht.Q2, "Q_Tf": list(ht.Q_TF_DIAG),
            "Q_Tf_index": list(ht.PERIODIC_INDEX), "Q_lo": ht.Q_LO}


def _liftoff_record() -> list:
    return np.asarray(ht.liftoff_state()).tolist()


@dataclasses.dataclass(frozen=True)
class HopperSettings:
    """Discretisation, solver and run settings of R9-R11 (defaults: the full run;
    :func:`settings`).

    Attributes:
        quick: a quick run (fewer hops, only the joint controller's figures, no pushed
            one-cycle-gain run).
        steps: RK4 steps of the flight and the stance.
        integrator: the planner's discretisation, recorded.
        sim_dt: the event-based simulator's step (s), recorded.
        max_hops: the most hops a run counts (its length: :func:`vsa_jax.tasks.hopper.simulation_time`).
        return_map_iterations: iterations of the return map towards its fixed point.
        timing: Algorithm 2's settings (:class:`HopperTimingSettings`).
        execution_rule: how a plan is executed on the simulator, recorded.
        gains: which feedback gains the controllers use, recorded.
        weights: the cost weights of :mod:`vsa_jax.tasks.hopper`, recorded.
        x0: the lift-off state (10,), recorded.
        u_guess: the initial controls (N m, N, N m/rad, N/m), recorded.
        durations_guess: the initial (flight, stance) durations (s), recorded.
        duration_bounds: lower and upper bounds of the durations (s), recorded.
    """

    quick: bool = False
    steps: tuple[int, int] = (410, 80)
    integrator: str = dataclasses.field(default="rk4", init=False)
    sim_dt: float = dataclasses.field(default=SIM_DT, init=False)
    max_hops: int = MAX_HOPS
    return_map_iterations: int = 40
    timing: HopperTimingSettings = HopperTimingSettings()
    execution_rule: str = dataclasses.field(default=ht.EXECUTION_RULE, init=False)
    gains: str = dataclasses.field(default=ht.GAINS, init=False)
    weights: dict = dataclasses.field(default_factory=_weights_record, init=False)
    x0: list = dataclasses.field(default_factory=_liftoff_record, init=False)
    u_guess: tuple[float, ...] = dataclasses.field(default=ht.U_GUESS, init=False)
    durations_guess: tuple[float, float] = dataclasses.field(default=ht.DURATIONS_GUESS, init=False)
    duration_bounds: tuple[tuple[float, float], tuple[float, float]] = dataclasses.field(
        default=(ht.DURATION_MIN, ht.DURATION_MAX), init=False)


def timing_options(s: HopperSettings) -> TimingOptions:
    """Algorithm 2's options of every plan (one options object: one compiled solver)."""
    t = s.timing
    return TimingOptions(max_outer=t.max_outer, max_step=t.max_step, tol=t.tol, hessian=t.hessian,
                         ilqr=ILQROptions(max_iter=t.ilqr_max_iter, tol=t.ilqr_tol))


def _optimise(task, x0, params, durations, fixed, options, progress, desc) -> TimingResult:
    return optimise_durations(task.problem, x0, ht.initial_controls(task.problem), params, durations,
                              duration_min=ht.DURATION_MIN, duration_max=ht.DURATION_MAX, options=options,
                              fixed=fixed, progress=None if progress is None else progress.callback(desc))


def optimise_joint(task, options: TimingOptions, progress=None) -> TimingResult:
    """R9: flight + stance in one problem (``tasks.hopper.cycle``), durations (T1, T_f - T1)
    optimised. progress: a :class:`framework.Progress` to count the outer iterations, or None."""
    return _optimise(task, task.x0, task.params, task.durations, None, options, progress, "R9 outer iterations")


def optimise_in_sequence(task, options: TimingOptions, progress=None, flight_time=None) -> PhaseSequence:
    """R10: the flight alone (stance masked out), then the stance alone (flight masked out)
    from the flight plan's pre-touch-down state, whose masked flight steps hold it and whose
    touch-down map gives the stance its start. flight_time: hold the flight duration at this
    value instead of optimising it."""
    d0 = np.array(task.durations, np.float64)
    if flight_time is not None:
        d0[0] = float(flight_time)
    flight = _optimise(task, task.x0, ht.with_phases(task.params, ht.FLIGHT_ONLY), d0,
                       (flight_time is not None, True), options, progress, "R10 flight outer iterations")
    x_minus = flight.solution.x_pre[0]
    stance = _optimise(task, x_minus, ht.with_phases(task.params, ht.STANCE_ONLY),
                       np.array([flight.durations[0], d0[1]]), (True, False), options, progress,
                       "R10 stance outer iterations")
    parts = [_phase_part(flight.solution, task.problem, 0), _phase_part(stance.solution, task.problem, 1)]
    return PhaseSequence(flight, stance, join_solutions(parts))


def _phase_part(sol: Solution, problem: HybridProblem, j: int) -> Solution:
    """Phase j of a cycle solution as a one-phase Solution for ``join_solutions``: its
    steps, its states from its start to its end (the flight's before the touch-down map)
    and its duration; the cost is the solution's (the masked-out phase costs nothing)."""
    n1, sl = problem.steps[0], problem.phase_slice(j)
    x = jnp.concatenate([sol.x[:n1], sol.x_pre[:1]]) if j == 0 else sol.x[n1:]
    return sol._replace(u=sol.u[sl], gains=sol.gains[sl], feedforward=sol.feedforward[sl], x=x,
                        x_pre=sol.x_pre[:0], durations=sol.durations[j:j + 1])


# --------------------------------------------------------------------------------------
# The closed loop: runs, return maps
# --------------------------------------------------------------------------------------


def controllers(task, plans: dict, gains: dict) -> dict:
    """The periodic-gain controller of every plan, and the one-cycle iLQR-gain controllers
    of the joint and the individual plan (diagnostics)."""
    ctrls = {k: ht.controller(task.problem, plan, gains[k].gains) for k, plan in plans.items()}
    for k in ("joint", "individual"):
        ctrls[f"{k}_one_cycle_gains"] = ht.controller(task.problem, plans[k])
    return ctrls


def simulate_runs(ctrls: dict, task, t_run: float, quick: bool, progress) -> dict:
    """Every controller unpushed, the joint and the individual (T1 fixed) ones with the R11
    pushes (full runs: the joint one-cycle-gain controller too); one compiled simulator."""
    runs = [(k, k, None) for k in ctrls] + [("push", "joint", ht.R11_PUSHES),
                                            ("push_individual_fixed_T1", "individual_fixed_T1", ht.R11_PUSHES)]
    if not quick:
        runs.append(("push_one_cycle_gains", "joint_one_cycle_gains", ht.R11_PUSHES))
    robot = task.params["robot"]
    sims = {}
    for name, ctrl, push in progress.bar(runs, "simulations"):
        sims[name] = jax.block_until_ready(ht.run_controller(ctrls[ctrl], task.x0, robot, t_run, SIM_DT, push))
        progress.write(f"  {name}: {int(sims[name].n_hops)} hops, fallen={bool(sims[name].fallen)}")
    return sims


# --------------------------------------------------------------------------------------
# Summaries, comparison, saved solutions, figures
# --------------------------------------------------------------------------------------


def _plan_summary(plan, sim, status, max_hops, params) -> dict:
    d = np.asarray(plan.durations)
    xpre = plan.x_pre[0]
    return {"T1": float(d[0]), "Tf": float(d.sum()), "cost": float(plan.cost),
            "hops_survived": ht.hops_survived(sim, max_hops), "fallen": bool(sim.fallen),
            "fall_time": float(sim.fall_time), "solver_status": status,
            "periodicity_cost": float(ht.periodicity_cost(plan.x[-1], params)),
            "foot_height_touchdown": float(hp.foot_position(xpre)[1]),
            "mu_touchdown": float(hp.energy_loss_coefficient(xpre, params["robot"]))}


def _bound_fractions(u, problem: HybridProblem) -> dict:
    """Fraction of each phase's steps with each command on a bound (bang-bang check)."""
    u = np.asarray(u)
    atol = 1e-9 * 25000
    at = np.isclose(u, problem.lower, rtol=0, atol=atol) | np.isclose(u, problem.upper, rtol=0, atol=atol)
    return {ph.name: at[problem.phase_slice(j)].mean(axis=0).tolist() for j, ph in enumerate(problem.phases)}


def _plan_summaries(r: dict, s: HopperSettings, task) -> dict:
    """The JSON records of the three plans."""
    mh, sims, floquet, gains = s.max_hops, r["sims"], r["floquet"], r["gains"]
    out = {}
    for name in PLANS:
        status = int(r["joint"].solution.status) if name == "joint" else \
            [int(r[name].flight.solution.status), int(r[name].stance.solution.status)]
        out[name] = {**_plan_summary(r["plans"][name], sims[name], status, mh, task.params),
                     "floquet_max": floquet[name]["multipliers"][0],
                     "periodic_gains_converged": bool(gains[name].converged)}
        if name != "joint":
            out[name].update(cost_flight=float(r[name].flight.cost), cost_stance=float(r[name].stance.cost))
    out["joint"]["one_cycle_gains"] = {"hops_survived": ht.hops_survived(sims["joint_one_cycle_gains"], mh),
                                       "floquet_max": floquet["joint_one_cycle_gains"]["multipliers"][0]}
    out["joint"]["commands_on_bounds"] = _bound_fractions(r["plans"]["joint"].u, task.problem)
    out["individual"]["one_cycle_gains"] = {"hops_survived": ht.hops_survived(sims["individual_one_cycle_gains"], mh)}
    return out


def _push_summary(sims: dict, max_hops: int) -> dict:
    """R11: the pushed joint controller (and the pushed individual (T1 fixed) one)."""
    sp = sims["push"]
    out = {**ht.push_recovery(sims["joint"], sp), "hops_survived": ht.hops_survived(sp, max_hops),
           "fallen": bool(sp.fallen), "fall_time": float(sp.fall_time), "t_final": float(sp.t[-1]),
           "pushes": [list(p) for p in ht.R11_PUSHES]}
    spi = sims["push_individual_fixed_T1"]
    out["individual_fixed_T1"] = {"hops_survived": ht.hops_survived(spi, max_hops), "fallen": bool(spi.fallen)}
    spo = sims.get("push_one_cycle_gains")
    out["one_cycle_gains"] = None if spo is None else {"hops_survived": ht.hops_survived(spo, max_hops),
                                                       "fallen": bool(spo.fallen)}
    return out


def comparison(res: dict) -> tuple[Quantity, ...]:
    """Our numbers next to the thesis' (``THESIS``; None where it gives none)."""
    j, i, f, p = res["joint"], res["individual"], res["individual_fixed_T1"], res["push"]
    tj, ti = THESIS["joint"], THESIS["individual"]
    return (
        Quantity("R9 joint T1", j["T1"], tj["T1"], "s"),
        Quantity("R9 joint T_f", j["Tf"], tj["Tf"], "s"),
        Quantity("R9 joint J", j["cost"], tj["cost"]),
        Quantity("R10 joint hops survived", j["hops_survived"], tj["hops_survived"]),
        Quantity("R10 joint largest |return-map multiplier|", j["floquet_max"]),
        Quantity("R10 joint, one-cycle iLQR gains: hops", j["one_cycle_gains"]["hops_survived"]),
        Quantity("R10 individual T1", i["T1"], None, "s"),
        Quantity("R10 individual T_f", i["Tf"], None, "s"),
        Quantity("R10 individual J", i["cost"], ti["cost"]),
        Quantity("R10 individual hops survived", i["hops_survived"], ti["hops_survived"]),
        Quantity("R10 indiv. (T1 fixed at joint) J", f["cost"], ti["cost"]),
        Quantity("R10 indiv. (T1 fixed at joint) hops", f["hops_survived"], ti["hops_survived"]),
        Quantity("R11 pushes: recovered", p["recovered"], THESIS["push"]["recovered"]),
        Quantity("R11 pushes: hops survived", p["hops_survived"]),
        Quantity("R11 pushes, indiv. (T1 fixed) controller: hops", p["individual_fixed_T1"]["hops_survived"]),
    )


def saved_solutions(r: dict, task) -> dict:
    """Every plan and every phase solve, each replayable on ``tasks.hopper.cycle``: the
    plans with both phases active, each R10 phase with its mask (the stance from the
    flight plan's pre-touch-down state)."""
    kwargs = {"flight_steps": task.problem.steps[0], "stance_steps": task.problem.steps[1]}

    def saved(x0, sol, params):
        return saved_solution(TASK, kwargs, x0, sol, params)

    out = {name: saved(task.x0, r["plans"][name], task.params) for name in PLANS}
    for name in PLANS[1:]:
        seq = r[name]
        out[f"{name}_flight"] = saved(task.x0, seq.flight.solution, ht.with_phases(task.params, ht.FLIGHT_ONLY))
        out[f"{name}_stance"] = saved(seq.flight.solution.x_pre[0], seq.stance.solution,
                                      ht.with_phases(task.params, ht.STANCE_ONLY))
    return out


def _arrays(r: dict) -> dict:
    fields = ("t", "x", "u", "mode", "touchdown_times", "liftoff_times")
    return {"x_pre": {k: p.x_pre for k, p in r["plans"].items()},
            "periodic_gains": {k: g.gains for k, g in r["gains"].items()},
            "one_cycle_gains": {k: p.gains for k, p in r["plans"].items()},
            "simulations": {k: {f: getattr(sim, f) for f in fields} for k, sim in r["sims"].items()}}


def figures(r: dict, task, quick: bool) -> dict:
    """The optimised cycles; every run (quick: the joint controller's, unpushed and pushed)."""
    from ..plotting import hopper as hplot

    out = {f"{NAME}_cycle.png": functools.partial(hplot.plot_cycle, steps=task.problem.steps,
                                                  joint=r["plans"]["joint"], individual=r["plans"]["individual"])}
    for name, sim in r["sims"].items():
        if quick and name not in ("joint", "push"):
            continue
        push = ht.R11_PUSHES if name.startswith("push") else None
        out[f"{NAME}_sim_{name}.png"] = functools.partial(
            hplot.plot_simulation, sim=sim, push=push, title=f"{name} controller on the event-based simulator")
        out[f"{NAME}_sticks_{name}.png"] = functools.partial(hplot.plot_sticks, sim=sim, push=push,
                                                             t_max=min(float(sim.t[-1]), 3.0))
    return out


# --------------------------------------------------------------------------------------
# The experiment
# --------------------------------------------------------------------------------------


def settings(quick: bool, seed: int) -> HopperSettings:
    """The full settings, or the quick ones (a coarser grid, fewer hops; for tests).
    Deterministic: ``seed`` is unused."""
    del seed
    if not quick:
        return HopperSettings()
    # Quick runs take the first Newton curvature from differences of the gradient: the
    # Hessian program through the cycle would be the largest compile of the run.
    timing = HopperTimingSettings(max_outer=8, tol=1e-3, ilqr_max_iter=60, ilqr_tol=1e-5, hessian="differences")
    return HopperSettings(quick=True, steps=(164, 32), max_hops=QUICK_MAX_HOPS, return_map_iterations=10,
                          timing=timing)


def plan_cycles(task, options: TimingOptions, progress) -> tuple[dict, dict]:
    """R9 and R10: (results by name, seconds by name)."""
    r, seconds = {}, {}
    t0 = time.perf_counter()
    with progress.stage("R9: flight and stance in one problem"):
        r["joint"] = optimise_joint(task, options, progress)
    seconds["joint"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    with progress.stage("R10: the flight alone, then the stance alone"):
        r["individual"] = optimise_in_sequence(task, options, progress)
    seconds["individual"] = time.perf_counter() - t0
    with progress.stage("R10: the same, the flight time held at the joint T1"):
        r["individual_fixed_T1"] = optimise_in_sequence(task, options, progress,
                                                        flight_time=r["joint"].durations[0])
    r["plans"] = {"joint": r["joint"].solution, "individual": r["individual"].plan,
                  "individual_fixed_T1": r["individual_fixed_T1"].plan}
    for name, plan in r["plans"].items():
        progress.write(f"  {name}: T1 = {float(plan.durations[0]):.4f} s, "
                       f"T_f = {float(jnp.sum(plan.durations)):.4f} s, J = {float(plan.cost):.5f}")
    return r, seconds


def run_closed_loop(r: dict, s: HopperSettings, task, progress) -> None:
    """Periodic gains, the simulated runs and the return maps of the plans (into ``r``)."""
    with progress.stage("periodic gains"):
        # (the backward pass reads only the bounds handling of the options: the defaults
        # give the same gains and share the compiled program with other users of the task)
        r["gains"] = {k: ht.cycle_gains(task.problem, plan, task.params) for k, plan in r["plans"].items()}
    ctrls = controllers(task, r["plans"], r["gains"])
    cycle_time = float(np.sum(r["joint"].durations))
    with progress.stage("event-based runs"):
        r["sims"] = simulate_runs(ctrls, task, ht.simulation_time(s.max_hops, cycle_time), s.quick, progress)
    keys = ("joint", "individual", "individual_fixed_T1", "joint_one_cycle_gains")
    r["floquet"] = {k: ht.return_map_multipliers(ctrls[k], task.x0, task.params["robot"], cycle_time,
                                                 iterations=s.return_map_iterations, dt=SIM_DT)
                    for k in progress.bar(keys, "return maps at lift-off")}


def compute(s: HopperSettings, progress) -> framework.ExperimentResult:
    """R9-R11. The run's statistics (timing_outer_iterations, return_maps, seconds) are
    its records, which the JSON keeps under "settings"."""
    t_start = time.perf_counter()
    task = ht.cycle(*s.steps)
    options = timing_options(s)
    r, seconds = plan_cycles(task, options, progress)
    run_closed_loop(r, s, task, progress)
    summary = {**_plan_summaries(r, s, task), "push": _push_summary(r["sims"], s.max_hops),
               "max_hops": s.max_hops}
    records = {"timing_outer_iterations": {"joint": r["joint"].outer_iterations,
                                           "flight": r["individual"].flight.outer_iterations,
                                           "stance": r["individual"].stance.outer_iterations},
               "return_maps": r["floquet"], "seconds": {**seconds, "total": time.perf_counter() - t_start}}
    return framework.ExperimentResult(summary, comparison(summary), saved_solutions(r, task), _arrays(r),
                                      figures(r, task, s.quick), records=records)


EXPERIMENT = framework.Experiment(
    name=NAME, settings=settings, compute=compute, thesis=THESIS)


def run(out_dir, quick: bool = False, seed: int = 0) -> dict:
    """R9-R11: print ours vs the thesis, write hopper.json, hopper_solutions.npz and the
    figures to ``out_dir``."""
    return framework.run(EXPERIMENT, out_dir, quick=quick, seed=seed)
