"""`vsa-bench mjcf`: a robot from an MJCF file through MuJoCo MJX, against the same robot by hand.

What it shows. The planar two-link arm shipped as ``vsa_jax/models/data/arm2.xml``
(:data:`vsa_jax.models.mjcf.ARM2_XML`), a MACCEPA with two servo motors on each joint
(:class:`vsa_jax.models.mjcf.MaccepaServo`), reaches a joint-space target at rest. The
same task is solved twice from the same start: with the MJX rigid-body dynamics
(``backend="mjx"``) and with the arm written by hand (``backend="hand"``: the library's
two-link rigid body :func:`vsa_jax.models.brachiation.joint_acceleration` with the same
masses, inertias, lengths and joint damping). Both must converge to the same optimum
(controls within 1e-6). Each row reports the compile time (first solve minus a compiled
solve), the wall time of a compiled solve (median of ``repeats``), the iterations and the
time per iteration.

Co-design gradient. The derivative of the optimal cost with respect to the MACCEPA
spring constant kappa_s (both joints), through the MJX model, against central
differences of converged re-solves: by the envelope theorem the reverse-mode gradient of
the rollout cost at the optimal controls (always), and the solver's implicit gradient
``jax.grad`` of ``solve(...).cost`` (full run only: its program compiles for minutes).

Assumptions. The task: N steps over T seconds, running cost 1e-2 |u|^2, terminal cost
100 (|q - q*|^2 + 0.1 |q'|^2), start at rest hanging down with the motors at qm = 0
and the initial controls holding the pre-tension at 0.8 rad (at zero pre-tension the
MACCEPA has no stiffness and iLQR stops at once, docs/adding_a_robot.md). Semi-implicit
Euler for both backends. Times are of this machine's CPU and vary with its load.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..ilqr import ILQROptions, rollout, solve
from ..tasks import mjcf as tasks
from . import framework
from .common import comparison_table, timed_solves

TASK = "vsa_jax.tasks.mjcf:reach_task"
BACKENDS = tasks.ARM_BACKENDS
HEADER = ("model", "backend", "status", "iterations", "solve_s", "per_iteration_ms", "compile_s", "cost")


@dataclasses.dataclass(frozen=True)
class MJCFSettings:
    """The settings of the comparison (:func:`settings`).

    Attributes:
        num_steps: time steps N of the reach.
        duration: T (s).
        target: the joint target q* (rad), (shoulder, elbow).
        max_iter: iLQR iteration limit.
        tol: iLQR's stationarity tolerance.
        repeats: compiled solves timed per backend (the median is reported).
        fd_step: the kappa_s step of the central differences (N/m).
        implicit_gradient: also differentiate through ``solve`` (compiles for minutes).
        seed: unused (the experiment has no random choice); kept for the CLI.
    """

    num_steps: int = 60
    duration: float = 0.6
    target: tuple[float, float] = (0.4, 0.3)
    max_iter: int = 200
    tol: float = 1e-9
    repeats: int = 5
    fd_step: float = 2.0
    implicit_gradient: bool = True
    seed: int = 0


def settings(quick: bool, seed: int) -> MJCFSettings:
    """The full settings, or the quick ones (one timed repeat, no implicit gradient)."""
    if quick:
        return MJCFSettings(repeats=1, implicit_gradient=False, seed=seed)
    return MJCFSettings(seed=seed)


def task_kwargs(s: MJCFSettings, backend: str) -> dict:
    """The keyword arguments of :func:`vsa_jax.tasks.mjcf.reach_task` for ``backend``."""
    return {"backend": backend, "num_steps": s.num_steps, "duration": s.duration, "target": list(s.target)}


def reaching_case(s: MJCFSettings, backend: str, robot=None):
    """(problem, x0, u_init, params, durations, options) of the reach; ``robot`` replaces
    the default robot parameters of ``backend``."""
    task = tasks.reach_task(**task_kwargs(s, backend))
    params = task.params if robot is None else dict(task.params, robot=robot)
    return (task.problem, task.x0, tasks.arm_u_init(s.num_steps), params, task.durations,
            ILQROptions(max_iter=s.max_iter, tol=s.tol))


def time_backend(s: MJCFSettings, backend: str) -> tuple[dict, object, tuple]:
    """One JSON row, the solution and the case (:func:`reaching_case`) of ``backend``."""
    case = reaching_case(s, backend)
    sol, fields = timed_solves(*case, s.repeats)
    return {"model": "arm2", "backend": backend, **fields}, sol, case


def spring_gradient(s: MJCFSettings, case: tuple, sol) -> dict:
    """dJ*/d kappa_s through the MJX model (``case``, its solution ``sol``): envelope
    (rollout) and, if asked, implicit."""
    problem, x0, u0, params, T, options = case
    kappa = tasks.SPRING.kappa_s

    def with_k(k):
        return dict(params, robot=tasks.with_spring_constant(params["robot"], k))

    envelope = jax.grad(lambda k: rollout(problem, x0, sol.u, with_k(k), T)[2])(jnp.asarray(kappa))
    costs = [solve(problem, x0, u0, with_k(k), T, options=options).cost for k in (kappa - s.fd_step, kappa + s.fd_step)]
    out = {"kappa_s": kappa, "central_difference": float((costs[1] - costs[0]) / (2 * s.fd_step)),
           "envelope": float(envelope), "implicit": None, "implicit_s": None}
    if s.implicit_gradient:
        t0 = time.perf_counter()
        implicit = jax.grad(lambda k: solve(problem, x0, u0, with_k(k), T, options=options).cost)(jnp.asarray(kappa))
        out["implicit"], out["implicit_s"] = float(implicit), time.perf_counter() - t0
    return out


def compute(s: MJCFSettings, progress) -> framework.ExperimentResult:
    from ..plotting import mjcf as plots

    rows, sols, cases = [], {}, {}
    for backend in progress.bar(BACKENDS, "mjcf solves"):
        row, sols[backend], cases[backend] = time_backend(s, backend)
        rows.append(row)
    du = float(jnp.max(jnp.abs(sols["mjx"].u - sols["hand"].u)))
    with progress.stage("mjcf spring gradient"):
        grad = spring_gradient(s, cases["mjx"], sols["mjx"])
    rel = {k: abs(grad[k] - grad["central_difference"]) / abs(grad["central_difference"])
           for k in ("envelope", "implicit") if grad[k] is not None}
    t = cases["mjx"][0].time_grid(cases["mjx"][4])
    trajectories = {b: {"t": t, "x": np.asarray(sols[b].x), "u": np.asarray(sols[b].u)} for b in BACKENDS}
    comparison = (framework.Quantity("max |u_mjx - u_hand|", du, None, "rad"),
                  *(framework.Quantity(f"dJ*/dkappa_s {k}, relative error vs re-solves", v, None, "")
                    for k, v in rel.items()))
    solutions = {b: framework.saved_solution(TASK, task_kwargs(s, b), cases[b][1], sols[b], cases[b][3])
                 for b in BACKENDS}
    summary = {"rows": rows, "max_control_difference": du, "spring_gradient": grad, "gradient_relative_error": rel,
               "target": list(s.target)}
    return framework.ExperimentResult(
        summary=summary, comparison=comparison, solutions=solutions,
        arrays={f"{b}_{k}": v for b, tr in trajectories.items() for k, v in tr.items()},
        figures={"mjcf_reach.png": lambda path: plots.reach_figure(trajectories, s.target, path)},
        tables=(comparison_table([[r[k] for k in HEADER] for r in rows], header=HEADER),),
        records={"solve_s": {r["backend"]: r["solve_s"] for r in rows}})


EXPERIMENT = framework.Experiment(name="mjcf", settings=settings, compute=compute)


def run(out_dir, quick: bool = False, seed: int = 0) -> dict:
    return framework.run(EXPERIMENT, out_dir, quick=quick, seed=seed)
