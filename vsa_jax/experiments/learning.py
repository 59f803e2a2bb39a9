"""R12-R15: iLQG with learned dynamics on the brachiating robot (thesis ch. 6).

- R14 (first milestone): single swing 0.42 -> 0.46 m, true spring constant kappa_s = 650
  instead of 771 N/m; gripper miss on the true plant before / after learning.
- R15: the same swing with link-1 mass bounds -0.2 kg and +0.3 kg: episodes until the
  miss is below eps_T = 0.04 m again.
- R12: link-1 mass / inertia / COM of the true plant per Table 6.1 (m1 = 1.240 kg,
  I1 = 0.0278 kg m^2, lc1 = 0.350 m): each phase of the multi-phase task (swing-up to 0.40,
  swings to 0.42 and 0.46 m) learned separately, each from a well-defined start: the
  swing-up hanging still (x = 0); swing 1 (to 0.42 m) from the start posture on bars 0.40 m
  apart at rest, ``start_state(0.40, robot of phase 1)`` (the swapped-link robot); swing 2
  (to 0.46 m) from ``start_state(0.42, robot of phase 2)``. (Chaining the phases, i.e.
  starting a swing from the previous plan's end state through the handhold map, gives a
  posture not on a bar and poor analytic plans.) The analytic plan's miss on the analytic
  model is reported (``analytic_model_miss_m``).
- R13: the multi-phase task re-optimised jointly with the learned per-phase models, and
  with one unified model trained on all phases' data; costs (4.46) evaluated on the true
  plant (the feedback law executed there) vs the individually learned phase solutions
  executed in sequence on the true plant (R8's sequential scheme, see below).

Method and assumptions
----------------------
- Durations are fixed during learning at the thesis' temporally optimised values (single
  swing T = 0.806 s, R3; multi-phase 5.259, 0.774, 0.802 s, R7), as the thesis fixes the
  temporal parameters in its learning experiments; no temporal optimisation here.
- Discretisation: explicit Euler; single swing N = 400 (dt ~ 2 ms); the multi-phase
  phases use N = (1000, 400, 400) (swing-up dt ~ 5.3 ms, cheaper than R7's 2000 steps;
  the swings share the single swing's compiled problem).
- Analytic plans: the single swing from zeros / a u1 ramp (``swing.swing_starts``, best
  kept); the R12 phases each on its own: the swing-up from u1 pumping at the hanging
  robot's natural frequency (``multiphase.pumping_starts``, best kept), each swing from
  zeros / a u1 ramp from its start posture on the bars (above). All plans (analytic ones
  included: empty learners make the composite model the analytic one exactly) are
  composite-problem solves with the sequential line search and tol 1e-5
  (``ilqg_ld.ILQGLDOptions``): one compiled solver per problem, much faster than the
  parallel line search, which evaluates the learner once per step size at every step.
- The mass bounds (R15) change only m1 (I1, lc1 nominal); the thesis states only masses.
- Pre-training variants: the bar distance(s) jittered by N(0, 0.02^2) m; command noise
  std (0.15, 0.1) rad on smooth 10-knot profiles; every 2nd visited sample is used.
- R13 joint re-optimisation = iLQG-LD episodes (Algorithm 3 without pre-training) on the
  whole multi-phase problem with the composite model, warm started from the concatenated
  individually learned plans, the per-phase learners (or the unified one, trained on all
  phases' data) continuing to learn from the executed multi-phase trajectories; at most
  ``multi_episodes`` episodes, the same stop rule. The reported costs are those of the
  last episode's feedback law executed on the true plant (before the joint episodes:
  ``*_before_joint_episodes``). The true plant's multi-phase optimum is ``oracle_cost``.
- "Sum of the individual phase solutions" (R13, ``sum_individual_cost``) = the individually
  learned phase solutions executed one after the other on the true plant, as the robot
  would run them (R8's sequential baseline with the learned models): the swing-up's learned
  plan from hanging still, then each swing re-planned with its own learned model (no
  further learning) from the true state in which the previous phase ended, after the
  handhold change (best of the individually learned plan, zeros and a u1 ramp as warm
  starts); the cost is (4.46) of the whole executed trajectory on the true plant, the cost
  function of the learned and unified numbers (per phase: ``sequential_phases``).
  A second reference, the sum of each phase's true-plant cost from its own start at
  rest on the bars (a different, cheaper problem: a swing from rest is easier than one from
  the posture and motor state the previous phase leaves), is kept as
  ``sum_individual_from_rest_cost``; the from-rest plans chained unchanged (no re-plan) as
  ``sequential_chained_cost``. The true plant's multi-phase optimum is ``oracle_cost``.
- R13 gap to the thesis: the ordering learned < unified < individual phases in sequence
  is the thesis' (35.13 < 37.25 < 44.45), but the sequential baseline costs far more than
  the thesis' 1.27x. The swing-up ends with the motors moving (the handhold change zeroes
  only the joint velocities), far from the rest start (qm = (-pi/2, 0), qm' = 0) on which
  swing 1's model was learned. From that state swing 1's learned plan predicts a low cost
  but misses the bar widely on the true plant: the model, used without further learning,
  is wrong off its training data. The state itself is hard, too: true-plant iLQR for
  swing 1 from that start (a diagnostic, same options and warm starts, not part of the
  experiment) still misses by more than 0.1 m, as does the analytic model's plan executed
  on the true plant. The joint re-optimisation avoids both: it plans the swing-up's end
  for the swings and keeps learning along the executed task.
- Learner: ``ilqg_ld.default_config`` (LocalRegressionConfig defaults, thesis norm_in),
  static across all runs, one (empty) state per learning run.
"""

from __future__ import annotations

import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .. import io
from ..ilqr import ILQROptions
from ..learning import ilqg_ld as ld
from ..learning import local_regression as lr
from ..models import brachiation as br
from . import brachiation_tasks as bt
from .common import comparison_table, progress, write_json
from .multiphase import natural_frequency, phase_params, pumping_starts
from .swing import best_of, swing_problem, swing_starts

NAME = "learning"
THESIS = {
    "mass": {"phases_miss_after_m": {"swing-up": 0.033, "swing 1": 0.004, "swing 2": 0.004},
             "nmse_final": 1e-4,
             "multiphase": {"learned_cost": 35.13, "sum_individual_cost": 44.45, "unified_cost": 37.25}},
    "kappa": {"miss_before_m": 0.054, "miss_after_m": 0.008, "nmse_final": "1e-3..1e-4"},
    "bounds": {"episodes_to_target": "< 10 for -0.2 kg and +0.3 kg"},
    "eps_T": 0.04,
}
SWING_T = 0.806
MULTI_DURATIONS = (5.259, 0.774, 0.802)
TABLE_6_1 = {"m1": 1.240, "I1": 0.0278, "lc1": 0.350}
KAPPA_TRUE = 650.0


def true_robot_mass(dm: float | None = None) -> br.BrachiationParams:
    """Table 6.1's link 1 (dm None), or link-1 mass shifted by dm kg (I1, lc1 nominal)."""
    p = br.BrachiationParams()
    lk = p.links
    if dm is None:
        links = lk._replace(m=lk.m.at[0].set(TABLE_6_1["m1"]), I=lk.I.at[0].set(TABLE_6_1["I1"]),
                            lc=lk.lc.at[0].set(TABLE_6_1["lc1"]))
    else:
        links = lk._replace(m=lk.m.at[0].add(dm))
    return p._replace(links=links)


def true_robot_kappa(kappa: float = KAPPA_TRUE) -> br.BrachiationParams:
    p = br.BrachiationParams()
    return p._replace(maccepa=p.maccepa._replace(kappa_s=kappa))


def gripper_errors(problem):
    """task_error for ilqg_ld: gripper-to-bar distance at each phase end (m)."""
    def err(x, x_pre, params):
        ends = [x_pre[j] for j in range(problem.num_phases - 1)] + [x[-1]]
        return jnp.stack([jnp.linalg.norm(br.gripper_position(e, params["robot"][j]) - params["target"][j][:2])
                          for j, e in enumerate(ends)])
    return err


def jitter_targets(spread: float):
    def perturb(params, rng):
        d = rng.normal(0.0, spread, params["target"].shape[0])
        return dict(params, target=params["target"].at[:, 0].add(jnp.asarray(d)))
    return perturb


def _settings(quick: bool, seed: int) -> dict:
    if quick:
        return {"swing_steps": 100, "multi_steps": [200, 100, 100], "max_iter": 60, "max_episodes": 3,
                "pretrain_targets": 2, "pretrain_sequences": 3, "pump_amplitudes": [1.0],
                "pump_phases": [0.0], "max_fields": 64, "multi_max_iter": 30, "multi_episodes": 2, "seed": seed}
    return {"swing_steps": 400, "multi_steps": [1000, 400, 400], "max_iter": 150, "max_episodes": 10,
            "pretrain_targets": 7, "pretrain_sequences": 10, "pump_amplitudes": [0.5, 1.0],
            "pump_phases": [0.0, np.pi], "max_fields": 64, "multi_max_iter": 100, "multi_episodes": 6, "seed": seed}


def _summary(res: ld.LearningResult, name: str) -> dict:
    final = res.episodes[-1] if res.episodes else res.before
    return {"name": name, "miss_before_m": res.before["error_max"], "miss_after_m": final["error_max"],
            "episodes": len(res.episodes), "episodes_to_target": res.episodes_to_target,
            "nmse_final": final["nmse_mean"], "nmse_final_per_output": final["nmse"],
            "fields": final["fields"], "true_cost_before": res.before["true_cost"],
            "true_cost_after": final["true_cost"], "oracle_cost": float(res.oracle.cost),
            "converged": res.converged, "pretrain": res.pretrain, "before": res.before,
            "history": res.episodes}


def _analytic(params, problem, config):
    """params for a composite-problem solve that is the analytic model (empty learners)."""
    return ld.with_learners(params, ld.empty_learners(problem, config))


def _swing_task(N, x0, params, true_robot, u_nominal, T, perturb):
    problem = swing_problem(N)
    true_params = dict(params, robot=bt.robots_for_phases(1, true_robot))
    return ld.LearningTask(problem, x0, params, true_params, jnp.array([T]), u_nominal,
                           gripper_errors(problem), perturb)


def sequential_learned(phase_problems, phase_runs, x0, params, true_params, durations, config, opts,
                       seed: int = 0) -> dict:
    """R13's reference: the individually learned phase solutions executed in sequence on the
    true plant, each phase planned (with its own learned model, no further learning) from the
    state where the previous phase really ended, after the handhold change (R8's sequential
    scheme with the learned models).

    Phase 0 starts at ``x0``, where its individual learning run started, so its learned plan
    is used as it is; phase j >= 1 is re-planned from the true end state of phase j - 1 through
    the transition map (best of the individually learned plan's commands, zeros and a u1 ramp
    as warm starts). Returns the per-phase plans (true-plant-consistent: each x_bar starts at
    the true state) and a table: per phase the start state, the phase cost on the true plant
    (the phase's own cost, as in the individual runs), the gripper miss and the solver
    record; the multi-phase cost follows from executing the concatenated plans on the
    multi-phase problem (same trajectories, since every x_bar starts where the true state is).
    """
    sols, table, x_start = [], [], jnp.asarray(x0)
    for j, (prob, r) in enumerate(zip(phase_problems, phase_runs)):
        pj, tj = phase_params(params, j), phase_params(true_params, j)
        Tj = jnp.array([durations[j]])
        learned = ld.with_learners(pj, (r.learner,))
        if j == 0:
            sol, starts_table = r.solution, [{"start": "individually learned plan (same start)"}]
        else:
            starts = [("individually learned plan", r.solution.u)] + swing_starts(prob.num_steps, 0, seed)
            sol, starts_table = best_of(ld.composite_problem(prob, config), x_start, starts, learned, Tj, opts)
        x, x_pre, _, cost = ld.execute_on_plant(prob, sol, x_start, tj, Tj)
        miss = float(np.asarray(gripper_errors(prob)(x, x_pre, pj))[-1])
        table.append({"phase": j, "start_state": np.asarray(x_start), "true_cost": float(cost),
                      "plan_cost": float(sol.cost), "miss_m": miss, "iterations": int(sol.iterations),
                      "status": int(sol.status), "starts": starts_table})
        sols.append(sol)
        x_start = br.handhold_transition(jnp.asarray(x[-1]))
    return {"solutions": sols, "phases": table}


def chain_solutions(solutions):
    """One multi-phase Solution-like plan (u, x_bar, gains) from consecutive phase plans."""
    return solutions[0]._replace(
        u=jnp.concatenate([s.u for s in solutions]),
        x=jnp.concatenate([s.x[:-1] for s in solutions] + [solutions[-1].x[-1:]]),
        gains=jnp.concatenate([s.gains for s in solutions]))


def run(out_dir, quick: bool = False, seed: int = 0) -> dict:
    from ..plotting import learning as plots

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    s = _settings(quick, seed)
    t_start = time.perf_counter()
    # Sequential line search (the parallel one evaluates the learner 8x per step) and a
    # looser tolerance: every plan is a composite-model solve.
    opts = ILQROptions(max_iter=s["max_iter"], parallel_line_search=False, tol=1e-5)
    config = ld.default_config(s["max_fields"], seed)
    ld_opts = ld.ILQGLDOptions(max_episodes=s["max_episodes"], pretrain_targets=s["pretrain_targets"],
                               pretrain_sequences=s["pretrain_sequences"], ilqr=opts, seed=seed)
    perturb = jitter_targets(0.02)
    bar = lambda it, desc, total=None: progress(it, desc, total)  # noqa: E731
    runs, timings = {}, {}

    # --- R14 / R15: the single swing --------------------------------------------------
    N = s["swing_steps"]
    _, x0, params = bt.single_swing(N)
    problem = swing_problem(N)
    T = jnp.array([SWING_T])
    nominal, _ = best_of(ld.composite_problem(problem, config), x0, swing_starts(N, 0, seed),
                         _analytic(params, problem, config), T, opts, "nominal swing")
    for key, robot in (("kappa", true_robot_kappa()), ("minus_0.2kg", true_robot_mass(-0.2)),
                       ("plus_0.3kg", true_robot_mass(0.3))):
        t0 = time.perf_counter()
        task = _swing_task(N, x0, params, robot, nominal.u, SWING_T, perturb)
        runs[key] = ld.learn(task, config, ld_opts, progress=bar)
        timings[key] = time.perf_counter() - t0
        print(f"  {key}: miss {runs[key].before['error_max']:.4f} -> "
              f"{(runs[key].episodes[-1] if runs[key].episodes else runs[key].before)['error_max']:.4f} m "
              f"({timings[key]:.0f} s)", flush=True)

    # --- R12: each phase of the multi-phase task learned separately -------------------
    steps = tuple(s["multi_steps"])
    multi_problem, mx0, mparams = bt.multiphase_task(steps)
    true_multi = dict(mparams, robot=bt.robots_for_phases(3, true_robot_mass()))
    up_problem = bt.task_problem((steps[0],), swing_up_first=True, time_cost=True)
    phase_problems = [up_problem, swing_problem(steps[1]), swing_problem(steps[2])]
    analytic_miss = []
    omega = natural_frequency(mparams["robot"][0])
    phase_tasks, phase_starts = [], []
    for j, prob in enumerate(phase_problems):
        pj, tj = phase_params(mparams, j), phase_params(true_multi, j)
        Tj = jnp.array([MULTI_DURATIONS[j]])
        if j == 0:
            # The swing-up starts hanging still (x = 0), as in the multi-phase task.
            x_start = jnp.asarray(mx0)
            starts = pumping_starts(steps[0], MULTI_DURATIONS[0], omega, s["pump_amplitudes"], s["pump_phases"])
        else:
            # Swing j starts from the well-defined start posture on the previous two bars,
            # at rest: both grippers on bars MULTI_BARS[j - 1] apart, phase j's robot (links
            # swapped after every handhold change, so phase 1 uses the swapped-link robot).
            x_start = br.start_state(bt.MULTI_BARS[j - 1], pj["robot"][0])
            starts = swing_starts(steps[j], 0, seed)
        sol, _ = best_of(ld.composite_problem(prob, config), x_start, starts, _analytic(pj, prob, config), Tj,
                         opts, f"nominal phase {j}")
        phase_starts.append(np.asarray(x_start))
        phase_tasks.append(ld.LearningTask(prob, x_start, pj, tj, Tj, sol.u, gripper_errors(prob), perturb))
        analytic_miss.append(float(bt.miss_distance(prob, sol, pj)[-1]))
    names = ["swing-up", "swing 1", "swing 2"]
    for j, task in enumerate(phase_tasks):
        t0 = time.perf_counter()
        runs[f"mass_{j}"] = ld.learn(task, config, ld_opts, progress=bar)
        timings[f"mass_{j}"] = time.perf_counter() - t0
        r = runs[f"mass_{j}"]
        print(f"  mass {names[j]}: miss {r.before['error_max']:.4f} -> "
              f"{(r.episodes[-1] if r.episodes else r.before)['error_max']:.4f} m ({timings[f'mass_{j}']:.0f} s)",
              flush=True)

    # --- R13: joint re-optimisation with the learned models ---------------------------
    t0 = time.perf_counter()
    mdur = jnp.asarray(MULTI_DURATIONS)
    per_phase = tuple(runs[f"mass_{j}"].learner for j in range(3))
    u_ind = jnp.concatenate([runs[f"mass_{j}"].solution.u for j in range(3)])
    individual = [(runs[f"mass_{j}"].episodes[-1] if runs[f"mass_{j}"].episodes
                   else runs[f"mass_{j}"].before)["true_cost"] for j in range(3)]
    # The individual plans chained on the true plant as they are (phase j's gains and x_bar
    # from its own from-rest plan, not re-planned): a diagnostic only.
    chain_sol = chain_solutions([runs[f"mass_{j}"].solution for j in range(3)])
    xc, xpc, _, chained_cost = ld.execute_on_plant(multi_problem, chain_sol, mx0, true_multi, mdur)
    # R13's reference ("sum of the individual phase solutions"): the individually learned
    # phases executed in sequence on the true plant, each re-planned with its learned model
    # from where the previous phase really ended; cost (4.46) of the whole executed sequence.
    seq = sequential_learned(phase_problems, [runs[f"mass_{j}"] for j in range(3)], mx0, mparams, true_multi,
                             MULTI_DURATIONS, config, opts, seed)
    xs_, xps_, _, seq_cost = ld.execute_on_plant(multi_problem, chain_solutions(seq["solutions"]), mx0,
                                                 true_multi, mdur)
    multi_opts = ILQROptions(max_iter=s["multi_max_iter"], parallel_line_search=False, tol=1e-5)
    # Joint re-optimisation: iLQG-LD episodes on the whole multi-phase task (no pre-training),
    # warm started from the concatenated individual plans, the learners continuing from the
    # per-phase ones (or the unified one) and training on the multi-phase task's own data:
    # the joint plan visits states the single-phase runs never saw (e.g. the swings start
    # moving, after the swing-up's end), so the models must follow it there.
    multi_task = ld.LearningTask(multi_problem, mx0, mparams, true_multi, mdur, u_ind,
                                 gripper_errors(multi_problem), None)
    multi_ld = ld.ILQGLDOptions(max_episodes=s["multi_episodes"], pretrain_targets=0, ilqr=multi_opts,
                                eps_T=ld_opts.eps_T, settle_rtol=ld_opts.settle_rtol, seed=seed)
    oracle_multi = ld.oracle_solution(multi_task, multi_opts, config)
    joint_res = ld.learn(multi_task, config, multi_ld, learners=per_phase, oracle=oracle_multi, progress=bar)
    data = [runs[f"mass_{j}"].data for j in range(3)]
    z_all = np.concatenate([d["z"] for d in data])
    y_all = np.concatenate([d["y"] for d in data])
    unified = lr.init_state(config)
    for i in range(0, len(z_all), 2000):
        unified = lr.update(unified, z_all[i:i + 2000], y_all[i:i + 2000], config)
    uni_res = ld.learn(multi_task, config, multi_ld, learners=(unified,) * 3, shared=True, oracle=oracle_multi,
                       progress=bar)
    joint, uni = joint_res.solution, uni_res.solution
    xj, xu = (jnp.asarray(r.executed[-1][0]) for r in (joint_res, uni_res))
    last = lambda r: r.episodes[-1] if r.episodes else r.before  # noqa: E731
    joint_cost, uni_cost = last(joint_res)["true_cost"], last(uni_res)["true_cost"]
    err = gripper_errors(multi_problem)
    timings["multiphase"] = time.perf_counter() - t0
    print(f"  R13: learned {float(joint_cost):.3f}, unified {float(uni_cost):.3f}, individual phases in "
          f"sequence {float(seq_cost):.3f} (sum of from-rest phase costs {float(sum(individual)):.3f}) "
          f"({timings['multiphase']:.0f} s)", flush=True)
    multiphase = {"learned_cost": float(joint_cost), "sum_individual_cost": float(seq_cost),
                  "unified_cost": float(uni_cost),
                  "sum_individual_definition": "individually learned phase plans executed in sequence on the true "
                                               "plant, phase j >= 1 re-planned with its learned model from the true "
                                               "end state of phase j - 1 (after the handhold change); cost (4.46) "
                                               "of the executed multi-phase trajectory",
                  "sequential_phase_true_costs": [p["true_cost"] for p in seq["phases"]],
                  "sequential_sum_of_phase_costs": float(sum(p["true_cost"] for p in seq["phases"])),
                  "sequential_miss_m": np.asarray(err(xs_, xps_, mparams)),
                  "sequential_phases": seq["phases"],
                  "sum_individual_from_rest_cost": float(sum(individual)),
                  "individual_costs_from_rest": individual, "individual_costs": individual,
                  "sequential_chained_cost": float(chained_cost),
                  "learned_miss_m": last(joint_res)["error"], "unified_miss_m": last(uni_res)["error"],
                  "chained_miss_m": np.asarray(err(xc, xpc, mparams)),
                  "learned_before_joint_episodes": {k: joint_res.before[k] for k in ("true_cost", "error")},
                  "unified_before_joint_episodes": {k: uni_res.before[k] for k in ("true_cost", "error")},
                  "learned_episodes": len(joint_res.episodes), "unified_episodes": len(uni_res.episodes),
                  "learned_nmse_final": last(joint_res)["nmse_mean"], "unified_nmse_final": last(uni_res)["nmse_mean"],
                  "oracle_cost": float(oracle_multi.cost),
                  "learned_plan_cost": float(joint.cost), "unified_plan_cost": float(uni.cost),
                  "unified_fields": unified.n_fields, "learned_iterations": int(joint.iterations),
                  "unified_iterations": int(uni.iterations), "learned_status": int(joint.status),
                  "unified_status": int(uni.status)}

    kappa = _summary(runs["kappa"], "first swing, kappa_s 650")
    bounds = {k: _summary(runs[k], f"first swing, m1 {k}") for k in ("minus_0.2kg", "plus_0.3kg")}
    for k in bounds:
        et = runs[k].episodes_to_target
        bounds[k]["episodes_to_target"] = 0 if runs[k].before["error_max"] < ld_opts.eps_T else et
    result = {
        "mass": {"phases": [dict(_summary(runs[f"mass_{j}"], names[j]), analytic_model_miss_m=analytic_miss[j],
                                 start_state=phase_starts[j]) for j in range(3)],
                 "multiphase": multiphase},
        "kappa": kappa,
        "bounds": bounds,
        "settings": {**s, "eps_T": ld_opts.eps_T, "settle_rtol": ld_opts.settle_rtol,
                     "noise_scale": ld_opts.noise_scale, "stride": ld_opts.stride,
                     "target_jitter_m": 0.02, "swing_T": SWING_T, "multi_durations": MULTI_DURATIONS,
                     "durations": "fixed during learning", "table_6_1": TABLE_6_1, "kappa_true": KAPPA_TRUE,
                     "learner": config.to_json(), "integrator": "euler", "timings_s": timings,
                     "wall_time_s": time.perf_counter() - t_start},
        "thesis": THESIS,
    }
    write_json(out_dir, NAME, result)

    arrays = {}
    for key, r in runs.items():
        arrays[f"{key}_u"] = np.asarray(r.solution.u)
        arrays[f"{key}_x_plan"] = np.asarray(r.solution.x)
        arrays[f"{key}_oracle_x"] = np.asarray(r.oracle.x)
        for i, (x, _u) in enumerate(r.executed):
            arrays[f"{key}_executed{i}_x"] = x
    for key, sol in (("multiphase_learned", joint), ("multiphase_unified", uni)):
        arrays[f"{key}_u"] = np.asarray(sol.u)
        arrays[f"{key}_x_plan"] = np.asarray(sol.x)
    arrays.update(multiphase_learned_x_true=np.asarray(xj), multiphase_unified_x_true=np.asarray(xu),
                  multiphase_durations=np.asarray(MULTI_DURATIONS), swing_T=SWING_T)
    io.save_arrays(out_dir / f"{NAME}_solutions.npz", **arrays)

    for key, title in (("kappa", "R14 kappa_s 771 -> 650"), ("minus_0.2kg", "R15 m1 - 0.2 kg"),
                       ("plus_0.3kg", "R15 m1 + 0.3 kg"), ("mass_0", "R12 swing-up"),
                       ("mass_1", "R12 swing 1"), ("mass_2", "R12 swing 2")):
        plots.plot_learning(out_dir / f"{NAME}_{key}.png", runs[key], title, ld_opts.eps_T)

    ph = result["mass"]["phases"]
    rows = [("R14 miss before (m)", kappa["miss_before_m"], 0.054),
            ("R14 miss after (m)", kappa["miss_after_m"], 0.008),
            ("R14 nMSE final", kappa["nmse_final"], "1e-3..1e-4"),
            ("R14 episodes", kappa["episodes"], None)]
    rows += [(f"R12 {p['name']} miss before/after (m)", f"{p['miss_before_m']:.4f} / {p['miss_after_m']:.4f}",
              THESIS["mass"]["phases_miss_after_m"][p["name"]]) for p in ph]
    rows += [(f"R12 {p['name']} nMSE final", p["nmse_final"], 1e-4) for p in ph]
    rows += [("R13 learned multi-phase J (true plant)", multiphase["learned_cost"], 35.13),
             ("R13 individual phases in sequence J", multiphase["sum_individual_cost"], 44.45),
             ("R13 unified model J", multiphase["unified_cost"], 37.25),
             ("R13 sum of from-rest phase J (old ref.)", multiphase["sum_individual_from_rest_cost"], None)]
    rows += [(f"R15 {k} episodes to target", bounds[k]["episodes_to_target"], "< 10") for k in bounds]
    rows += [(f"R15 {k} miss before/after (m)",
              f"{bounds[k]['miss_before_m']:.4f} / {bounds[k]['miss_after_m']:.4f}", "< 0.04") for k in bounds]
    print(comparison_table(rows))
    return result
