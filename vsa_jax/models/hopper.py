"""Planar monopod hopper with VSA hip and leg (thesis ch. 5).

Generalised coordinates q = [x, y, theta, phi, r]: hip (= body COM) position (m), leg
angle theta from the downward vertical (rad, counter-clockwise positive, so the foot is
at (x + r sin theta, y - r cos theta)), body angle phi (rad), leg length r (m). The state
is x = [q, q'] (10,) in both phases; u = [u1, u2, u3, u4] (4,):

    tau_hip = u1 - u3 (phi - theta)    (5.4)   u1 hip torque (N m), u3 hip stiffness (N m/rad)
    tau_leg = u2 - u4 (r - r0)         (5.5)   u2 leg force (N), u4 leg stiffness (N/m)

with bounds ``U_MIN`` = [-100, -100, 10, 2000] <= u <= ``U_MAX`` = [100, 100, 150, 25000]
(5.6). Phases: ``FLIGHT`` = 0 (``flight_dynamics``, (5.1)) and ``STANCE`` = 1
(``stance_dynamics``, (5.2)); maps ``touchdown`` (5.7)-(5.8) and ``liftoff``;
``simulate`` is the event-based simulator (state-triggered switching) for many cycles.

Every dynamics function takes an optional horizontal external force ``f_ext`` (N) on
the body (the pushes of R11); the solver calls them as f(x, u, params), i.e. unpushed.

Assumptions
-----------
- Stance keeps the 10-dim state: x and y are not independent there. ``stance_dynamics``
  sets x'' and y'' to the second time derivatives of the foot constraint
  x = x_f - r sin theta, y = r cos theta, so a consistent state keeps the foot fixed
  without knowing x_f (x_f = x + r sin theta can always be recovered from the state).
- Flight keeps r and r' as states with r'' = 0 (r = r0, r' = 0 after ``liftoff``).
- ``touchdown``: positions unchanged; [x', y', theta', phi'] -> Gamma(q) [x', y', theta',
  phi'] (5.8) with J = [cos theta, sin theta, r0, 0]; the leg rate is then set to the
  radial foot velocity, r'+ = y'+ cos theta - x'+ sin theta, so that the post-impact
  state satisfies the stance constraint (the radial part "taken up by the leg spring").
- ``liftoff``: r = r0, r' = 0; the hip velocity is continuous.
- The external push enters stance through its generalised forces on theta and r
  (-f r cos theta and -f sin theta) and flight as x'' += f / M.
- ``simulate``: fixed steps of RK4 with u held over a step (the policy is evaluated at
  the step start and again right after an event, with tau = 0); the push force is
  sampled at the step midpoint (exact impulses for pushes aligned with the grid); at
  most one event per step (the rest of an event step is integrated without event
  detection); events are located inside a step by Newton iterations on the sub-step
  length; lift-off happens only at r = r0 (a negative normal force before that does not
  end the stance, but may count as a fall, see ``FallLimits``). A touch-down after which
  the leg would already extend (r'+ > 0: the hip moves away from the foot along the
  leg, e.g. the foot strikes far behind the hip) is a "bounce": the lift-off map follows
  at once and both events are recorded at the same time (a stance of zero length).
- Fall conditions: see ``FallLimits``; once fallen the state is frozen.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from vsa_jax.arraytypes import Array, ArrayLike, PyTree
from vsa_jax.integrators import rk4

FLIGHT = 0
STANCE = 1

U_MIN = np.array([-100.0, -100.0, 10.0, 2000.0])
U_MAX = np.array([100.0, 100.0, 150.0, 25000.0])

STATE_DIM = 10
CONTROL_DIM = 4


class HopperParams(NamedTuple):
    """Hopper parameters (ch. 5).

    Attributes:
        M: body mass (kg), all of it at the hip.
        J_b: body inertia (kg m^2).
        J_l: leg inertia about the hip (kg m^2).
        r0: rest leg length (m).
        g: gravity (m/s^2).
    """

    M: float = 11.0
    J_b: float = 2.5
    J_l: float = 0.25
    r0: float = 0.7
    g: float = 9.81


def hip_torque(x: ArrayLike, u: ArrayLike) -> ArrayLike:
    """tau_hip = u1 - u3 (phi - theta) (5.4), N m."""
    return u[0] - u[2] * (x[3] - x[2])


def leg_force(x: ArrayLike, u: ArrayLike, p: HopperParams) -> ArrayLike:
    """tau_leg = u2 - u4 (r - r0) (5.5), N."""
    return u[1] - u[3] * (x[4] - p.r0)


def flight_dynamics(x: ArrayLike, u: ArrayLike, p: HopperParams, f_ext: ArrayLike = 0.0) -> Array:
    """Flight dynamics (5.1): ballistic hip, leg and body rotate against each other.

    M x'' = f_ext, M y'' = -M g, J_l theta'' = -tau_hip, J_b phi'' = tau_hip, r'' = 0.

    Args:
        x: state (10,).
        u: control (4,).
        p: HopperParams.
        f_ext: horizontal push on the body (N).

    Returns:
        x' (10,).
    """
    tau = hip_torque(x, u)
    acc = jnp.stack(
        [
            f_ext / p.M + jnp.zeros_like(x[0]),
            -p.g + jnp.zeros_like(x[0]),
            -tau / p.J_l,
            tau / p.J_b,
            jnp.zeros_like(x[0]),
        ]
    )
    return jnp.concatenate([x[5:], acc])


def stance_dynamics(x: ArrayLike, u: ArrayLike, p: HopperParams, f_ext: ArrayLike = 0.0) -> Array:
    """Stance dynamics (5.2), foot fixed at (x_f, 0), x = x_f - r sin theta, y = r cos theta.

      (J_l + M r^2) theta'' + 2 M r r' theta' - M g r sin theta = -tau_hip - f_ext r cos theta
      J_b phi'' = tau_hip
      M r'' - M r theta'^2 + M g cos theta = tau_leg - f_ext sin theta

    x'' and y'' are the second derivatives of the constraint (module Assumptions).

    Args:
        x: state (10,).
        u: control (4,).
        p: HopperParams.
        f_ext: horizontal push on the body (N).

    Returns:
        x' (10,).
    """
    th, r = x[2], x[4]
    thd, rd = x[7], x[9]
    s, c = jnp.sin(th), jnp.cos(th)
    tau_hip = hip_torque(x, u)
    tau_leg = leg_force(x, u, p)
    M = p.M
    thdd = (-tau_hip - f_ext * r * c - 2.0 * M * r * rd * thd + M * p.g * r * s) / (
        p.J_l + M * r**2
    )
    phidd = tau_hip / p.J_b
    rdd = (tau_leg - f_ext * s + M * r * thd**2 - M * p.g * c) / M
    xdd = -rdd * s - 2.0 * rd * thd * c - r * thdd * c + r * thd**2 * s
    ydd = rdd * c - 2.0 * rd * thd * s - r * thdd * s - r * thd**2 * c
    return jnp.concatenate([x[5:], jnp.stack([xdd, ydd, thdd, phidd, rdd])])


def foot_position(x: ArrayLike, p: HopperParams | None = None) -> Array:
    """Foot position (x + r sin theta, y - r cos theta) (2,), m."""
    del p
    return jnp.stack([x[0] + x[4] * jnp.sin(x[2]), x[1] - x[4] * jnp.cos(x[2])])


def foot_velocity(x: ArrayLike, p: HopperParams | None = None) -> Array:
    """Foot velocity (2,), m/s (zero in a consistent stance state)."""
    del p
    s, c = jnp.sin(x[2]), jnp.cos(x[2])
    r, thd, rd = x[4], x[7], x[9]
    return jnp.stack([x[5] + rd * s + r * thd * c, x[6] - rd * c + r * thd * s])


def _impact_jacobian(x, p: HopperParams):
    """J = [cos theta, sin theta, r0, 0] (5.8) and diag(M_f)^-1 on [x, y, theta, phi]."""
    th = x[2]
    J = jnp.stack([jnp.cos(th), jnp.sin(th), p.r0 + jnp.zeros_like(th), jnp.zeros_like(th)])
    m_inv = jnp.stack([1.0 / p.M, 1.0 / p.M, 1.0 / p.J_l, 1.0 / p.J_b]) + jnp.zeros_like(th)
    return J, m_inv


def energy_loss_coefficient(x: ArrayLike, p: HopperParams) -> Array:
    """mu = x' cos theta + y' sin theta + r0 theta' (5.11), m/s: the foot velocity
    perpendicular to the leg just before touch-down (mu = 0: no impact loss)."""
    J, _ = _impact_jacobian(x, p)
    return J @ x[5:9]


def touchdown(x: ArrayLike, p: HopperParams) -> Array:
    """Touch-down map (5.7)-(5.8): q+ = q-, q'+ = Gamma(q) q'-, x (10,) -> x+ (10,).

    Gamma = I - M_f^-1 J' (J M_f^-1 J')^-1 J on [x', y', theta', phi'], M_f =
    diag(M, M, J_l, J_b); then r'+ = y'+ cos theta - x'+ sin theta (module Assumptions).
    After the map mu = 0 and the foot velocity is zero.
    """
    J, m_inv = _impact_jacobian(x, p)
    v = x[5:9]
    v_plus = v - m_inv * J * (J @ v) / (J @ (m_inv * J))
    th = x[2]
    rd_plus = v_plus[1] * jnp.cos(th) - v_plus[0] * jnp.sin(th)
    return jnp.concatenate([x[:5], v_plus, rd_plus[None]])


def liftoff(x: Array, p: HopperParams) -> Array:
    """Lift-off map: r = r0, r' = 0 (the massless leg's radial motion stops)."""
    return x.at[4].set(p.r0).at[9].set(0.0)


def mechanical_energy(x: ArrayLike, p: HopperParams) -> ArrayLike:
    """1/2 M |v_hip|^2 + 1/2 J_l theta'^2 + 1/2 J_b phi'^2 + M g y, J (both phases)."""
    return (
        0.5 * p.M * (x[5] ** 2 + x[6] ** 2)
        + 0.5 * p.J_l * x[7] ** 2
        + 0.5 * p.J_b * x[8] ** 2
        + p.M * p.g * x[1]
    )


def total_energy(x: ArrayLike, u: ArrayLike, p: HopperParams) -> ArrayLike:
    """Mechanical energy + hip spring 1/2 u3 (phi - theta)^2 + leg spring 1/2 u4 (r - r0)^2.

    Conserved with u1 = u2 = 0 and constant u3, u4 in either phase (no push).
    """
    return (
        mechanical_energy(x, p)
        + 0.5 * u[2] * (x[3] - x[2]) ** 2
        + 0.5 * u[3] * (x[4] - p.r0) ** 2
    )


def ground_reaction_force(x: ArrayLike, u: ArrayLike, p: HopperParams, f_ext: ArrayLike = 0.0) -> Array:
    """Ground reaction force on the foot in stance, (F_t, F_n) (2,), N.

    All mass is at the hip, so F = M a_hip - (f_ext, -M g).
    """
    a = stance_dynamics(x, u, p, f_ext)
    return jnp.stack([p.M * a[5] - f_ext, p.M * (a[6] + p.g)])


def push_force(t: ArrayLike, push: ArrayLike) -> Array:
    """Total horizontal push (N) at time t from an array of (t_start, duration, force)
    rows (P, 3): each force acts on t_start <= t < t_start + duration."""
    active = (t >= push[:, 0]) & (t < push[:, 0] + push[:, 1])
    return jnp.sum(jnp.where(active, push[:, 2], 0.0))


PUSH_ROWS = 4  # ``simulate`` pads the push table to a multiple of this many rows


class FallLimits(NamedTuple):
    """Fall conditions of ``simulate``; any one violated means a fall.

    Attributes:
        min_hip_height: y below this (m); default 0.5 r0 for r0 = 0.7.
        max_leg_angle: |theta| above this (rad).
        max_body_angle: |phi| above this (rad).
        max_penetration: foot height below -max_penetration in flight (m): the foot
            went through the ground without a touch-down (e.g. moving down at lift-off).
        friction_coefficient: foot slip in stance when |F_t| > friction_coefficient F_n
            (default inf: no slip check).
        min_normal_force: F_n below this in stance (N) (default -inf: no check; 0
            flags any pulling on the ground).
    """

    min_hip_height: float = 0.35
    max_leg_angle: float = jnp.pi / 3
    max_body_angle: float = jnp.pi / 3
    max_penetration: float = 0.01
    friction_coefficient: float = jnp.inf
    min_normal_force: float = -jnp.inf


class HopperSimulation(NamedTuple):
    """Result of ``simulate`` (N = number of steps, E = max_events).

    Attributes:
        t: grid times (N + 1,), s.
        x: states on the grid (N + 1, 10).
        u: clipped controls applied over each step (N, 4).
        mode: contact mode on the grid (N + 1,), FLIGHT = 0 / STANCE = 1.
        touchdown_times: touch-down times (E,), s, NaN-padded.
        liftoff_times: lift-off times (E,), s, NaN-padded.
        liftoff_states: the post-lift-off state at each lift-off (E, 10), NaN-padded
            (the Poincare section of the return map at lift-off).
        foot_x: foot position x_f at each touch-down (E,), NaN-padded.
        n_touchdowns: number of touch-downs.
        n_hops: number of lift-offs (completed stance phases = full cycles when the run
            starts at lift-off).
        fallen: whether a fall condition was met.
        fall_time: grid time the fall was detected (NaN if none).
    """

    t: jnp.ndarray
    x: jnp.ndarray
    u: jnp.ndarray
    mode: jnp.ndarray
    touchdown_times: jnp.ndarray
    liftoff_times: jnp.ndarray
    liftoff_states: jnp.ndarray
    foot_x: jnp.ndarray
    n_touchdowns: jnp.ndarray
    n_hops: jnp.ndarray
    fallen: jnp.ndarray
    fall_time: jnp.ndarray


def _mode_dynamics(x, u, mode, p, f_ext):
    return jnp.where(
        mode == FLIGHT, flight_dynamics(x, u, p, f_ext), stance_dynamics(x, u, p, f_ext)
    )


def touchdown_guard(x: ArrayLike, p: HopperParams) -> Array:
    """Guard of the touch-down event: the foot height y - r cos theta (m); positive in
    flight, reaching 0 (moving down) at touch-down."""
    return foot_position(x, p)[1]


def liftoff_guard(x: ArrayLike, p: HopperParams) -> ArrayLike:
    """Guard of the lift-off event: r0 - r (m); positive in stance (leg compressed),
    reaching 0 (extending) at lift-off."""
    return p.r0 - x[4]


def _event_function(x, mode, p):
    """Positive inside the phase, crosses to <= 0 at its end (the mode's guard)."""
    return jnp.where(mode == FLIGHT, touchdown_guard(x, p), liftoff_guard(x, p))


def _fell(x, u, mode, p, f_ext, limits: FallLimits):
    grf = ground_reaction_force(x, u, p, f_ext)
    in_stance = mode == STANCE
    slip = (
        in_stance
        & jnp.isfinite(limits.friction_coefficient)
        & (jnp.abs(grf[0]) > limits.friction_coefficient * grf[1])
    )
    pulling = in_stance & (grf[1] < limits.min_normal_force)
    penetrated = (mode == FLIGHT) & (foot_position(x)[1] < -limits.max_penetration)
    return (
        (x[1] < limits.min_hip_height)
        | (jnp.abs(x[2]) > limits.max_leg_angle)
        | (jnp.abs(x[3]) > limits.max_body_angle)
        | penetrated
        | slip
        | pulling
        | ~jnp.all(jnp.isfinite(x))
    )


class _Carry(NamedTuple):
    x: jnp.ndarray
    mode: jnp.ndarray
    t_event: jnp.ndarray
    x_f: jnp.ndarray
    n_td: jnp.ndarray
    n_lo: jnp.ndarray
    td_times: jnp.ndarray
    lo_times: jnp.ndarray
    lo_states: jnp.ndarray
    foot_x: jnp.ndarray
    fallen: jnp.ndarray
    fall_time: jnp.ndarray


class _Run(NamedTuple):
    """What every step of a run reads: the clipped policy and the run's constants."""

    control: Callable
    p: HopperParams
    dt: jnp.ndarray
    push: jnp.ndarray
    limits: FallLimits
    max_events: int
    newton_iterations: int


def _event_inside_step(run: _Run, x, u, mode, t, f_ext, e0, e1):
    """A step in which the mode's guard crosses zero: Newton iterations on the sub-step
    length locate the event, the map applies there (touch-down; lift-off, or both at once
    for a bounce) and the rest of the step is integrated in the new mode.

    Returns (x at the step end, new mode, bounce, event time, foot x, post-event state)."""
    p, dt = run.p, run.dt

    def f(xx, uu, pp):
        return _mode_dynamics(xx, uu, mode, pp, f_ext)

    def newton(_, s):
        xs = rk4(f, x, u, s * dt, p)
        es, de = jax.jvp(lambda z: _event_function(z, mode, p), (xs,), (f(xs, u, p),))
        return jnp.clip(s - es / (dt * jnp.where(de == 0.0, -1.0, de)), 0.0, 1.0)

    s = lax.fori_loop(0, run.newton_iterations, newton, e0 / (e0 - e1))
    x_ev = rk4(f, x, u, s * dt, p)
    x_td = touchdown(x_ev, p)
    # the leg already extending after the impact cannot load: immediate lift-off
    bounce = (mode == FLIGHT) & (x_td[9] > 0.0)
    x_plus = jnp.where(mode == FLIGHT, x_td, x_ev)
    x_plus = jnp.where((mode == STANCE) | bounce, liftoff(x_plus, p), x_plus)
    new_mode = jnp.where(bounce, FLIGHT, 1 - mode)
    u_plus = run.control(x_plus, new_mode, 0.0)
    x_next = rk4(lambda xx, uu, pp: _mode_dynamics(xx, uu, new_mode, pp, f_ext), x_plus, u_plus, (1.0 - s) * dt, p)
    return x_next, new_mode, bounce, t + s * dt, foot_position(x_plus)[0], x_plus


def _step(run: _Run, carry: _Carry, k):
    """One fixed step of the run (an event inside it located and applied), the events
    recorded, a fall detected (the state is frozen from then on)."""
    p, dt, max_events = run.p, run.dt, run.max_events
    t = k.astype(dt.dtype) * dt
    x, mode = carry.x, carry.mode
    f_ext = push_force(t + 0.5 * dt, run.push)
    u = run.control(x, mode, t - carry.t_event)
    x_full = rk4(lambda xx, uu, pp: _mode_dynamics(xx, uu, mode, pp, f_ext), x, u, dt, p)
    e0 = _event_function(x, mode, p)
    e1 = _event_function(x_full, mode, p)
    event = (e0 > 0.0) & (e1 <= 0.0) & ~carry.fallen

    def without_event(_):
        return x_full, mode, jnp.asarray(False), carry.t_event, carry.x_f, x_full

    x_next, mode_next, bounce, t_event, x_f, x_event = lax.cond(
        event, lambda _: _event_inside_step(run, x, u, mode, t, f_ext, e0, e1), without_event, None)
    is_td = event & (mode == FLIGHT)
    is_lo = (event & (mode == STANCE)) | bounce
    td_idx = jnp.where(is_td, carry.n_td, max_events)
    lo_idx = jnp.where(is_lo, carry.n_lo, max_events)

    fell_now = ~carry.fallen & _fell(x_next, u, mode_next, p, f_ext, run.limits)
    keep = carry.fallen
    new = _Carry(
        x=jnp.where(keep, x, x_next),
        mode=jnp.where(keep, mode, mode_next),
        t_event=t_event,
        x_f=x_f,
        n_td=carry.n_td + is_td.astype(carry.n_td.dtype),
        n_lo=carry.n_lo + is_lo.astype(carry.n_lo.dtype),
        td_times=carry.td_times.at[td_idx].set(t_event, mode="drop"),
        lo_times=carry.lo_times.at[lo_idx].set(t_event, mode="drop"),
        lo_states=carry.lo_states.at[lo_idx].set(x_event, mode="drop"),
        foot_x=carry.foot_x.at[td_idx].set(x_f, mode="drop"),
        fallen=carry.fallen | fell_now,
        fall_time=jnp.where(fell_now, t + dt, carry.fall_time),
    )
    return new, (new.x, new.mode, u)


def _initial_carry(x0, mode0, max_events: int) -> _Carry:
    nan_events = jnp.full((max_events,), jnp.nan)
    return _Carry(
        x=x0,
        mode=mode0,
        t_event=jnp.asarray(0.0, x0.dtype),
        x_f=foot_position(x0)[0],
        n_td=jnp.asarray(0),
        n_lo=jnp.asarray(0),
        td_times=nan_events,
        lo_times=nan_events,
        lo_states=jnp.full((max_events, STATE_DIM), jnp.nan),
        foot_x=nan_events,
        fallen=jnp.asarray(False),
        fall_time=jnp.asarray(jnp.nan, x0.dtype),
    )


def _simulate(policy, n_steps, max_events, newton_iterations, x0, mode0, p, dt, push,
              policy_params, limits):
    def control(x, mode, tau):
        return jnp.clip(policy(x, mode, tau, policy_params), U_MIN, U_MAX)

    run = _Run(control, p, dt, push, limits, max_events, newton_iterations)
    final, (xs, modes, us) = lax.scan(functools.partial(_step, run), _initial_carry(x0, mode0, max_events),
                                      jnp.arange(n_steps))
    return HopperSimulation(
        t=jnp.arange(n_steps + 1, dtype=dt.dtype) * dt,
        x=jnp.concatenate([x0[None], xs]),
        u=us,
        mode=jnp.concatenate([jnp.asarray(mode0)[None], modes]),
        touchdown_times=final.td_times,
        liftoff_times=final.lo_times,
        liftoff_states=final.lo_states,
        foot_x=final.foot_x,
        n_touchdowns=final.n_td,
        n_hops=final.n_lo,
        fallen=final.fallen,
        fall_time=final.fall_time,
    )


_simulate_jit = jax.jit(_simulate, static_argnums=(0, 1, 2, 3))


def simulate(
    policy: Callable,
    x0: ArrayLike,
    params: HopperParams,
    t_final: float,
    dt: float = 1e-3,
    push: ArrayLike | None = None,
    *,
    mode0: int = FLIGHT,
    policy_params: PyTree | None = None,
    limits: FallLimits = FallLimits(),
    max_events: int = 512,
    newton_iterations: int = 3,
) -> HopperSimulation:
    """Event-based simulation of the hopper with state-triggered switching.

    Touch-down (flight -> stance, ``touchdown`` map, x_f recorded) when the foot height
    reaches 0 moving down; lift-off (stance -> flight, ``liftoff`` map) when r reaches
    r0 while extending. Fixed RK4 steps in a jit-compiled ``lax.scan``, the contact mode
    in the carry; an event inside a step is located by Newton iterations on the
    sub-step length, the map applied there and the rest of the step integrated in the
    new mode. A run stops (state frozen) at the first fall (``FallLimits``).

    Args:
        policy: ``policy(x, mode, tau, policy_params) -> u`` (4,), x (10,), mode 0 = flight
            / 1 = stance, tau = time since the last event (s; since t = 0 before the
            first). The simulator clips u to [U_MIN, U_MAX]. Static (hashable):
            pass a module-level function, not a fresh lambda, to avoid recompiles.
        x0: initial state (10,).
        mode0: its contact mode (default flight, e.g. at lift-off).
        params: HopperParams.
        t_final: duration (s); the run has round(t_final / dt) steps.
        dt: step (s).
        push: horizontal pushes on the body as (t_start, duration, force) triples
            (s, s, N), e.g. ``tasks.hopper.R11_PUSHES``; None for none.
        policy_params: any pytree handed to the policy (traced: new gains, no recompile).
        limits: FallLimits.
        max_events: capacity of the event-time arrays (static).
        newton_iterations: Newton iterations locating an event in a step (static).

    Returns:
        HopperSimulation.
    """
    if not dt > 0.0:
        raise ValueError(f"dt must be positive, got {dt}")
    if not t_final > 0.0:
        raise ValueError(f"t_final must be positive, got {t_final}")
    x0 = jnp.asarray(x0, dtype=float)
    if x0.shape != (STATE_DIM,):
        raise ValueError(f"x0 must have shape ({STATE_DIM},), got {x0.shape}")
    push_arr = jnp.zeros((0, 3)) if push is None else jnp.asarray(push, dtype=float).reshape(-1, 3)
    # pad with zero-force rows to a multiple of PUSH_ROWS: runs with and without (up to
    # PUSH_ROWS) pushes share one compiled simulator
    rows = PUSH_ROWS * max(1, -(-push_arr.shape[0] // PUSH_ROWS))
    push_arr = jnp.concatenate([push_arr, jnp.zeros((rows - push_arr.shape[0], 3))])
    n_steps = int(round(t_final / dt))
    return _simulate_jit(
        policy, n_steps, int(max_events), int(newton_iterations), x0, jnp.asarray(mode0),
        params, jnp.asarray(dt, dtype=float), push_arr, policy_params, limits,
    )
