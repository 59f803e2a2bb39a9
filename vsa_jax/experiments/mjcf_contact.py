"""`vsa-bench mjcf-contact`: a planar leg in MuJoCo's soft contact, inside one phase and as hybrid phases.

What it shows. The planar leg shipped as ``vsa_jax/models/data/leg2.xml``
(:data:`vsa_jax.models.mjcf.LEG2_XML`, torque sources on hip and knee, MJX's contact
solver at one iteration) solves three tasks from the same standing start
(:mod:`vsa_jax.tasks.mjcf`):

- ``push-off``: raise the hip and leave it rising, the foot in contact throughout: a
  soft contact inside one phase, the contact forces found by MJX at every step.
- ``jump-1-phase``: reach a hip height at rest (the apex of a jump) that needs the foot to
  leave the plane, still in that one phase. A linearisation about a trajectory in contact
  does not see the flight that lift-off starts.
- ``jump-2-phases``: the same jump as the library's hybrid problem: a stance phase with
  the contact, then a flight phase of the leg without contacts; the foot off the plane at
  the switch (a via inequality) and above it throughout the flight (a path inequality).

Every solution is checked against MuJoCo's C code along its trajectory: the joint
accelerations of MJX against C's with the contact solver at one iteration (the same
model) and at its default 100 (the converged contact forces: where they differ, the
solution relies on the one-iteration approximation, as when the foot slides), and the
normal contact force and the foot's clearance per step, which the figure draws.

Assumptions. Costs, start and leg: :mod:`vsa_jax.tasks.mjcf`. Fixed phase durations.
Zero initial torques. Times are of this machine's CPU and vary with its load; each
problem compiles once (a minute on two cores), the compile time being the first solve
minus the median of the timed re-solves.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ..ilqr import ILQROptions
from ..tasks import mjcf as tasks
from . import framework
from .common import comparison_table, timed_solves

NAME = "mjcf_contact"
HEADER = ("task", "phases", "status", "iterations", "solve_s", "per_iteration_ms", "compile_s", "cost",
          "hip_height_m", "hip_speed_m_s", "min_clearance_mm", "final_clearance_mm")


@dataclasses.dataclass(frozen=True)
class ContactSettings:
    """The settings of the contact tasks (:func:`settings`).

    Attributes:
        push_off_steps, push_off_duration: N and T (s) of the push-off.
        push_off_rise, push_off_speed: its hip rise (m) and final hip speed (m/s).
        jump_steps, jump_durations: N and T (s) of stance and flight; the one-phase jump
            has their sums.
        jump_rise: the hip's rise (m) at the jump's end, reached at rest (its apex).
        max_iter, tol: iLQR's iteration limit (of all augmented-Lagrangian subproblems
            together) and its stationarity tolerance.
        repeats: compiled solves timed per task (the median is reported).
        seed: unused (the experiment has no random choice); kept for the CLI.
    """

    push_off_steps: int = 50
    push_off_duration: float = 0.25
    push_off_rise: float = 0.0295
    push_off_speed: float = 1.0
    jump_steps: tuple[int, int] = (50, 20)
    jump_durations: tuple[float, float] = (0.25, 0.10)
    jump_rise: float = 0.10
    max_iter: int = 400
    tol: float = 1e-9
    repeats: int = 3
    seed: int = 0


def settings(quick: bool, seed: int) -> ContactSettings:
    """The full settings, or the quick ones (one timed repeat; compiling dominates either way)."""
    return ContactSettings(repeats=1 if quick else 3, seed=seed)


def task_cases(s: ContactSettings) -> dict[str, tuple[str, dict]]:
    """Task name -> (task builder, its keyword arguments)."""
    return {
        "push-off": ("vsa_jax.tasks.mjcf:push_off_task",
                     {"num_steps": s.push_off_steps, "duration": s.push_off_duration, "rise": s.push_off_rise,
                      "speed": s.push_off_speed}),
        "jump-1-phase": ("vsa_jax.tasks.mjcf:jump_task",
                         {"phases": 1, "num_steps": [sum(s.jump_steps)], "durations": [sum(s.jump_durations)],
                          "rise": s.jump_rise, "speed": 0.0}),
        "jump-2-phases": ("vsa_jax.tasks.mjcf:jump_task",
                          {"phases": 2, "num_steps": list(s.jump_steps), "durations": list(s.jump_durations),
                           "rise": s.jump_rise, "speed": 0.0}),
    }


def check_with_mujoco(x: np.ndarray, u: np.ndarray) -> dict:
    """Along states x (N+1, 6) under torques u (N, 2), MuJoCo's C code on leg2.xml: the
    largest difference of its joint accelerations from those of the MJX dynamics (rad/s^2),
    with the contact solver at one iteration, the MJX model's own ``mj_model``
    (``"one_iteration"``), and at MuJoCo's default 100 (``"converged"``); and the normal
    contact force (N) per step of the one-iteration model, the one the solver optimised."""
    import mujoco

    leg = tasks.leg_model(True)
    mjx_qacc = np.asarray(jax.vmap(lambda xk, uk: leg.dynamics(xk, uk, leg.params)[3:6])(x[:-1], u))
    out = {"force": np.zeros(len(u))}
    wrench = np.zeros(6)
    converged = mujoco.MjModel.from_xml_path(tasks.mjcf.LEG2_XML)  # MuJoCo's default solver iterations
    for solver, m in (("one_iteration", leg.mj_model), ("converged", converged)):
        d = mujoco.MjData(m)
        qacc = np.zeros((len(u), 3))
        for k in range(len(u)):
            d.qpos[:], d.qvel[:] = x[k, :3], x[k, 3:]
            d.qfrc_applied[:] = (0.0, *u[k])
            mujoco.mj_forward(m, d)
            qacc[k] = d.qacc
            if m is leg.mj_model:
                for i in range(d.ncon):
                    mujoco.mj_contactForce(m, d, i, wrench)
                    out["force"][k] += wrench[0]
        out[solver] = float(np.max(np.abs(qacc - mjx_qacc)))
    return out


def solve_case(s: ContactSettings, builder: str, kwargs: dict) -> tuple[dict, object, object, np.ndarray]:
    """One JSON row, the solution, the task of one case (``builder(**kwargs)``) and the
    foot's clearance (m) along the solution."""
    task = framework.task_builder(builder)(**kwargs)
    problem = task.problem
    sol, fields = timed_solves(problem, task.x0, jnp.zeros((problem.num_steps, 2)), task.params, task.durations,
                               ILQROptions(max_iter=s.max_iter, tol=s.tol), s.repeats)
    x = np.asarray(sol.x)
    clearance = np.asarray(jax.vmap(tasks.foot_clearance)(sol.x))
    row = {"model": "leg2", "backend": "mjx", "phases": problem.num_phases, **fields,
           "constraint_violation": float(sol.constraint_violation), "hip_height_m": float(x[-1, 0]),
           "hip_speed_m_s": float(x[-1, 3]), "target_height_m": float(task.params["height"]),
           "min_clearance_mm": 1e3 * float(clearance.min()), "final_clearance_mm": 1e3 * float(clearance[-1])}
    return row, sol, task, clearance


def compute(s: ContactSettings, progress) -> framework.ExperimentResult:
    from ..plotting import mjcf as plots

    rows, curves, solutions = {}, {}, {}
    for case, (builder, kwargs) in progress.bar(task_cases(s).items(), "contact solves"):
        row, sol, task, clearance = solve_case(s, builder, kwargs)
        check = check_with_mujoco(np.asarray(sol.x), np.asarray(sol.u))
        row["qacc_vs_mujoco_one_iteration"] = check["one_iteration"]
        row["qacc_vs_mujoco_converged"] = check["converged"]
        rows[case] = {"task": case, **row}
        curves[case] = {"t": task.problem.time_grid(sol.durations), "x": np.asarray(sol.x), "u": np.asarray(sol.u),
                        "force": check["force"], "clearance": clearance,
                        "switches": task.problem.switching_times(sol.durations)[:-1],
                        "target": row["target_height_m"]}
        solutions[case] = framework.saved_solution(builder, kwargs, task.x0, sol, task.params)
    comparison = tuple(framework.Quantity(f"{case}: status, iterations", f"{r['status']}, {r['iterations']}")
                       for case, r in rows.items())
    comparison += tuple(
        framework.Quantity(f"{case}: max |qacc_mjx - qacc_mujoco|, 1 / 100 solver iterations",
                           f"{r['qacc_vs_mujoco_one_iteration']:.2g} / {r['qacc_vs_mujoco_converged']:.2g}", None,
                           "rad/s^2") for case, r in rows.items())
    summary = {"rows": list(rows.values())}
    return framework.ExperimentResult(
        summary=summary, comparison=comparison, solutions=solutions,
        arrays={f"{case}_{k}": v for case, c in curves.items() for k, v in c.items() if k != "target"},
        figures={"mjcf_contact.png": lambda path: plots.contact_figure(curves, path)},
        tables=(comparison_table([[r[k] for k in HEADER] for r in rows.values()], header=HEADER),),
        records={"solve_s": {case: r["solve_s"] for case, r in rows.items()}})


EXPERIMENT = framework.Experiment(name=NAME, settings=settings, compute=compute)


def run(out_dir, quick: bool = False, seed: int = 0) -> dict:
    return framework.run(EXPERIMENT, out_dir, quick=quick, seed=seed)
