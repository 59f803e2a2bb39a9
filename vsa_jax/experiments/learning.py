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
- The learned residual, the learner and the true robots: :mod:`vsa_jax.tasks.brachiation_learning`.
- Durations are fixed during learning at the thesis' temporally optimised values (single
  swing T = 0.806 s, R3; multi-phase 5.259, 0.774, 0.802 s, R7), as the thesis fixes the
  temporal parameters in its learning experiments; no temporal optimisation here.
- Discretisation: explicit Euler; single swing N = 400 (dt ~ 2 ms); the multi-phase
  phases use N = (1000, 400, 400) (swing-up dt ~ 5.3 ms, cheaper than R7's 2000 steps).
- One phase structure for every one-phase run: the swing-up's (``multiphase_swing_task``
  with one phase), whose elbow-limit penalty and time cost are weighted by params (w_q2, w_T);
  for a swing both weights are 0, which leaves exactly the swing cost (4.42). So every
  one-phase run of one step count shares one compiled solver (in quick mode, where all
  have the same N, there is one).
- Analytic plans: the single swing from zeros / a u1 ramp (``tasks.brachiation.swing_starts``,
  best kept); the R12 phases each on its own: the swing-up from u1 pumping at the hanging
  robot's natural frequency (``tasks.brachiation.pumping_starts``, best kept), each swing
  from zeros / a u1 ramp from its start posture on the bars (above). All plans (analytic
  ones included: empty learners make the composite model the analytic one exactly) are
  composite-problem solves with the sequential line search (the parallel one evaluates the
  learner once per step size at every step) that stop once a step lowers the cost by less
  than 1e-5 relative (``STALLED`` unless stationary first): a plan on a learned model is
  good to the model's accuracy long before it is stationary, and fully optimising it
  exploits the model's errors.
- The mass bounds (R15) change only m1 (I1, lc1 nominal); the thesis states only masses.
- Pre-training variants: the bar distance(s) jittered by N(0, 0.02^2) m; command noise
  std (0.15, 0.1) rad on smooth 10-knot profiles; every 2nd visited sample is used.
- R13 joint re-optimisation = iLQG-LD episodes (Algorithm 3 without pre-training) on the
  whole multi-phase problem with the composite model, warm started from the concatenated
  individually learned plans, the per-phase learners (or the unified one, trained on all
  phases' data in chunks of ``unified_chunk`` samples) continuing to learn from the
  executed multi-phase trajectories; at most ``multi_episodes`` episodes, the same stop
  rule. The reported costs are those of the last episode's feedback law executed on the
  true plant (before the joint episodes: ``*_before_joint_episodes``). The true plant's
  multi-phase optimum is ``oracle_cost``.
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
  ``sequential_chained_cost``.
- R13 gap to the thesis: both joint re-optimisations are far cheaper than the individual
  phases in sequence, as in the thesis, but the full run has the unified model slightly
  ahead of the per-phase ones (unified 58.94 < per-phase 60.45 < in sequence 5426; thesis:
  per-phase 35.13 < unified 37.25 < in sequence 44.45; the true plant's multi-phase optimum
  is 57.37), and the sequential baseline costs far more than the thesis' 1.27x (about
  90x). The swing-up ends with the motors moving (the handhold
  change zeroes only the joint velocities; motor velocities up to 11.6 rad/s), far from
  the rest start (qm = (-pi/2, 0), qm' = 0) on which swing 1's model was learned. From that
  state swing 1's learned plan predicts a low cost (6.26) but misses the bar widely on the
  true plant (cost 3293, a 0.57 m miss): the model, used without further learning, is
  wrong off its training data. Whether the state is also hard for a planner with the true
  model was checked by a diagnostic outside the experiment (true-plant iLQR for swing 1
  from that start); learning.json does not hold it. The joint re-optimisation avoids the
  problem: it plans the swing-up's end for the swings and keeps learning along the
  executed task.
- One learner configuration for all runs, one (empty) state per learning run.
- Saved solutions (``learning_solutions.npz``): every executed feedback law, as executed
  on the true plant: the commands it applied and the true plant's params, so that each
  replays open loop on the analytic problem with those params to the true-plant cost the
  JSON reports (``saved_solutions`` in the JSON says so).
- Every program of the runs (solvers, executions, learner updates) is compiled ahead in
  worker threads (``ilqg_ld.compile_ahead``), the multi-phase ones while the one-phase
  runs go on; the results do not depend on it.
- Quick mode is a smoke test: every phase has 120 steps (one compiled one-phase solver),
  16 receptive fields evaluated without the field-count buckets, fewer iterations and
  episodes; its numbers show the mechanics, not the thesis' results.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..arraytypes import ArrayLike
from ..ilqr import ILQROptions
from ..joining import join_solutions
from ..learning import ilqg_ld as ld
from ..learning import local_regression as lr
from ..models import brachiation as br
from ..problem import HybridProblem
from ..tasks import brachiation as bt
from ..tasks.brachiation_learning import (
    BRACHIATION,
    KAPPA_TRUE,
    TABLE_6_1,
    TARGET_JITTER_M,
    jitter_targets,
    learner_config,
    true_robot_kappa,
    true_robot_mass,
)
from . import framework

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
PHASE_NAMES = ("swing-up", "swing 1", "swing 2")
#: The task builder of every saved solution's problem (kwargs {"steps": [...]}).
TASK = "vsa_jax.tasks.brachiation:multiphase_swing_task"
def task_problem(steps) -> HybridProblem:
    """The problem of ``TASK`` with these steps (one object per structure, so one compiled
    solver): one step count = the one-phase structure of every single-phase run, three =
    the multi-phase task (4.46)."""
    return bt.task_problem(steps, swing_up_first=True, time_cost=True)


def phase_params(params: dict, j: int) -> dict:
    """Phase j of the multi-phase task's params as a one-phase task; a swing (j > 0) has no
    elbow-limit penalty (4.46), so its w_q2 is 0 on the one-phase structure."""
    p = bt.phase_params(params, j)
    return p if j == 0 else dict(p, w_q2=jnp.zeros_like(p["w_q2"]))


_LD_DEFAULTS = ld.ILQGLDOptions()  # the stop rule and pre-training noise of every learning run


@dataclasses.dataclass(frozen=True)
class LearningSettings:
    """The settings of R12-R15 (defaults: the full run; :func:`settings`).

    Attributes:
        swing_steps: Euler steps N of the single swing (R14, R15).
        multi_steps: Euler steps of the swing-up and the two swings (R12, R13).
        max_iter: iLQR iterations per one-phase plan.
        max_episodes: most iLQG-LD episodes per learning run.
        pretrain_targets: pre-training task variants (jittered bars) per learning run.
        pretrain_sequences: noisy command sequences executed per variant.
        pump_amplitudes: amplitudes A of the swing-up's pumping starts (rad).
        pump_phases: their phases phi (rad).
        max_fields: the learner's capacity (receptive fields).
        field_buckets: the learner evaluates only the fields in use, in power-of-four buckets.
        multi_max_iter: iLQR iterations per multi-phase plan (R13).
        multi_episodes: most iLQG-LD episodes of R13's joint re-optimisation.
        unified_chunk: samples per update when the unified learner is trained (R13).
        seed: seed of the learner's random features, the pre-training noise and the initial commands.
        eps_T: the task-error target of the stop rule (m), recorded.
        settle_rtol: relative nMSE change below which the model has settled, recorded.
        noise_scale: std of the pre-training command noise (rad, rad), recorded.
        stride: every stride-th visited sample is trained on, recorded.
        target_jitter_m: std of the pre-training variants' bar distances (m), recorded.
        swing_T: the single swing's fixed duration (s), recorded.
        multi_durations: the multi-phase task's fixed durations (s), recorded.
        durations: how the durations are treated, recorded.
        table_6_1: the true plant's link 1 (kg, kg m^2, m), recorded.
        kappa_true: the true plant's spring constant in R14 (N/m), recorded.
        learner: the learner's configuration (JSON), derived.
        integrator: the discretisation, recorded.
    """

    swing_steps: int = 400
    multi_steps: tuple[int, int, int] = (1000, 400, 400)
    max_iter: int = 150
    max_episodes: int = 10
    pretrain_targets: int = 7
    pretrain_sequences: int = 10
    pump_amplitudes: tuple[float, ...] = (0.5, 1.0)
    pump_phases: tuple[float, ...] = (0.0, np.pi)
    max_fields: int = 64
    field_buckets: bool = True
    multi_max_iter: int = 100
    multi_episodes: int = 6
    unified_chunk: int = 2000
    seed: int = 0
    eps_T: float = dataclasses.field(default=_LD_DEFAULTS.eps_T, init=False)
    settle_rtol: float = dataclasses.field(default=_LD_DEFAULTS.settle_rtol, init=False)
    noise_scale: tuple[float, ...] = dataclasses.field(default=_LD_DEFAULTS.noise_scale, init=False)
    stride: int = dataclasses.field(default=_LD_DEFAULTS.stride, init=False)
    target_jitter_m: float = dataclasses.field(default=TARGET_JITTER_M, init=False)
    swing_T: float = dataclasses.field(default=SWING_T, init=False)
    multi_durations: tuple[float, float, float] = dataclasses.field(default=MULTI_DURATIONS, init=False)
    durations: str = dataclasses.field(default="fixed during learning", init=False)
    table_6_1: dict = dataclasses.field(default_factory=lambda: dict(TABLE_6_1), init=False)
    kappa_true: float = dataclasses.field(default=KAPPA_TRUE, init=False)
    learner: str = dataclasses.field(init=False)
    integrator: str = dataclasses.field(default="euler", init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "learner", learner_config(self.max_fields, self.seed, self.field_buckets).to_json())


def settings(quick: bool, seed: int) -> LearningSettings:
    """The full settings, or the quick ones (a smoke test of the mechanics)."""
    if quick:
        # One step count for every phase: every one-phase run shares one compiled solver, and
        # the training batches have two sizes (a phase, the whole multi-phase task).
        return LearningSettings(swing_steps=120, multi_steps=(120, 120, 120), max_iter=40, max_episodes=3,
                                pretrain_targets=2, pretrain_sequences=2, pump_amplitudes=(1.0,), pump_phases=(0.0,),
                                max_fields=16, field_buckets=False, multi_max_iter=20, multi_episodes=2,
                                unified_chunk=120, seed=seed)
    return LearningSettings(seed=seed)


class LearningSetup(NamedTuple):
    """What every learning run of one experiment run shares (:meth:`of` its settings): the
    learner's config, the solver options of a plan, Algorithm 3's options for the
    one-phase runs and for R13's joint re-optimisation, and the seed."""

    config: lr.LocalRegressionConfig
    ilqr: ILQROptions
    learning: ld.ILQGLDOptions
    multi_learning: ld.ILQGLDOptions
    seed: int

    @classmethod
    def of(cls, s: LearningSettings) -> LearningSetup:
        """The setup of an experiment run with settings ``s``."""
        # Sequential line search (the parallel one evaluates the learner 8x per step) and an
        # early stop (module docstring): every plan is a composite-model solve.
        early = {"parallel_line_search": False, "stall_tol": 1e-5, "stall_iterations": 1}
        opts = ILQROptions(max_iter=s.max_iter, **early)
        multi_opts = ILQROptions(max_iter=s.multi_max_iter, **early)
        learning = ld.ILQGLDOptions(max_episodes=s.max_episodes, pretrain_targets=s.pretrain_targets,
                                    pretrain_sequences=s.pretrain_sequences, ilqr=opts, seed=s.seed)
        # R13's joint re-optimisation: episodes without pre-training, the same stop rule.
        multi = ld.ILQGLDOptions(max_episodes=s.multi_episodes, pretrain_targets=0, ilqr=multi_opts,
                                 eps_T=learning.eps_T, settle_rtol=learning.settle_rtol, seed=s.seed)
        return cls(learner_config(s.max_fields, s.seed, s.field_buckets), opts, learning, multi, s.seed)

    def composite(self, problem):
        return ld.composite_problem(problem, BRACHIATION, self.config)

    def analytic(self, params: dict, problem) -> dict:
        """params for a composite-problem solve that is the analytic model (empty learners)."""
        return ld.with_learners(params, ld.empty_learners(problem, self.config))


def learning_task(problem: HybridProblem, x0: ArrayLike, params: dict, true_params: dict, durations: ArrayLike,
                  u_init: ArrayLike) -> ld.LearningTask:
    """The ``ld.LearningTask`` of a one-phase brachiation problem: the analytic model
    ``params`` and the true plant ``true_params`` from x0 over the fixed ``durations``,
    warm-started from the analytic plan u_init, with the ``BRACHIATION`` residual; its task
    error is the gripper miss (m), its pre-training variants move the bar by
    N(0, TARGET_JITTER_M^2)."""
    return ld.LearningTask(problem, BRACHIATION, x0, params, true_params, durations, u_init, bt.miss_distance,
                           jitter_targets(TARGET_JITTER_M))


class Learned(NamedTuple):
    """One learning run: its task and what Algorithm 3 made of it."""

    task: ld.LearningTask
    result: ld.LearningResult


def _learn(key: str, task: ld.LearningTask, setup: LearningSetup, write, timings: dict) -> Learned:
    t0 = time.perf_counter()
    res = ld.learn(task, setup.config, setup.learning)
    timings[key] = time.perf_counter() - t0
    write(f"  {key}: miss {res.before['error_max']:.4f} -> {res.final['error_max']:.4f} m ({timings[key]:.0f} s)")
    return Learned(task, res)


def single_swing_runs(s: LearningSettings, setup: LearningSetup, compiled, write, timings: dict) -> dict:
    """R14, R15: the single swing learned with a wrong spring constant and wrong masses
    (once ``compiled``, the Futures of its programs, are done)."""
    N = s.swing_steps
    swing = bt.swing_task(N)
    x0, params = swing.x0, swing.params
    problem = task_problem((N,))
    T = jnp.array([SWING_T])
    _wait(compiled)
    nominal, _ = bt.best_of(setup.composite(problem), x0, bt.swing_starts(N, 0, setup.seed),
                            setup.analytic(params, problem), T, setup.ilqr)
    runs = {}
    for key, robot in (("kappa", true_robot_kappa()), ("minus_0.2kg", true_robot_mass(-0.2)),
                       ("plus_0.3kg", true_robot_mass(0.3))):
        true_params = dict(params, robot=bt.robots_for_phases(1, robot))
        runs[key] = _learn(key, learning_task(problem, x0, params, true_params, T, nominal.u), setup,
                           write, timings)
    return runs


class MultiTask(NamedTuple):
    """The multi-phase task (4.46) with its true plant (Table 6.1's link 1)."""

    steps: tuple
    x0: object
    params: dict
    true_params: dict
    durations: object

    @classmethod
    def of(cls, steps) -> MultiTask:
        task = bt.multiphase_swing_task(tuple(steps))
        true_params = dict(task.params, robot=bt.robots_for_phases(3, true_robot_mass()))
        return cls(tuple(steps), task.x0, task.params, true_params, jnp.asarray(MULTI_DURATIONS))

    @property
    def problem(self):
        return task_problem(self.steps)

    def learning_task(self, u_init) -> ld.LearningTask:
        """The task of R13's joint re-optimisation (no pre-training variants)."""
        return ld.LearningTask(self.problem, BRACHIATION, self.x0, self.params, self.true_params, self.durations,
                               u_init, bt.miss_distance, None)


def _phase_start(s: LearningSettings, multi: MultiTask, j: int, seed: int):
    """Phase j's start state and initial command sequences (module docstring, R12)."""
    steps, pj = multi.steps, phase_params(multi.params, j)
    if j == 0:
        # The swing-up starts hanging still (x = 0), as in the multi-phase task.
        omega = bt.natural_frequency(multi.params["robot"][0])
        return jnp.asarray(multi.x0), bt.pumping_starts(steps[0], MULTI_DURATIONS[0], omega,
                                                         s.pump_amplitudes, s.pump_phases)
    # Swing j starts from the start posture on the previous two bars, at rest: phase j's
    # robot (links swapped after every handhold change, so phase 1 uses the swapped-link robot).
    return br.start_state(bt.MULTI_BARS[j - 1], pj["robot"][0]), bt.swing_starts(steps[j], 0, seed)


def phase_runs(s: LearningSettings, multi: MultiTask, setup: LearningSetup, compiled, write, timings: dict):
    """R12: each phase of the multi-phase task learned on its own (once ``compiled`` are
    done). Returns (runs, per-phase {"analytic_model_miss_m", "start_state"})."""
    runs, info = {}, []
    _wait(compiled)
    for j in range(3):
        problem, pj = task_problem((multi.steps[j],)), phase_params(multi.params, j)
        Tj = jnp.array([MULTI_DURATIONS[j]])
        x_start, starts = _phase_start(s, multi, j, setup.seed)
        sol, _ = bt.best_of(setup.composite(problem), x_start, starts, setup.analytic(pj, problem), Tj, setup.ilqr)
        info.append({"analytic_model_miss_m": float(bt.miss_distance(problem, sol, pj)[-1]),
                     "start_state": np.asarray(x_start)})
        task = learning_task(problem, x_start, pj, phase_params(multi.true_params, j), Tj, sol.u)
        runs[f"mass_{j}"] = _learn(f"mass_{j}", task, setup, write, timings)
    return runs, info


def _sequential_phase(j, problem, run, x_start, multi, setup):
    """Phase j of the sequence: its plan from ``x_start`` with its learned model (the
    individually learned plan for the swing-up, which starts where it was learned)."""
    pj = phase_params(multi.params, j)
    Tj = jnp.array([MULTI_DURATIONS[j]])
    if j == 0:
        return run.solution, [{"start": "individually learned plan (same start)"}]
    starts = [("individually learned plan", run.solution.u)] + bt.swing_starts(problem.num_steps, 0, setup.seed)
    return bt.best_of(setup.composite(problem), x_start, starts, ld.with_learners(pj, run.learner), Tj, setup.ilqr)


def sequential_learned(multi: MultiTask, phase_results, setup: LearningSetup) -> dict:
    """R13's reference: the individually learned phase solutions executed in sequence on the
    true plant, each phase planned (with its own learned model, no further learning) from the
    state where the previous phase really ended, after the handhold change (R8's sequential
    scheme with the learned models).

    Phase 0 starts at the task's start, where its individual learning run started, so its
    learned plan is used as it is; phase j >= 1 is re-planned from the true end state of
    phase j - 1 through the transition map. Returns the per-phase plans (each x_bar starts at
    the true state) and a table: per phase the start state, the phase cost on the true plant
    (the phase's own cost, as in the individual runs), the gripper miss and the solver
    record; the multi-phase cost follows from executing the joined plans on the multi-phase
    problem (same trajectories, since every x_bar starts where the true state is).
    """
    sols, table, x_start = [], [], jnp.asarray(multi.x0)
    for j, run in enumerate(phase_results):
        problem = task_problem((multi.steps[j],))
        sol, starts_table = _sequential_phase(j, problem, run, x_start, multi, setup)
        x, x_pre, _, cost = ld.execute_on_plant(problem, sol, x_start, phase_params(multi.true_params, j),
                                                jnp.array([MULTI_DURATIONS[j]]))
        miss = float(bt.miss_distance(x, x_pre, phase_params(multi.params, j))[-1])
        table.append({"phase": j, "start_state": np.asarray(x_start), "true_cost": float(cost),
                      "plan_cost": float(sol.cost), "miss_m": miss, "iterations": int(sol.iterations),
                      "status": int(sol.status), "starts": starts_table})
        sols.append(sol)
        x_start = br.handhold_transition(jnp.asarray(x[-1]))
    return {"solutions": sols, "phases": table}


class Executed(NamedTuple):
    """A feedback law executed on the true plant: what it applied and what it cost."""

    x: object
    x_pre: object
    u: object
    cost: float


def _execute_multi(multi: MultiTask, plan) -> Executed:
    x, x_pre, u, cost = ld.execute_on_plant(multi.problem, plan, multi.x0, multi.true_params, multi.durations)
    return Executed(x, x_pre, u, float(cost))


def joint_runs(s: LearningSettings, multi: MultiTask, phase_results, setup: LearningSetup, progress, compiled) -> dict:
    """R13's joint re-optimisation: iLQG-LD episodes on the whole multi-phase task (no
    pre-training), warm started from the joined individual plans, the learners continuing
    from the per-phase ones (or the unified one) and training on the multi-phase task's own
    data: the joint plan visits states the single-phase runs never saw (e.g. the swings
    start moving, after the swing-up's end), so the models must follow it there. The
    solves wait for ``compiled``, the multi-phase programs."""
    options = setup.multi_learning
    task = multi.learning_task(jnp.concatenate([r.solution.u for r in phase_results]))
    unified = ld.unified_learner(phase_results, setup.config, s.unified_chunk)
    with progress.stage("compiling the multi-phase programs"):
        _wait(compiled)
    with progress.stage("true plant's multi-phase optimum"):
        oracle = ld.oracle_solution(task, options.ilqr, setup.config)
    per_phase = tuple(r.learner[0] for r in phase_results)
    with progress.stage("joint re-optimisation, learned models"):
        joint = ld.learn(task, setup.config, options, learners=per_phase, oracle=oracle, progress=progress)
    with progress.stage("joint re-optimisation, unified model"):
        uni = ld.learn(task, setup.config, options, learners=(unified,) * 3, shared=True, oracle=oracle,
                       progress=progress)
    return {"oracle": oracle, "learned": joint, "unified": uni, "unified_fields": unified.n_fields}


def multiphase_runs(s: LearningSettings, multi: MultiTask, phase_results, setup: LearningSetup, progress, timings: dict,
                    compiled) -> dict:
    """R13: the two references (sequence, chained plans), which need the one-phase programs
    only, then the joint re-optimisations (once ``compiled``, the multi-phase programs)."""
    t0 = time.perf_counter()
    # The individual plans chained on the true plant as they are (phase j's gains and x_bar
    # from its own from-rest plan, not re-planned): a diagnostic only.
    chained = _execute_multi(multi, join_solutions([r.solution for r in phase_results]))
    with progress.stage("individually learned phases in sequence"):
        seq = sequential_learned(multi, phase_results, setup)
    sequence = _execute_multi(multi, join_solutions(seq["solutions"]))
    joint = joint_runs(s, multi, phase_results, setup, progress, compiled)
    timings["multiphase"] = time.perf_counter() - t0
    individual = [r.final["true_cost"] for r in phase_results]
    progress.write(f"  R13: learned {joint['learned'].final['true_cost']:.3f}, unified "
                   f"{joint['unified'].final['true_cost']:.3f}, individual phases in sequence {sequence.cost:.3f} "
                   f"(sum of from-rest phase costs {sum(individual):.3f}) ({timings['multiphase']:.0f} s)")
    return {**joint, "chained": chained, "sequence": sequence, "sequential": seq, "individual": individual}


def _compile_ahead(s: LearningSettings, multi: MultiTask, setup: LearningSetup, pool) -> dict:
    """Every program of the learning runs, compiled in ``pool``'s threads, in parallel with
    each other and with the runs: steps -> Futures, per one-phase step count and for the
    multi-phase task (both learner layouts: per-phase and unified)."""
    ahead = {}
    for n in dict.fromkeys([s.swing_steps, *multi.steps]):
        problem = task_problem((n,))
        shapes = learning_task(problem, multi.x0, phase_params(multi.params, 0),
                               phase_params(multi.true_params, 0), jnp.array([SWING_T]),
                               np.zeros((n, problem.control_dim)))
        ahead[(n,)] = ld.compile_ahead(shapes, setup.config, setup.learning, executor=pool)
    ahead[multi.steps] = ld.compile_ahead(multi.learning_task(np.zeros((multi.problem.num_steps, 2))), setup.config,
                                          setup.multi_learning, shared=None, executor=pool)
    return ahead


def _wait(futures) -> None:
    """Wait for compiles started by _compile_ahead (and raise their errors)."""
    for f in futures:
        f.result()


def _compute(s: LearningSettings, progress) -> framework.ExperimentResult:
    from ..plotting import learning as plots

    setup, timings = LearningSetup.of(s), {}
    multi = MultiTask.of(s.multi_steps)
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 1, thread_name_prefix="compile") as pool:
        ahead = _compile_ahead(s, multi, setup, pool)
        with progress.stage("R14, R15: the single swing"):
            runs = single_swing_runs(s, setup, ahead[(s.swing_steps,)], progress.write, timings)
        with progress.stage("R12: each phase on its own"):
            phases, phase_info = phase_runs(s, multi, setup, [f for n in multi.steps for f in ahead[(n,)]],
                                            progress.write, timings)
        runs.update(phases)
        r13 = multiphase_runs(s, multi, [runs[f"mass_{j}"].result for j in range(3)], setup, progress, timings,
                              ahead[multi.steps])
    summary = _summary(runs, phase_info, r13, multi, setup)
    summary["timings_s"] = timings
    figures = {f"{NAME}_{key}.png": functools.partial(plots.plot_learning, result=runs[key].result, title=title,
                                                      eps_T=setup.learning.eps_T)
               for key, title in (("kappa", "R14: spring constant kappa_s 771 -> 650 N/m"),
                                  ("minus_0.2kg", "R15: link-1 mass m1 - 0.2 kg"),
                                  ("plus_0.3kg", "R15: link-1 mass m1 + 0.3 kg"),
                                  ("mass_0", "R12: swing-up, link 1 of Table 6.1"),
                                  ("mass_1", "R12: swing 1, link 1 of Table 6.1"),
                                  ("mass_2", "R12: swing 2, link 1 of Table 6.1"))}
    return framework.ExperimentResult(summary=summary, comparison=_comparison(summary),
                                      solutions=_solutions(runs, r13, multi), arrays=_arrays(runs, r13),
                                      figures=figures)


# --------------------------------------------------------------------------------------
# The JSON summary, the comparison rows, the saved solutions and arrays
# --------------------------------------------------------------------------------------


def _run_summary(res: ld.LearningResult, name: str) -> dict:
    final = res.final
    return {"name": name, "miss_before_m": res.before["error_max"], "miss_after_m": final["error_max"],
            "episodes": len(res.episodes), "episodes_to_target": res.episodes_to_target,
            "nmse_final": final["nmse_mean"], "nmse_final_per_output": final["nmse"],
            "fields": final["fields"], "true_cost_before": res.before["true_cost"],
            "true_cost_after": final["true_cost"], "oracle_cost": float(res.oracle.cost),
            "converged": res.converged, "pretrain": res.pretrain, "before": res.before,
            "history": list(res.episodes)}


def _multiphase_summary(r13: dict, multi: MultiTask) -> dict:
    joint, uni, seq = r13["learned"], r13["unified"], r13["sequential"]
    err = bt.miss_distance
    plans = {"learned": joint.solution, "unified": uni.solution}
    return {"learned_cost": joint.final["true_cost"], "sum_individual_cost": r13["sequence"].cost,
            "unified_cost": uni.final["true_cost"],
            "sum_individual_definition": "individually learned phase plans executed in sequence on the true "
                                         "plant, phase j >= 1 re-planned with its learned model from the true "
                                         "end state of phase j - 1 (after the handhold change); cost (4.46) "
                                         "of the executed multi-phase trajectory",
            "sequential_phase_true_costs": [p["true_cost"] for p in seq["phases"]],
            "sequential_sum_of_phase_costs": float(sum(p["true_cost"] for p in seq["phases"])),
            "sequential_miss_m": np.asarray(err(r13["sequence"].x, r13["sequence"].x_pre, multi.params)),
            "sequential_phases": seq["phases"],
            "sum_individual_from_rest_cost": float(sum(r13["individual"])),
            "individual_costs_from_rest": r13["individual"], "individual_costs": r13["individual"],
            "sequential_chained_cost": r13["chained"].cost,
            "learned_miss_m": joint.final["error"], "unified_miss_m": uni.final["error"],
            "chained_miss_m": np.asarray(err(r13["chained"].x, r13["chained"].x_pre, multi.params)),
            "learned_before_joint_episodes": {k: joint.before[k] for k in ("true_cost", "error")},
            "unified_before_joint_episodes": {k: uni.before[k] for k in ("true_cost", "error")},
            "learned_episodes": len(joint.episodes), "unified_episodes": len(uni.episodes),
            "learned_nmse_final": joint.final["nmse_mean"], "unified_nmse_final": uni.final["nmse_mean"],
            "oracle_cost": float(r13["oracle"].cost), "unified_fields": r13["unified_fields"],
            **{f"{k}_plan_cost": float(p.cost) for k, p in plans.items()},
            **{f"{k}_iterations": int(p.iterations) for k, p in plans.items()},
            **{f"{k}_status": int(p.status) for k, p in plans.items()}}


def _summary(runs: dict, phase_info: list, r13: dict, multi: MultiTask, setup: LearningSetup) -> dict:
    res = {k: r.result for k, r in runs.items()}
    bounds = {k: _run_summary(res[k], f"first swing, m1 {k}") for k in ("minus_0.2kg", "plus_0.3kg")}
    for k, b in bounds.items():
        # Already on target before learning: 0 episodes needed.
        b["episodes_to_target"] = 0 if res[k].before["error_max"] < setup.learning.eps_T else res[k].episodes_to_target
    phases = [dict(_run_summary(res[f"mass_{j}"], PHASE_NAMES[j]), **phase_info[j]) for j in range(3)]
    return {"mass": {"phases": phases, "multiphase": _multiphase_summary(r13, multi)},
            "kappa": _run_summary(res["kappa"], "first swing, kappa_s 650"), "bounds": bounds,
            "saved_solutions": "each is a feedback law as executed on the true plant (the commands it applied, "
                               "the true plant's params): it replays open loop on the analytic problem with "
                               "those params to its true-plant cost, (4.42) for a swing, (4.46) for the "
                               "multi-phase task"}


def _comparison(summary: dict) -> tuple[framework.Quantity, ...]:
    Q, kappa, bounds = framework.Quantity, summary["kappa"], summary["bounds"]
    multi, th = summary["mass"]["multiphase"], THESIS
    rows = [Q("R14 miss before", kappa["miss_before_m"], th["kappa"]["miss_before_m"], "m"),
            Q("R14 miss after", kappa["miss_after_m"], th["kappa"]["miss_after_m"], "m"),
            Q("R14 nMSE final", kappa["nmse_final"], th["kappa"]["nmse_final"]),
            Q("R14 episodes", kappa["episodes"], None)]
    for p in summary["mass"]["phases"]:
        rows += [Q(f"R12 {p['name']} miss before", p["miss_before_m"], None, "m"),
                 Q(f"R12 {p['name']} miss after", p["miss_after_m"], th["mass"]["phases_miss_after_m"][p["name"]],
                   "m"),
                 Q(f"R12 {p['name']} nMSE final", p["nmse_final"], th["mass"]["nmse_final"])]
    rows += [Q("R13 learned multi-phase J (true plant)", multi["learned_cost"],
               th["mass"]["multiphase"]["learned_cost"]),
             Q("R13 individual phases in sequence J", multi["sum_individual_cost"],
               th["mass"]["multiphase"]["sum_individual_cost"]),
             Q("R13 unified model J", multi["unified_cost"], th["mass"]["multiphase"]["unified_cost"]),
             Q("R13 sum of from-rest phase J", multi["sum_individual_from_rest_cost"], None)]
    for k, b in bounds.items():
        rows += [Q(f"R15 {k} episodes to target", b["episodes_to_target"], th["bounds"]["episodes_to_target"]),
                 Q(f"R15 {k} miss before", b["miss_before_m"], None, "m"),
                 Q(f"R15 {k} miss after", b["miss_after_m"], None, "m")]
    return tuple(rows)


def _saved(steps, x0, executed, params, durations, cost) -> framework.SavedSolution:
    x, u = executed
    return framework.saved_solution(TASK, {"steps": [int(n) for n in steps]}, np.asarray(x0), np.asarray(u), params,
                                    durations, cost, np.asarray(x))


def _solutions(runs: dict, r13: dict, multi: MultiTask) -> dict:
    """Every executed feedback law, as executed on the true plant (module docstring): per
    learning run before and after learning, and R13's four multi-phase executions."""
    out = {}
    for key, (task, res) in runs.items():
        steps = (task.problem.num_steps,)
        out[f"{key}_before"] = _saved(steps, task.x0, res.executed[0], task.true_params, task.durations,
                                      res.before["true_cost"])
        out[f"{key}_after"] = _saved(steps, task.x0, res.executed[-1], task.true_params, task.durations,
                                     res.final["true_cost"])
    for key in ("learned", "unified"):
        res = r13[key]
        out[f"multiphase_{key}"] = _saved(multi.steps, multi.x0, res.executed[-1], multi.true_params,
                                          multi.durations, res.final["true_cost"])
    for key in ("sequence", "chained"):
        ex = r13[key]
        out[f"multiphase_{key}"] = _saved(multi.steps, multi.x0, (ex.x, ex.u), multi.true_params, multi.durations,
                                          ex.cost)
    return out


def _arrays(runs: dict, r13: dict) -> dict:
    """The plans, the true plant's optima and every executed trajectory, for plotting."""
    arrays = {}
    for key, (_, r) in runs.items():
        arrays[f"{key}_u"] = np.asarray(r.solution.u)
        arrays[f"{key}_x_plan"] = np.asarray(r.solution.x)
        arrays[f"{key}_oracle_x"] = np.asarray(r.oracle.x)
        for i, (x, _u) in enumerate(r.executed):
            arrays[f"{key}_executed{i}_x"] = x
    for key in ("learned", "unified"):
        res = r13[key]
        arrays[f"multiphase_{key}_u"] = np.asarray(res.solution.u)
        arrays[f"multiphase_{key}_x_plan"] = np.asarray(res.solution.x)
        arrays[f"multiphase_{key}_x_true"] = np.asarray(res.executed[-1][0])
    arrays.update(multiphase_durations=np.asarray(MULTI_DURATIONS), swing_T=SWING_T)
    return arrays


EXPERIMENT = framework.Experiment(name=NAME, settings=settings, compute=_compute, thesis=THESIS)


def run(out_dir, quick: bool = False, seed: int = 0) -> dict:
    """Run R12-R15 and write learning.json, learning_solutions.npz and the figures to out_dir."""
    return framework.run(EXPERIMENT, out_dir, quick=quick, seed=seed)
