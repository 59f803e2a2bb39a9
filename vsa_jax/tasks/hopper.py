"""The hopper's task (thesis ch. 5): one hopping cycle as a hybrid problem, and the feedback
controllers that run a cycle plan on the event-based simulator (``models.hopper.simulate``).

One cycle runs lift-off to lift-off: a flight phase (``hopper.flight_dynamics``, (5.1))
that ends in the touch-down map (5.7)-(5.8) with the via cost (5.9), (5.11), then a stance
phase (``hopper.stance_dynamics``, (5.2)) that ends with the periodicity cost (5.10).

Cost weights (the thesis does not state them; the same for every controller):

    running  u' R u,  R = diag(1e-2, 1e-2, 1e-3, 1e-7)   (hip torque, leg force, hip
             stiffness, leg stiffness: 1 N m or 1 N costs as much as 3.2 N m/rad or
             316 N/m, i.e. the stiffness commands are regularised lightly)
    via      Q1 y_foot(T1^-)^2 + Q2 mu(T1^-)^2,  Q1 = 1e4 /m^2, Q2 = 10 s^2/m^2
    terminal (z(T_f) - z0)' Q_Tf (z(T_f) - z0) + Q_lo min(r'(T_f), 0)^2 on
             z = [y, theta, phi, r, x', y', theta', phi'] (all but the horizontal
             position x and the leg rate r', which the lift-off map zeroes),
             Q_Tf = diag(1e3, 1e3, 1e3, 1e3, 1e2, 1e2, 10, 10), Q_lo = 1e2.

One problem, :func:`cycle`, serves the joint cycle (R9) and each phase alone (R10): the
parameter ``"active"`` masks a phase out. An inactive phase keeps the state where it is
(its dynamics are multiplied by 0), costs nothing (its via or terminal cost is multiplied
by 0) and its controls are pulled to ``"u_hold"`` by (u - u_hold)' R (u - u_hold), which
keeps the control Hessian of its steps positive and is exactly zero along a solution (the
held controls never move: their gradient is zero). So

- the flight alone, active = (1, 0): the flight's running and touch-down cost; the stance
  steps hold the touch-down state;
- the stance alone, active = (0, 1), from the flight plan's pre-touch-down state x^-: the
  flight steps hold x^-, the touch-down map gives the stance its start state exactly, and
  the cost is the stance's running and periodicity cost.

Parameters pytree (all traced, so every mask and start state shares one compiled solver):

    {"robot":   HopperParams,
     "x0":      (10,) the lift-off state the periodicity cost returns to,
     "weights": {"R": (4,), "Q1", "Q2", "Q_Tf": (8,), "Q_lo"},
     "active":  (2,) 1 for the phases optimised, 0 for a phase masked out,
     "u_hold":  (4,) the controls of a masked phase}

Lift-off state (thesis ch. 5: x' = 2.0 m/s, theta = -6 deg; the rest from a passive-running
guess, i.e. synchronised leg swing and compression): hip at x = 0, foot on the ground
(y = r0 cos theta), r = r0, r' = 0 (lift-off map), y' = 2.0 m/s (a ballistic flight of
2 y'/g = 0.41 s to the mirrored touch-down posture theta = +6 deg), and the leg and body
rates of :func:`liftoff_state`: a passive, loss-free run (leg and hip springs, no torques)
is the guess. Initial controls ``U_GUESS`` = [0, 0, 13, 17000]: the hip stiffness of a
0.41 s leg-body oscillation and the leg stiffness of a 0.08 s stance.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .. import io, mpc, orbit
from ..arraytypes import Array, ArrayLike
from ..ilqr import ILQROptions, Solution, feedback_law
from ..integrators import rk4
from ..models import hopper as hp
from ..problem import HybridProblem, Phase
from . import Task

R_DIAG = (1e-2, 1e-2, 1e-3, 1e-7)
Q1 = 1e4
Q2 = 10.0
Q_TF_DIAG = (1e3, 1e3, 1e3, 1e3, 1e2, 1e2, 10.0, 10.0)
Q_LO = 1e2
PERIODIC_INDEX = (1, 2, 3, 4, 5, 6, 7, 8)

LIFTOFF_SPEED = 2.0
LIFTOFF_ANGLE = -np.deg2rad(6.0)
LIFTOFF_VERTICAL_SPEED = 2.0
U_GUESS = (0.0, 0.0, 13.0, 17000.0)
#: Nominal (flight, stance) durations (s), where temporal optimisation starts, and its bounds.
DURATIONS_GUESS = (0.41, 0.08)
DURATION_MIN = (0.25, 0.03)
DURATION_MAX = (0.60, 0.20)

#: Phase masks of ``params["active"]``: the cycle, the flight alone, the stance alone.
BOTH_PHASES = (1.0, 1.0)
FLIGHT_ONLY = (1.0, 0.0)
STANCE_ONLY = (0.0, 1.0)

#: The pushes of R11 (thesis ch. 5) as (t_start, duration, force) rows (s, s, N):
#: +150 N at 1.0 s and -250 N at 2.0 s, 0.05 s each.
R11_PUSHES = ((1.0, 0.05, 150.0), (2.0, 0.05, -250.0))
#: The longest run counted (hops): a controller that hops this often "runs on".
MAX_HOPS = 100

# The robot's parameter type sits in the tasks' params, so saved solutions hold it.
io.register(hp.HopperParams)


# --------------------------------------------------------------------------------------
# The one-cycle problem (5.9)-(5.11)
# --------------------------------------------------------------------------------------


def liftoff_state(params: hp.HopperParams = hp.HopperParams(), x_d: float = LIFTOFF_SPEED,
                  theta: float = LIFTOFF_ANGLE, y_d: float = LIFTOFF_VERTICAL_SPEED,
                  stance_time: float = DURATIONS_GUESS[1]) -> Array:
    """The lift-off state x0 (10,) of the cycle (module docstring).

    theta' solves the stance kinematics x' = -r' sin theta - r theta' cos theta,
    y' = r' cos theta - r theta' sin theta for the given hip velocity at r = r0 (at the
    mirrored touch-down the same rate makes mu = 0). phi' is the body rate of a
    torque-free cycle whose body angle returns: in flight (T1 = 2 y'/g) the leg swings
    from theta to -theta and the angular momentum J_l theta' + J_b phi' about the hip is
    conserved; in stance (``stance_time``) the body keeps its rate. That gives
    phi' = J_l (-2 theta - theta' T1) / (J_b (T1 + stance_time)).
    """
    s, c, r = np.sin(theta), np.cos(theta), params.r0
    theta_d = -(x_d * c + y_d * s) / r
    t1 = 2.0 * y_d / params.g
    phi_d = params.J_l * (-2.0 * theta - theta_d * t1) / (params.J_b * (t1 + stance_time))
    return jnp.array([0.0, r * c, theta, 0.0, r, x_d, y_d, theta_d, phi_d, 0.0])


def cycle_params(x0: ArrayLike | None = None, robot: hp.HopperParams = hp.HopperParams(),
                 active: ArrayLike = BOTH_PHASES) -> dict:
    """The parameter pytree of :func:`cycle` (module docstring); x0 defaults to
    :func:`liftoff_state`."""
    return {
        "robot": robot,
        "x0": liftoff_state(robot) if x0 is None else jnp.asarray(x0, float),
        "weights": {"R": jnp.asarray(R_DIAG), "Q1": jnp.asarray(Q1), "Q2": jnp.asarray(Q2),
                    "Q_Tf": jnp.asarray(Q_TF_DIAG), "Q_lo": jnp.asarray(Q_LO)},
        "active": jnp.asarray(active, float),
        "u_hold": jnp.asarray(U_GUESS),
    }


def with_phases(params: dict, active: ArrayLike) -> dict:
    """``params`` with the phase mask ``active`` (``BOTH_PHASES``, ``FLIGHT_ONLY``, ...)."""
    return {**params, "active": jnp.asarray(active, float)}


def effort(u: ArrayLike, prm: dict) -> ArrayLike:
    """u' R u (the running cost of an active phase; integrated over time)."""
    return u @ (prm["weights"]["R"] * u)


def touchdown_cost(x: ArrayLike, prm: dict) -> Array:
    """Q1 y_foot(T1^-)^2 + Q2 mu(T1^-)^2 (5.9), (5.11)."""
    w = prm["weights"]
    return w["Q1"] * hp.foot_position(x)[1] ** 2 + w["Q2"] * hp.energy_loss_coefficient(x, prm["robot"]) ** 2


def periodicity_cost(x: ArrayLike, prm: dict) -> Array:
    """(z(T_f) - z0)' Q_Tf (z(T_f) - z0) + Q_lo min(r'(T_f), 0)^2 (5.10), z without the
    horizontal position and the leg rate (module docstring)."""
    w = prm["weights"]
    idx = jnp.asarray(PERIODIC_INDEX)
    e = x[idx] - prm["x0"][idx]
    return e @ (w["Q_Tf"] * e) + w["Q_lo"] * jnp.minimum(x[9], 0.0) ** 2


def _masked_running_cost(j: int):
    def running(x, u, prm):
        a = prm["active"][j]
        held = u - prm["u_hold"]
        return a * effort(u, prm) + (1.0 - a) * effort(held, prm)

    return running


def flight_phase(num_steps: int) -> Phase:
    """Phase 0: flight, the touch-down via cost and map (masked by ``active[0]``)."""

    def dynamics(x, u, prm):
        return prm["active"][0] * hp.flight_dynamics(x, u, prm["robot"])

    def via(x, prm):
        return prm["active"][0] * touchdown_cost(x, prm)

    def transition(x, prm):
        return hp.touchdown(x, prm["robot"])

    return Phase(dynamics, num_steps, _masked_running_cost(0), hp.U_MIN, hp.U_MAX, via, transition, "flight")


def stance_phase(num_steps: int) -> Phase:
    """Phase 1: stance (masked by ``active[1]``); the periodicity cost is the terminal cost."""

    def dynamics(x, u, prm):
        return prm["active"][1] * hp.stance_dynamics(x, u, prm["robot"])

    return Phase(dynamics, num_steps, _masked_running_cost(1), hp.U_MIN, hp.U_MAX, None, None, "stance")


def _terminal_cost(x, prm):
    return prm["active"][1] * periodicity_cost(x, prm)


def cycle(flight_steps: int, stance_steps: int) -> Task:
    """The one-cycle problem (flight, stance; RK4), built once per step counts, with the
    lift-off state, :func:`cycle_params` (both phases active) and ``DURATIONS_GUESS``."""
    return _cycle(int(flight_steps), int(stance_steps))


# Cached on the canonical positional arguments: the same structure, however it is asked
# for (by keyword when a saved solution is replayed), is one problem and one compiled solver.
@functools.cache
def _cycle(flight_steps: int, stance_steps: int) -> Task:
    problem = HybridProblem((flight_phase(flight_steps), stance_phase(stance_steps)), _terminal_cost,
                            hp.STATE_DIM, hp.CONTROL_DIM, integrator=rk4)
    params = cycle_params()
    return Task(problem, params["x0"], params, jnp.asarray(DURATIONS_GUESS))


def initial_controls(problem: HybridProblem) -> Array:
    """(N, 4): ``U_GUESS`` at every step."""
    return jnp.broadcast_to(jnp.asarray(U_GUESS), (problem.num_steps, hp.CONTROL_DIM))


# --------------------------------------------------------------------------------------
# Feedback controllers on the event-based simulator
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


def cycle_gains(problem: HybridProblem, plan: Solution, params: dict, *,
                options: ILQROptions = ILQROptions()) -> orbit.PeriodicGains:
    """Periodic gains (``orbit.PeriodicGains``) of a one-cycle plan of :func:`cycle`'s
    ``problem`` (params with both phases active) repeated with event switching:
    touch-down at foot height 0, lift-off at r = r0 followed by the lift-off map onto the
    next flight, clock reset at each event as in the execution rule."""
    return orbit.periodic_gains(problem, plan, params, (_touchdown_guard, _liftoff_guard), _liftoff,
                                clock_reset=True, options=options)


def controller_params(u_flight: ArrayLike, x_flight: ArrayLike, L_flight: ArrayLike, T1: float,
                      u_stance: ArrayLike, x_stance: ArrayLike, L_stance: ArrayLike, T2: float) -> dict:
    """policy_params of ``phase_indexed_policy`` from the two parts of a plan.

    Dynamics and costs are invariant to the horizontal position x, so the x column of
    the optimal gains is zero to round-off; it is zeroed here (x is left out of the
    feedback, no cycle offset needed).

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
    """The part's law at step floor(tau / dt), clipped to the part (a longer phase holds
    its last reference and gain until the event): ``vsa_jax.ilqr.feedback_law`` without
    bounds (the simulator clips the command to the robot's)."""
    n = part["u"].shape[0]
    k = jnp.clip(jnp.floor(tau / part["dt"]).astype(jnp.int32), 0, n - 1)
    return feedback_law(part["u"][k], part["L"][k], x, part["x"][k], -jnp.inf, jnp.inf)


def phase_indexed_policy(x: ArrayLike, mode: ArrayLike, tau: ArrayLike, policy_params: dict) -> Array:
    """The execution rule of every controller (``EXECUTION_RULE``): u = u_opt[k] + L[k]
    (x - x_opt[k]) with the plan's part of the simulator's mode and k = floor(tau /
    dt_part), tau the time since the last event, clipped to the part (a static function
    for ``hopper.simulate``, which clips u to the robot's bounds)."""
    u_f = _part_control(policy_params["flight"], x, tau)
    u_s = _part_control(policy_params["stance"], x, tau)
    return jnp.where(mode == hp.FLIGHT, u_f, u_s)


def controller(problem: HybridProblem, plan: Solution, gains: ArrayLike | None = None) -> dict:
    """policy_params of a plan of :func:`cycle`'s ``problem``; gains: (N, 4, 10), default
    the plan's own (one-cycle iLQR) gains."""
    n1 = problem.steps[0]
    L = plan.gains if gains is None else gains
    d = np.asarray(plan.durations)
    return controller_params(plan.u[:n1], plan.x[:n1], L[:n1], d[0], plan.u[n1:], plan.x[n1:-1], L[n1:], d[1])


def run_controller(ctrl: dict, x0: ArrayLike, robot: hp.HopperParams, t_final: float, dt: float = 1e-3,
                   push: ArrayLike | None = None) -> hp.HopperSimulation:
    """Run a controller (``phase_indexed_policy``) on the event-based simulator from the
    lift-off state x0 (room for the events of ``MAX_HOPS`` hops and more)."""
    return hp.simulate(phase_indexed_policy, x0, robot, t_final, dt, push, mode0=hp.FLIGHT,
                       policy_params=ctrl, max_events=2 * MAX_HOPS * 2 + 16)


#: The lift-off section of the return map: y, theta, phi, x', y', theta', phi' (r = r0 and
#: r' = 0 after the lift-off map, x does not matter).
SECTION_INDEX = (1, 2, 3, 5, 6, 7, 8)


def _first_liftoff(ctrl, x, robot, t_final, dt):
    sim = hp.simulate(phase_indexed_policy, x, robot, t_final, dt, None, mode0=hp.FLIGHT,
                      policy_params=ctrl, max_events=4)
    return np.asarray(sim.liftoff_states[0])


def return_map_multipliers(ctrl: dict, x_start: ArrayLike, robot: hp.HopperParams, cycle_time: float,
                           iterations: int = 40, eps: float = 1e-5, dt: float = 1e-3) -> dict:
    """Stability of the closed-loop hopping cycle of a controller (``phase_indexed_policy``
    with policy_params ``ctrl``): the return map P (lift-off state -> next lift-off state,
    on the event-based simulator with steps of ``dt`` s, x excluded) is iterated
    ``iterations`` times from the lift-off state x_start (10,) towards its fixed point,
    where its Jacobian is taken by central differences (step eps) on ``SECTION_INDEX``.
    cycle_time: the plan's cycle duration (s); each map runs for 1.5 of it.

    Returns a dict: multipliers (sorted |eigenvalues|, descending; the orbit is
    asymptotically stable when all are < 1), fixed_point (10,), residual |P(x*) - x*|_inf
    (NaN entries: the robot fell during the iteration: no stable orbit near x_start).
    """
    t_final = float(np.ceil(1.5 * float(cycle_time) / dt) * dt)  # rounded: one compiled program
    x = np.asarray(x_start, np.float64)
    for _ in range(iterations):
        x_next = _first_liftoff(ctrl, x, robot, t_final, dt)
        if not np.all(np.isfinite(x_next)):
            nan = float("nan")
            return {"multipliers": [nan], "fixed_point": [nan] * 10, "residual": nan}
        x = x_next.copy()
        x[0] = 0.0
    idx = np.asarray(SECTION_INDEX)
    images = [_first_liftoff(ctrl, x + sign * eps * np.eye(10)[i], robot, t_final, dt)
              for sign in (1.0, -1.0) for i in idx]
    plus, minus = np.stack(images[:idx.size]), np.stack(images[idx.size:])
    jac = (plus[:, idx] - minus[:, idx]).T / (2 * eps)
    mult = np.sort(np.abs(np.linalg.eigvals(jac)))[::-1] if np.all(np.isfinite(jac)) else np.full(1, np.nan)
    residual = np.max(np.abs(_first_liftoff(ctrl, x, robot, t_final, dt)[idx] - x[idx]))
    return {"multipliers": mult.tolist(), "fixed_point": x.tolist(), "residual": float(residual)}


# --------------------------------------------------------------------------------------
# What a run achieved
# --------------------------------------------------------------------------------------


def simulation_time(max_hops: int, cycle_time: float) -> float:
    """Length of a simulated run (s): 20 % more than max_hops cycles of cycle_time,
    rounded up to whole seconds so that all runs share one compiled simulator."""
    return float(np.ceil(1.2 * max_hops * float(cycle_time)))


def hops_survived(sim: hp.HopperSimulation, max_hops: int = MAX_HOPS) -> int:
    """Lift-offs before a fall (``hopper.FallLimits`` defaults) or the end of the run, at
    most ``max_hops``."""
    return min(int(sim.n_hops), int(max_hops))


def cycle_speeds(sim: hp.HopperSimulation) -> np.ndarray:
    """Mean forward speed of each completed cycle (lift-off to lift-off), m/s."""
    lo = np.asarray(sim.liftoff_times)
    lo = np.concatenate([[0.0], lo[np.isfinite(lo)]])
    t, xs = np.asarray(sim.t), np.asarray(sim.x)
    ia, ib = np.searchsorted(t, lo[:-1]), np.searchsorted(t, lo[1:])
    done = ib > ia
    return (xs[ib[done], 0] - xs[ia[done], 0]) / (t[ib[done]] - t[ia[done]])


def mode_cycle_speeds(t: ArrayLike, x: ArrayLike, mode: ArrayLike) -> np.ndarray:
    """Mean forward speed (m/s) of each cycle between consecutive lift-offs of a run
    sampled on a grid: t (S,) times (s), x (S, 10) states, mode (S,) contact modes (a
    lift-off is a sample in flight after one in stance; the run starts at a lift-off)."""
    t, x, mode = np.asarray(t), np.asarray(x), np.asarray(mode)
    lo = np.flatnonzero((mode[:-1] == hp.STANCE) & (mode[1:] == hp.FLIGHT)) + 1
    lo = np.concatenate([[0], lo])
    return np.asarray([(x[b, 0] - x[a, 0]) / (t[b] - t[a]) for a, b in zip(lo[:-1], lo[1:]) if b > a])


#: R11: a pushed run has recovered when its final speed is within this fraction of the reference.
RECOVERY_SPEED_TOLERANCE = 0.1


def recovered(fallen: bool, speeds: np.ndarray, reference_speed: float) -> tuple[bool, float]:
    """R11's criterion on a run's cycle speeds (m/s): (recovered, v_end), recovered = the
    run did not fall and v_end, its mean forward speed over its last three cycles, is
    within :data:`RECOVERY_SPEED_TOLERANCE` of ``reference_speed``."""
    v_end = float(np.mean(speeds[-3:])) if speeds.size >= 3 else float("nan")
    ok = (not bool(fallen)) and bool(np.isfinite(v_end)) and (
        abs(v_end - reference_speed) <= RECOVERY_SPEED_TOLERANCE * abs(reference_speed))
    return bool(ok), v_end


def push_recovery(unpushed: hp.HopperSimulation, pushed: hp.HopperSimulation) -> dict:
    """R11's criterion (:func:`recovered`) for a pushed run, against the unpushed run's
    mean speed over its first three cycles."""
    v_base = cycle_speeds(unpushed)
    v_ref = float(np.mean(v_base[:3])) if v_base.size else float("nan")
    ok, v_end = recovered(pushed.fallen, cycle_speeds(pushed), v_ref)
    return {"recovered": ok, "speed_unpushed": v_ref, "speed_end": v_end}


# --------------------------------------------------------------------------------------
# Receding-horizon control (``vsa_jax.mpc``): the cycle with a cost-to-go, the plant
# --------------------------------------------------------------------------------------


def cost_to_go_terminal_cost(x: ArrayLike, prm: dict) -> Array:
    """The periodicity cost (5.10) plus the cost-to-go of the cycles that follow,
    1/2 (x - x_end)' P (x - x_end), with P (10, 10) and x_end (10,) from ``prm`` (e.g.
    P = Xi' S0 Xi of the periodic Riccati solution, Xi the lift-off saltation matrix, x_end
    the nominal end of the cycle; P = 0: the cycle problem's own terminal cost)."""
    e = x - prm["x_end"]
    return periodicity_cost(x, prm) + 0.5 * e @ prm["P"] @ e


@functools.cache
def cost_to_go_problem(steps: tuple[int, int]) -> HybridProblem:
    """The cycle problem of :func:`cycle` (flight, stance; RK4) with the terminal cost
    :func:`cost_to_go_terminal_cost`: a receding-horizon window of the periodic hopping
    task (``vsa_jax.mpc``); steps: (flight, stance) step counts. Built once per steps."""
    return HybridProblem((flight_phase(steps[0]), stance_phase(steps[1])), cost_to_go_terminal_cost,
                         hp.STATE_DIM, hp.CONTROL_DIM, integrator=rk4)


def cost_to_go_params(P: ArrayLike | None = None, x_end: ArrayLike | None = None) -> dict:
    """:func:`cycle_params` with the cost-to-go of :func:`cost_to_go_terminal_cost`:
    P (10, 10), x_end (10,) (None: zeros, no cost-to-go)."""
    return dict(cycle_params(), P=np.zeros((10, 10)) if P is None else np.asarray(P, np.float64),
                x_end=np.zeros(10) if x_end is None else np.asarray(x_end, np.float64))


class PlantState(NamedTuple):
    """The hopper plant between MPC segments: state x (10,), contact mode, absolute phase
    (0 = the first flight, odd = stance), time in it (s), absolute time (s), lift-offs so
    far, fall flag and fall time (s, NaN while standing)."""

    x: Array
    mode: Array
    phase: Array
    elapsed: Array
    t: Array
    hops: Array
    fallen: Array
    fall_time: Array


def plant_state(x: ArrayLike, mode: int = hp.FLIGHT, phase: int = 0, elapsed: float = 0.0, t: float = 0.0,
                hops: int = 0, fallen: bool = False, fall_time: float = np.nan) -> PlantState:
    """A :class:`PlantState` with fixed dtypes (the start state and every segment's
    result then share one compiled segment)."""
    f64, i32 = jnp.float64, jnp.int32
    return PlantState(jnp.asarray(x, f64), jnp.asarray(mode, i32), jnp.asarray(phase, i32),
                      jnp.asarray(elapsed, f64), jnp.asarray(t, f64), jnp.asarray(hops, i32),
                      jnp.asarray(fallen, bool), jnp.asarray(fall_time, f64))


@functools.cache
def segment_policy(problem: HybridProblem) -> Callable:
    """The simulator's policy (x, mode, tau, policy_params) -> u during a segment:
    ``mpc.feedback`` of the plan ``policy_params["plan"]`` of ``problem``, with the phase
    and the time in it from the simulator's events (an event inside the segment moves the
    controller to the next phase, its clock restarted at the event). policy_params also
    hold the segment's start: "mode0", "phase0", "elapsed0". A bounce (touch-down and
    lift-off at the same instant) leaves the mode unchanged and is not seen until the
    segment ends; the segment's bookkeeping counts both events."""

    def policy(x, mode, tau, pp):
        same = mode == pp["mode0"]
        phase = jnp.where(same, pp["phase0"], pp["phase0"] + 1)
        elapsed = jnp.where(same, pp["elapsed0"] + tau, tau)
        return mpc.feedback(problem, pp["plan"], x, phase, elapsed)

    return policy


def _plant_segment(problem, replan_every, dt, state: PlantState, plan, plant_params):
    pp = {"plan": plan, "mode0": state.mode, "phase0": state.phase, "elapsed0": state.elapsed}
    push = plant_params["push"].at[:, 0].add(-state.t)  # the simulator's clock starts at the segment
    length = replan_every * dt
    sim = hp.simulate(segment_policy(problem), state.x, plant_params["robot"], length, dt, push,
                      mode0=state.mode, policy_params=pp, max_events=8)
    events = (sim.n_touchdowns + sim.n_hops).astype(jnp.int32)
    times = jnp.concatenate([sim.touchdown_times, sim.liftoff_times])
    last = jnp.max(jnp.where(jnp.isfinite(times), times, -jnp.inf))
    elapsed = jnp.where(events > 0, length - last, state.elapsed + length)
    fall_time = jnp.where(state.fallen, state.fall_time, state.t + sim.fall_time)
    new = plant_state(sim.x[-1], sim.mode[-1], state.phase + events, elapsed, state.t + length,
                      state.hops + sim.n_hops.astype(state.hops.dtype), state.fallen | sim.fallen, fall_time)
    return new, mpc.Measurement(new.x, new.phase, new.elapsed), {"x": sim.x[1:], "mode": sim.mode[1:], "u": sim.u}


@functools.cache
def event_plant(problem: HybridProblem, replan_every: int, dt: float) -> Callable:
    """The hopper as a plant of ``mpc.run`` (``mpc.segment``): each segment runs
    ``replan_every`` steps of ``dt`` s of the event-based simulator under
    :func:`segment_policy` of the plan, from a :class:`PlantState`; plant_params =
    {"robot": HopperParams, "push": (P, 3) rows (t_start, duration, force) in absolute
    time (s, s, N), :func:`padded_pushes`}. A segment returns (next PlantState,
    ``mpc.Measurement``, logs {"x" (replan_every, 10), "mode", "u" (replan_every, 4)})."""
    return functools.partial(_plant_segment, problem, int(replan_every), float(dt))


#: The most pushes of one run on :func:`event_plant` (:func:`padded_pushes`).
MAX_PUSHES = 4


def padded_pushes(push: ArrayLike) -> Array:
    """(MAX_PUSHES, 3) push rows (t_start, duration, force), ``push`` (P, 3) padded with
    zero-force rows (one compiled segment for every number of pushes)."""
    rows = np.zeros((MAX_PUSHES, 3))
    rows[:len(push)] = np.asarray(push, float).reshape(-1, 3)
    return jnp.asarray(rows)
