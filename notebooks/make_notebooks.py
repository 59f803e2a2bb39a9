"""Generate the tutorial notebooks from the Python source below (run from anywhere):

    python notebooks/make_notebooks.py            # write the cells
    python notebooks/make_notebooks.py --execute  # write them and store their quick-mode outputs

Each notebook is a list of ("md" | "code", source) cells. Edit the notebooks here, not in
Jupyter, so that they stay reviewable. The committed .ipynb files carry the outputs of a
quick-mode run (``VSA_QUICK=1``), figures included, so that they read without running:
``--execute`` runs every notebook (or the ones named, e.g. ``--execute 02_brachiation``) in a
fresh ``python3`` kernel and stores it with its outputs, without timestamps or kernel details.
Without ``--execute`` a notebook whose code cells are unchanged keeps its stored outputs and any
other is written without outputs (then run ``--execute`` on it). ``tests/test_notebooks.py``
checks the stored notebooks against this file and executes each one in quick mode.
"""

from __future__ import annotations

import argparse
import copy
import os
import re
import sys
import tempfile
import textwrap
from pathlib import Path

import nbformat

HERE = Path(__file__).resolve().parent

INSTALL_MD = """\
**Setup.** The two cells below make sure `vsa_jax` is importable. If it is not installed yet,
the second one installs it into this kernel's Python: from this checkout (`pip install -e ..`)
when the notebook runs inside the repository, otherwise the package by its name
(`pip install vsa_jax`). To install it from somewhere else — a git URL
(`git+https://...`), a local path or a wheel file — set `VSA_JAX_SOURCE` in the next cell.

Set the environment variable `VSA_QUICK=1` before starting the kernel for a quick run (small
horizons, few iterations: what the test suite executes); the default is the full run."""

SOURCE = r'''
VSA_JAX_SOURCE = ""  # set to a git URL, a path or a wheel to install vsa_jax from there
'''

INSTALL = r'''
import importlib
import importlib.util
import sys
from pathlib import Path


def pip_install(*args):
    """pip install into this kernel's Python; returns pip's error output ("" on success)."""
    import subprocess

    done = subprocess.run([sys.executable, "-m", "pip", "install", "-q", *args], capture_output=True, text=True)
    return "" if done.returncode == 0 else (done.stderr or done.stdout).strip() or f"exit code {done.returncode}"


if VSA_JAX_SOURCE or importlib.util.find_spec("vsa_jax") is None:
    repo = Path.cwd().parent
    if VSA_JAX_SOURCE:
        source, error = VSA_JAX_SOURCE, pip_install(VSA_JAX_SOURCE)
    elif (repo / "pyproject.toml").is_file() and (repo / "vsa_jax" / "__init__.py").is_file():
        source, error = str(repo), pip_install("-e", str(repo))
        sys.path.insert(0, str(repo))  # an editable install's path file is read only at start-up
    else:
        source, error = "vsa_jax", pip_install("vsa_jax")
    importlib.invalidate_caches()
    if error or importlib.util.find_spec("vsa_jax") is None:
        print(error[-2000:] or "pip succeeded, but vsa_jax is still not importable", file=sys.stderr)
        raise ModuleNotFoundError(
            f"Installing vsa_jax from {source!r} failed (see above). Set VSA_JAX_SOURCE in the cell "
            "above to a git URL, a path or a wheel of vsa_jax (or install it into this kernel's Python "
            "yourself), then run this cell again.") from None
'''

SETUP = r'''
import os

# Avoids an XLA CPU scheduler deadlock seen on 2-core machines (both worker threads waiting
# inside LAPACK kernels); it has to be set before JAX starts its backend.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")
QUICK = os.environ.get("VSA_QUICK", "0") == "1"

%matplotlib inline
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import vsa_jax as vj  # enables float64

print(f"vsa_jax {vj.__version__}, jax {jax.__version__}, devices {jax.devices()}, quick mode: {QUICK}")
'''


def header(title: str, intro: str):
    return [("md", f"# {title}\n\n{intro}"), ("md", INSTALL_MD), ("code", SOURCE), ("code", INSTALL),
            ("code", SETUP)]


# --------------------------------------------------------------------------------------
# 01 quickstart
# --------------------------------------------------------------------------------------

QUICKSTART = header(
    "01 — Quickstart: a hybrid problem, iLQR, and its feedback policy",
    """A hybrid task in `vsa_jax` is a fixed sequence of **phases**. Each phase has its own
continuous dynamics `f(x, u, params)`, a number of time steps, a running cost rate, control
bounds and — at its end — an optional via-point cost and a **transition** (impact) map
`x+ = Delta(x-)`. The phase *durations* are data (traced), not structure: changing them, the
initial state or any parameter never recompiles.

The example: a ball with an actuated vertical thrust falls from 1 m, bounces off the ground
(an impact that reverses and damps its velocity with restitution `e`), and has to reach an apex
of 1.2 m at the end of the second phase.""") + [
    ("code", r'''
def ball(x, u, p):
    """x = [height (m), velocity (m/s)], u = [thrust acceleration (m/s^2)]."""
    return jnp.array([x[1], -9.81 + u[0]])


def impact(x, p):
    """Ground contact: the velocity reverses, scaled by the restitution p["e"]."""
    return jnp.array([x[0], -p["e"] * x[1]])


def effort(x, u, p):
    return 1e-2 * u @ u  # a cost rate: a step costs effort * dt


def on_ground(x, p):
    return 1e3 * x[0] ** 2  # via cost at the end of the fall: be at the ground at the switch


def apex(x, p):
    return 1e3 * (x[0] - p["apex"]) ** 2 + 1e2 * x[1] ** 2


N_FALL, N_FLIGHT = 60, 60
fall = vj.Phase(ball, N_FALL, effort, u_min=-15.0, u_max=15.0, via_cost=on_ground,
                transition=impact, name="fall")
flight = vj.Phase(ball, N_FLIGHT, effort, u_min=-15.0, u_max=15.0, name="flight")
problem = vj.HybridProblem((fall, flight), apex, state_dim=2, control_dim=1)

params = {"e": jnp.asarray(0.8), "apex": jnp.asarray(1.2)}
x0 = jnp.array([1.0, 0.0])
durations = jnp.array([0.45, 0.6])  # seconds, one per phase
options = vj.ILQROptions(max_iter=50 if QUICK else 200)
problem.num_steps, problem.offsets
'''),
    ("md", """`solve` compiles once per (problem, options) and returns a `Solution` pytree:
controls `u` (N, m), states `x` (N+1, n) (the post-impact state at a phase start), the
pre-impact states `x_pre`, feedback gains `gains` (N, m, n), the cost, a `status` code and a
per-iteration `history`."""),
    ("code", r'''
sol = vj.solve(problem, x0, jnp.zeros((problem.num_steps, 1)), params, durations, options=options)
print(f"status {vj.status_name(sol.status)}, J = {float(sol.cost):.4f}, iterations {int(sol.iterations)}")
print("pre-impact state:", np.asarray(sol.x_pre[0]), " final state:", np.asarray(sol.x[-1]))
assert np.isfinite(float(sol.cost))
'''),
    ("code", r'''
t = problem.time_grid(durations)
t_switch = problem.switching_times(durations)[0]
fig, axes = plt.subplots(1, 3, figsize=(14, 3.5))
axes[0].plot(t, sol.x[:, 0])
axes[0].axhline(float(params["apex"]), color="k", ls=":", lw=0.8)
axes[0].set_ylabel("height (m)")
axes[1].plot(t, sol.x[:, 1])
axes[1].set_ylabel("velocity (m/s)")
axes[2].step(t[:-1], sol.u[:, 0], where="post")
axes[2].set_ylabel("thrust (m/s$^2$)")
for ax in axes:
    ax.axvline(t_switch, color="C3", ls="--", lw=0.8)
    ax.set_xlabel("time (s)")
    ax.grid(alpha=0.3)
fig.suptitle("optimal trajectory (dashed: impact)")
fig.tight_layout()

it = int(sol.iterations)
plt.figure(figsize=(5, 3))
plt.semilogy(np.arange(1, it + 1), np.asarray(sol.history.cost[:it]), "o-", ms=3)
plt.xlabel("iteration")
plt.ylabel("cost J")
plt.title("cost history")
plt.grid(alpha=0.3, which="both");
'''),
    ("md", """## The feedback policy under disturbances

Besides the open-loop plan, iLQR returns the time-varying feedback law
`u_k = clip(u_opt[k] + L[k] (x - x_opt[k]))` (`vj.policy`). Below the "real" ball bounces
less (`e = 0.7` instead of 0.8) and starts 5 cm higher. `rollout` replays the open-loop
controls; `closed_loop_rollout` executes the feedback law. Both are jit-compiled once with the
problem as a static argument."""),
    ("code", r'''
open_loop = jax.jit(vj.rollout, static_argnums=0)
closed_loop = jax.jit(vj.closed_loop_rollout, static_argnums=0)

real = dict(params, e=jnp.asarray(0.7))
x0_real = x0 + jnp.array([0.05, 0.0])
x_ol, _, cost_ol = open_loop(problem, x0_real, sol.u, real, durations)
x_cl, _, u_cl, cost_cl = closed_loop(problem, x0_real, sol.u, sol.x, sol.gains, real, durations)
for name, x in (("open loop", x_ol), ("feedback", x_cl)):
    print(f"{name:10s}: final height {float(x[-1, 0]):.3f} m (target 1.2), final velocity {float(x[-1, 1]):+.3f} m/s")
assert abs(float(x_cl[-1, 0]) - 1.2) < abs(float(x_ol[-1, 0]) - 1.2)
'''),
    ("md", """`vj.policy(problem, solution, x, k)` evaluates the law at one step, so it can drive any
simulator. Here a small `lax.scan` simulator applies the impact at the phase switch and an
upward kick of 1 m/s in the middle of the flight phase."""),
    ("code", r'''
dt_of_step = (durations / jnp.asarray(problem.steps))[problem.phase_of_step]
impact_step = problem.offsets[1]
kick_step = impact_step + N_FLIGHT // 2


@jax.jit
def simulate_with_kick(x0, p, kick):
    def body(x, k):
        x = jnp.where(k == impact_step, impact(x, p), x)
        x = x + jnp.where(k == kick_step, jnp.array([0.0, kick]), 0.0)
        u = vj.policy(problem, sol, x, k)
        return vj.euler(ball, x, u, dt_of_step[k], p), (x, u)

    x_end, (xs, us) = jax.lax.scan(body, x0, jnp.arange(problem.num_steps))
    return jnp.concatenate([xs, x_end[None]]), us


x_kick, u_kick = simulate_with_kick(x0, params, 1.0)
fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
axes[0].plot(t, sol.x[:, 0], "k--", label="plan")
axes[0].plot(t, x_cl[:, 0], label="e = 0.7, +5 cm start")
axes[0].plot(t, x_kick[:, 0], label="kick of 1 m/s mid-flight")
axes[0].set_ylabel("height (m)")
axes[0].legend(fontsize=8)
axes[1].step(t[:-1], sol.u[:, 0], "k--", where="post")
axes[1].step(t[:-1], u_cl[:, 0], where="post")
axes[1].step(t[:-1], u_kick[:, 0], where="post")
axes[1].set_ylabel("thrust (m/s$^2$)")
for ax in axes:
    ax.set_xlabel("time (s)")
    ax.grid(alpha=0.3)
fig.tight_layout()
print(f"final height after the kick: {float(x_kick[-1, 0]):.3f} m")
'''),
    ("md", """## Changing data does not recompile

A new apex target, restitution or set of durations is traced data: the second solve below reuses
the compiled program (it runs in milliseconds). Durations can also be *optimised*
(`vj.optimise_durations`, see notebook 02)."""),
    ("code", r'''
import time

t0 = time.perf_counter()
sol2 = vj.solve(problem, x0, sol.u, dict(params, apex=jnp.asarray(1.5)), jnp.array([0.45, 0.7]), options=options)
print(f"new target: J = {float(sol2.cost):.4f}, final height {float(sol2.x[-1, 0]):.3f} m, "
      f"{time.perf_counter() - t0:.2f} s (no recompile)")
'''),
]

# --------------------------------------------------------------------------------------
# 02 brachiation
# --------------------------------------------------------------------------------------

BRACHIATION = header(
    "02 — Brachiation: a swing with temporal optimisation, then the multi-phase task",
    """The two-link brachiating robot with a MACCEPA variable-stiffness elbow (thesis ch. 4):
state `x = [q1, q2, q1', q2', qm1, qm2, qm1', qm2']`, commands `u = [u1, u2]` to the two servos
(equilibrium angle and spring pre-tension). `vsa_jax.tasks.brachiation` builds the
tasks as `HybridProblem`s.

1. **Single swing** from a bar at 0.42 m behind to a bar 0.46 m ahead: iLQR over the commands and
   Algorithm 2 over the swing time T (the thesis reports T = 0.806 s and J = 2.979 at N = 400).
2. **Multi-phase task**: swing up from hanging still to a bar at 0.40 m, then swing on to bars at
   0.42 m and 0.46 m, all three phases in one hybrid problem with handhold-change transitions.""") + [
    ("code", r'''
from vsa_jax.plotting import brachiation as bplot
from vsa_jax.tasks import brachiation as bt

N = 100 if QUICK else 400
problem, x0, params = bt.single_swing(N)
robot = params["robot"][0]
options = vj.ILQROptions(max_iter=60 if QUICK else 500)
timing = vj.TimingOptions(max_outer=3 if QUICK else 30, ilqr=options)
print(f"N = {N}, state {problem.state_dim}, controls {problem.control_dim}, "
      f"bounds {problem.lower[0]} .. {problem.upper[0]}")
'''),
    ("md", """`optimise_durations` alternates iLQR to convergence with a safeguarded Newton step on the
time scale of each phase; dJ/dT comes from autodiff through the closed-loop rollout. Zero
commands are a good start for this swing."""),
    ("code", r'''
res = vj.optimise_durations(problem, x0, jnp.zeros((N, 2)), params, [0.8], duration_min=0.3,
                            duration_max=2.0, options=timing,
                            progress=lambda k, d, J: print(f"  outer {k}: T = {d[0]:.4f} s, J = {J:.4f}"))
swing = res.solution
miss = bt.miss_distance(problem, swing, params)[-1]
print(f"T = {res.durations[0]:.3f} s (thesis 0.806), J = {res.cost:.3f} (thesis 2.979), "
      f"gripper miss {miss * 100:.2f} cm, stopped: {res.history['stopped']}")
assert np.isfinite(res.cost)
'''),
    ("code", r'''
t = vj.time_grid([N], res.durations)
prof = bplot.actuator_profiles(swing.x, robot)
fig = plt.figure(figsize=(12, 7))
gs = fig.add_gridspec(2, 3, height_ratios=[1.3, 1])
bplot.draw_sticks(fig.add_subplot(gs[0, :]), np.asarray(swing.x), [N], [robot], [bt.SWING_D_R],
                  d_rear=bt.SWING_D_L)
ax = fig.add_subplot(gs[1, 0])
ax.plot(t, swing.x[:, 0], label="q1")
ax.plot(t, swing.x[:, 1], label="q2")
ax.set_ylabel("joint angle (rad)")
ax.legend(fontsize=8)
ax = fig.add_subplot(gs[1, 1])
ax.step(t[:-1], swing.u[:, 0], where="post", label="u1 (equilibrium)")
ax.step(t[:-1], swing.u[:, 1], where="post", label="u2 (pre-tension)")
ax.set_ylabel("command (rad)")
ax.legend(fontsize=8)
ax = fig.add_subplot(gs[1, 2])
ax.plot(t, prof["stiffness"], color="C2")
ax.set_ylabel("elbow stiffness (N m/rad)")
for a in fig.axes[1:]:
    a.set_xlabel("time (s)")
    a.grid(alpha=0.3)
fig.suptitle(f"single swing: T = {res.durations[0]:.3f} s, J = {res.cost:.3f}")
fig.tight_layout()
'''),
    ("md", """## The multi-phase task

Cost (4.46): the swing cost of every phase, a time cost `w_T T_1` on the swing-up and a penalty on
elbow angles beyond 100 degrees. The swing-up needs energy pumping, so the controls start from
`u1 = A sin(omega t)` at the hanging robot's natural frequency. In quick mode the horizons are
short and the switching times fixed at the thesis' T = (5.2, 5.9, 6.7) s; the full run then
optimises all three durations as well (thesis: J = 37.8 at T = 5.259, 6.033, 6.835 s)."""),
    ("code", r'''
steps = (200, 30, 30) if QUICK else (2000, 300, 300)
mproblem, mx0, mparams = bt.multiphase_task(steps)
fixed = jnp.asarray(bt.MULTI_DURATIONS)
omega = bt.natural_frequency(mparams["robot"][0])
u_pump = bt.pumping_starts(steps[0], bt.MULTI_DURATIONS[0], omega, [1.0], [0.0])[0][1]
u_init = np.concatenate([u_pump, np.zeros((steps[1] + steps[2], 2))])
# Quick mode: the short horizon's coarse steps need a small starting regularisation.
moptions = vj.ILQROptions(max_iter=100, mu_init=1e-3) if QUICK else vj.ILQROptions(max_iter=500)
joint = vj.solve(mproblem, mx0, u_init, mparams, fixed, options=moptions)
print(f"fixed switching times {np.cumsum(bt.MULTI_DURATIONS)} s: J = {float(joint.cost):.3f} "
      f"({vj.status_name(joint.status)}, {int(joint.iterations)} iterations), "
      f"misses {np.round(bt.miss_distance(mproblem, joint, mparams) * 100, 2)} cm")
multi, mdur = joint, np.asarray(bt.MULTI_DURATIONS)
if not QUICK:
    r7 = vj.optimise_durations(mproblem, mx0, joint.u, mparams, bt.MULTI_DURATIONS,
                               duration_min=bt.MULTI_DURATION_MIN, duration_max=bt.MULTI_DURATION_MAX,
                               options=vj.TimingOptions(max_outer=12, ilqr=moptions))
    multi, mdur = r7.solution, r7.durations
    print(f"optimised: T = {np.round(r7.switching_times, 3)} s, J = {r7.cost:.3f} (thesis 37.815)")
assert np.isfinite(float(multi.cost))
'''),
    ("code", r'''
fig, ax = plt.subplots(figsize=(12, 4))
bplot.draw_sticks(ax, np.asarray(multi.x), steps, mparams["robot"], bt.MULTI_BARS, frames=10)
ax.set_title(f"swing-up and two swings: T = {np.round(np.cumsum(mdur), 3)} s, J = {float(multi.cost):.2f}")
t = vj.time_grid(steps, mdur)
fig, ax = plt.subplots(figsize=(12, 3))
ax.plot(t, multi.x[:, 0], label="q1")
ax.plot(t, multi.x[:, 1], label="q2")
for tj in np.cumsum(mdur)[:-1]:
    ax.axvline(tj, color="k", ls="--", lw=0.6)
ax.set_xlabel("time (s)")
ax.set_ylabel("joint angle (rad)")
ax.legend()
ax.grid(alpha=0.3)
'''),
    ("md", """The same runs with the thesis' settings, tables and figures:
`vsa-bench swing` and `vsa-bench multiphase` (their numbers: docs/results.md)."""),
]

# --------------------------------------------------------------------------------------
# 03 hopper
# --------------------------------------------------------------------------------------

HOPPER = header(
    "03 — Hopper: one optimised hopping cycle, run on an event-based simulator",
    """The planar monopod with variable-stiffness hip and leg (thesis ch. 5). One cycle runs
lift-off to lift-off: a **flight** phase that ends in the touch-down impact map (with a via cost
on the foot height and the impact loss), then a **stance** phase that ends with a periodicity
cost. `vsa_jax.experiments.hopper` builds the problem; its plan then runs as a feedback controller
`u = u_opt + L (x - x_opt)` on `vsa_jax.models.hopper.simulate`, a simulator with
*state-triggered* switching (touch-down when the foot reaches the ground, lift-off when the leg
is back at rest length) — a different, event-based world from the time-based plan.

State `x = [x, y, theta, phi, r, x', y', theta', phi', r']`; commands
`u = [hip torque, leg force, hip stiffness, leg stiffness]`.""") + [
    ("code", r'''
from vsa_jax.experiments import hopper as hx
from vsa_jax.models import hopper as hp
from vsa_jax.tasks import hopper as ht

steps = (82, 16) if QUICK else (410, 80)
task = ht.cycle(*steps)  # the cycle problem, its lift-off state, parameters and guessed durations
params = task.params
x0, robot = params["x0"], params["robot"]
u_guess = jnp.broadcast_to(jnp.asarray(ht.U_GUESS), (sum(steps), 4))
print("lift-off state x0 =", np.round(np.asarray(x0), 3))
print("initial guess: durations", ht.DURATIONS_GUESS, "s, u =", ht.U_GUESS)
'''),
    ("md", """In the full run Algorithm 2 optimises both phase durations (flight T1 and stance
T_f - T1; thesis: T1 = 0.410 s, T_f = 0.490 s, J = 1.624; ours with the documented weights:
0.409 s, 0.499 s, 1.69). In quick mode the durations stay at the guess and iLQR runs a few
iterations."""),
    ("code", r'''
if QUICK:
    options = vj.ILQROptions(max_iter=25, tol=1e-6)
    plan = vj.solve(task.problem, x0, u_guess, params, jnp.asarray(ht.DURATIONS_GUESS), options=options)
else:
    result = hx.optimise_joint(task, hx.timing_options(hx.settings(False, 0)))
    plan = result.solution
d = np.asarray(plan.durations)
print(f"T1 = {d[0]:.3f} s, T_f = {d.sum():.3f} s, J = {float(plan.cost):.4f}, "
      f"status {vj.status_name(plan.status)} after {int(plan.iterations)} iterations")
xpre = plan.x_pre[0]
print(f"at touch-down: foot height {float(hp.foot_position(xpre)[1]) * 1e3:.2f} mm, "
      f"impact loss mu = {float(hp.energy_loss_coefficient(xpre, robot)):.4f}")
assert np.isfinite(float(plan.cost))
'''),
    ("code", r'''
t = vj.time_grid(task.problem.steps, d)
x, u = np.asarray(plan.x), np.asarray(plan.u)
fig, axes = plt.subplots(2, 3, figsize=(14, 6), sharex=True)
axes[0, 0].plot(t, x[:, 1]); axes[0, 0].set_ylabel("hip height y (m)")
axes[0, 1].plot(t, np.rad2deg(x[:, 2]), label="leg theta"); axes[0, 1].plot(t, np.rad2deg(x[:, 3]), label="body phi")
axes[0, 1].set_ylabel("angle (deg)"); axes[0, 1].legend(fontsize=8)
axes[0, 2].plot(t, x[:, 4]); axes[0, 2].set_ylabel("leg length r (m)")
for i, (ax, name) in enumerate(zip(axes[1], ("hip torque (N m)", "leg force (N)", "hip stiffness (N m/rad)"))):
    ax.step(t[:-1], u[:, i], where="post"); ax.set_ylabel(name); ax.set_xlabel("time from lift-off (s)")
for ax in axes.flat:
    ax.axvline(d[0], color="k", lw=0.6, ls="--")
    ax.grid(alpha=0.3)
fig.suptitle("one hopping cycle (dashed: touch-down)")
fig.tight_layout()
'''),
    ("md", """## The plan as a controller on the event-based simulator

The plan's own iLQR gains are those of one cycle with *time-based* switching. The robot repeats
the cycle and switches on *events*, so `ht.cycle_gains` recomputes the gains as the fixed point of
the backward pass around the repeated cycle, with the saltation matrices of touch-down and
lift-off (`vsa_jax.orbit.periodic_gains`). `ht.controller` packs the plan's flight and stance
parts with these gains; the policy picks the part of the simulator's current contact mode and
the step from the time since the last event. The second run
gets the two pushes of the thesis' robustness test (150 N forward at 1 s, 250 N backward at 2 s,
50 ms each). Both runs share one compiled simulator (same length; the simulator pads the push table)."""),
    ("code", r'''
gains = ht.cycle_gains(task.problem, plan, params)
print(f"periodic gains: {int(gains.cycles)} backward passes, converged: {bool(gains.converged)}")
ctrl = ht.controller(task.problem, plan, gains.gains)
t_run = 2.5 if QUICK else ht.simulation_time(20, d.sum())
sims = {"undisturbed": ht.run_controller(ctrl, x0, robot, t_run),
        "pushed": ht.run_controller(ctrl, x0, robot, t_run, push=ht.R11_PUSHES)}
for name, sim in sims.items():
    print(f"{name:12s}: {int(sim.n_hops)} hops in {t_run:.1f} s, fallen: {bool(sim.fallen)}")
'''),
    ("code", r'''
fig, axes = plt.subplots(3, 1, figsize=(12, 7), sharex=True)
for name, sim in sims.items():
    ts, xs = np.asarray(sim.t), np.asarray(sim.x)
    axes[0].plot(ts, xs[:, 5], label=name)
    axes[1].plot(ts, xs[:, 1])
    axes[2].plot(ts, np.asarray(sim.mode), lw=0.8)
for t0, dur, f in ht.R11_PUSHES:
    for ax in axes:
        ax.axvspan(t0, t0 + dur, color="tab:red", alpha=0.3, lw=0)
axes[0].set_ylabel("forward speed (m/s)"); axes[0].legend(fontsize=8)
axes[1].set_ylabel("hip height (m)")
axes[2].set_ylabel("mode (0 flight, 1 stance)"); axes[2].set_xlabel("time (s)")
for ax in axes:
    ax.grid(alpha=0.3)

sim = sims["pushed"]
ts, xs = np.asarray(sim.t), np.asarray(sim.x)
fig, ax = plt.subplots(figsize=(14, 3))
for k in range(0, len(ts), 40):
    s = xs[k]
    foot = (s[0] + s[4] * np.sin(s[2]), s[1] - s[4] * np.cos(s[2]))
    ax.plot([s[0], foot[0]], [s[1], foot[1]], color="tab:green" if sim.mode[k] == hp.STANCE else "tab:blue", lw=1)
    ax.plot([s[0] - 0.15 * np.cos(s[3]), s[0] + 0.15 * np.cos(s[3])],
            [s[1] - 0.15 * np.sin(s[3]), s[1] + 0.15 * np.sin(s[3])], "k", lw=2, alpha=0.7)
ax.axhline(0.0, color="k", lw=0.8)
ax.set_aspect("equal")
ax.set_title("pushed run every 40 ms (leg blue in flight, green in stance)");
'''),
    ("md", """The full experiment (joint vs individually optimised phases, 100 hops, pushes):
`vsa-bench hopper`."""),
]

# --------------------------------------------------------------------------------------
# 04 learned dynamics
# --------------------------------------------------------------------------------------

LEARNING = header(
    "04 — Learned dynamics: local regression and iLQG-LD",
    """When the analytic model is wrong, iLQG-LD (thesis ch. 6) plans with a **composite model**
`f_c = f + f_tilde`: the analytic dynamics plus a learned residual of the joint accelerations,
predicted by a batched local-regression learner (`vsa_jax.learning.local_regression`, the LWPR
stand-in). The learner state is a pytree inside the problem parameters, so re-planning after
training never recompiles, and iLQR differentiates straight through the learner's prediction.

1. The learner on a toy data stream.
2. A short iLQG-LD loop (`vsa_jax.learning.ilqg_ld.learn`): a brachiation swing whose real spring
   is softer (kappa_s = 650 N/m) than the model's (771 N/m).""") + [
    ("code", r'''
from vsa_jax.learning import local_regression as lr

config = lr.LocalRegressionConfig(n_in=1, n_out=1, max_fields=16, init_D=4.0, n_random_features=2,
                                  feature_warmup=20.0)
state = lr.init_state(config)
rng = np.random.default_rng(0)
z_test = np.linspace(-3, 3, 200)[:, None]
target = lambda z: np.sin(2 * z) + 0.3 * z  # noqa: E731
history = []
for batch in range(4 if QUICK else 12):
    z = rng.uniform(-3, 3, size=(100, 1))
    y = target(z) + 0.05 * rng.normal(size=z.shape)
    state = lr.update(state, z, y, config)
    y_hat = np.asarray(lr.predict(state, z_test, config))
    history.append((int(state.n_seen), float(np.mean((y_hat - target(z_test)) ** 2) / np.var(target(z_test)))))
    print(f"after {history[-1][0]:4d} samples: {state.n_fields:2d} receptive fields, nMSE {history[-1][1]:.4f}")

fig, axes = plt.subplots(1, 2, figsize=(11, 3.5))
axes[0].plot(z_test, target(z_test), "k--", label="true function")
axes[0].plot(z_test, y_hat, label="prediction")
axes[0].plot(np.asarray(state.centres)[np.asarray(state.active), 0],
             np.zeros(state.n_fields) - 1.5, "|", ms=12, label="field centres")
axes[0].legend(fontsize=8)
axes[1].semilogy(*zip(*history), "o-")
axes[1].set_xlabel("samples seen")
axes[1].set_ylabel("test nMSE")
for ax in axes:
    ax.grid(alpha=0.3)
fig.tight_layout()
'''),
    ("md", """## iLQG-LD on a swing with a wrong spring constant

`LearningTask` bundles the analytic problem, the model parameters and the "true" plant's
parameters (here the same robot with kappa_s = 650 N/m). Each episode plans with the composite
model, executes the feedback law on the true plant, trains the learner on the visited states
(the residual target is the exact acceleration error between the two models) and re-plans.
Durations stay fixed at the thesis' optimal swing time during learning. In quick mode the swing
is short (N = 100), there is no pre-training and only two episodes."""),
    ("code", r'''
from vsa_jax.learning import ilqg_ld as ld
from vsa_jax.tasks import brachiation as bt
from vsa_jax.tasks.brachiation_learning import BRACHIATION, jitter_targets, learner_config, true_robot_kappa

N = 100 if QUICK else 400
problem, x0, params = bt.single_swing(N)
T = jnp.array([0.806])
options = vj.ILQROptions(max_iter=40 if QUICK else 150)
nominal = vj.solve(problem, x0, jnp.zeros((N, 2)), params, T, options=options)
true_params = dict(params, robot=bt.robots_for_phases(1, true_robot_kappa(650.0)))
# BRACHIATION: the learner corrects q'' (state rows 2, 3) from z = [x, u], normalised as in the thesis.
task = ld.LearningTask(problem, BRACHIATION, x0, params, true_params, T, nominal.u, bt.miss_distance,
                       perturb=None if QUICK else jitter_targets(0.02))
config = learner_config(max_fields=16 if QUICK else 64)
ld_options = ld.ILQGLDOptions(max_episodes=2 if QUICK else 12, pretrain_targets=0 if QUICK else 7,
                              ilqr=options)
learned = ld.learn(task, config, ld_options)
print(f"miss on the true plant before learning: {learned.before['error_max'] * 100:.2f} cm")
for e in learned.episodes:
    print(f"episode {e['episode']}: miss {e['error_max'] * 100:.2f} cm, nMSE {e['nmse_mean']:.3g}, "
          f"{e['fields']} fields, true-plant cost {e['true_cost']:.3f}")
assert learned.episodes and np.isfinite(learned.episodes[-1]["true_cost"])
'''),
    ("code", r'''
fig, axes = plt.subplots(1, 2, figsize=(11, 4))
ax = axes[0]
ax.plot(learned.executed[0][0][:, 0], learned.executed[0][0][:, 1], color="tab:red", label="analytic plan on the true plant")
ax.plot(learned.executed[-1][0][:, 0], learned.executed[-1][0][:, 1], color="tab:blue", label="after learning")
ax.plot(learned.oracle.x[:, 0], learned.oracle.x[:, 1], "k--", lw=1, label="true-plant optimum")
ax.set_xlabel("q1 (rad)"); ax.set_ylabel("q2 (rad)"); ax.legend(fontsize=8)
miss = [learned.before["error_max"]] + [e["error_max"] for e in learned.episodes]
axes[1].semilogy(range(len(miss)), np.asarray(miss) * 100, "o-")
axes[1].axhline(ld_options.eps_T * 100, color="tab:red", ls="--", label="eps_T")
axes[1].set_xlabel("episode (0 = analytic plan)"); axes[1].set_ylabel("gripper miss (cm)"); axes[1].legend(fontsize=8)
for ax in axes:
    ax.grid(alpha=0.3)
fig.tight_layout()
'''),
    ("md", """The composite model is an ordinary `HybridProblem` (`ld.composite_problem`), so the
learned model can also be re-planned by hand, e.g. with another target bar — the learner state
is data in `params["learner"]`."""),
    ("code", r'''
comp = ld.composite_problem(problem, BRACHIATION, config)
p_learned = ld.with_learners(params, learned.learner)
replan = vj.solve(comp, x0, learned.solution.u, p_learned, T, options=options)
x_true, x_pre_true, _, cost_true = ld.execute_on_plant(problem, replan, x0, true_params, T)
print(f"re-planned with the learned model: plan cost {float(replan.cost):.3f}, true-plant cost "
      f"{float(cost_true):.3f}, miss {float(bt.miss_distance(x_true, x_pre_true, params)[-1]) * 100:.2f} cm")
'''),
    ("md", "The full experiments (R12-R15): `vsa-bench learning`."),
]

# --------------------------------------------------------------------------------------
# 05 batch multi-start
# --------------------------------------------------------------------------------------

BATCH = header(
    "05 — Batch multi-start, batched targets, and sharding over devices",
    """iLQR is local. `vj.solve_batch` solves a whole batch of initialisations — and, optionally,
of initial states, parameter sets (targets, masses) and durations — in **one** jit-compiled
call, returns every solution and picks the best finite one. On a GPU the solver is vmapped over
the batch (`strategy="vmap"`); on a CPU, where vmapping gains nothing over a single solve's
loop kernels, the members run one after another inside the program, each with its own
iteration count (`strategy="map"`); `"auto"` (the default) picks by device. With several
devices the batch axis is sharded over them with `jax.sharding`; on one device the same code
runs unchanged.

The example is a torque-limited pendulum swing-up (|u| <= 3 N m is too weak to lift it
directly, so it has to pump) under a small constant wind torque: going over the top clockwise
or counter-clockwise are two local optima of different cost.""") + [
    ("code", r'''
def pendulum(x, u, p):
    """x = [angle from hanging (rad), rate (rad/s)], u = [torque (N m)], unit mass and length."""
    return jnp.array([x[1], -9.81 * jnp.sin(x[0]) - 0.1 * x[1] + p["wind"] + u[0]])


def upright(x, p):
    return 100.0 * (1.0 - jnp.cos(x[0] - p["target"])) + 10.0 * x[1] ** 2  # periodic in the angle


N, T = 100, 4.0
problem = vj.HybridProblem((vj.Phase(pendulum, N, lambda x, u, p: 1e-2 * u @ u, -3.0, 3.0),),
                           upright, 2, 1)
options = vj.ILQROptions(max_iter=60 if QUICK else 200)
params = {"target": jnp.asarray(np.pi), "wind": jnp.asarray(0.3)}
B = 8 if QUICK else 64
u0 = vj.random_initial_controls(seed=0, batch=B, problem=problem, amplitude=3.0)
print(u0.shape, "(B, N, m); member 0 is the all-zero sequence")
'''),
    ("code", r'''
import time

t0 = time.perf_counter()
res = vj.solve_batch(problem, jnp.zeros(2), u0, params, T, options=options)
jax.block_until_ready(res.solutions.cost)
print(f"B = {B}: {time.perf_counter() - t0:.1f} s including the compile")
costs = np.asarray(res.solutions.cost)
status = [vj.status_name(s) for s in np.asarray(res.solutions.status)]
print("costs:", np.round(costs, 3))
print("final angles:", np.round(np.asarray(res.solutions.x[:, -1, 0]), 2), "(+pi or -pi: over the top either way)")
print(f"best member {res.best_index}: J = {float(res.best.cost):.4f} ({status[res.best_index]}), "
      f"worst J = {costs.max():.4f}")

t = np.linspace(0, T, N + 1)
fig, axes = plt.subplots(1, 2, figsize=(11, 3.5))
for i in range(B):
    best = i == res.best_index
    axes[0].plot(t, res.solutions.x[i, :, 0], color="C3" if best else "0.7", lw=2 if best else 0.8, zorder=3 if best else 1)
axes[0].axhline(np.pi, color="k", ls=":")
axes[0].axhline(-np.pi, color="k", ls=":")
axes[0].set_xlabel("time (s)"); axes[0].set_ylabel("angle (rad)"); axes[0].set_title("all members (best in red)")
axes[1].bar(np.arange(B), costs, color=["C3" if i == res.best_index else "C0" for i in range(B)])
axes[1].set_yscale("log"); axes[1].set_xlabel("member"); axes[1].set_ylabel("final cost J")
fig.tight_layout()
'''),
    ("md", """## Batched targets

With `batch_params=True` every leaf of `params` carries a leading batch axis: here one swing-up
per target angle (and `batch_durations=True` would batch the horizon lengths as well). Targets are
traced data, so any new set of targets reuses this compiled program."""),
    ("code", r'''
targets = jnp.linspace(np.pi / 2, np.pi, 4 if QUICK else 16)
batched = {"target": targets, "wind": jnp.full(targets.shape, 0.3)}
u_zero = np.zeros((targets.shape[0], N, 1))
res_t = vj.solve_batch(problem, jnp.zeros(2), u_zero, batched, T, options=options, batch_params=True)
for target, xf, c in zip(np.asarray(targets), np.asarray(res_t.solutions.x[:, -1, 0]), np.asarray(res_t.solutions.cost)):
    print(f"target {target:.3f} rad -> final angle {xf:.3f} rad, J = {c:.3f}")
'''),
    ("md", """## Saving results

Solutions (and temporal-optimisation results, learner states) save to `.npz` + JSON metadata
and load back bit-identically."""),
    ("code", r'''
import tempfile

path = vj.io.save(Path(tempfile.mkdtemp()) / "best.npz", res.best, metadata={"B": B, "seed": 0})
loaded, meta = vj.io.load(path)
assert np.array_equal(loaded.u, np.asarray(res.best.u))
print(path.name, meta)
'''),
    ("md", """## Sharding the batch over several devices

`solve_batch(..., devices=...)` builds a one-axis `Mesh` named `"batch"` over the devices and
places the batched inputs with `NamedSharding(mesh, PartitionSpec("batch"))` (the shared ones
replicated); XLA then runs each device's slice of the batch (with `"map"` through `shard_map`, so
every device works through its own members independently). It does so when there are several
devices and B is a multiple of their number; by default it uses all local devices, so on a
multi-GPU machine (or a TPU) nothing changes in the call. On one device it runs unchanged:"""),
    ("code", r'''
devices = jax.local_devices()
res_d = vj.solve_batch(problem, jnp.zeros(2), u0, params, T, options=options, devices=devices)
print(f"{len(devices)} device(s): best J = {float(res_d.best.cost):.4f}")
assert np.array_equal(np.asarray(res_d.solutions.u), np.asarray(res.solutions.u))
'''),
    ("md", """To try it on a CPU, XLA can split the host into several devices; that has to be set
before JAX starts, so the example runs in a fresh process (`XLA_FLAGS=--xla_force_host_platform_device_count=2`).
It runs in the full mode only (it compiles the batch again)."""),
    ("code", r'''
import subprocess
import sys
import textwrap

script = textwrap.dedent("""
    import jax, jax.numpy as jnp, numpy as np
    import vsa_jax as vj
    def pendulum(x, u, p):
        return jnp.array([x[1], -9.81 * jnp.sin(x[0]) - 0.1 * x[1] + p["wind"] + u[0]])
    def upright(x, p):
        return 100.0 * (1.0 - jnp.cos(x[0] - p["target"])) + 10.0 * x[1] ** 2
    problem = vj.HybridProblem((vj.Phase(pendulum, 100, lambda x, u, p: 1e-2 * u @ u, -3.0, 3.0),),
                               upright, 2, 1)
    u0 = vj.random_initial_controls(seed=0, batch=8, problem=problem, amplitude=3.0)
    params = {"target": jnp.asarray(np.pi), "wind": jnp.asarray(0.3)}
    res = vj.solve_batch(problem, jnp.zeros(2), u0, params, 4.0, options=vj.ILQROptions(max_iter=200))
    print(len(jax.devices()), "devices; sharding of the results:", res.solutions.u.sharding)
    print("best member", res.best_index, "J =", float(res.best.cost))
""")
if QUICK:
    print("quick mode: skipping the two-device subprocess")
else:
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2 "
               + os.environ.get("XLA_FLAGS", ""))
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600)
    print(out.stdout or out.stderr)
'''),
]

# --------------------------------------------------------------------------------------
# 06 differentiable
# --------------------------------------------------------------------------------------

DIFFERENTIABLE = header(
    "06 — Differentiating through the solver: inverse optimal control and co-design",
    """`jax.grad` of anything computed from a solve's result — states, controls, the optimal cost
— with respect to the parameters, the initial state and the phase durations is one call. The
derivative is that of the **converged** solution (the implicit function theorem at the optimum:
one adjoint LQR about the solution, about the cost of one solver iteration), not of the
iterations that found it. A solve that did not converge (that is not stationary to its
tolerance) gives NaN gradients and a warning saying why, never a silently wrong number.

Two uses: recovering a cost weight from a demonstration (inverse optimal control), and the
MACCEPA co-design of `vsa-bench codesign` in short.""") + [
    ("md", """## Inverse optimal control on the one-link reaching task

The one-link MACCEPA arm with variable damping reaches q* = 30 deg; its running cost is
`(q - q*)^2 + eps |u|^2`. A demonstration is made with a known effort weight `eps_true`; starting
from a weight ten times smaller, gradient descent through `solve` on the trajectory mismatch
`mean |x - x_demo|^2` recovers it (optimised in log space with optax)."""),
    ("code", r'''
import optax

from vsa_jax.tasks import one_link as reaching

N, T = 100, 2.0
problem = reaching.reaching_problem(N, False)
x0 = reaching.initial_state(False)
u_init = jnp.tile(jnp.array([0.0, 0.3, 0.3]), (N, 1))
options = vj.ILQROptions(max_iter=500)      # converged = stationary to tol 1e-5: gradients to about 1e-4

eps_true = 1e-2
demo = vj.solve(problem, x0, u_init, reaching.reaching_params(eps=eps_true), T, options=options)
print("demonstration:", vj.status_name(demo.status), f"J = {float(demo.cost):.4f}")


def mismatch(log_eps):
    sol = vj.solve(problem, x0, u_init, reaching.reaching_params(eps=jnp.exp(log_eps)), T, options=options)
    return jnp.mean(jnp.sum((sol.x - demo.x) ** 2, axis=1)), sol


step = jax.jit(jax.value_and_grad(mismatch, has_aux=True))
log_eps = jnp.log(1e-3)
opt = optax.adam(0.2)
state = opt.init(log_eps)
path = []
for i in range(15 if QUICK else 40):
    (loss, sol), g = step(log_eps)
    path.append((float(jnp.exp(log_eps)), float(loss), vj.status_name(sol.status)))
    updates, state = opt.update(g, state)
    log_eps = optax.apply_updates(log_eps, updates)
print(f"recovered eps = {float(jnp.exp(log_eps)):.4g} (true {eps_true:g}); statuses: {sorted(set(p[2] for p in path))}")
'''),
    ("code", r'''
eps_path, loss_path, _ = zip(*path)
fitted = vj.solve(problem, x0, u_init, reaching.reaching_params(eps=jnp.exp(log_eps)), T, options=options)
t = np.linspace(0.0, T, N + 1)
fig, axes = plt.subplots(1, 2, figsize=(11, 3.5))
axes[0].semilogy(eps_path, "o-", label="estimate")
axes[0].axhline(eps_true, color="k", ls=":", label="true weight")
axes[0].set(title="Effort weight during the fit", xlabel="gradient step", ylabel="eps")
axes[0].legend()
axes[1].plot(t, np.rad2deg(demo.x[:, 0]), "k", lw=3, alpha=0.4, label="demonstration")
axes[1].plot(t, np.rad2deg(fitted.x[:, 0]), "C3", label="fitted weight")
axes[1].set(title="Joint angle", xlabel="time (s)", ylabel="q (deg)")
axes[1].legend()
fig.tight_layout()
'''),
    ("md", """## Co-design of the brachiator's MACCEPA, in short

`vsa-bench codesign` optimises the actuator a builder could change — spring constant, lever
length, pin offset, drum radius, each within 0.5-2x of the thesis' design — together with the
swing time, with the gradient of the optimal cost `J*(design, T)` from one `jax.grad` through
`solve` (by the envelope theorem that gradient is the partial derivative at the optimal
controls). Below: the gradient at the thesis' design, checked against a central finite
difference of re-solved problems."""),
    ("code", r'''
from vsa_jax.tasks import brachiation as bt

swing, xs0, sparams = bt.single_swing(num_steps=100 if QUICK else 400)
soptions = vj.ILQROptions(max_iter=500, tol=1e-8)       # more digits for the comparison below
u_swing = jnp.zeros((swing.num_steps, 2))


def optimal_cost(kappa_s, T):
    robot = sparams["robot"][0]
    robot = robot._replace(maccepa=robot.maccepa._replace(kappa_s=kappa_s))
    return vj.solve(swing, xs0, u_swing, {**sparams, "robot": (robot,)}, T, options=soptions).cost


kappa, T_swing = 771.0, 0.81
dJ_dkappa, dJ_dT = jax.grad(optimal_cost, argnums=(0, 1))(kappa, T_swing)
h = 1.0
fd = (float(optimal_cost(kappa + h, T_swing)) - float(optimal_cost(kappa - h, T_swing))) / (2 * h)
print(f"J* = {float(optimal_cost(kappa, T_swing)):.4f}; dJ*/dkappa_s = {float(dJ_dkappa):.6g} per N/m "
      f"(finite difference {fd:.6g}); dJ*/dT = {float(dJ_dT):.4g} per s")
'''),
    ("md", "The full co-design (design path, J* before and after, the reach range 0.38-0.58 m): `vsa-bench codesign`."),
]



# --------------------------------------------------------------------------------------
# 07 constraints
# --------------------------------------------------------------------------------------

CONSTRAINTS = header(
    "07 — Constraints: exact grasps, state limits, and gradients through active constraints",
    """Besides the box on the controls, a phase can carry path constraints `h(x, u) = 0`,
`g(x, u) <= 0` at every step, via constraints on the state that ends it, and the problem
terminal constraints on the final state. The solver meets them exactly (to
`ILQROptions.constraint_tol`) with an augmented Lagrangian around iLQR, reports their
multipliers, and differentiates through the active ones: a parameter inside a constraint — a
target, a speed limit, the position of the next bar — has an exact gradient.""") + [
    ("md", """## A reach with a speed limit

A damped double integrator must arrive at `target` at rest (a terminal equality) while its
speed stays below `vmax` at every step (a path inequality). The multipliers of the speed limit
are positive exactly where it is active."""),
    ("code", r'''
def damped(x, u, p):
    return jnp.array([x[1], u[0] - 0.3 * x[1]])


N, T = 60, 2.0
reach = vj.HybridProblem(
    (vj.Phase(damped, N, lambda x, u, p: 1e-2 * u @ u + 0.1 * x[0] ** 2, -2.0, 2.0,
              inequality=lambda x, u, p: jnp.array([x[1] - p["vmax"]])),),
    lambda x, p: 0.0 * x[0], 2, 1, terminal_equality=lambda x, p: x - p["target"])
params = {"target": jnp.array([1.0, 0.0]), "vmax": jnp.asarray(0.6)}
options = vj.ILQROptions(max_iter=800, tol=1e-9, constraint_tol=1e-10)
sol = vj.solve(reach, jnp.zeros(2), jnp.zeros((N, 1)), params, T, options=options)
print(vj.status_name(sol.status), f"after {int(sol.iterations)} iterations; violation "
      f"{float(sol.constraint_violation):.1e}; x_N = {np.round(np.asarray(sol.x[-1]), 10)}")
print("terminal multipliers:", np.asarray(sol.multipliers.terminal_equality))
'''),
    ("code", r'''
t = np.linspace(0.0, T, N + 1)
mu = np.asarray(sol.multipliers.inequality[0][:, 0])
fig, axes = plt.subplots(1, 2, figsize=(11, 3.5))
axes[0].plot(t, sol.x[:, 1], label="speed")
axes[0].axhline(float(params["vmax"]), color="k", ls=":", label="limit vmax")
axes[0].set(title="Speed under its limit", xlabel="time (s)", ylabel="x' (m/s)")
axes[0].legend()
axes[1].plot(t[:-1], mu, "C3")
axes[1].set(title="Multiplier of the speed limit", xlabel="time (s)", ylabel="mu (per step)")
fig.tight_layout()
'''),
    ("md", """## Gradients through the active constraints

`jax.grad` of the optimal cost with respect to the target and the speed limit — parameters
that only appear inside constraints — against central differences of re-solved problems.
The envelope term is the Lagrangian's: `dJ*/dvmax` is minus the summed multipliers of the
limit."""),
    ("code", r'''
def optimal_cost(p):
    return vj.solve(reach, jnp.zeros(2), jnp.zeros((N, 1)), p, T, options=options).cost


grad = jax.grad(optimal_cost)(params)
h = 1e-5
fd_vmax = (float(optimal_cost({**params, "vmax": params["vmax"] + h}))
           - float(optimal_cost({**params, "vmax": params["vmax"] - h}))) / (2 * h)
e = jnp.array([h, 0.0])
fd_target = (float(optimal_cost({**params, "target": params["target"] + e}))
             - float(optimal_cost({**params, "target": params["target"] - e}))) / (2 * h)
print(f"dJ*/dvmax      = {float(grad['vmax']):.8f}  (central difference {fd_vmax:.8f}; -sum(mu) = {-mu.sum():.8f})")
print(f"dJ*/dtarget[0] = {float(grad['target'][0]):.8f}  (central difference {fd_target:.8f})")
'''),
    ("md", """## The brachiation swing with an exact grasp

The thesis' swing asks the gripper to reach the next bar through a weight on its position,
and misses it by a few millimetres. `vsa_jax.tasks.grasp` builds the same swing with the
grasp as a terminal equality (the position weight dropped). The gradient of the optimal cost
with respect to the spring constant then flows through the active grasp constraint.
`vsa-bench constraints` runs the full study (three phases, motor limits, co-design)."""),
    ("code", r'''
from vsa_jax.tasks import brachiation as bt
from vsa_jax.tasks import grasp

Ns = 100 if QUICK else 400
penalty, exact = bt.swing_task(Ns), grasp.grasp_swing_task(Ns)
soptions = vj.ILQROptions(max_iter=1000, penalty_init=2e4)   # the first subproblem is the penalty task
for name, task in (("penalty", penalty), ("grasp equality", exact)):
    s = vj.solve(task.problem, task.x0, jnp.zeros((Ns, 2)), task.params, task.durations, options=soptions)
    miss = float(bt.miss_distance(task.problem, s, task.params)[0])
    print(f"{name:15s} {vj.status_name(s.status):10s} {int(s.iterations):4d} iterations  J = {float(s.cost):.4f}  "
          f"miss = {miss:.1e} m")
'''),
    ("code", r'''
def grasped_cost(kappa_s):
    robot = exact.params["robot"][0]
    robot = robot._replace(maccepa=robot.maccepa._replace(kappa_s=kappa_s))
    return vj.solve(exact.problem, exact.x0, jnp.zeros((Ns, 2)), {**exact.params, "robot": (robot,)},
                    exact.durations, options=soptions).cost


kappa = 771.0
g = float(jax.grad(grasped_cost)(kappa))
fd = (float(grasped_cost(kappa + 1.0)) - float(grasped_cost(kappa - 1.0))) / 2.0
print(f"dJ*/dkappa_s through the grasp constraint: {g:.6g} per N/m (central difference {fd:.6g})")
'''),
]

# --------------------------------------------------------------------------------------
# 08 MJCF models through MuJoCo MJX
# --------------------------------------------------------------------------------------

#: What a cell prints when it skips an optional section (tests/test_notebooks.py then expects no figure from it).
SKIPPED_SECTION = "this section is skipped"

MJX_MD = """**MuJoCo MJX.** This notebook needs the optional extra `vsa_jax[mjx]` (MuJoCo and its JAX
implementation MJX; Python 3.11 or newer). If `mujoco` is not importable, the next cell installs
it into this kernel's Python with `pip install "vsa_jax[mjx]"` (pip takes the extra's
requirements from the installed `vsa_jax`), or stops and says what to do. MJCF models run in
float64 on the CPU only, so the cell also selects JAX's CPU backend before JAX starts
(`JAX_PLATFORMS=cpu`, unless the variable is set already)."""

MJX_INSTALL = r'''
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")  # from_mjcf refuses a GPU or TPU default backend
if importlib.util.find_spec("mujoco") is None:
    if sys.version_info < (3, 11):
        raise RuntimeError(f"MuJoCo MJX (vsa_jax[mjx]) needs Python >= 3.11; this kernel runs Python "
                           f"{sys.version.split()[0]}. Run this notebook in a newer Python.")
    error = pip_install("vsa_jax[mjx]")
    importlib.invalidate_caches()
    if error or importlib.util.find_spec("mujoco") is None:
        print(error[-2000:] or "pip succeeded, but mujoco is still not importable", file=sys.stderr)
        raise ModuleNotFoundError('Installing MuJoCo MJX failed (see above): run pip install "vsa_jax[mjx]" '
                                  "for this kernel's Python yourself, then run this cell again.") from None
'''

_MJCF_HEADER = header(
    "08 — Bring your own robot: MJCF models through MuJoCo MJX",
    """A robot that already exists as an MJCF model (MuJoCo's XML format) need not be written by
hand: `vsa_jax.models.mjcf.from_mjcf` reads the file, lets **MuJoCo MJX** (MuJoCo's JAX
implementation) compute the joint accelerations of its rigid-body tree, and drives each joint
with one of the library's actuator models — a MACCEPA with two servo motors (`MaccepaServo`), a
variable damper (`VariableDamping`) or a torque source (`Torque`). The result plugs into
`single_phase_problem` and `solve` like any hand-written model, and its masses and spring
constants are traced parameters: new values never recompile, and gradients reach them.

1. The package's two-link arm (`mjcf.ARM2_XML`) with a MACCEPA on both joints reaches a target.
2. A heavier forearm and a softer spring re-solve without compiling again; the gradient of the
   optimal cost with respect to the spring constant, checked against re-solves.
3. Gymnasium's reacher (if `gymnasium` is installed): a model written for simulation, edited
   with `mujoco.MjSpec` into one `from_mjcf` takes, and a fingertip reach.
4. Contacts inside a phase: the planar leg `mjcf.LEG2_XML` pushes off the ground (full run only).

More: `docs/adding_a_robot.md`, section 9 (what `from_mjcf` accepts and returns, and its
limits), and `vsa-bench mjcf` (this arm against the same arm written by hand).""")

MJCF = _MJCF_HEADER[:4] + [("md", MJX_MD), ("code", MJX_INSTALL)] + _MJCF_HEADER[4:] + [
    ("md", """## 1. The shipped two-link arm with two MACCEPA joints

`mjcf.ARM2_XML` is the path of `arm2.xml`, a planar arm hanging in the x-z plane (joint angles
from the downward vertical). Each joint gets a MACCEPA whose equilibrium angle (motor qm1) and
spring pre-tension (motor qm2) follow critically damped servos with commands u1 and u2.
`state_names` and `control_names` spell out the layout of x and u."""),
    ("code", r'''
import contextlib
import io

from vsa_jax.actuators import MaccepaParams
from vsa_jax.models import mjcf

with contextlib.redirect_stdout(io.StringIO()):
    import mujoco.mjx  # noqa: F401  (on import MJX prints that its optional GPU backend, warp, is absent)

spring = MaccepaParams(kappa_s=771.0, B=0.03, C=0.125, r_d=0.01)  # N/m, m, m, m
arm = mjcf.from_mjcf(mjcf.ARM2_XML, actuators={
    "shoulder": mjcf.MaccepaServo(spring, servo_a=20.0),   # servo bandwidth (rad/s)
    "elbow": mjcf.MaccepaServo(spring, servo_a=25.0),
})
print(f"joints {arm.joint_names}, bodies {arm.body_names}, masses {arm.params.body_mass} kg")
print(f"state x ({arm.state_dim}):")
for i, name in enumerate(arm.state_names):
    print(f"  x[{i:2d}] {name}")
print(f"controls u ({arm.control_dim}):")
for i, name in enumerate(arm.control_names):
    print(f"  u[{i}] {name:12s} in [{arm.u_min[i]:+.3f}, {arm.u_max[i]:+.3f}] rad")
print("arm.state(zeros(2)) =", np.asarray(arm.state(jnp.zeros(2))))
'''),
    ("md", """The reach: from hanging at rest to the joint angles q* = (0.4, 0.3) rad at rest after
0.6 s, N = 60 steps; running cost `1e-2 |u|^2`, terminal cost `100 (|q - q*|^2 + 0.1 |q'|^2)`.
The initial commands hold the pre-tension at 0.8 rad (at zero pre-tension the MACCEPA has no
stiffness and iLQR has no gradient to follow). The first solve compiles the MJX dynamics and
their derivatives (tens of seconds on a CPU); every later solve of the same problem reuses
that program."""),
    ("code", r'''
import time

N, T = 60, jnp.array([0.6])


def running_cost(x, u, prm):
    return 1e-2 * u @ u


def terminal_cost(x, prm):
    e = x[0:2] - prm["target"]
    return 100.0 * (e @ e + 0.1 * x[2:4] @ x[2:4])


problem = vj.single_phase_problem(lambda x, u, prm: arm.dynamics(x, u, prm["robot"]), N, running_cost,
                                  terminal_cost, arm.state_dim, arm.control_dim, arm.u_min, arm.u_max,
                                  integrator=arm.integrator)
params = {"robot": arm.params, "target": jnp.array([0.4, 0.3])}
x0 = arm.state(jnp.zeros(2))
u_init = jnp.broadcast_to(jnp.array([0.0, 0.8, 0.0, 0.8]), (N, 4))
options = vj.ILQROptions(max_iter=200, tol=1e-9)

t0 = time.perf_counter()
sol = jax.block_until_ready(vj.solve(problem, x0, u_init, params, T, options=options))
print(f"status {vj.status_name(sol.status)} after {int(sol.iterations)} iterations, J = {float(sol.cost):.6f} "
      f"(first solve, compile included: {time.perf_counter() - t0:.0f} s)")
print(f"final q = {np.round(np.asarray(sol.x[-1, :2]), 4)} rad (target {np.asarray(params['target'])}), "
      f"q' = {np.round(np.asarray(sol.x[-1, 2:4]), 4)} rad/s")
assert vj.status_name(sol.status) == "converged"
'''),
    ("code", r'''
t = problem.time_grid(T)
index = {name: i for i, name in enumerate(arm.state_names)}
fig, axes = plt.subplots(1, 3, figsize=(15, 3.8))
for j, joint in enumerate(arm.joint_names):
    axes[0].plot(t, sol.x[:, index[joint]], color=f"C{j}", label=joint)
    axes[0].axhline(float(params["target"][j]), color=f"C{j}", ls=":", lw=0.8)
    for motor, ls, what in (("qm1", "-", "equilibrium"), ("qm2", "--", "pre-tension")):
        axes[1].plot(t, sol.x[:, index[f"{joint}.{motor}"]], color=f"C{j}", ls=ls, label=f"{joint}.{motor} ({what})")
for i, name in enumerate(arm.control_names):
    axes[2].step(t[:-1], sol.u[:, i], where="post", color=f"C{i // 2}", ls="-" if name.endswith("u1") else "--",
                 label=name)
axes[0].set(title="Joint angles (dotted: target)", ylabel="q (rad)")
axes[1].set(title="Motor positions", ylabel="qm (rad)")
axes[2].set(title="Servo commands", ylabel="u (rad)")
for ax in axes:
    ax.set_xlabel("time (s)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
fig.tight_layout()
'''),
    ("md", """## 2. Traced parameters: new masses and springs, no new program

`arm.params` is an `MJCFParams` pytree: `body_mass` (one per body, the world first),
`body_inertia` and `actuators` (joint name -> actuator spec). Each is traced data: MJX recomputes
the mass matrix and the gravity forces from the new masses at every call. Below the forearm
gets 0.45 kg instead of 0.3 kg, and both springs get kappa_s = 600 N/m instead of 771 N/m;
`vj.compile_count()` (the solver programs built so far in this process) does not change."""),
    ("code", r'''
def with_kappa(robot, kappa):
    """The robot's parameters with spring constant kappa (N/m) on every MACCEPA joint."""
    springs = {name: a._replace(maccepa=a.maccepa._replace(kappa_s=kappa)) for name, a in robot.actuators.items()}
    return robot._replace(actuators=springs)


masses = np.array(arm.params.body_mass)
masses[arm.body_names.index("forearm")] = 0.45
variants = {"forearm 0.45 kg": arm.params._replace(body_mass=masses), "kappa_s 600 N/m": with_kappa(arm.params, 600.0)}

before = vj.compile_count()
solutions = {"as in arm2.xml": sol}
for label, robot in variants.items():
    t0 = time.perf_counter()
    s = jax.block_until_ready(vj.solve(problem, x0, u_init, {**params, "robot": robot}, T, options=options))
    solutions[label] = s
    print(f"{label:16s} {vj.status_name(s.status)} after {int(s.iterations):3d} iterations, J = {float(s.cost):.6f}, "
          f"{1e3 * (time.perf_counter() - t0):.0f} ms")
print(f"compile_count: {before} before, {vj.compile_count()} after")
assert vj.compile_count() == before
'''),
    ("code", r'''
fig, axes = plt.subplots(1, 2, figsize=(11, 3.5))
for label, s in solutions.items():
    for j, joint in enumerate(arm.joint_names):
        axes[j].plot(t, s.x[:, j], label=label)
for j, joint in enumerate(arm.joint_names):
    axes[j].axhline(float(params["target"][j]), color="k", ls=":", lw=0.8)
    axes[j].set(title=f"{joint} angle", xlabel="time (s)", ylabel="q (rad)")
    axes[j].grid(alpha=0.3)
axes[0].legend(fontsize=8)
fig.tight_layout()
'''),
    ("md", """**The gradient of the optimal cost with respect to kappa_s.** By the envelope theorem,
dJ*/dkappa_s is the partial derivative of the cost at the optimal controls: the controls' own
change does not count to first order, because J is stationary in them at the optimum (and the
control bounds do not depend on kappa_s). So `jax.grad` of `vj.rollout` — which returns the
states, the pre-impact states and the cost — at `sol.u` gives it, through MJX. The check: a
central difference of two re-solves at kappa_s +- 2 N/m (the compiled program again). The
gradient through `solve` itself (`jax.grad` of `solve(...).cost`, notebook 06) gives the same
number, but its program compiles for minutes through MJX."""),
    ("code", r'''
kappa, h = 771.0, 2.0


def cost_at_optimal_controls(k):
    return vj.rollout(problem, x0, sol.u, {**params, "robot": with_kappa(arm.params, k)}, T)[2]


envelope = float(jax.grad(cost_at_optimal_controls)(jnp.asarray(kappa)))
resolved = [float(vj.solve(problem, x0, u_init, {**params, "robot": with_kappa(arm.params, k)}, T,
                           options=options).cost) for k in (kappa - h, kappa + h)]
central = (resolved[1] - resolved[0]) / (2 * h)
print(f"dJ*/dkappa_s: envelope (jax.grad of the rollout) {envelope:.8e} per N/m")
print(f"              central difference of re-solves   {central:.8e} per N/m "
      f"(relative difference {abs(envelope - central) / abs(central):.1e})")
assert abs(envelope - central) < 1e-3 * abs(central)
assert vj.compile_count() == before
'''),
    ("md", """## 3. A model from elsewhere: Gymnasium's reacher

Gymnasium ships the MJCF of its `Reacher` environment inside the package
(`gymnasium/envs/mujoco/assets/reacher.xml`): a two-link arm in the horizontal plane (hinges
`joint0`, `joint1`), a fingertip, and a target on two slide joints that the environment moves at
random. It was written for simulation: `joint1` and the target's slides have joint limits, and
MuJoCo `<motor>`s drive the joints. `from_mjcf` takes contact- and constraint-free models whose
joints are driven by the library's actuator models only, so it refuses the file and names each
cause. (This section needs `pip install gymnasium`; without it, it is skipped.)"""),
    ("code", r'''
SKIP = "gymnasium is not installed: pip install gymnasium; this section is skipped"
try:
    import gymnasium
except ImportError:
    REACHER_XML = None
    print(SKIP)
else:
    REACHER_XML = Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets" / "reacher.xml"
    print(f"gymnasium {gymnasium.__version__}: {REACHER_XML.name}")
    try:
        mjcf.from_mjcf(REACHER_XML)
    except mjcf.MJCFConstraintError as error:
        print(f"MJCFConstraintError: {error}")
'''),
    ("md", """**Editing the model with `mujoco.MjSpec`.** `MjSpec.from_file` parses the MJCF into an
editable tree; `to_xml()` writes it back. The edit: keep the motors' torque limits (gear x
control range) for `mjcf.Torque`, delete the motors, delete the target's slide joints (the
target body stays, welded to the world, as the marker of the goal, moved to the goal), and make
every joint unlimited. Gravity acts along the hinge axes, so it does no work in this plane; the
joints' armature (1 kg m^2) and damping (1 N m s/rad) stay as in the file."""),
    ("code", r'''
GOAL = (-0.05, 0.15)  # m, in the arena's x-y plane


def edit_reacher(path, goal):
    """reacher.xml as from_mjcf takes it: (the MJCF string, joint name -> motor torque limit in N m)."""
    spec = mujoco.MjSpec.from_file(str(path))
    limits = {motor.target: float(motor.gear[0] * motor.ctrlrange[1]) for motor in spec.actuators}
    for motor in list(spec.actuators):
        spec.delete(motor)
    target = spec.body("target")
    for joint in list(target.joints):
        spec.delete(joint)
    target.pos = [goal[0], goal[1], target.pos[2]]
    for joint in spec.joints:
        joint.limited = mujoco.mjtLimited.mjLIMITED_FALSE
    return spec.to_xml(), limits


if REACHER_XML is None:
    print(SKIP)
else:
    reacher_xml, limits = edit_reacher(REACHER_XML, GOAL)
    reacher = mjcf.from_mjcf(reacher_xml, {joint: mjcf.Torque(limit) for joint, limit in limits.items()})
    m = reacher.mj_model
    print(f"joints {reacher.joint_names}, torque limits {limits} N m")
    print(f"state {reacher.state_names}, controls {reacher.control_names}")
    print(f"bodies {reacher.body_names}, masses {np.round(reacher.params.body_mass, 4)} kg (from the geoms)")
'''),
    ("md", """**A fingertip reach.** The fingertip's position by forward kinematics in `jnp`: the
link lengths are the offsets of the bodies in the XML (`body1` sits 0.1 m along `body0`'s x axis,
the `fingertip` 0.11 m along `body1`'s), the hinges turn about z. The task: from the arm
stretched along x at rest, put the fingertip on the target in 0.4 s and stop there (terminal
cost `1e4 |p - p*|^2 + |q'|^2`, running cost `1e-3 |u|^2`). The last line checks the
forward kinematics against MuJoCo's own (`mj_kinematics` on the edited model)."""),
    ("code", r'''
if REACHER_XML is None:
    print(SKIP)
else:
    L0, L1 = float(m.body("body1").pos[0]), float(m.body("fingertip").pos[0])
    goal = jnp.asarray(m.body("target").pos[:2])

    def fingertip(q):
        return jnp.array([L0 * jnp.cos(q[0]) + L1 * jnp.cos(q[0] + q[1]),
                          L0 * jnp.sin(q[0]) + L1 * jnp.sin(q[0] + q[1])])

    def reach_cost(x, prm):
        e = fingertip(x[:2]) - prm["goal"]
        return 1e4 * e @ e + x[2:4] @ x[2:4]

    Nr, Tr = 50, jnp.array([0.4])
    reach = vj.single_phase_problem(lambda x, u, prm: reacher.dynamics(x, u, prm["robot"]), Nr,
                                    lambda x, u, prm: 1e-3 * u @ u, reach_cost, reacher.state_dim,
                                    reacher.control_dim, reacher.u_min, reacher.u_max, integrator=reacher.integrator)
    rsol = vj.solve(reach, reacher.state(jnp.zeros(2)), jnp.zeros((Nr, 2)), {"robot": reacher.params, "goal": goal},
                    Tr, options=vj.ILQROptions(max_iter=200, tol=1e-9))
    tip = np.asarray(jax.vmap(fingertip)(rsol.x[:, :2]))
    print(f"status {vj.status_name(rsol.status)} after {int(rsol.iterations)} iterations, J = {float(rsol.cost):.4f}")
    print(f"fingertip misses the target by {1e3 * np.linalg.norm(tip[-1] - np.asarray(goal)):.2f} mm, "
          f"peak torque {float(jnp.max(jnp.abs(rsol.u))):.1f} N m")
    data = mujoco.MjData(m)
    data.qpos[:] = np.asarray(rsol.x[-1, :2])
    mujoco.mj_kinematics(m, data)
    print(f"|fingertip - MuJoCo's fingertip| = {np.linalg.norm(tip[-1] - data.body('fingertip').xpos[:2]):.1e} m")
    assert vj.status_name(rsol.status) == "converged"

    tr = reach.time_grid(Tr)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for k in np.linspace(0, Nr, 6).astype(int):
        q = np.asarray(rsol.x[k, :2])
        elbow = L0 * np.array([np.cos(q[0]), np.sin(q[0])])
        axes[0].plot([0, elbow[0], tip[k, 0]], [0, elbow[1], tip[k, 1]], "o-", color="C0",
                     alpha=0.25 + 0.75 * k / Nr, ms=3)
    axes[0].plot(tip[:, 0], tip[:, 1], "C1", label="fingertip")
    axes[0].plot(*np.asarray(goal), "rx", ms=10, label="target")
    axes[0].set(title="Arm every 0.08 s (top view)", xlabel="x (m)", ylabel="y (m)", aspect="equal")
    axes[0].legend(fontsize=8)
    for j, joint in enumerate(reacher.joint_names):
        axes[1].plot(tr, rsol.x[:, j], label=joint)
        axes[2].step(tr[:-1], rsol.u[:, j], where="post", label=reacher.control_names[j])
    axes[1].set(title="Joint angles", xlabel="time (s)", ylabel="q (rad)")
    axes[2].set(title="Joint torques", xlabel="time (s)", ylabel="tau (N m)")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    axes[2].legend(fontsize=8)
    fig.tight_layout()
'''),
    ("md", """## 4. Contacts inside a phase

`from_mjcf(..., contacts=True)` keeps a model's contacts: MuJoCo's soft contact model acts inside
a phase, as part of the continuous dynamics (its constraint solver at one iteration, so that
reverse mode works). The package ships a model for it, `mjcf.LEG2_XML`: a planar leg whose hip
slides vertically above a ground plane. `docs/adding_a_robot.md` (section 9, *Contacts inside a
phase*) explains the settings, what one solver iteration means and when the library's hybrid
phases (a touchdown as a transition between phases) are the better choice, and
`vsa-bench mjcf-contact` solves this push-off with a jump, in one phase and as stance + flight
phases. The push-off compiles for about a minute on a CPU, so it runs only in the full run (not
in quick mode): raise the hip by 3 cm in 0.25 s and leave it rising at 1 m/s, the foot pressing
on the plane."""),
    ("code", r'''
if QUICK:
    print("quick mode: the contact push-off is skipped (it compiles for about a minute)")
else:
    leg = mjcf.from_mjcf(mjcf.LEG2_XML, actuators={"hip": mjcf.Torque(8.0), "knee": mjcf.Torque(8.0)},
                         contacts=True)
    print(f"state {leg.state_names}, solver iterations {leg.mj_model.opt.iterations}")
    push = vj.single_phase_problem(lambda x, u, prm: leg.dynamics(x, u, prm["robot"]), 50,
                                   lambda x, u, prm: 1e-3 * u @ u,
                                   lambda x, prm: 1000.0 * (x[0] + 0.07) ** 2 + 10.0 * (x[3] - 1.0) ** 2,
                                   leg.state_dim, leg.control_dim, leg.u_min, leg.u_max, integrator=leg.integrator)
    lsol = vj.solve(push, leg.state(jnp.array([-0.0995, 0.5, -1.0])), jnp.zeros((50, 2)), {"robot": leg.params},
                    jnp.array([0.25]), options=vj.ILQROptions(max_iter=200, tol=1e-9))
    print(f"status {vj.status_name(lsol.status)} after {int(lsol.iterations)} iterations: the hip ends at "
          f"{float(lsol.x[-1, 0]):.4f} m rising at {float(lsol.x[-1, 3]):.4f} m/s (target -0.07 m, 1 m/s)")
'''),
]


NOTEBOOKS = {
    "01_quickstart.ipynb": QUICKSTART,
    "02_brachiation.ipynb": BRACHIATION,
    "03_hopper.ipynb": HOPPER,
    "04_learned_dynamics.ipynb": LEARNING,
    "05_batch_multistart.ipynb": BATCH,
    "06_differentiable.ipynb": DIFFERENTIABLE,
    "07_constraints.ipynb": CONSTRAINTS,
    "08_mjcf.ipynb": MJCF,
}


def build(cells) -> nbformat.NotebookNode:
    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    for i, (kind, source) in enumerate(cells):
        source = textwrap.dedent(source).strip("\n")
        cell = nbformat.v4.new_markdown_cell(source) if kind == "md" else nbformat.v4.new_code_cell(source)
        cell["id"] = f"cell-{i:02d}"  # stable ids: regenerating gives the same file
        nb.cells.append(cell)
    nbformat.validate(nb)
    return nb


# --------------------------------------------------------------------------------------
# Executing the notebooks
# --------------------------------------------------------------------------------------

FIGURE_DPI = 72  # stored figures: readable, and a few tens of kB each
CELL_TIMEOUT_S = 600
_PLOTS = re.compile(r"\bplt\.|\bbplot\.draw_")


def plots(source: str) -> bool:
    """Whether a code cell draws a figure (so that its stored outputs must hold an image)."""
    return bool(_PLOTS.search(source))


def kernel_env(*, fast_compile: bool = False, base=None) -> dict:
    """The environment of a quick-mode kernel: ``base`` (default: this process') with VSA_QUICK=1.

    ``fast_compile`` selects XLA's cheaper optimisation level (quick mode is dominated by
    compiles; the test uses it, stored outputs are made without it).
    """
    env = dict(os.environ if base is None else base)
    env["VSA_QUICK"] = "1"
    env["MPLBACKEND"] = "module://matplotlib_inline.backend_inline"
    # See the set-up cell; the kernel inherits it before JAX starts.
    env.setdefault("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")
    if fast_compile:
        env["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1"
    else:
        env.pop("JAX_DISABLE_MOST_OPTIMIZATIONS", None)
    return env


def execute(nb: nbformat.NotebookNode, env: dict, timeout: int = CELL_TIMEOUT_S) -> nbformat.NotebookNode:
    """Run ``nb`` in place, top to bottom, in a fresh ``python3`` kernel started with ``env``
    and ``notebooks/`` as its working directory; raises ``nbclient.exceptions.CellExecutionError``
    (with the traceback) on the first failing cell. Returns ``nb`` without volatile metadata."""
    import nbclient  # the dev extra; only needed to execute

    with tempfile.TemporaryDirectory() as rc_dir:
        # A matplotlibrc of its own: figures do not depend on the user's matplotlib settings.
        Path(rc_dir, "matplotlibrc").write_text(f"figure.dpi: {FIGURE_DPI}\nsavefig.dpi: figure\n")
        client = nbclient.NotebookClient(nb, timeout=timeout, kernel_name="python3", record_timing=False,
                                         resources={"metadata": {"path": str(HERE)}})
        client.execute(env={**env, "MATPLOTLIBRC": rc_dir})
    return strip_volatile(nb)


def strip_volatile(nb: nbformat.NotebookNode) -> nbformat.NotebookNode:
    """Drop what changes from run to run or machine to machine besides the outputs themselves
    (the kernel's language details, per-cell execution metadata) and merge consecutive prints
    to one stream into one output, as Jupyter shows them."""
    nb.metadata["language_info"] = {"name": "python"}
    for cell in nb.cells:
        cell.metadata.pop("execution", None)
        if cell.cell_type != "code":
            continue
        merged = []
        for output in cell.outputs:
            previous = merged[-1] if merged else None
            if (output.output_type == "stream" and previous is not None and previous.output_type == "stream"
                    and previous.name == output.name):
                previous.text += output.text
            else:
                merged.append(output)
        cell.outputs = merged
    return nb


def keep_outputs(new: nbformat.NotebookNode, old: nbformat.NotebookNode) -> bool:
    """Copy the outputs of ``old`` into ``new`` if their code cells are the same; says whether it did."""
    code = lambda nb: [c.source for c in nb.cells if c.cell_type == "code"]  # noqa: E731
    if code(new) != code(old):
        return False
    old_code = iter(c for c in old.cells if c.cell_type == "code")
    for cell in new.cells:
        if cell.cell_type == "code":
            stored = next(old_code)
            cell.outputs, cell.execution_count = copy.deepcopy(stored.outputs), stored.execution_count
    return True


def _selected(names) -> list[str]:
    if not names:
        return list(NOTEBOOKS)
    chosen = []
    for name in names:
        stem = Path(name).name.removesuffix(".ipynb")
        match = [nb for nb in NOTEBOOKS if nb.removesuffix(".ipynb") == stem or nb.split("_")[0] == stem]
        if len(match) != 1:
            raise SystemExit(f"unknown notebook {name!r}; the notebooks are {', '.join(NOTEBOOKS)}")
        chosen += match
    return chosen


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Generate the tutorial notebooks in notebooks/.")
    parser.add_argument("--execute", nargs="*", metavar="NOTEBOOK",
                        help="also run these notebooks (all when none is named; e.g. 02 or 02_brachiation) "
                             "in quick mode and store their outputs")
    args = parser.parse_args(argv)
    to_run = set(_selected(args.execute)) if args.execute is not None else set()
    env = kernel_env()
    failed = []
    for name, cells in NOTEBOOKS.items():
        path = HERE / name
        nb = build(cells)
        if name in to_run:
            print(f"executing {name} in quick mode ...", flush=True)
            try:
                execute(nb, env)
            except Exception as error:  # nbclient's CellExecutionError, a timeout or a dead kernel
                print(f"{name} failed, left as it was:\n{error}", file=sys.stderr)
                failed.append(name)
                continue
            note = "with outputs"
        elif path.is_file() and keep_outputs(nb, nbformat.read(path, as_version=4)):
            note = "stored outputs kept" if any(c.get("outputs") for c in nb.cells) else "without outputs"
        else:
            note = f"without outputs: run {Path(__file__).name} --execute {name.split('_')[0]}"
        nbformat.write(nb, path)
        print(f"wrote {path} ({note})")
    if failed:
        print(f"not executed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
