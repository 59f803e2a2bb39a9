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

import jax.numpy as jnp
import numpy as np

from .. import io, orbit
from ..arraytypes import Array, ArrayLike
from ..ilqr import ILQROptions, Solution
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
    its last reference and gain until the event)."""
    n = part["u"].shape[0]
    k = jnp.clip(jnp.floor(tau / part["dt"]).astype(jnp.int32), 0, n - 1)
    return part["u"][k] + part["L"][k] @ (x - part["x"][k])


def phase_indexed_policy(x: ArrayLike, mode: ArrayLike, tau: ArrayLike, policy_params: dict) -> Array:
    """The execution rule of every controller (``EXECUTION_RULE``): u = u_opt[k] + L[k]
    (x - x_opt[k]) with the plan's part of the simulator's mode and k = floor(tau /
    dt_part), tau the time since the last event, clipped to the part (a static function
    for ``hopper.simulate``)."""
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
