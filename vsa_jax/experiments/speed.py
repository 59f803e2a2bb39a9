"""`vsa-bench speed`: how fast the solver is, part by part and batched.

Problems: the acrobot benchmark (``vsa_jax.models.acrobot``, unconstrained and with
|u| <= 5 N m, N = 800), the single brachiation swing at T = 0.806 s (box-bounded,
N = 400 and 800, no temporal optimisation) and the multi-phase brachiation task at the
thesis' optimal durations. For each: compile time, full-solve wall time (median of
repeats after warm-up, ``block_until_ready``), iterations, time per iteration, the time of
one linearisation / backward pass / forward pass with line search, batched multi-start
throughput for B = 1, 8, 32, 128, and whether a new target or mass recompiled anything;
for the acrobots also the iterations and time our solver needs to reach the cost at which
Crocoddyl stops on the same problem (``CROCODDYL``).
"""

from __future__ import annotations

import dataclasses
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import adjoint, ilqr, xla_tuning
from ..ilqr import ILQROptions, compile_count, lower_solve, solve
from ..models import acrobot
from ..multistart import random_initial_controls, resolve_strategy, solve_batch
from . import brachiation_tasks as bt
from . import multiphase
from .common import comparison_table, progress, write_json


def _median_time(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


# The parts are compiled like the solver's own program (``xla_tuning.jit_kwargs``).
_linearize = jax.jit(ilqr.linearize.__wrapped__, static_argnums=0, **xla_tuning.jit_kwargs())
_backward = jax.jit(ilqr.backward_pass, static_argnums=(0, 5), **xla_tuning.jit_kwargs())
_line_search = jax.jit(ilqr.line_search, static_argnums=(0, 9), **xla_tuning.jit_kwargs())
_solution_vjp = jax.jit(adjoint.solution_vjp, static_argnums=0, **xla_tuning.jit_kwargs())


def trajectory_loss_cotangent(sol: ilqr.Solution, target) -> ilqr.Solution:
    """The cotangent of the loss |x_N - target|^2 + sum_k |u_k|^2 with respect to ``sol``."""
    zeros = jax.tree_util.tree_map(jnp.zeros_like, sol)
    x_bar = zeros.x.at[-1].set(2.0 * (sol.x[-1] - target))
    return zeros._replace(x=x_bar, u=2.0 * sol.u)


# Crocoddyl 3.2.1 (SolverDDP / SolverBoxDDP) on the same acrobot from the same start (u = 0
# and its rollout): iterations and the cost it stops at, from benchmarks/crocoddyl_acrobot.py
# (benchmarks/data/crocoddyl_acrobot.json); its native C++ time per iteration is noted in
# benchmarks/data/README.md (Python-evaluated models make its wall time meaningless here).
CROCODDYL = {
    "acrobot": {"iterations": 182, "cost": 0.0152838},
    "acrobot-box": {"iterations": 100, "cost": 0.0257001},
}


def time_problem(name, problem, x0, u0, params, durations, options, *, bounded, repeats=5,
                 batch_sizes=(1, 8, 32, 128), batch_amplitude=0.1, seed=0, reference=None) -> dict:
    """Time one problem; returns its row of the speed report (``speed.json``).

    With ``reference`` ({"iterations", "cost"} of another solver, e.g. ``CROCODDYL[name]``)
    the row's ``to_reference`` also holds the iterations our solver needs to be at least as
    good and the wall time of a solve stopped there (``max_iter`` set to that count, timed
    like the full solve).
    """
    durations = jnp.atleast_1d(jnp.asarray(durations, jnp.float64))
    x0 = jnp.asarray(x0, jnp.float64)
    u0 = jnp.asarray(u0, jnp.float64)
    t0 = time.perf_counter()
    compiled = lower_solve(problem, x0, u0, params, durations, options=options).compile()
    compile_s = time.perf_counter() - t0
    sol = compiled(x0, u0, params, durations)
    jax.block_until_ready(sol)
    solve_s = _median_time(lambda: compiled(x0, u0, params, durations), repeats)
    iterations = int(sol.iterations)
    to_reference = None
    if reference is not None:
        to_reference = {"reference_iterations": reference["iterations"], "reference_cost": reference["cost"]}
        reached = np.flatnonzero(np.asarray(sol.history.cost)[:iterations] <= reference["cost"])
        if reached.size:
            k = int(reached[0]) + 1
            short = lower_solve(problem, x0, u0, params, durations,
                                options=dataclasses.replace(options, max_iter=k)).compile()
            cut = short(x0, u0, params, durations)
            to_reference.update(iterations=k, cost=float(cut.cost),
                                solve_s=_median_time(lambda: short(x0, u0, params, durations), repeats))

    d = _linearize(problem, sol.x, sol.x_pre, sol.u, params, durations)
    bw = _backward(problem, d, sol.u, sol.feedforward, sol.mu, options)
    ls = _line_search(problem, x0, sol.x, sol.x_pre, sol.u, bw, sol.cost, params, durations, options)
    jax.block_until_ready((d, bw, ls))
    reps = 20
    lin_ms = 1e3 * _median_time(lambda: _linearize(problem, sol.x, sol.x_pre, sol.u, params, durations), reps)
    bw_ms = 1e3 * _median_time(lambda: _backward(problem, d, sol.u, sol.feedforward, sol.mu, options), reps)
    fw_ms = 1e3 * _median_time(lambda: _line_search(problem, x0, sol.x, sol.x_pre, sol.u, bw, sol.cost,
                                                    params, durations, options), reps)
    # One reverse-mode gradient of a trajectory loss after the solve (the implicit VJP of
    # vsa_jax.adjoint: one adjoint LQR, independent of the iteration count).
    cot = trajectory_loss_cotangent(sol, jnp.zeros_like(x0))
    vjp = lambda: _solution_vjp(problem, sol, x0, params, durations, cot)  # noqa: E731
    vjp_finite = all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree_util.tree_leaves(vjp()))
    vjp_ms = 1e3 * _median_time(vjp, reps)

    # Batched multi-start with solve_batch's default strategy for the local devices ("map" on CPU:
    # members one after another, each with its own iteration count; "vmap" on accelerators,
    # where a vmapped while loop runs to its slowest member). Iteration budget: twice what
    # the single solve needed, capped at 200 so that slow problems (the bounded acrobot
    # needs ~550) finish; throughput is also reported per member iteration actually run.
    strategy = resolve_strategy("auto", jax.local_devices())
    batch_options = dataclasses.replace(options, max_iter=min(max(2 * iterations, 20), 200))
    batch = []
    for B in batch_sizes:
        us = random_initial_controls(seed, B, problem, centre=np.asarray(u0), amplitude=batch_amplitude)
        res = solve_batch(problem, x0, us, params, durations, options=batch_options)  # compile, warm up
        before_b = compile_count()
        t = _median_time(lambda: solve_batch(problem, x0, us, params, durations, options=batch_options).solutions,
                         1 if B >= 32 else max(1, min(3, repeats)))
        assert compile_count() == before_b
        member_iterations = int(np.sum(np.asarray(res.solutions.iterations)))
        batch.append({"B": B, "strategy": strategy, "devices": jax.local_device_count(),
                      "solves_per_s": B / t, "seconds": t, "max_iter": batch_options.max_iter,
                      "member_iterations_per_s": member_iterations / t,
                      "iterations_max": int(np.max(np.asarray(res.solutions.iterations))),
                      "best_cost": float(res.best.cost) if res.best is not None else None,
                      "converged": int(np.sum(np.asarray(res.solutions.status) == 1))})
    return {
        "name": name, "N": problem.num_steps, "bounded": bounded, "cost": float(sol.cost),
        "status": ilqr.status_name(sol.status), "compile_s": compile_s, "solve_s": solve_s,
        "iterations": iterations, "per_iteration_ms": 1e3 * solve_s / max(iterations, 1),
        "linearize_ms": lin_ms, "backward_ms": bw_ms, "forward_ms": fw_ms, "batch": batch,
        "vjp_ms": vjp_ms, "vjp_per_iteration": vjp_ms / (1e3 * solve_s / max(iterations, 1)),
        "vjp_finite": vjp_finite,
        "to_reference": to_reference,
    }


def _reference_cell(ref) -> str:
    if not ref:
        return "-"
    if "iterations" not in ref:
        return f"not reached (J {ref['reference_cost']:.4g})"
    return (f"{ref['iterations']} / {ref['solve_s']:.3f} "
            f"(J {ref['reference_cost']:.4g} in {ref['reference_iterations']})")


def _no_recompile_check(problem, x0, u0, params, new_params, durations, options) -> bool:
    """True if solving with new (traced) targets/parameters compiled anything new."""
    solve(problem, x0, u0, params, durations, options=options)
    before = compile_count()
    solve(problem, x0, u0, new_params, durations, options=options)
    return compile_count() != before


def run(out_dir, quick: bool = False, seed: int = 0) -> dict:
    out_dir = Path(out_dir)
    repeats = 2 if quick else 5
    batches = (1, 8) if quick else (1, 8, 32, 128)
    rows = []
    cases = []
    n_acro = acrobot.NUM_STEPS
    for bounded in ((True,) if quick else (False, True)):
        prob = acrobot.problem(bounded, n_acro)
        prm = acrobot.default_params()
        heavier = dict(prm, target=jnp.array([-0.40, 0.1]))
        heavier["robot"] = prm["robot"]._replace(links=prm["robot"].links._replace(
            m=prm["robot"].links.m * 1.1))
        cases.append((f"acrobot{'-box' if bounded else ''}", prob, acrobot.X0, jnp.zeros((n_acro, 1)), prm,
                      heavier, n_acro * acrobot.DT, ILQROptions(max_iter=100 if quick else 1000), bounded))
    for n in ((100,) if quick else (400, 800)):
        prob, x0, prm = bt.single_swing(n)
        new = dict(prm, target=prm["target"].at[0, 0].set(0.47))
        cases.append((f"swing-{n}", prob, x0, jnp.zeros((n, 2)), prm, new, 0.806,
                      ILQROptions(max_iter=500), True))
    if not quick:
        steps = (2000, 300, 300)
        prob, x0, prm = bt.multiphase_task(steps)
        new = dict(prm, target=prm["target"].at[2, 0].set(0.45))
        # Hanging still with u = 0 is a stationary point (no pre-tension: the elbow transmits
        # no torque to first order), so start the swing-up from one pumping sequence.
        omega = multiphase.natural_frequency(prm["robot"][0])
        _, pump = multiphase.pumping_starts(steps[0], 5.259, omega, [1.0], [0.0])[0]
        u0 = jnp.concatenate([jnp.asarray(pump), jnp.zeros((steps[1] + steps[2], 2))])
        cases.append(("multiphase", prob, x0, u0, prm, new, jnp.array([5.259, 0.774, 0.802]),
                      ILQROptions(max_iter=300), True))
    results = []
    for name, prob, x0, u0, prm, new, T, opts, bounded in progress(cases, "speed", enabled=True):
        bs = batches if name != "multiphase" else tuple(b for b in batches if b <= 8)
        row = time_problem(name, prob, x0, u0, prm, T, opts, bounded=bounded, repeats=repeats,
                           batch_sizes=bs, seed=seed, reference=CROCODDYL.get(name))
        row["recompiled_on_new_target"] = _no_recompile_check(prob, x0, u0, prm, new, jnp.atleast_1d(
            jnp.asarray(T, jnp.float64)), opts)
        results.append(row)
        b1 = row["batch"][0]["solves_per_s"]
        bl = row["batch"][-1]
        rows.append((name, row["N"], row["iterations"], row["cost"], row["compile_s"], row["solve_s"],
                     row["per_iteration_ms"], row["linearize_ms"], row["backward_ms"], row["forward_ms"],
                     row["vjp_ms"],
                     f"{bl['solves_per_s'] / b1:.1f}x@B={bl['B']}", row["recompiled_on_new_target"],
                     _reference_cell(row["to_reference"])))
    data = {
        "device": str(jax.devices()[0]), "device_kind": jax.devices()[0].device_kind,
        "num_devices": jax.device_count(), "jax": jax.__version__, "dtype": str(jnp.zeros(()).dtype),
        "platform": platform.processor() or platform.machine(), "problems": results,
        "settings": {"quick": quick, "repeats": repeats, "batch_sizes": list(batches),
                     # whether importing vsa_jax could still set XLA's single-kernel loop option
                     "loop_kernels": bool(xla_tuning.LOOP_KERNELS), "xla_tuning": xla_tuning.status()},
        "reference": {"acrobot_box_target_solve_s": 0.5, "acrobot_target_ms_per_iteration": 2.5,
                      "swing800_target_ms_per_iteration": 3.0, "swing800_target_solve_s": 0.5,
                      "batch128_target_speedup": 10.0, "vjp_target_per_iteration": 1.5,
                      "crocoddyl": CROCODDYL},
    }
    print(comparison_table(rows, header=("problem", "N", "iters", "cost", "compile s", "solve s", "ms/iter",
                                         "lin ms", "bw ms", "fw ms", "vjp ms", "batch", "recompiled",
                                         "to Crocoddyl's J: its / s")))
    write_json(out_dir, "speed", data)
    return data
