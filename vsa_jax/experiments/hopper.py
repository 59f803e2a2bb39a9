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
  L are the periodic gains of the plan repeated with event switching
  (``vsa_jax.orbit``, see Assumptions); the plans' own one-cycle iLQR gains are run
  as a diagnostic. The closed-loop return map at lift-off is iterated to its fixed
  point and its multipliers reported (``return_map_multipliers``).

Cost weights (the thesis does not state them; the same for every controller):

    running  u' R u,  R = diag(1e-2, 1e-2, 1e-3, 1e-7)   (hip torque, leg force, hip
             stiffness, leg stiffness: 1 N m or 1 N costs as much as 3.2 N m/rad or
             316 N/m, i.e. the stiffness commands are regularised lightly)
    via      Q1 y_foot(T1^-)^2 + Q2 mu(T1^-)^2,  Q1 = 1e4 /m^2, Q2 = 10 s^2/m^2
    terminal (z(T_f) - z0)' Q_Tf (z(T_f) - z0) + Q_lo min(r'(T_f), 0)^2 on
             z = [y, theta, phi, r, x', y', theta', phi'] (all but the horizontal
             position x and the leg rate r', which the lift-off map zeroes),
             Q_Tf = diag(1e3, 1e3, 1e3, 1e3, 1e2, 1e2, 10, 10), Q_lo = 1e2.

  Why these stiffness weights (one choice for all controllers): lighter weights on the
  stiffness commands, e.g. (1e-4, 1e-8), make the stance plan's leg stiffness bang-bang
  between its bounds (and the hip stiffness sit on its lower bound), and the
  periodic-gain controller then falls after the -250 N push. Heavier ones, e.g.
  (1e-2, 1e-6), survive the pushes but pin the hip stiffness at its lower bound
  throughout (no hip impedance modulation left) and stretch the stance well beyond the
  thesis' timing. With (1e-3, 1e-7) the leg stiffness stays inside its bounds except at
  the ends of the stance, the cycle timing is close to the thesis' and the controller
  survives both pushes.

Assumptions
-----------
- Lift-off state (thesis ch. 5: x' = 2.0 m/s, theta = -6 deg; the rest from a
  passive-running guess, i.e. synchronised leg swing and compression): hip at x = 0,
  foot on the ground (y = r0 cos theta), r = r0, r' = 0 (lift-off map), y' = 2.0 m/s
  (a ballistic flight of 2 y'/g = 0.41 s to the mirrored touch-down posture
  theta = +6 deg), body at rest phi = phi' = 0, and the leg rate theta' that the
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
  ``phase_indexed_policy``): the contact mode the simulator is in (the events, not
  the clock) selects the flight or stance part of the plan, and the step is k =
  floor(tau / dt_part) with tau the time since the last event, clipped to the part (a
  longer phase holds its last reference and gain until the event).
- Gains (``GAINS``): the one-cycle iLQR gains are those of *time-based* switching with a
  cycle that ends at T_f; the robot's switches are events and the cycle repeats. The
  gains used are the fixed point of the backward pass around the repeated cycle, with
  the saltation matrices of touch-down and lift-off for the execution rule's clock reset
  (``vsa_jax.orbit.periodic_gains``). Evidence (``vsa-bench hopper``, the diagnostic
  runs): with the one-cycle gains the joint controller falls within a few hops (the
  closed-loop return map has no fixed point to be found), with the periodic gains the
  return map's multipliers lie well inside the unit circle and the robot hops on,
  through both pushes.
  Re-indexing the flight by a predicted time to touch-down, or the stance by the leg's
  compression phase, would be inconsistent with the saltation linearisation (whose
  clock restarts at the event), and such rules also recover worse from the pushes.
- R10 with a free flight time (each phase optimised alone, its duration free) does not
  give the thesis' near-joint cost: the flight alone sees only its touch-down cost and
  effort, which keep falling as the flight gets longer, and from that later, lower
  touch-down the stance cannot close the cycle (its duration runs to its 0.2 s bound
  and the cost explodes). The same sequence with the flight time held at the joint
  plan's T1 ("individual_fixed_T1") costs a few per cent more than the joint plan
  (thesis: 1.686 vs 1.624), and its controller hops on like the joint one instead of
  falling after 25 hops as in the thesis.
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

from .. import io, orbit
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

R_DIAG = (1e-2, 1e-2, 1e-3, 1e-7)
Q1 = 1e4
Q2 = 10.0
Q_TF_DIAG = (1e3, 1e3, 1e3, 1e3, 1e2, 1e2, 10.0, 10.0)
Q_LO = 1e2
PERIODIC_INDEX = (1, 2, 3, 4, 5, 6, 7, 8)
MAX_HOPS = 100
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
                              duration_min=DURATION_MIN, duration_max=DURATION_MAX, options=_timing_options(quick),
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
        duration_min=DURATION_MIN[:1], duration_max=DURATION_MAX[:1], options=opts,
        fixed=None if flight_time is None else (True,),
        progress=_progress_printer(f"{label} flight", verbose))
    x_td = hp.touchdown(flight.solution.x[-1], params["robot"])
    stance = optimise_durations(
        problems.stance, x_td, jnp.broadcast_to(jnp.asarray(U_GUESS), (n2, 4)), params,
        DURATIONS_GUESS[1:], duration_min=DURATION_MIN[1:], duration_max=DURATION_MAX[1:], options=opts,
        progress=_progress_printer(f"{label} stance", verbose))
    return flight, stance, x_td


# --------------------------------------------------------------------------------------
# Feedback controller on the event-based simulator
# --------------------------------------------------------------------------------------


EXECUTION_RULE = ("u = u_opt[k] + L[k] (x - x_opt[k]) with the plan's part of the contact mode the "
                  "simulator is in (the events, not the clock, switch the parts) and k = floor(tau / dt_part), "
                  "tau = time since the last event, clipped to the part; L: periodic gains of the "
                  "event-switched cycle (saltation matrices, clock reset at the events)")
GAINS = ("periodic: the fixed point of the backward pass around the repeated cycle, saltation "
         "matrices at touch-down and lift-off (vsa_jax.orbit.periodic_gains)")


def _touchdown_guard(x, prm):
    return hp.touchdown_guard(x, prm["robot"])


def _liftoff_guard(x, prm):
    return hp.liftoff_guard(x, prm["robot"])


def _liftoff(x, prm):
    return hp.liftoff(x, prm["robot"])


def cycle_gains(problems: CycleProblems, plan, params, options: ILQROptions = ILQROptions()):
    """Periodic gains of a one-cycle plan (in the joint problem's layout) repeated with
    event switching: touch-down at foot height 0, lift-off at r = r0 followed by the
    lift-off map onto the next flight (``vsa_jax.orbit.periodic_gains``, clock reset
    at each event as in the execution rule)."""
    return orbit.periodic_gains(problems.joint, plan, params, (_touchdown_guard, _liftoff_guard), _liftoff,
                                clock_reset=True, options=options)


def stitch(flight_sol, stance_sol):
    """The individual plan (flight, then stance from its touch-down state) in the joint
    problem's layout: a Solution with u (N, 4), x (N + 1, 10) (post-touch-down state at
    the first stance step), x_pre (1, 10), gains, durations (T1, T2); cost = their sum."""
    x_pre = flight_sol.x[-1]
    return stance_sol._replace(
        u=jnp.concatenate([flight_sol.u, stance_sol.u]),
        x=jnp.concatenate([flight_sol.x[:-1], stance_sol.x]),
        x_pre=x_pre[None],
        gains=jnp.concatenate([flight_sol.gains, stance_sol.gains]),
        feedforward=jnp.concatenate([flight_sol.feedforward, stance_sol.feedforward]),
        durations=jnp.concatenate([flight_sol.durations, stance_sol.durations]),
        cost=flight_sol.cost + stance_sol.cost)


def controller_params(u_flight, x_flight, L_flight, T1, u_stance, x_stance, L_stance, T2) -> dict:
    """policy_params of ``phase_indexed_policy`` from the two parts of a plan.

    The x column of the gains is zeroed (module Assumptions).

    Args:
        u_flight: (N_1, 4) flight controls.
        x_flight: (N_1, 10) flight states at the step starts.
        L_flight: (N_1, 4, 10) flight gains.
        T1: flight duration (s).
        u_stance: (N_2, 4) stance controls.
        x_stance: (N_2, 10) stance states at the step starts (the first one is the
            post-touch-down state).
        L_stance: (N_2, 4, 10) stance gains.
        T2: stance duration (s).
    """
    def part(u, x, L, T):
        L = jnp.asarray(L).at[:, :, 0].set(0.0)
        u = jnp.asarray(u)
        return {"u": u, "x": jnp.asarray(x), "L": L, "dt": jnp.asarray(T / u.shape[0], float)}

    return {"flight": part(u_flight, x_flight, L_flight, T1), "stance": part(u_stance, x_stance, L_stance, T2)}


def _part_control(part, x, tau):
    """The part's law at step floor(tau / dt), clipped to the part."""
    n = part["u"].shape[0]
    k = jnp.clip(jnp.floor(tau / part["dt"]).astype(jnp.int32), 0, n - 1)
    return part["u"][k] + part["L"][k] @ (x - part["x"][k])


def phase_indexed_policy(x, mode, tau, policy_params):
    """The execution rule of every controller (``EXECUTION_RULE``): u = u_opt[k] + L[k]
    (x - x_opt[k]) with the plan's part of the simulator's mode and k = floor(tau /
    dt_part), tau the time since the last event, clipped to the part (a static function
    for ``hopper.simulate``)."""
    u_f = _part_control(policy_params["flight"], x, tau)
    u_s = _part_control(policy_params["stance"], x, tau)
    return jnp.where(mode == hp.FLIGHT, u_f, u_s)


def controller(problem: HybridProblem, plan, gains=None) -> dict:
    """policy_params of a plan in the joint layout; gains: (N, 4, 10), default the plan's
    own (one-cycle iLQR) gains."""
    n1 = problem.steps[0]
    L = plan.gains if gains is None else gains
    d = np.asarray(plan.durations)
    return controller_params(plan.u[:n1], plan.x[:n1], L[:n1], d[0], plan.u[n1:], plan.x[n1:-1], L[n1:], d[1])


def run_controller(ctrl: dict, x0, robot, t_final, dt=1e-3, push=None):
    """Run a controller (``phase_indexed_policy``) on the event-based simulator from
    the lift-off state x0."""
    return hp.simulate(phase_indexed_policy, x0, robot, t_final, dt, push, mode0=hp.FLIGHT,
                       policy_params=ctrl, max_events=2 * MAX_HOPS * 2 + 16)


# the lift-off section of the return map: y, theta, phi, x', y', theta', phi' (r = r0 and
# r' = 0 after the lift-off map, x does not matter)
SECTION_INDEX = (1, 2, 3, 5, 6, 7, 8)


def _first_liftoff(ctrl, x, robot, t_final, dt):
    sim = hp.simulate(phase_indexed_policy, x, robot, t_final, dt, None, mode0=hp.FLIGHT,
                      policy_params=ctrl, max_events=4)
    return sim.liftoff_states[0]


_first_liftoffs = jax.jit(jax.vmap(_first_liftoff, in_axes=(None, 0, None, None, None)), static_argnums=(3, 4))


def return_map_multipliers(ctrl, x_start, robot, cycle_time, iterations=40, eps=1e-5, dt=1e-3):
    """Stability of the closed-loop hopping cycle: the return map P (lift-off state ->
    next lift-off state, on the event-based simulator, x excluded) is iterated from
    x_start to its fixed point, where its Jacobian is taken by central differences
    (step eps) on ``SECTION_INDEX``.

    Returns a dict: multipliers (sorted |eigenvalues|, descending; the orbit is
    asymptotically stable when all are < 1), fixed_point (10,), residual |P(x*) - x*|_inf
    (NaN entries: the robot fell during the iteration: no stable orbit near x_start).
    """
    t_final = float(np.ceil(1.5 * float(cycle_time) / dt) * dt)  # rounded: one compiled program
    x = jnp.asarray(x_start)
    for _ in range(iterations):
        x_next = _first_liftoffs(ctrl, x[None], robot, t_final, dt)[0]
        if not bool(jnp.all(jnp.isfinite(x_next))):
            nan = float("nan")
            return {"multipliers": [nan], "fixed_point": [nan] * 10, "residual": nan}
        x = x_next.at[0].set(0.0)
    idx = np.asarray(SECTION_INDEX)
    basis = jnp.zeros((idx.size, 10)).at[np.arange(idx.size), idx].set(eps)
    pts = jnp.concatenate([x[None], x + basis, x - basis])
    out = np.asarray(_first_liftoffs(ctrl, pts, robot, t_final, dt))
    jac = (out[1:1 + idx.size][:, idx] - out[1 + idx.size:][:, idx]).T / (2 * eps)
    ok = np.all(np.isfinite(jac))
    mult = np.sort(np.abs(np.linalg.eigvals(jac)))[::-1] if ok else np.full(1, np.nan)
    return {"multipliers": mult.tolist(), "fixed_point": np.asarray(x).tolist(),
            "residual": float(np.max(np.abs(out[0][idx] - np.asarray(x)[idx])))}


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


def _summary(plan, sim, status, max_hops, params):
    d = np.asarray(plan.durations)
    xpre = plan.x_pre[0]
    return {"T1": float(d[0]), "Tf": float(d.sum()), "cost": float(plan.cost),
            "hops_survived": hops_survived(sim, max_hops), "fallen": bool(sim.fallen),
            "fall_time": float(sim.fall_time), "solver_status": status,
            "periodicity_cost": float(periodicity_cost(plan.x[-1], params)),
            "foot_height_touchdown": float(hp.foot_position(xpre)[1]),
            "mu_touchdown": float(hp.energy_loss_coefficient(xpre, params["robot"]))}


def _bound_fractions(u, problem: HybridProblem):
    """Fraction of each phase's steps with each command on a bound (bang-bang check)."""
    u = np.asarray(u)
    atol = 1e-9 * 25000
    at = np.isclose(u, problem.lower, rtol=0, atol=atol) | np.isclose(u, problem.upper, rtol=0, atol=atol)
    return {ph.name: at[problem.phase_slice(j)].mean(axis=0).tolist() for j, ph in enumerate(problem.phases)}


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
    opts = _timing_options(quick).ilqr

    print("R9: joint flight + stance optimisation", flush=True)
    t0 = time.perf_counter()
    joint = optimise_joint(problems, params, quick)
    t_joint = time.perf_counter() - t0
    print("R10: individual phases in sequence", flush=True)
    t0 = time.perf_counter()
    ind_f, ind_s, _ = optimise_individual(problems, params, quick)
    t_ind = time.perf_counter() - t0
    jd = np.asarray(joint.durations)
    print("R10 diagnostic: individual phases with the flight time held at the joint T1", flush=True)
    fix_f, fix_s, _ = optimise_individual(problems, params, quick, flight_time=jd[0])

    plans = {"joint": joint.solution, "individual": stitch(ind_f.solution, ind_s.solution),
             "individual_fixed_T1": stitch(fix_f.solution, fix_s.solution)}
    gains = {k: cycle_gains(problems, plan, params, opts) for k, plan in plans.items()}
    for k, g in gains.items():
        print(f"  periodic gains, {k}: {int(g.cycles)} backward passes, converged={bool(g.converged)}", flush=True)
    ctrls = {k: controller(problems.joint, plan, gains[k].gains) for k, plan in plans.items()}
    # diagnostics: the plans' own one-cycle iLQR gains (time-based switching)
    ctrls["joint_one_cycle_gains"] = controller(problems.joint, plans["joint"])
    ctrls["individual_one_cycle_gains"] = controller(problems.joint, plans["individual"])
    t_run = simulation_time(max_hops, jd.sum())
    runs = [(k, k, None) for k in ctrls] + [("push", "joint", hp.SPEC_PUSHES),
                                            ("push_individual_fixed_T1", "individual_fixed_T1", hp.SPEC_PUSHES)]
    if not quick:
        runs.append(("push_one_cycle_gains", "joint_one_cycle_gains", hp.SPEC_PUSHES))
    sims = {}
    for name, ctrl, push in progress(runs, "hopper simulations"):
        t0 = time.perf_counter()
        sims[name] = jax.block_until_ready(run_controller(ctrls[ctrl], x0, robot, t_run, sim_dt, push))
        print(f"  simulated {name}: {int(sims[name].n_hops)} hops, fallen={bool(sims[name].fallen)} "
              f"({time.perf_counter() - t0:.1f} s)", flush=True)
    print("return maps at lift-off (closed-loop fixed point and multipliers)", flush=True)
    floquet = {k: return_map_multipliers(ctrls[k], x0, robot, jd.sum(), iterations=10 if quick else 40)
               for k in ("joint", "individual", "individual_fixed_T1", "joint_one_cycle_gains")}

    def summary(name, status):
        out = _summary(plans[name], sims[name], status, max_hops, params)
        out["floquet_max"] = floquet[name]["multipliers"][0]
        out["periodic_gains_converged"] = bool(gains[name].converged)
        return out

    joint_res = summary("joint", int(joint.solution.status))
    joint_res["one_cycle_gains"] = {"hops_survived": hops_survived(sims["joint_one_cycle_gains"], max_hops),
                                    "floquet_max": floquet["joint_one_cycle_gains"]["multipliers"][0]}
    joint_res["commands_on_bounds"] = _bound_fractions(plans["joint"].u, problems.joint)
    ind_res = summary("individual", [int(ind_f.solution.status), int(ind_s.solution.status)])
    ind_res["cost_flight"], ind_res["cost_stance"] = float(ind_f.cost), float(ind_s.cost)
    ind_res["one_cycle_gains"] = {"hops_survived": hops_survived(sims["individual_one_cycle_gains"], max_hops)}
    fix_res = summary("individual_fixed_T1", [int(fix_f.solution.status), int(fix_s.solution.status)])
    fix_res["cost_flight"], fix_res["cost_stance"] = float(fix_f.cost), float(fix_s.cost)

    sj, sp = sims["joint"], sims["push"]
    v_base, v_push = cycle_speeds(sj), cycle_speeds(sp)
    v_ref = float(np.mean(v_base[:3])) if v_base.size else float("nan")
    v_end = float(np.mean(v_push[-3:])) if v_push.size >= 3 else float("nan")
    recovered = (not bool(sp.fallen)) and bool(np.isfinite(v_end)) and abs(v_end - v_ref) <= 0.1 * abs(v_ref)
    push_res = {"recovered": bool(recovered), "hops_survived": hops_survived(sp, max_hops), "fallen": bool(sp.fallen),
                "fall_time": float(sp.fall_time), "t_final": float(sp.t[-1]), "speed_unpushed": v_ref,
                "speed_end": v_end, "pushes": [list(p) for p in hp.SPEC_PUSHES]}
    spi = sims["push_individual_fixed_T1"]
    push_res["individual_fixed_T1"] = {"hops_survived": hops_survived(spi, max_hops), "fallen": bool(spi.fallen)}
    spo = sims.get("push_one_cycle_gains")
    push_res["one_cycle_gains"] = None if spo is None else {
        "hops_survived": hops_survived(spo, max_hops), "fallen": bool(spo.fallen)}

    settings = {
        "quick": quick, "steps": list(steps), "integrator": "rk4", "sim_dt": sim_dt,
        "execution_rule": EXECUTION_RULE, "gains": GAINS,
        "weights": {"R": list(R_DIAG), "Q1": Q1, "Q2": Q2, "Q_Tf": list(Q_TF_DIAG),
                    "Q_Tf_index": list(PERIODIC_INDEX), "Q_lo": Q_LO},
        "x0": np.asarray(x0).tolist(), "u_guess": list(U_GUESS), "durations_guess": list(DURATIONS_GUESS),
        "duration_bounds": [list(DURATION_MIN), list(DURATION_MAX)],
        "timing_outer_iterations": {"joint": joint.outer_iterations, "flight": ind_f.outer_iterations,
                                    "stance": ind_s.outer_iterations},
        "return_maps": floquet,
        "seconds": {"joint": t_joint, "individual": t_ind, "total": time.perf_counter() - t_start},
    }
    result = {"joint": joint_res, "individual": ind_res, "individual_fixed_T1": fix_res, "push": push_res,
              "max_hops": max_hops, "settings": settings, "thesis": THESIS}

    rows = [
        ("joint T1 (s)", joint_res["T1"], 0.410, relative_gap(joint_res["T1"], 0.410)),
        ("joint T_f (s)", joint_res["Tf"], 0.490, relative_gap(joint_res["Tf"], 0.490)),
        ("joint J", joint_res["cost"], 1.624, relative_gap(joint_res["cost"], 1.624)),
        ("joint hops survived", joint_res["hops_survived"], f"runs on ({max_hops})", None),
        ("joint largest |Floquet multiplier|", joint_res["floquet_max"], None, None),
        ("joint, one-cycle iLQR gains: hops", joint_res["one_cycle_gains"]["hops_survived"], None, None),
        ("individual T1 (s)", ind_res["T1"], None, None),
        ("individual T_f (s)", ind_res["Tf"], None, None),
        ("individual J", ind_res["cost"], 1.686, relative_gap(ind_res["cost"], 1.686)),
        ("individual hops survived", ind_res["hops_survived"], 25, None),
        ("indiv. (T1 fixed at joint) J", fix_res["cost"], 1.686, relative_gap(fix_res["cost"], 1.686)),
        ("indiv. (T1 fixed at joint) hops", fix_res["hops_survived"], 25, None),
        ("pushes: recovered", recovered, True, None),
        ("pushes: hops survived", push_res["hops_survived"], None, None),
        ("pushes, indiv. (T1 fixed) controller: hops", push_res["individual_fixed_T1"]["hops_survived"], None, None),
    ]
    print(comparison_table(rows, header=("quantity", "ours", "thesis", "rel. gap")), flush=True)

    write_json(out_dir, "hopper", result)
    io.save_arrays(out_dir / "hopper_solutions.npz",
                   **{f"{k}_{f}": np.asarray(getattr(plan, f)) for k, plan in plans.items()
                      for f in ("u", "x", "x_pre", "durations")},
                   **{f"{k}_periodic_gains": np.asarray(g.gains) for k, g in gains.items()},
                   joint_one_cycle_gains=np.asarray(plans["joint"].gains), x0=np.asarray(x0),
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
