"""iLQG with learned dynamics (iLQG-LD): the composite model (6.1) and Algorithm 3 (thesis ch. 6).

Composite model (6.1): f_c(x, u) = f(x, u) + f_tilde(x, u), where f is the analytic
(wrong) model of a phase and f_tilde adds the learned residual to the joint accelerations
(state entries 2, 3), predicted by a ``vsa_jax.learning.local_regression`` learner from
z = [q, q', qm, qm', u] = [x, u] (10 inputs). The learner state is a pytree carried in the
problem parameters, ``params["learner"]`` = one state per phase (the same state in every
slot for a model shared by all phases), so re-planning after training is a traced change
and never recompiles; the learner config is static and closed over. iLQR linearises f_c
by autodiff through the learner's prediction. Transition maps stay analytic.

Training data: the states and commands visited by the feedback law u_bar + L (x - x_bar)
executed on the "true" plant (another parameter set of the same model); the residual target
at a visited (x, u) is the acceleration error y = q''_true(x, u) - q''_model(x, u), computed
exactly from the two dynamics functions (the thesis uses measured accelerations).

Algorithm 3 (``learn``):

1. before learning: the plan of the analytic model executed on the true plant (its data are
   the first training batch);
2. pre-training: ``pretrain_targets`` random task variants near the task (``perturb``, e.g.
   bar distances jittered), each planned with the composite model and executed closed loop
   on the true plant with ``pretrain_sequences`` noise-perturbed command sequences;
3. iLQG-LD episodes: plan with f_c (warm started from the previous plan) -> execute
   u_bar + L (x - x_bar) on the true plant -> train on the visited data -> re-plan, until the
   task error (gripper miss) of the executed trajectory is below ``eps_T`` and the nMSE has
   settled, or ``max_episodes``.

Per episode the record holds the nMSE of the residual per output on the true optimal
trajectory (the optimum of the true plant, a fixed test set; nMSE = mean((y - y_hat)^2) /
var(y)), the receptive-field count, the task errors and the true-plant cost.

Durations are fixed during learning (as in the thesis' learning experiments): the caller
passes them (e.g. the temporally optimised ones of the analytic model).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..ilqr import ILQROptions, Solution, closed_loop_rollout, solve
from ..multistart import smooth_noise
from ..problem import HybridProblem
from . import local_regression as lr

#: The thesis' LWPR input normalisation for z = [q, q', qm, qm', u] (ch. 6).
NORM_IN = (1.0, 1.0, 5.0, 5.0, 1.0, 1.0, 10.0, 10.0, 1.0, 1.0)
#: State rows that receive the learned residual: the joint accelerations q''.
RESIDUAL_ROWS = (2, 3)


def default_config(max_fields: int = 64, seed: int = 0) -> lr.LocalRegressionConfig:
    """Learner settings for the brachiation residual: 10 inputs, 2 outputs, thesis norm_in,
    otherwise LocalRegressionConfig's defaults."""
    return lr.LocalRegressionConfig(n_in=10, n_out=2, max_fields=max_fields, norm_in=NORM_IN, seed=seed)


def residual_input(x, u):
    """z = [x, u] = [q, q', qm, qm', u] (..., 10) from states (..., 8) and commands (..., 2)."""
    return jnp.concatenate([x, u], axis=-1)


@functools.cache
def composite_problem(problem: HybridProblem, config: lr.LocalRegressionConfig) -> HybridProblem:
    """The problem with every phase's dynamics replaced by the composite model (6.1).

    Phase j adds ``lr.predict(params["learner"][j], [x, u])`` to x'[2:4]. Built once per
    (problem, config) (cached: the solver compiles per problem object).
    """
    rows = jnp.asarray(RESIDUAL_ROWS)

    def make(j, dynamics):
        def composite(x, u, params):
            residual = lr.predict(params["learner"][j], residual_input(x, u), config)
            return dynamics(x, u, params).at[rows].add(residual)

        return composite

    phases = tuple(dataclasses.replace(ph, dynamics=make(j, ph.dynamics), name=f"{ph.name} (learned)")
                   for j, ph in enumerate(problem.phases))
    return dataclasses.replace(problem, phases=phases)


def with_learners(params: dict, learners) -> dict:
    """params with ``"learner"`` set: a tuple of per-phase states (or one state for all)."""
    return dict(params, learner=tuple(learners))


def _acceleration_error(problem: HybridProblem, x, u, model_params, true_params):
    rows = jnp.asarray(RESIDUAL_ROWS)
    out = []
    for j, ph in enumerate(problem.phases):
        sl = problem.phase_slice(j)

        def err(xk, uk, f=ph.dynamics):
            return f(xk, uk, true_params)[rows] - f(xk, uk, model_params)[rows]

        out.append(jax.vmap(err)(x[sl], u[sl]))
    return jnp.concatenate(out)


acceleration_error = jax.jit(_acceleration_error, static_argnums=0)
acceleration_error.__doc__ = """Residual targets y = q''_true - q''_model (N, 2) at the visited
(x[:-1], u) of a trajectory (x (N+1, n), u (N, m)) of the analytic ``problem``; phase j's
steps use phase j's dynamics."""

_execute = jax.jit(closed_loop_rollout, static_argnums=0)


@functools.partial(jax.jit, static_argnums=0)
def _execute_noisy(problem, x0, u_bar, x_bar, gains, noise, params, durations):
    """Closed-loop rollouts of u_bar + noise_i + L (x - x_bar) for a batch of noise (S, N, m)."""
    def one(du):
        return closed_loop_rollout(problem, x0, u_bar + du, x_bar, gains, params, durations)

    return jax.vmap(one)(noise)


def nmse(y, y_hat) -> np.ndarray:
    """nMSE per output, mean((y - y_hat)^2) / var(y): (B, n_out) -> (n_out,)."""
    y, y_hat = np.asarray(y), np.asarray(y_hat)
    return np.mean((y - y_hat) ** 2, axis=0) / np.maximum(np.var(y, axis=0), 1e-300)


@dataclasses.dataclass(frozen=True)
class ILQGLDOptions:
    """Settings of Algorithm 3.

    Attributes:
        max_episodes: iLQG-LD episodes after pre-training (a cap).
        eps_T: task-error threshold (m): learning stops once the executed trajectory's
            largest gripper miss is below it and the nMSE has settled.
        settle_rtol: the nMSE has settled when the mean over outputs changed by less than
            this (relative) since the previous episode.
        pretrain_targets: p, random task variants of the pre-training.
        pretrain_sequences: noise-perturbed command sequences per variant.
        noise_scale: standard deviation of the command noise (rad), per command.
        noise_knots: knots of the smooth (linearly interpolated) noise.
        stride: train on every stride-th visited sample of the pre-training rollouts
            (episode rollouts are used in full).
        ilqr: options of the planning solves (static; the same in every episode, so no
            recompiles). The default uses the sequential line search: the parallel one
            vmaps the rollout over all step sizes, i.e. evaluates the learner's prediction 8
            times per step, which makes every composite solve far slower.
        seed: seed of the pre-training targets and noise.
    """

    max_episodes: int = 15
    eps_T: float = 0.04
    settle_rtol: float = 0.3
    pretrain_targets: int = 7
    pretrain_sequences: int = 10
    noise_scale: tuple = (0.15, 0.1)
    noise_knots: int = 10
    stride: int = 2
    ilqr: ILQROptions = ILQROptions(max_iter=100, parallel_line_search=False, tol=1e-5)
    seed: int = 0


class LearningTask(NamedTuple):
    """A task to learn: the analytic problem, its start, parameters and the true plant.

    Attributes:
        problem: the analytic HybridProblem.
        x0: (n,) start.
        params: the analytic model's parameters.
        true_params: the true plant's parameters (same structure).
        durations: (K+1,) phase durations, fixed.
        u_init: (N, m) the analytic model's plan (warm start).
        task_error: ``(x, x_pre, params) -> (K+1,)`` errors at the phase ends (e.g.
            gripper misses, m).
        perturb: ``(params, rng) -> params`` a random task variant for pre-training (e.g.
            jittered targets), or None.
    """

    problem: HybridProblem
    x0: jax.Array
    params: dict
    true_params: dict
    durations: jax.Array
    u_init: jax.Array
    task_error: Callable
    perturb: Callable | None = None


@dataclasses.dataclass
class LearningResult:
    """Outcome of ``learn``.

    Attributes:
        episodes: one dict per iLQG-LD episode (``episode``, ``error`` per phase,
            ``error_max``, ``nmse`` per output, ``nmse_mean``, ``fields``, ``true_cost``,
            ``plan_cost``, ``iterations``, ``status``, ``seconds``).
        before: the same for the analytic plan executed on the true plant (``nmse`` of the
            empty learner).
        pretrain: counts and nMSE after pre-training.
        solution: the last plan (composite model).
        learner: final learner state.
        executed: (x, u) on the true plant per episode, index 0 = before learning.
        data: all training samples (z (S, 10), y (S, 2), phase (S,)).
        oracle: the true plant's optimal Solution (the nMSE test trajectory).
        converged: the stop rule fired (not the cap).
        episodes_to_target: the first episode whose largest task error is below ``eps_T``
            (None if none).
    """

    episodes: list
    before: dict
    pretrain: dict
    solution: Solution
    learner: lr.LocalRegressionState
    executed: list
    data: dict
    oracle: Solution
    converged: bool
    episodes_to_target: int | None


def _samples(problem, x, u, params, true_params, stride=1):
    y = acceleration_error(problem, x, u, params, true_params)
    z = residual_input(x[:-1], u)
    phase = jnp.asarray(problem.phase_of_step)
    return z[::stride], y[::stride], phase[::stride]


class _Data:
    """Growing training set; also trains the learner(s) on each new batch."""

    def __init__(self):
        self.z, self.y, self.phase = [], [], []

    def add(self, z, y, phase):
        self.z.append(np.asarray(z))
        self.y.append(np.asarray(y))
        self.phase.append(np.asarray(phase))

    def arrays(self):
        return {"z": np.concatenate(self.z), "y": np.concatenate(self.y),
                "phase": np.concatenate(self.phase)}


def train(learners: tuple, config, z, y, phase, shared: bool) -> tuple:
    """Update per-phase learners (phase j learns from its samples) or one shared learner."""
    z, y, phase = np.asarray(z), np.asarray(y), np.asarray(phase)
    ok = np.all(np.isfinite(z), axis=1) & np.all(np.isfinite(y), axis=1)
    z, y, phase = z[ok], y[ok], phase[ok]
    if shared:
        state = lr.update(learners[0], z, y, config) if len(z) else learners[0]
        return tuple(state for _ in learners)
    out = []
    for j, state in enumerate(learners):
        sel = phase == j
        out.append(lr.update(state, z[sel], y[sel], config) if np.any(sel) else state)
    return tuple(out)


def _episode_record(task, x, x_pre, cost, test, learners, config):
    err = np.asarray(task.task_error(x, x_pre, task.params))
    z_t, y_t, ph_t = test
    y_hat = np.concatenate([np.asarray(lr.predict(learners[j], z_t[ph_t == j], config))
                            for j in range(len(learners))])
    y_ord = np.concatenate([y_t[ph_t == j] for j in range(len(learners))])
    e = nmse(y_ord, y_hat)
    fields = sorted({int(s.n_fields) for s in learners}) if len(learners) > 1 else [learners[0].n_fields]
    return {"error": err, "error_max": float(np.max(err)), "nmse": e, "nmse_mean": float(np.mean(e)),
            "fields": int(sum(s.n_fields for s in _unique(learners))), "fields_per_model": fields,
            "true_cost": float(cost)}


def _unique(learners):
    seen, out = set(), []
    for s in learners:
        if id(s) not in seen:
            seen.add(id(s))
            out.append(s)
    return out


def empty_learners(problem: HybridProblem, config: lr.LocalRegressionConfig) -> tuple:
    """One empty learner state per phase: the composite model then equals the analytic one
    exactly (the prediction is 0 where no field is active)."""
    empty = lr.init_state(config)
    return tuple(empty for _ in range(problem.num_phases))


def analytic_solve(problem: HybridProblem, config: lr.LocalRegressionConfig, x0, u_init, params, durations,
                   options: ILQROptions) -> Solution:
    """iLQR on the analytic model of ``problem`` (with parameters ``params``), solved with the
    composite problem and empty learners: the same compiled program as the iLQG-LD plans, so
    the analytic problem's solver never needs compiling (saves one solver compile per problem)."""
    return solve(composite_problem(problem, config), jnp.asarray(x0), u_init,
                 with_learners(params, empty_learners(problem, config)), durations, options=options)


def oracle_solution(task: LearningTask, options: ILQROptions,
                    config: lr.LocalRegressionConfig | None = None) -> Solution:
    """The true plant's optimum (warm started from the analytic plan): the nMSE test set.
    With ``config``, solved through ``analytic_solve`` (shares the composite program)."""
    if config is not None:
        return analytic_solve(task.problem, config, task.x0, task.u_init, task.true_params, task.durations,
                              options)
    return solve(task.problem, task.x0, task.u_init, task.true_params, task.durations, options=options)


def learn(task: LearningTask, config: lr.LocalRegressionConfig, options: ILQGLDOptions = ILQGLDOptions(),
          learners: tuple | None = None, shared: bool = False, oracle: Solution | None = None,
          progress: Callable | None = None) -> LearningResult:
    """Algorithm 3 on ``task`` (module docstring).

    Args:
        task: ``LearningTask``.
        config: learner settings (static; the same for every episode).
        options: ``ILQGLDOptions``.
        learners: initial learner states, one per phase (default: empty ones).
        shared: one learner for all phases (trained on every phase's data).
        oracle: the true plant's optimum if already known (else solved here).
        progress: ``progress(iterable, desc, total) -> iterable`` for a progress bar.

    Returns:
        ``LearningResult``.
    """
    problem, x0, durations = task.problem, jnp.asarray(task.x0), jnp.asarray(task.durations)
    K1 = problem.num_phases
    comp = composite_problem(problem, config)
    if learners is None:
        empty = lr.init_state(config)
        learners = tuple(empty for _ in range(K1))
    learners = tuple(learners)
    if len(learners) != K1:
        raise ValueError(f"learners must hold one state per phase ({K1}), got {len(learners)}")
    bar = progress or (lambda it, desc, total=None: it)
    rng = np.random.default_rng(options.seed)
    data = _Data()

    if oracle is None:
        oracle = oracle_solution(task, options.ilqr, config)
    test = tuple(np.asarray(a) for a in _samples(problem, oracle.x, oracle.u, task.params, task.true_params))

    # Before learning: the current model's plan (analytic if the learners are empty) on the true plant.
    t0 = time.perf_counter()
    plan = solve(comp, x0, task.u_init, with_learners(task.params, learners), durations, options=options.ilqr)
    x, x_pre, u, cost = _execute(problem, x0, plan.u, plan.x, plan.gains, task.true_params, durations)
    before = _episode_record(task, x, x_pre, cost, test, learners, config)
    before.update(plan_cost=float(plan.cost), iterations=int(plan.iterations), status=int(plan.status),
                  seconds=time.perf_counter() - t0, episode=0)
    executed = [(np.asarray(x), np.asarray(u))]
    data.add(*_samples(problem, x, u, task.params, task.true_params))
    learners = train(learners, config, *data.arrays().values(), shared)

    # Pre-training on random task variants, noise-perturbed, closed loop on the true plant.
    t0 = time.perf_counter()
    n_pre = 0
    if task.perturb is not None and options.pretrain_targets > 0:
        # The variants are planned with the episodes' solver options: the same compiled program.
        for _ in bar(range(options.pretrain_targets), "pre-training", options.pretrain_targets):
            p_model = task.perturb(task.params, rng)
            p_true = dict(task.true_params, **{k: v for k, v in p_model.items() if k != "robot"})
            sol = solve(comp, x0, plan.u, with_learners(p_model, learners), durations, options=options.ilqr)
            noise = np.stack([smooth_noise(rng, problem.num_steps, options.noise_knots, options.noise_scale)
                              for _ in range(options.pretrain_sequences)])
            xs, _, us, _ = _execute_noisy(problem, x0, sol.u, sol.x, sol.gains, jnp.asarray(noise),
                                          p_true, durations)
            batch = _Data()
            for xi, ui in zip(xs, us):
                batch.add(*_samples(problem, xi, ui, task.params, task.true_params, options.stride))
            arr = batch.arrays()
            data.add(*arr.values())
            n_pre += len(arr["z"])
            learners = train(learners, config, arr["z"], arr["y"], arr["phase"], shared)
    pre_rec = _episode_record(task, x, x_pre, cost, test, learners, config)
    pretrain = {"samples": n_pre, "nmse": pre_rec["nmse"], "fields": pre_rec["fields"],
                "seconds": time.perf_counter() - t0}

    # iLQG-LD episodes.
    episodes, converged, to_target = [], False, None
    for ep in bar(range(1, options.max_episodes + 1), "iLQG-LD episodes", options.max_episodes):
        t0 = time.perf_counter()
        plan = solve(comp, x0, plan.u, with_learners(task.params, learners), durations, options=options.ilqr)
        x, x_pre, u, cost = _execute(problem, x0, plan.u, plan.x, plan.gains, task.true_params, durations)
        executed.append((np.asarray(x), np.asarray(u)))
        z, y, ph = _samples(problem, x, u, task.params, task.true_params)
        data.add(z, y, ph)
        learners = train(learners, config, z, y, ph, shared)
        rec = _episode_record(task, x, x_pre, cost, test, learners, config)
        rec.update(episode=ep, plan_cost=float(plan.cost), iterations=int(plan.iterations),
                   status=int(plan.status), seconds=time.perf_counter() - t0)
        episodes.append(rec)
        if rec["error_max"] < options.eps_T and to_target is None:
            to_target = ep
        prev = episodes[-2]["nmse_mean"] if len(episodes) > 1 else pretrain_mean(pretrain)
        settled = abs(rec["nmse_mean"] - prev) <= options.settle_rtol * max(prev, 1e-12)
        if rec["error_max"] < options.eps_T and settled:
            converged = True
            break
    return LearningResult(episodes=episodes, before=before, pretrain=pretrain, solution=plan,
                          learner=learners if K1 > 1 else learners[0], executed=executed,
                          data=data.arrays(), oracle=oracle, converged=converged,
                          episodes_to_target=to_target)


def pretrain_mean(pretrain: dict) -> float:
    return float(np.mean(pretrain["nmse"]))


def execute_on_plant(problem: HybridProblem, solution: Solution, x0, true_params, durations):
    """Run u_bar + L (x - x_bar) of ``solution`` on the true plant: (x, x_pre, u, cost)."""
    return _execute(problem, jnp.asarray(x0), solution.u, solution.x, solution.gains, true_params,
                    jnp.asarray(durations))
