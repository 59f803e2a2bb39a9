"""The brachiator's MACCEPA design and the implicit gradient of the optimal swing cost
with respect to it, shared by ``experiments.codesign`` (the swing with the grasp as a
penalty) and ``experiments.constraints`` (the grasp as an equality, with or without
motor limits).

The design vector d holds the MACCEPA fields a builder can change (``DESIGN_NAMES``),
optimised as z = log(d / d_thesis) within ``BOUND_FACTORS`` of the thesis' values, and
the swing time as log T within ``tasks.brachiation.T_BOUNDS``. J*(z, log T) is the cost
:func:`vsa_jax.solve` converges to; ``jax.value_and_grad`` through the solve gives its
implicit (adjoint) gradient at the converged solution, NaN where it is not defined.

- :func:`cost_and_gradient`: the compiled program of one task builder and solver options;
- :class:`Point` and :class:`Evaluator`: one evaluation of J* and its gradient;
- :func:`gradient_check`: the implicit gradient against central differences of re-solves;
- :func:`design_path`: projected Adam on (z, log T) with the library's outer loop.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import xla_tuning
from ..ilqr import ILQROptions, Solution, Status, solve
from ..models import brachiation as br
from ..outer import Evaluation, OuterMethod, OuterOptions, OuterResult, minimise
from ..plotting.brachiation import actuator_profiles
from ..tasks.brachiation import T_BOUNDS

DESIGN_NAMES = ("kappa_s", "B", "C", "r_d")
DESIGN_UNITS = ("N/m", "m", "m", "m")
BOUND_FACTORS = (0.5, 2.0)
#: Units of the variables a gradient check can differentiate by: the design's and T's.
VARIABLE_UNITS = dict(zip((*DESIGN_NAMES, "T"), (*DESIGN_UNITS, "s")))


def thesis_design() -> np.ndarray:
    """The thesis' MACCEPA (Table 4.1) as a design vector aligned with DESIGN_NAMES."""
    m = br.BrachiationParams().maccepa
    return np.array([float(getattr(m, n)) for n in DESIGN_NAMES])


def robot_with(design, robot: br.BrachiationParams | None = None) -> br.BrachiationParams:
    """``robot`` (default: the thesis' robot) with its MACCEPA fields set from ``design``."""
    robot = br.BrachiationParams() if robot is None else robot
    mac = robot.maccepa._replace(**{n: design[i] for i, n in enumerate(DESIGN_NAMES)})
    return robot._replace(maccepa=mac)


def design_from_z(z) -> np.ndarray:
    """The design of the log design z = log(d / d_thesis)."""
    return thesis_design() * np.exp(np.asarray(z, float))


@functools.cache
def cost_and_gradient(builder, options: ILQROptions, **task_kwargs):
    """One compiled program of the swing task ``builder(**task_kwargs)`` (its problem and
    start state) solved with ``options``:

        (z, log_T, u_init, params) -> ((J*, aux), (dJ*/dz, dJ*/dlog T))

    z (4,) the log design relative to the thesis' one, log_T the log swing time, u_init
    (N, 2) the initial controls, params a dict of task parameters that replace the
    builder's (arguments of the program, e.g. the target bar; the builder's other
    parameters are its constants). The MACCEPA of the robot ``params["robot"][0]`` is
    replaced by the design. aux: the Solution and the final gripper-to-bar distance
    "miss" (m)."""
    task = builder(**task_kwargs)
    d0 = jnp.asarray(thesis_design())

    def optimal_cost(z, log_T, u_init, params):
        params = dict(task.params, **params)
        robot = robot_with(d0 * jnp.exp(z), params["robot"][0])
        sol = solve(task.problem, task.x0, u_init, dict(params, robot=(robot,)), jnp.exp(log_T)[None],
                    options=options)
        miss = jnp.linalg.norm(br.gripper_position(sol.x[-1], robot) - params["target"][0, :2])
        return sol.cost, {"solution": sol, "miss": miss}

    return jax.jit(jax.value_and_grad(optimal_cost, argnums=(0, 1), has_aux=True), **xla_tuning.jit_kwargs())


class Point(NamedTuple):
    """One evaluation of J*(z, T) with its gradient."""

    z: np.ndarray
    log_T: float
    cost: float
    g_z: np.ndarray
    g_log_T: float
    solution: Solution
    status: int
    miss: float

    @property
    def ok(self) -> bool:
        return (self.status == Status.CONVERGED and np.isfinite(self.cost)
                and bool(np.all(np.isfinite(self.g_z))) and np.isfinite(self.g_log_T))

    @property
    def T(self) -> float:
        return float(np.exp(self.log_T))

    @property
    def design(self) -> np.ndarray:
        return design_from_z(self.z)

    @property
    def profiles(self) -> dict:
        """Elbow torque (N m), spring tension (N) and stiffness (N m/rad) along the states."""
        return actuator_profiles(self.solution.x, robot_with(self.design))


class Evaluator:
    """J* and its gradient at (z, log T) (log T clipped to ``T_BOUNDS``) by one program
    of :func:`cost_and_gradient` with the task parameters ``params`` (those replacing the
    builder's), counting the solves in ``counter`` (shared by the evaluators of one run)."""

    def __init__(self, program, params: dict, counter: dict | None = None):
        self.program, self.params = program, params
        self.counter = {"solves": 0} if counter is None else counter

    def at_target(self, target) -> Evaluator:
        """The same program and counter with the target bar ``target`` (1, 4)."""
        return Evaluator(self.program, dict(self.params, target=jnp.asarray(target)), self.counter)

    def __call__(self, z, log_T, u_init) -> Point:
        z = np.asarray(z, np.float64)
        log_T = float(np.clip(log_T, np.log(T_BOUNDS[0]), np.log(T_BOUNDS[1])))
        (cost, aux), (g_z, g_T) = self.program(jnp.asarray(z), jnp.asarray(np.float64(log_T)),
                                               jnp.asarray(u_init, jnp.float64), self.params)
        self.counter["solves"] += 1
        sol = aux["solution"]
        return Point(z, log_T, float(cost), np.asarray(g_z, np.float64), float(g_T), sol, int(sol.status),
                     float(aux["miss"]))


def evaluation(p: Point, T_only: bool = False, log_T_scale: float = 1.0) -> Evaluation:
    """A point as the outer loop's Evaluation of J* in theta = (z, log_T_scale log T) (or,
    ``T_only``, in log T alone), the Point itself as its data; a point without a finite
    cost and gradient has the status ``NON_FINITE``."""
    gradient = p.g_log_T if T_only else np.append(p.g_z, p.g_log_T / log_T_scale)
    return Evaluation(p.cost, gradient, None, p.solution, Status(p.status) if p.ok else Status.NON_FINITE, p)


def gradient_check(ev: Evaluator, p: Point, rel_step: float, variables=DESIGN_NAMES) -> list[dict]:
    """dJ*/dtheta at ``p`` by the implicit gradient against central differences of J*
    re-solved at theta (1 +- ``rel_step``), warm started from the point's controls, for
    each of ``variables`` (design names and "T"), theta in physical units.

    Returns rows of {"variable", "unit", "ad", "fd", "rel_err", "step"}."""
    d0 = thesis_design()
    out = []
    for name in variables:
        costs = []
        if name == "T":
            h = rel_step * p.T
            for sgn in (+1, -1):
                q = ev(p.z, np.log(p.T + sgn * h), p.solution.u)
                costs.append(q.cost if q.status == Status.CONVERGED else np.nan)
            ad = float(p.g_log_T / p.T)  # dJ/dlog T = T dJ/dT
        else:
            i = DESIGN_NAMES.index(name)
            d = p.design[i]
            h = rel_step * d
            for sgn in (+1, -1):
                z = p.z.copy()
                z[i] = np.log((d + sgn * h) / d0[i])
                q = ev(z, p.log_T, p.solution.u)
                costs.append(q.cost if q.status == Status.CONVERGED else np.nan)
            ad = float(p.g_z[i] / d)  # dJ/dz_i = d_i dJ/dd_i
        fd = float((costs[0] - costs[1]) / (2.0 * h))
        out.append({"variable": name, "unit": f"1/({VARIABLE_UNITS[name]})", "ad": ad, "fd": fd,
                    "rel_err": float(abs(ad - fd) / max(abs(fd), 1e-300)), "step": float(h)})
    return out


def design_path(ev: Evaluator, start: Point, optimizer, iterations: int, backtracks: int, progress,
                log_T_scale: float = 1.0) -> OuterResult:
    """Projected Adam (``optimizer``, an optax transformation) on theta = (z, log_T_scale
    log T) from ``start``: :func:`vsa_jax.outer.minimise` (``OPTAX``) in the box of the
    design bounds (``BOUND_FACTORS``) and ``T_BOUNDS``, a step accepted by the outer
    loop's rule (converged, cost not higher) or halved ``backtracks`` times, at most
    ``iterations`` steps. The result's evaluations hold their Points as data."""
    k = len(DESIGN_NAMES)
    lower = np.append(np.full(k, np.log(BOUND_FACTORS[0])), log_T_scale * np.log(T_BOUNDS[0]))
    upper = np.append(np.full(k, np.log(BOUND_FACTORS[1])), log_T_scale * np.log(T_BOUNDS[1]))

    def J(theta: np.ndarray, warm: Evaluation) -> Evaluation:
        return evaluation(ev(theta[:k], theta[k] / log_T_scale, warm.solution.u), log_T_scale=log_T_scale)

    options = OuterOptions(method=OuterMethod.OPTAX, optimizer=optimizer, max_iter=iterations, tol=1e-7,
                           max_step=None, backtracks=backtracks)
    return minimise(J, np.append(start.z, log_T_scale * start.log_T), options, lower=lower, upper=upper,
                    start=evaluation(start, log_T_scale=log_T_scale),
                    progress=progress.callback("Adam", iterations))
