"""`vsa-bench speed`: how fast the solver is, part by part and batched.

Problems: the acrobot benchmark (``vsa_jax.models.acrobot``, unconstrained and with
|u| <= 5 N m, N = 800), the single brachiation swing at T = 0.806 s (box-bounded,
N = 400 and 800, no temporal optimisation) and the multi-phase brachiation task at the
thesis' optimal durations. For each: compile time, full-solve wall time (median of
repeats after warm-up, ``block_until_ready``), iterations, time per iteration, the time of
one linearisation / backward pass / forward pass with line search, batched multi-start
throughput for B = 1, 8, 32, 128, and whether a new target or mass recompiled anything;
for the acrobots also the iterations and time our solver needs to reach the cost at which
Crocoddyl stops on the same problem (``CROCODDYL``). Constrained rows (every row reports
``constraint_violation``): the acrobot swing-up to the upright with a terminal equality
and |u| <= 5 N m (N = 50, dt = 0.1 s) and the bounded acrobot with its box written as
path inequalities (``acrobot-box-al``, augmented Lagrangian, next to the box-QP row).

Every row says its ``shooting`` ("single" or "multiple", ``ILQROptions.shooting``) and
``start``. The acrobots and the multi-phase task have a row for each kind from the same
start (controls, states their rollout); multiple shooting also from state guesses: the
acrobot from x_k = x0 at every node, and the multi-phase task from its phases solved one
by one from nominal starts and stitched (states and controls; the defects at the
switches are what the joint solve closes), next to single shooting from the stitched
controls. Batches always start from controls.
"""

from __future__ import annotations

import dataclasses
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from .. import adjoint, ilqr, xla_tuning
from ..ilqr import GAP_TOL, ILQROptions, Shooting, compile_count, lower_solve, solve
from ..models import acrobot
from ..models import brachiation as br
from ..multistart import random_initial_controls, resolve_strategy, solve_batch
from ..tasks import brachiation as bt
from . import framework
from .common import comparison_table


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


def _timed_solve(problem, x0, u0, params, durations, options, guess, repeats, reference):
    """(solution, compile s, median solve s, to_reference) of one compiled solve."""
    args = (x0, u0, params, durations, *guess.values())
    t0 = time.perf_counter()
    compiled = lower_solve(problem, x0, u0, params, durations, options=options, **guess).compile()
    compile_s = time.perf_counter() - t0
    sol = compiled(*args)
    jax.block_until_ready(sol)
    solve_s = _median_time(lambda: compiled(*args), repeats)
    to_reference = None
    if reference is not None:
        to_reference = {"reference_iterations": reference["iterations"], "reference_cost": reference["cost"]}
        reached = np.flatnonzero(np.asarray(sol.history.cost)[:int(sol.iterations)] <= reference["cost"])
        if reached.size:
            k = int(reached[0]) + 1
            short = lower_solve(problem, x0, u0, params, durations,
                                options=dataclasses.replace(options, max_iter=k), **guess).compile()
            cut = short(*args)
            to_reference.update(iterations=k, cost=float(cut.cost),
                                solve_s=_median_time(lambda: short(*args), repeats))
    return sol, compile_s, solve_s, to_reference


def _timed_parts(problem, sol, x0, params, durations, options, gaps, reps: int = 20) -> dict:
    """ms of one linearisation, backward pass, line search and implicit gradient at ``sol``."""
    d = _linearize(problem, sol.x, sol.x_pre, sol.u, params, durations)
    bw = _backward(problem, d, sol.u, sol.feedforward, sol.mu, options, gaps=gaps)
    jax.block_until_ready((d, bw, _line_search(problem, x0, sol.x, sol.x_pre, sol.u, bw, sol.cost, params,
                                               durations, options, gaps=gaps)))
    ms = {"linearize_ms": lambda: _linearize(problem, sol.x, sol.x_pre, sol.u, params, durations),
          "backward_ms": lambda: _backward(problem, d, sol.u, sol.feedforward, sol.mu, options, gaps=gaps),
          "forward_ms": lambda: _line_search(problem, x0, sol.x, sol.x_pre, sol.u, bw, sol.cost, params,
                                             durations, options, gaps=gaps)}
    out = {k: 1e3 * _median_time(f, reps) for k, f in ms.items()}
    # One reverse-mode gradient of a trajectory loss after the solve (the implicit VJP of
    # vsa_jax.adjoint: one adjoint LQR, independent of the iteration count).
    cot = trajectory_loss_cotangent(sol, jnp.zeros_like(x0))
    vjp = lambda: _solution_vjp(problem, sol, x0, params, durations, cot)  # noqa: E731
    out["vjp_finite"] = all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree_util.tree_leaves(vjp()))
    out["vjp_ms"] = 1e3 * _median_time(vjp, reps)
    return out


def _timed_batches(problem, x0, u0, params, durations, options, iterations, batch_sizes, amplitude, seed,
                   repeats) -> list:
    """Batched multi-start with solve_batch's default strategy for the local devices ("map"
    on CPU: members one after another, each with its own iteration count; "vmap" on
    accelerators, where a vmapped while loop runs to its slowest member). Iteration
    budget: twice what the single solve needed, capped at 200 so that slow problems (the
    bounded acrobot needs ~550) finish; throughput is also reported per member iteration."""
    strategy = resolve_strategy("auto", jax.local_devices())
    batch_options = dataclasses.replace(options, max_iter=min(max(2 * iterations, 20), 200))
    batch = []
    for B in batch_sizes:
        us = random_initial_controls(seed, B, problem, centre=np.asarray(u0), amplitude=amplitude)
        res = solve_batch(problem, x0, us, params, durations, options=batch_options)  # compile, warm up
        before_b = compile_count()
        t = _median_time(lambda: solve_batch(problem, x0, us, params, durations, options=batch_options).solutions,
                         1 if B >= 32 else max(1, min(3, repeats)))
        assert compile_count() == before_b
        its = np.asarray(res.solutions.iterations)
        batch.append({"B": B, "strategy": strategy.value, "devices": jax.local_device_count(),
                      "solves_per_s": B / t, "seconds": t, "max_iter": batch_options.max_iter,
                      "member_iterations_per_s": int(np.sum(its)) / t, "iterations_max": int(np.max(its)),
                      "best_cost": float(res.best.cost) if res.best is not None else None,
                      "converged": int(np.sum(np.asarray(res.solutions.status) == 1))})
    return batch


def time_problem(name, problem, x0, u0, params, durations, options, *, bounded, repeats=5,
                 batch_sizes=(1, 8, 32, 128), batch_amplitude=0.1, seed=0, reference=None,
                 x_init=None, x_pre_init=None, start="controls") -> dict:
    """Time one problem; returns its row of the speed report (``speed.json``).

    With ``reference`` ({"iterations", "cost"} of another solver, e.g. ``CROCODDYL[name]``)
    the row's ``to_reference`` also holds the iterations our solver needs to be at least as
    good and the wall time of a solve stopped there (``max_iter`` set to that count, timed
    like the full solve). ``x_init`` / ``x_pre_init``: a state guess (multiple shooting,
    ``options.shooting``); ``start`` says in words where the solve starts. In multiple
    shooting the parts are timed on the gap-carrying code path (with the defects of the
    solution, zero once it is feasible) and ``feasible_at`` is the first iteration after
    which every defect was below ``ilqr.GAP_TOL``.
    """
    durations = jnp.atleast_1d(jnp.asarray(durations, jnp.float64))
    x0, u0 = jnp.asarray(x0, jnp.float64), jnp.asarray(u0, jnp.float64)
    guess = {} if x_init is None else {"x_init": jnp.asarray(x_init, jnp.float64)}
    if x_init is not None and x_pre_init is not None:
        guess["x_pre_init"] = jnp.asarray(x_pre_init, jnp.float64)
    sol, compile_s, solve_s, to_reference = _timed_solve(problem, x0, u0, params, durations, options, guess,
                                                         repeats, reference)
    iterations = int(sol.iterations)
    multiple = options.shooting is Shooting.MULTIPLE
    gaps = ilqr.defects(problem, sol.x, sol.x_pre, sol.u, params, durations) if multiple else None
    feasible = np.flatnonzero(np.asarray(sol.history.max_gap)[:iterations] < GAP_TOL)
    parts = _timed_parts(problem, sol, x0, params, durations, options, gaps)
    per_iteration_ms = 1e3 * solve_s / max(iterations, 1)
    return {
        "name": name, "N": problem.num_steps, "bounded": bounded, "cost": float(sol.cost),
        "shooting": options.shooting.value, "start": start, "max_gap": float(sol.max_gap),
        "feasible_at": int(feasible[0]) + 1 if multiple and feasible.size else (0 if not multiple else None),
        "status": ilqr.status_name(sol.status), "stationarity": float(sol.stationarity),
        "constraint_violation": float(sol.constraint_violation),
        "compile_s": compile_s, "solve_s": solve_s,
        "iterations": iterations, "per_iteration_ms": per_iteration_ms, **parts,
        "vjp_per_iteration": parts["vjp_ms"] / per_iteration_ms,
        "batch": _timed_batches(problem, x0, u0, params, durations, options, iterations, batch_sizes,
                                batch_amplitude, seed, repeats),
        "to_reference": to_reference,
    }


def reference_cell(ref: dict) -> str:
    """The table cell of a row's ``to_reference`` record (:func:`time_problem`):
    "iterations / seconds (J reference cost in its iterations)", "not reached (J ...)" when
    no iterate got as low as the reference, "-" without a reference."""
    if not ref:
        return "-"
    if "iterations" not in ref:
        return f"not reached (J {ref['reference_cost']:.4g})"
    return (f"{ref['iterations']} / {ref['solve_s']:.3f} "
            f"(J {ref['reference_cost']:.4g} in {ref['reference_iterations']})")


def _no_recompile_check(problem, x0, u0, params, new_params, durations, options, guess=None) -> bool:
    """True if solving with new (traced) targets/parameters compiled anything new."""
    guess = guess or {}
    solve(problem, x0, u0, params, durations, options=options, **guess)
    before = compile_count()
    solve(problem, x0, u0, new_params, durations, options=options, **guess)
    return compile_count() != before


def stitched_multiphase_start(steps, durations, options: ILQROptions):
    """A state guess for the multi-phase task from its phases solved one by one.

    The swing-up is solved alone from hanging still (from one pumping sequence, as the
    task's own start), each swing alone from hanging at rest from its bar with the other
    hand at the previous bar (``models.brachiation.start_state``), each with its own cost,
    at its duration. Their states and controls, put one after another, are a plan of the
    multi-phase problem without defects inside the phases; at the switches the handhold
    change of one phase's end state does not meet the next phase's nominal start. Returns
    (u (N, 2), x (N+1, 8), x_pre (2, 8), iterations of the three solves).
    """
    problem, x0, params = bt.multiphase_task(tuple(steps))
    omega = bt.natural_frequency(params["robot"][0])
    _, pump = bt.pumping_starts(steps[0], float(durations[0]), omega, [1.0], [0.0])[0]
    up = bt.task_problem((steps[0],), swing_up_first=True, time_cost=True)
    parts = [solve(up, x0, jnp.asarray(pump), bt.phase_params(params, 0), durations[:1], options=options)]
    for j in range(1, len(steps)):
        start = br.start_state(bt.MULTI_BARS[j - 1], params["robot"][j])
        parts.append(solve(bt.task_problem((steps[j],)), start, jnp.zeros((steps[j], 2)), bt.phase_params(params, j),
                           durations[j:j + 1], options=options))
    x = jnp.concatenate([p.x[:-1] for p in parts[:-1]] + [parts[-1].x])
    x_pre = jnp.stack([p.x[-1] for p in parts[:-1]])
    return jnp.concatenate([p.u for p in parts]), x, x_pre, [int(p.iterations) for p in parts]


def _acrobot_cases(quick: bool) -> list:
    cases, n = [], acrobot.NUM_STEPS
    single, multiple = Shooting.SINGLE.value, Shooting.MULTIPLE.value
    for bounded in ((True,) if quick else (False, True)):
        prob, prm = acrobot.problem(bounded, n), acrobot.default_params()
        # A new target (-0.40, 0.1) of the same array type as the default one (a NumPy and a
        # JAX array are different jit signatures) and 10 % heavier links.
        heavier = dict(prm, target=prm["target"] + np.array([0.06, 0.1]))
        heavier["robot"] = prm["robot"]._replace(links=prm["robot"].links._replace(m=prm["robot"].links.m * 1.1))
        name = f"acrobot{'-box' if bounded else ''}"
        for shooting in ((single,) if quick else (single, multiple)):
            cases.append((name, prob, acrobot.X0, jnp.zeros((n, 1)), prm, heavier, n * acrobot.DT,
                          ILQROptions(max_iter=100 if quick else 1000, shooting=shooting), bounded, {},
                          "controls u = 0"))
        if not bounded:  # multiple shooting from the start state at every node (controls zero)
            cases.append((f"{name}-x0", prob, acrobot.X0, jnp.zeros((n, 1)), prm, heavier, n * acrobot.DT,
                          ILQROptions(max_iter=100 if quick else 1000, shooting=multiple), bounded,
                          {"x_init": jnp.tile(acrobot.X0, (n + 1, 1))}, "states x_k = x0, u = 0"))
    return cases


def _constrained_cases(quick: bool) -> list:
    """The constrained rows: the swing-up to the upright with a terminal equality and, in a
    full run, the bounded acrobot with its box written as path inequalities."""
    n = acrobot.SWING_UP_STEPS
    prm = dict(acrobot.default_params(), goal=jnp.asarray(acrobot.UPRIGHT))
    tilted = dict(prm, goal=prm["goal"] + jnp.array([0.1, 0.0, 0.0, 0.0]))
    cases = [("acrobot-swingup", acrobot.swing_up_problem(n), acrobot.X0, jnp.zeros((n, 1)), prm, tilted,
              n * acrobot.SWING_UP_DT, ILQROptions(max_iter=2000), True, {}, "controls u = 0")]
    if not quick:
        n, prm = acrobot.NUM_STEPS, acrobot.default_params()
        heavier = dict(prm, target=prm["target"] + np.array([0.06, 0.1]))
        cases.append(("acrobot-box-al", acrobot.box_constrained_problem(n), acrobot.X0, jnp.zeros((n, 1)), prm,
                      heavier, n * acrobot.DT, ILQROptions(max_iter=1000), True, {}, "controls u = 0"))
    return cases


def _swing_cases(quick: bool) -> list:
    cases = []
    for n in ((100,) if quick else (400, 800)):
        prob, x0, prm = bt.single_swing(n)
        new = dict(prm, target=prm["target"].at[0, 0].set(0.47))
        cases.append((f"swing-{n}", prob, x0, jnp.zeros((n, 2)), prm, new, 0.806,
                      ILQROptions(max_iter=500), True, {}, "controls u = 0"))
    return cases


def _multiphase_cases() -> list:
    steps, T = (2000, 300, 300), jnp.array([5.259, 0.774, 0.802])
    prob, x0, prm = bt.multiphase_task(steps)
    new = dict(prm, target=prm["target"].at[2, 0].set(0.45))
    # Hanging still with u = 0 is a stationary point (no pre-tension: the elbow transmits
    # no torque to first order), so start the swing-up from one pumping sequence.
    omega = bt.natural_frequency(prm["robot"][0])
    _, pump = bt.pumping_starts(steps[0], 5.259, omega, [1.0], [0.0])[0]
    u0 = jnp.concatenate([jnp.asarray(pump), jnp.zeros((steps[1] + steps[2], 2))])
    cases = [("multiphase", prob, x0, u0, prm, new, T, ILQROptions(max_iter=300, shooting=shooting), True, {},
              "controls: pumping swing-up, then zeros") for shooting in (Shooting.SINGLE, Shooting.MULTIPLE)]
    u_st, x_st, x_pre_st, part_its = stitched_multiphase_start(steps, T, ILQROptions(max_iter=300))
    what = f"phases solved alone ({'+'.join(map(str, part_its))} iterations) and stitched"
    cases.append(("multiphase-stitched", prob, x0, u_st, prm, new, T, ILQROptions(max_iter=300), True, {},
                  f"controls of the {what}"))
    cases.append(("multiphase-stitched", prob, x0, u_st, prm, new, T, ILQROptions(max_iter=300, shooting="multiple"),
                  True, {"x_init": x_st, "x_pre_init": x_pre_st}, f"states and controls of the {what}"))
    return cases


def _table_row(row: dict) -> tuple:
    b1, bl = row["batch"][0]["solves_per_s"], row["batch"][-1]
    return (row["name"], row["shooting"], row["N"], row["status"], row["iterations"], row["cost"],
            row["constraint_violation"], row["compile_s"], row["solve_s"],
            row["per_iteration_ms"], row["linearize_ms"], row["backward_ms"], row["forward_ms"], row["vjp_ms"],
            f"{bl['solves_per_s'] / b1:.1f}x@B={bl['B']}", row["recompiled_on_new_target"],
            reference_cell(row["to_reference"]))


HEADER = ("problem", "shooting", "N", "status", "iterations", "cost", "violation", "compile (s)", "solve (s)",
          "per iteration (ms)",
          "linearise (ms)", "backward (ms)", "forward (ms)", "gradient (ms)", "batch speed-up", "recompiled",
          "to Crocoddyl's J: iterations / s")
REFERENCE = {"acrobot_box_target_solve_s": 0.5, "acrobot_target_ms_per_iteration": 2.5,
             "swing800_target_ms_per_iteration": 3.0, "swing800_target_solve_s": 0.5,
             "batch128_target_speedup": 10.0, "vjp_target_per_iteration": 1.5, "crocoddyl": CROCODDYL,
             # goals for multiple shooting
             "acrobot_box_goal": {"cost": 1.01 * 0.0017643, "iterations": 150, "solve_s": 0.12},
             "acrobot_x0_goal_iterations": 25, "multiphase_goal_iterations": 100}


@dataclasses.dataclass(frozen=True)
class SpeedSettings:
    """The settings of the speed report (defaults: the full run; :func:`settings`).

    Attributes:
        quick: a quick run (the bounded acrobot with single shooting and the swing at N = 100 only).
        seed: seed of the batched multi-starts' initial controls.
        repeats: timed repeats of each solve (the median is reported).
        batch_sizes: the multi-start batch sizes B timed.
        loop_kernels: whether importing vsa_jax could still set XLA's single-kernel loop option, recorded.
        xla_tuning: the XLA options in effect (``xla_tuning.status()``), recorded.
    """

    quick: bool = False
    seed: int = 0
    repeats: int = 5
    batch_sizes: tuple[int, ...] = (1, 8, 32, 128)
    loop_kernels: bool = dataclasses.field(default_factory=lambda: bool(xla_tuning.LOOP_KERNELS), init=False)
    xla_tuning: dict = dataclasses.field(default_factory=xla_tuning.status, init=False)


def settings(quick: bool, seed: int) -> SpeedSettings:
    """The full settings, or the quick ones (one batch program per problem)."""
    if quick:
        return SpeedSettings(quick=True, seed=seed, repeats=2, batch_sizes=(8,))
    return SpeedSettings(seed=seed)


def compute(s: SpeedSettings, progress) -> framework.ExperimentResult:
    cases = (_acrobot_cases(s.quick) + _constrained_cases(s.quick) + _swing_cases(s.quick)
             + ([] if s.quick else _multiphase_cases()))
    results = []
    for name, prob, x0, u0, prm, new, T, opts, bounded, guess, start in progress.bar(cases, "speed"):
        bs = tuple(b for b in s.batch_sizes if b <= 8 or not name.startswith("multiphase"))
        row = time_problem(name, prob, x0, u0, prm, T, opts, bounded=bounded, repeats=s.repeats,
                           batch_sizes=bs, seed=s.seed, reference=CROCODDYL.get(name), start=start, **guess)
        row["recompiled_on_new_target"] = _no_recompile_check(prob, x0, u0, prm, new, jnp.atleast_1d(
            jnp.asarray(T, jnp.float64)), opts, guess)
        results.append(row)
    device = jax.devices()[0]
    summary = {"device": str(device), "device_kind": device.device_kind, "num_devices": jax.device_count(),
               "jax": jax.__version__, "dtype": str(jnp.zeros(()).dtype),
               "platform": platform.processor() or platform.machine(), "problems": results, "reference": REFERENCE}
    return framework.ExperimentResult(summary=summary,
                                      tables=(comparison_table([_table_row(r) for r in results], header=HEADER),))


EXPERIMENT = framework.Experiment(name="speed", settings=settings, compute=compute)


def run(out_dir, quick: bool = False, seed: int = 0) -> dict:
    return framework.run(EXPERIMENT, out_dir, quick=quick, seed=seed)
