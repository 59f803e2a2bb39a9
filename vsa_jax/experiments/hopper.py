"""R9-R11: one hopping cycle of the VSA monopod, joint vs individual phases, pushes (ch. 5).

One cycle runs lift-off to lift-off: a flight phase (``hopper.flight_dynamics``) that ends
in the touch-down map with the via cost Q1 y_foot^2 + Q2 mu^2 (5.9)-(5.11), then a stance
phase (``hopper.stance_dynamics``) that ends with the periodicity cost (5.10). Both phase
durations (flight T1 and stance T_f - T1) are optimised by Algorithm 2.

- R9 ("joint"): both phases in one hybrid problem.
- R10 ("individual"): the flight phase alone (its via cost as terminal cost), then the
  stance phase alone from the touch-down state the flight plan reaches, each with its own
  duration optimisation. Its cost is the sum of the two phases' costs (the same weights).
- Both plans run as feedback controllers u = u_opt + L (x - x_opt) on the event-based
  simulator (``hopper.simulate``) for up to ``MAX_HOPS`` hops; R11 pushes the joint one.

Cost weights (the thesis does not state them; the same for every controller):

    running  u' R u,  R = diag(1e-2, 1e-2, 1e-4, 1e-8)   (hip torque, leg force, hip
             stiffness, leg stiffness: about 1 N m or 10 N costs as much as 10 N m/rad or
             1000 N/m, i.e. the stiffness commands are regularised lightly)
    via      Q1 y_foot(T1^-)^2 + Q2 mu(T1^-)^2,  Q1 = 1e4 /m^2, Q2 = 10 s^2/m^2
    terminal (z(T_f) - z0)' Q_Tf (z(T_f) - z0) + Q_lo min(r'(T_f), 0)^2 on
             z = [y, theta, phi, r, x', y', theta', phi'] (all but the horizontal
             position x and the leg rate r', which the lift-off map zeroes),
             Q_Tf = diag(1e3, 1e3, 1e3, 1e3, 1e2, 1e2, 10, 10), Q_lo = 1e2.

Assumptions
-----------
- Lift-off state (SPEC 3.3: x' = 2.0 m/s, theta = -6 deg, the rest a passive-running
  guess): hip at x = 0, foot on the ground (y = r0 cos theta), r = r0, r' = 0 (lift-off
  map), y' = 2.0 m/s (a ballistic flight of 2 y'/g = 0.41 s to the mirrored touch-down
  posture theta = +6 deg), body at rest phi = phi' = 0, and the leg rate theta' that the
  stance kinematics give for that hip velocity at lift-off (about -2.54 rad/s): at the
  mirrored touch-down the same rate makes mu = 0, so a passive, loss-free run (leg and
  hip springs, no torques) is the guess. Initial controls: u = [0, 0, 13, 17000], the
  hip stiffness of a 0.41 s leg-body oscillation and the leg stiffness of a 0.08 s
  stance.
- Both the planner and the event-based simulator integrate with RK4 (dt about 1 ms).
- The stance must end at lift-off: r(T_f) = r0 is part of the periodicity cost and
  r'(T_f) >= 0 a one-sided penalty.
- Horizontal position: dynamics and costs are invariant to x, so the x column of the
  optimal gains is zero to round-off; the controller zeroes it explicitly, i.e. x is
  excluded from the feedback (no cycle offset needed).
- Execution rule of the feedback law (``EXECUTION_RULE``, the same for every controller;
  :func:`progress_indexed_policy`): the contact mode the simulator is in (the events,
  not the clock) selects the flight or stance part of the plan. Flight is indexed by
  its phase progress s = tau / (tau + t_go), tau = time since lift-off, t_go = the
  ballistic time until the hip falls to the plan's touch-down hip height y_td (from
  y, y' alone: t_go = (y' + sqrt(y'^2 + 2 g max(y - y_td, 0))) / g), step
  k = floor(s N_flight): on the plan s equals tau / T1 (the time-indexed law), and a
  flight that a push makes longer or shorter is stretched to its predicted length
  instead of running off the end of the plan (the leg-placement part of the plan is
  applied when the robot is actually about to land). Stance is indexed by its compression
  phase psi = atan2((r0 - r) / d, -r' / v) (0 at touch-down, pi/2 at the deepest
  compression, pi at lift-off; d, v the plan's deepest compression and largest |r'|):
  k = the last plan step whose (monotone) psi is <= the robot's, so the stiffness
  schedule follows the leg's actual compression, and a long stance holds the last
  reference and gains until the lift-off event (``STANCE_INDEXING = "time"``: by the
  time since the actual touch-down instead, clipped). On the plan both equal the
  time-indexed law up to the step grid. Evidence (finite-difference lift-off return
  map, 1e-3 perturbations, of the joint plan): the largest Floquet multiplier was 3.9
  (time-indexed) and 1.1 (this rule) for one plan, 16.4 and 10.6 for a practically
  identical one (durations within 3e-6 s, cost within 1e-5): the unstable mode is the
  lift-off vertical speed (d y'_next / d y' = -16) and barely depends on the feedback
  (most commands of the plan sit on their bounds, so their gains are zero or saturate);
  the execution rule cannot stabilise such a plan. The plain time-indexed law
  (:func:`phase_indexed_policy`: both parts by the time since the last event, clipped)
  is kept as a diagnostic ("push_time_indexed" in the JSON).
- Hops survived = lift-offs before a fall (``hopper.FallLimits`` defaults), at most
  ``MAX_HOPS`` (the run lasts long enough for 20 % more).
- Recovery after the pushes (R11): no fall, and the mean forward speed over the last
  three cycles of the run within 10 % of the unpushed run's.
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..ilqr import ILQROptions
from ..integrators import rk4
from ..models import hopper as hp
from ..problem import HybridProblem, Phase
from ..timing import TimingOptions, optimise_durations
from .common import comparison_table, progress, relative_gap, write_json

THESIS = {
    "joint": {"T1": 0.410, "Tf": 0.490, "cost": 1.624, "hops_survived": "runs on (100)"},
    "individual": {"cost": 1.686, "hops_survived": 25},
    "push": {"recovered": True},
}

R_DIAG = (1e-2, 1e-2, 1e-4, 1e-8)
Q1 = 1e4
Q2 = 10.0
Q_TF_DIAG = (1e3, 1e3, 1e3, 1e3, 1e2, 1e2, 10.0, 10.0)
Q_LO = 1e2
PERIODIC_INDEX = (1, 2, 3, 4, 5, 6, 7, 8)
MAX_HOPS = 100
STANCE_INDEXING = "phase"  # "phase" (compression phase) or "time" (since touch-down)
QUICK_MAX_HOPS = 10  # quick runs (``--quick``, tests): 6 s simulated, both pushes inside

LIFTOFF_SPEED = 2.0
LIFTOFF_ANGLE = -np.deg2rad(6.0)
LIFTOFF_VERTICAL_SPEED = 2.0
U_GUESS = (0.0, 0.0, 13.0, 17000.0)
DURATIONS_GUESS = (0.41, 0.08)
DURATION_MIN = (0.25, 0.03)
DURATION_MAX = (0.60, 0.20)


# --------------------------------------------------------------------------------------
# The one-cycle problem (5.9)-(5.11)
# --------------------------------------------------------------------------------------


def liftoff_state(params: hp.HopperParams = hp.HopperParams(), x_d=LIFTOFF_SPEED,
                  theta=LIFTOFF_ANGLE, y_d=LIFTOFF_VERTICAL_SPEED, stance_time=DURATIONS_GUESS[1]):
    """The lift-off state x0 (10,) of the cycle (module Assumptions).

    theta' solves the stance kinematics x' = -r' sin theta - r theta' cos theta,
    y' = r' cos theta - r theta' sin theta for the given hip velocity at r = r0. phi'
    is the body rate of a torque-free cycle whose body angle returns: in flight
    (T1 = 2 y'/g) the leg swings from theta to -theta and the angular momentum
    J_l theta' + J_b phi' about the hip is conserved; in stance (``stance_time``) the
    body keeps its rate. That gives
    phi' = J_l (-2 theta - theta' T1) / (J_b (T1 + stance_time)).
    """
    s, c, r = np.sin(theta), np.cos(theta), params.r0
    theta_d = -(x_d * c + y_d * s) / r
    t1 = 2.0 * y_d / params.g
    phi_d = params.J_l * (-2.0 * theta - theta_d * t1) / (params.J_b * (t1 + stance_time))
    return jnp.array([0.0, r * c, theta, 0.0, r, x_d, y_d, theta_d, phi_d, 0.0])


def _weights(prm):
    return prm["weights"]


def running_cost(x, u, prm):
    """u' R u (N^2 m^2 / s etc.; integrated over time)."""
    del x
    return u @ (_weights(prm)["R"] * u)


def touchdown_cost(x, prm):
    """Q1 y_foot(T1^-)^2 + Q2 mu(T1^-)^2 (5.9), (5.11)."""
    w = _weights(prm)
    p = prm["robot"]
    return w["Q1"] * hp.foot_position(x)[1] ** 2 + w["Q2"] * hp.energy_loss_coefficient(x, p) ** 2


def periodicity_cost(x, prm):
    """(z(T_f) - z0)' Q_Tf (z(T_f) - z0) + Q_lo min(r'(T_f), 0)^2 (5.10), z without the
    horizontal position and the leg rate (module docstring)."""
    w = _weights(prm)
    idx = jnp.asarray(PERIODIC_INDEX)
    e = x[idx] - prm["x0"][idx]
    return e @ (w["Q_Tf"] * e) + w["Q_lo"] * jnp.minimum(x[9], 0.0) ** 2


def default_params(x0=None, robot: hp.HopperParams = hp.HopperParams()) -> dict:
    """The parameter pytree of the hopper problems (traced)."""
    return {
        "robot": robot,
        "x0": liftoff_state(robot) if x0 is None else jnp.asarray(x0, float),
        "weights": {
            "R": jnp.asarray(R_DIAG),
            "Q1": jnp.asarray(Q1),
            "Q2": jnp.asarray(Q2),
            "Q_Tf": jnp.asarray(Q_TF_DIAG),
            "Q_lo": jnp.asarray(Q_LO),
        },
    }


def _flight(x, u, prm):
    return hp.flight_dynamics(x, u, prm["robot"])


def _stance(x, u, prm):
    return hp.stance_dynamics(x, u, prm["robot"])


def _touchdown(x, prm):
    return hp.touchdown(x, prm["robot"])


def _zero(x, prm):
    return jnp.zeros((), x.dtype)


def flight_phase(num_steps: int, *, last: bool = False) -> Phase:
    """Flight with the touch-down via cost and map; ``last``: the phase alone (R10), its
    via cost kept and no transition (the solver adds it at the end)."""
    return Phase(_flight, num_steps, running_cost, hp.U_MIN, hp.U_MAX, touchdown_cost,
                 None if last else _touchdown, "flight")


def stance_phase(num_steps: int) -> Phase:
    return Phase(_stance, num_steps, running_cost, hp.U_MIN, hp.U_MAX, None, None, "stance")


class CycleProblems:
    """The three problems of the experiment, built once (they are identity-hashed)."""

    def __init__(self, steps: tuple[int, int]):
        self.steps = tuple(int(n) for n in steps)
        self.joint = HybridProblem((flight_phase(steps[0]), stance_phase(steps[1])),
                                   periodicity_cost, hp.STATE_DIM, hp.CONTROL_DIM, integrator=rk4)
        self.flight = HybridProblem((flight_phase(steps[0], last=True),), _zero,
                                    hp.STATE_DIM, hp.CONTROL_DIM, integrator=rk4)
        self.stance = HybridProblem((stance_phase(steps[1]),), periodicity_cost,
                                    hp.STATE_DIM, hp.CONTROL_DIM, integrator=rk4)


def _timing_options(quick: bool) -> TimingOptions:
    ilqr = ILQROptions(max_iter=60 if quick else 200, tol=1e-6 if quick else 1e-8)
    return TimingOptions(max_outer=8 if quick else 30, max_step=0.1, tol=1e-3 if quick else 1e-4,
                         ilqr=ilqr)


def _progress_printer(label: str, enabled: bool):
    def report(k, durations, cost):
        if enabled:
            d = ", ".join(f"{v:.4f}" for v in durations)
            print(f"  [{label}] outer {k:2d}: durations ({d}) s, J = {cost:.5f}", flush=True)
    return report


def optimise_joint(problems: CycleProblems, params, quick=False, verbose=True):
    """R9: flight + stance in one problem, durations (T1, T_f - T1) optimised."""
    n = sum(problems.steps)
    u0 = jnp.broadcast_to(jnp.asarray(U_GUESS), (n, 4))
    return optimise_durations(problems.joint, params["x0"], u0, params, DURATIONS_GUESS,
                              DURATION_MIN, DURATION_MAX, _timing_options(quick),
                              progress=_progress_printer("joint", verbose))


def optimise_individual(problems: CycleProblems, params, quick=False, verbose=True, flight_time=None):
    """R10: flight alone, then stance alone from the touch-down state of the flight plan.

    flight_time: hold the flight duration at this value instead of optimising it (the
    diagnostic variant at the joint plan's T1). Returns (flight TimingResult, stance
    TimingResult, touch-down state x^+)."""
    opts = _timing_options(quick)
    n1, n2 = problems.steps
    label = "individual" if flight_time is None else "individual, fixed T1"
    flight = optimise_durations(
        problems.flight, params["x0"], jnp.broadcast_to(jnp.asarray(U_GUESS), (n1, 4)), params,
        DURATIONS_GUESS[:1] if flight_time is None else (float(flight_time),),
        DURATION_MIN[:1], DURATION_MAX[:1], opts, fixed=None if flight_time is None else (True,),
        progress=_progress_printer(f"{label} flight", verbose))
    x_td = hp.touchdown(flight.solution.x[-1], params["robot"])
    stance = optimise_durations(
        problems.stance, x_td, jnp.broadcast_to(jnp.asarray(U_GUESS), (n2, 4)), params,
        DURATIONS_GUESS[1:], DURATION_MIN[1:], DURATION_MAX[1:], opts,
        progress=_progress_printer(f"{label} stance", verbose))
    return flight, stance, x_td


# --------------------------------------------------------------------------------------
# Feedback controller on the event-based simulator
# --------------------------------------------------------------------------------------


EXECUTION_RULE = ("flight: plan step floor(N1 tau / (tau + t_go)), tau = time since lift-off, "
                  "t_go = ballistic time until the hip reaches the plan's touch-down height; "
                  "stance: the plan step of the leg's compression phase atan2((r0 - r)/d, -r'/v) "
                  "(last reference and gains held until lift-off); the contact events, not "
                  "the clock, switch the parts")


def controller_params(u_flight, x_flight, L_flight, T1, u_stance, x_stance, L_stance, T2,
                      y_touchdown=None, g: float = hp.HopperParams().g) -> dict:
    """policy_params of :func:`progress_indexed_policy` / :func:`phase_indexed_policy`
    from the two parts of a plan.

    u_*: (N_j, 4) controls, x_*: (N_j, 10) states at the step starts (the stance part
    starts at the post-touch-down state), L_*: (N_j, 4, 10) gains, T1/T2: durations (s),
    y_touchdown: the plan's hip height at touch-down (m; default the last flight step
    start's), g: gravity of the progress prediction. The x column of the gains is zeroed
    (module Assumptions).
    """
    def part(u, x, L, T):
        L = jnp.asarray(L).at[:, :, 0].set(0.0)
        u = jnp.asarray(u)
        return {"u": u, "x": jnp.asarray(x), "L": L, "dt": jnp.asarray(T / u.shape[0], float)}

    y_td = jnp.asarray(x_flight)[-1, 1] if y_touchdown is None else y_touchdown
    stance = part(u_stance, x_stance, L_stance, T2)
    xs = jnp.asarray(x_stance)
    scale = (jnp.maximum(jnp.max(hp.HopperParams().r0 - xs[:, 4]), 1e-6),
             jnp.maximum(jnp.max(jnp.abs(xs[:, 9])), 1e-6))
    stance["psi_scale"] = jnp.stack(scale)
    # the plan's compression phase at its step starts, made monotone (a lookup table)
    stance["psi"] = jax.lax.cummax(jax.vmap(lambda z: stance_phase_angle(z, stance["psi_scale"]))(xs))
    return {"flight": part(u_flight, x_flight, L_flight, T1),
            "stance": stance,
            "y_td": jnp.asarray(y_td, float), "g": jnp.asarray(g, float)}


def _part_control_at(part, x, s):
    """The part's law at step floor(s), clipped to the part."""
    n = part["u"].shape[0]
    k = jnp.clip(jnp.floor(s).astype(jnp.int32), 0, n - 1)
    return part["u"][k] + part["L"][k] @ (x - part["x"][k])


def _part_control(part, x, tau):
    return _part_control_at(part, x, tau / part["dt"])


def flight_time_to_go(x, y_td, g):
    """Ballistic time (s) until the hip height y falls to y_td: (y' + sqrt(y'^2 + 2 g
    max(y - y_td, 0))) / g (0 once below and falling)."""
    y, yd = x[1], x[6]
    return jnp.maximum(yd + jnp.sqrt(yd**2 + 2.0 * g * jnp.maximum(y - y_td, 0.0)), 0.0) / g


def flight_progress(x, tau, policy_params):
    """Phase progress s = tau / (tau + t_go) in [0, 1] of the flight (module Assumptions)."""
    t_go = flight_time_to_go(x, policy_params["y_td"], policy_params["g"])
    return jnp.clip(tau / jnp.maximum(tau + t_go, 1e-9), 0.0, 1.0)


def stance_phase_angle(x, scale, r0: float = hp.HopperParams().r0):
    """Compression phase psi = atan2((r0 - r) / d, -r' / v) of the stance leg: 0 at
    touch-down (r = r0, r' < 0), pi/2 at the deepest compression, pi at lift-off;
    scale = (d, v): the plan's deepest compression and largest |r'|."""
    return jnp.arctan2((r0 - x[4]) / scale[0], -x[9] / scale[1])


def progress_indexed_policy(x, mode, tau, policy_params):
    """The execution rule of both controllers (``EXECUTION_RULE``, module Assumptions):
    u = u_opt[k] + L[k] (x - x_opt[k]); in flight k = floor(s N_flight) with the phase
    progress s = :func:`flight_progress`, in stance k = floor(tau / dt_stance) from the
    actual touch-down, both clipped to their part (a static function for
    ``hopper.simulate``)."""
    f = policy_params["flight"]
    u_f = _part_control_at(f, x, flight_progress(x, tau, policy_params) * f["u"].shape[0])
    st = policy_params["stance"]
    if STANCE_INDEXING == "phase":
        psi = stance_phase_angle(x, st["psi_scale"])
        u_s = _part_control_at(st, x, jnp.searchsorted(st["psi"], psi, side="right") - 1)
    else:
        u_s = _part_control(st, x, tau)
    return jnp.where(mode == hp.FLIGHT, u_f, u_s)


def phase_indexed_policy(x, mode, tau, policy_params):
    """The plain time-indexed law (diagnostic): u = u_opt[k] + L[k] (x - x_opt[k]) with
    the plan's part for the simulator's mode and k = floor(tau / dt_part) clipped to the
    part (a static function for ``hopper.simulate``)."""
    u_f = _part_control(policy_params["flight"], x, tau)
    u_s = _part_control(policy_params["stance"], x, tau)
    return jnp.where(mode == hp.FLIGHT, u_f, u_s)


def joint_controller(problem: HybridProblem, solution) -> dict:
    n1 = problem.steps[0]
    d = np.asarray(solution.durations)
    return controller_params(solution.u[:n1], solution.x[:n1], solution.gains[:n1], d[0],
                             solution.u[n1:], solution.x[n1:-1], solution.gains[n1:], d[1],
                             y_touchdown=solution.x_pre[0, 1])


def individual_controller(flight_sol, stance_sol) -> dict:
    return controller_params(flight_sol.u, flight_sol.x[:-1], flight_sol.gains,
                             float(flight_sol.durations[0]), stance_sol.u, stance_sol.x[:-1],
                             stance_sol.gains, float(stance_sol.durations[0]),
                             y_touchdown=flight_sol.x[-1, 1])


def run_controller(ctrl: dict, x0, robot, t_final, dt=1e-3, push=None, policy=None):
    """Run a controller on the event-based simulator; policy: the execution rule
    (default :func:`progress_indexed_policy`, the rule of every controller here)."""
    return hp.simulate(progress_indexed_policy if policy is None else policy, x0, robot, t_final,
                       dt, push, mode0=hp.FLIGHT, policy_params=ctrl, max_events=2 * MAX_HOPS * 2 + 16)


def simulation_time(max_hops: int, cycle_time: float) -> float:
    """Length of every simulated run (s): 20 % more than max_hops cycles of the joint
    plan, rounded up to whole seconds so that all runs share one compiled simulator."""
    return float(np.ceil(1.2 * max_hops * float(cycle_time)))


def hops_survived(sim, max_hops: int = MAX_HOPS) -> int:
    """Lift-offs before the fall (or the end of the run), at most ``max_hops``."""
    return min(int(sim.n_hops), int(max_hops))


def cycle_speeds(sim) -> np.ndarray:
    """Mean forward speed of each completed cycle (lift-off to lift-off), m/s."""
    lo = np.asarray(sim.liftoff_times)
    lo = np.concatenate([[0.0], lo[np.isfinite(lo)]])
    t, xs = np.asarray(sim.t), np.asarray(sim.x)
    out = []
    for a, b in zip(lo[:-1], lo[1:]):
        ia, ib = np.searchsorted(t, a), np.searchsorted(t, b)
        if ib > ia:
            out.append((xs[ib, 0] - xs[ia, 0]) / (t[ib] - t[ia]))
    return np.asarray(out)


# --------------------------------------------------------------------------------------
# The experiment
# --------------------------------------------------------------------------------------


def _summary(T1, T2, cost, sim, status, max_hops):
    return {"T1": float(T1), "Tf": float(T1 + T2), "cost": float(cost),
            "hops_survived": hops_survived(sim, max_hops), "fallen": bool(sim.fallen),
            "fall_time": float(sim.fall_time), "solver_status": status}


def run(out_dir, quick: bool = False, seed: int = 0) -> dict:
    """Run R9-R11; print the table, write hopper.json, hopper_solutions.npz and figures."""
    del seed  # deterministic: no random initialisation
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    steps = (164, 32) if quick else (410, 80)
    max_hops = QUICK_MAX_HOPS if quick else MAX_HOPS
    sim_dt = 1e-3
    problems = CycleProblems(steps)
    params = default_params()
    robot = params["robot"]
    x0 = params["x0"]

    print("R9: joint flight + stance optimisation", flush=True)
    t0 = time.perf_counter()
    joint = optimise_joint(problems, params, quick)
    t_joint = time.perf_counter() - t0
    print("R10: individual phases in sequence", flush=True)
    t0 = time.perf_counter()
    ind_f, ind_s, x_td_ind = optimise_individual(problems, params, quick)
    t_ind = time.perf_counter() - t0

    jd = np.asarray(joint.durations)
    print("R10 diagnostic: individual phases with the flight time held at the joint T1", flush=True)
    fix_f, fix_s, _ = optimise_individual(problems, params, quick, flight_time=jd[0])
    i1, i2 = float(ind_f.durations[0]), float(ind_s.durations[0])
    ctrl_joint = joint_controller(problems.joint, joint.solution)
    ctrl_ind = individual_controller(ind_f.solution, ind_s.solution)
    t_run = simulation_time(max_hops, jd.sum())

    sims = {}
    ctrl_fix = individual_controller(fix_f.solution, fix_s.solution)
    runs = [("joint", ctrl_joint, None), ("individual", ctrl_ind, None),
            ("individual_fixed_T1", ctrl_fix, None),
            ("push", ctrl_joint, hp.SPEC_PUSHES)]
    if not quick:  # the diagnostic needs its own compiled simulator (another policy)
        runs.append(("push_time_indexed", ctrl_joint, hp.SPEC_PUSHES))
    for name, ctrl, push in progress(runs, "hopper simulations"):
        t0 = time.perf_counter()
        policy = phase_indexed_policy if name.endswith("time_indexed") else None
        sims[name] = jax.block_until_ready(run_controller(ctrl, x0, robot, t_run, sim_dt, push, policy))
        print(f"  simulated {name}: {int(sims[name].n_hops)} hops, fallen={bool(sims[name].fallen)} "
              f"({time.perf_counter() - t0:.1f} s)", flush=True)

    sj, si, sp = sims["joint"], sims["individual"], sims["push"]
    joint_res = _summary(jd[0], jd[1], joint.cost, sj, int(joint.solution.status), max_hops)
    ind_cost = float(ind_f.cost) + float(ind_s.cost)
    ind_res = _summary(i1, i2, ind_cost, si, [int(ind_f.solution.status), int(ind_s.solution.status)], max_hops)
    ind_res["cost_flight"], ind_res["cost_stance"] = float(ind_f.cost), float(ind_s.cost)
    fix_res = _summary(float(fix_f.durations[0]), float(fix_s.durations[0]),
                       float(fix_f.cost) + float(fix_s.cost), sims["individual_fixed_T1"],
                       [int(fix_f.solution.status), int(fix_s.solution.status)], max_hops)
    fix_res["cost_flight"], fix_res["cost_stance"] = float(fix_f.cost), float(fix_s.cost)
    fix_res["periodicity_cost"] = float(periodicity_cost(fix_s.solution.x[-1], params))
    # the individual plan's state at the end of its cycle, for comparison with the joint one
    ind_res["periodicity_cost"] = float(periodicity_cost(ind_s.solution.x[-1], params))
    joint_res["periodicity_cost"] = float(periodicity_cost(joint.solution.x[-1], params))
    xpre = joint.solution.x_pre[0]
    joint_res["foot_height_touchdown"] = float(hp.foot_position(xpre)[1])
    joint_res["mu_touchdown"] = float(hp.energy_loss_coefficient(xpre, robot))
    xf_ind = ind_f.solution.x[-1]
    ind_res["foot_height_touchdown"] = float(hp.foot_position(xf_ind)[1])
    ind_res["mu_touchdown"] = float(hp.energy_loss_coefficient(xf_ind, robot))

    v_base = cycle_speeds(sj)
    v_push = cycle_speeds(sp)
    v_ref = float(np.mean(v_base[:3])) if v_base.size else float("nan")
    v_end = float(np.mean(v_push[-3:])) if v_push.size >= 3 else float("nan")
    recovered = (not bool(sp.fallen)) and bool(np.isfinite(v_end)) and abs(v_end - v_ref) <= 0.1 * abs(v_ref)
    push_res = {"recovered": bool(recovered), "hops_survived": int(sp.n_hops), "fallen": bool(sp.fallen),
                "t_final": float(sp.t[-1]), "speed_unpushed": v_ref, "speed_end": v_end,
                "pushes": [list(p) for p in hp.SPEC_PUSHES]}
    spt = sims.get("push_time_indexed")
    v_pt = cycle_speeds(spt) if spt is not None else np.zeros(0)
    push_res["time_indexed"] = None if spt is None else {
        "hops_survived": int(spt.n_hops), "fallen": bool(spt.fallen), "fall_time": float(spt.fall_time),
        "speed_end": float(np.mean(v_pt[-3:])) if v_pt.size >= 3 else float("nan")}
    push_res["fall_time"] = float(sp.fall_time)

    settings = {
        "quick": quick, "steps": list(steps), "integrator": "rk4", "sim_dt": sim_dt,
        "execution_rule": EXECUTION_RULE, "stance_indexing": STANCE_INDEXING,
        "weights": {"R": list(R_DIAG), "Q1": Q1, "Q2": Q2, "Q_Tf": list(Q_TF_DIAG),
                    "Q_Tf_index": list(PERIODIC_INDEX), "Q_lo": Q_LO},
        "x0": np.asarray(x0).tolist(), "u_guess": list(U_GUESS), "durations_guess": list(DURATIONS_GUESS),
        "duration_bounds": [list(DURATION_MIN), list(DURATION_MAX)],
        "timing_outer_iterations": {"joint": joint.outer_iterations, "flight": ind_f.outer_iterations,
                                    "stance": ind_s.outer_iterations},
        "seconds": {"joint": t_joint, "individual": t_ind, "total": time.perf_counter() - t_start},
    }
    result = {"joint": joint_res, "individual": ind_res, "individual_fixed_T1": fix_res, "push": push_res, "max_hops": max_hops,
              "settings": settings, "thesis": THESIS}

    rows = [
        ("joint T1 (s)", joint_res["T1"], 0.410, relative_gap(joint_res["T1"], 0.410)),
        ("joint T_f (s)", joint_res["Tf"], 0.490, relative_gap(joint_res["Tf"], 0.490)),
        ("joint J", joint_res["cost"], 1.624, relative_gap(joint_res["cost"], 1.624)),
        ("joint hops survived", joint_res["hops_survived"], f"runs on ({max_hops})", None),
        ("individual T1 (s)", ind_res["T1"], None, None),
        ("individual T_f (s)", ind_res["Tf"], None, None),
        ("individual J", ind_cost, 1.686, relative_gap(ind_cost, 1.686)),
        ("individual hops survived", ind_res["hops_survived"], 25, None),
        ("indiv. (T1 fixed at joint) T_f (s)", fix_res["Tf"], None, None),
        ("indiv. (T1 fixed at joint) J", fix_res["cost"], 1.686, relative_gap(fix_res["cost"], 1.686)),
        ("indiv. (T1 fixed at joint) hops", fix_res["hops_survived"], 25, None),
        ("pushes: recovered", recovered, True, None),
        ("pushes: hops survived", push_res["hops_survived"], None, None),
        ("pushes, time-indexed law: hops",
         None if spt is None else push_res["time_indexed"]["hops_survived"], None, None),
    ]
    print(comparison_table(rows, header=("quantity", "ours", "thesis", "rel. gap")), flush=True)

    write_json(out_dir, "hopper", result)
    np.savez(out_dir / "hopper_solutions.npz",
             joint_u=joint.solution.u, joint_x=joint.solution.x, joint_gains=joint.solution.gains,
             joint_durations=jd, joint_x_pre=joint.solution.x_pre,
             ind_flight_u=ind_f.solution.u, ind_flight_x=ind_f.solution.x,
             ind_flight_gains=ind_f.solution.gains, ind_stance_u=ind_s.solution.u,
             ind_stance_x=ind_s.solution.x, ind_stance_gains=ind_s.solution.gains,
             ind_durations=np.array([i1, i2]), x0=np.asarray(x0),
             **{f"sim_{k}_{f}": np.asarray(getattr(s, f)) for k, s in sims.items()
                for f in ("t", "x", "u", "mode", "touchdown_times", "liftoff_times")})

    from ..plotting import hopper as hplot

    hplot.plot_cycle(out_dir / "hopper_cycle.png", problems.joint, joint.solution, robot,
                     ind=(ind_f.solution, ind_s.solution))
    for name, sim in sims.items():
        if quick and name not in ("joint", "push"):
            continue  # quick runs: the figures of the joint controller only
        push = hp.SPEC_PUSHES if name.startswith("push") else None
        hplot.plot_simulation(out_dir / f"hopper_sim_{name}.png", sim, robot, push=push,
                              title=f"{name} controller on the event-based simulator")
        hplot.plot_sticks(out_dir / f"hopper_sticks_{name}.png", sim, robot, push=push,
                          t_max=min(float(sim.t[-1]), 3.0))
    settings["seconds"]["total"] = time.perf_counter() - t_start
    write_json(out_dir, "hopper", result)
    return result
