"""iLQG with learned dynamics (iLQG-LD): the composite model (6.1) and Algorithm 3 (thesis ch. 6),
for any :class:`~vsa_jax.problem.HybridProblem`.

Composite model (6.1): f_c(x, u) = f(x, u) + f_tilde(x, u), where f is the analytic (wrong)
model of a phase and f_tilde a learned correction of some rows of x' (for a mechanical
robot its accelerations), predicted by a :mod:`vsa_jax.learning.local_regression` learner
from an input z made of chosen entries of x and u. A :class:`Residual` describes that
correction for one robot: the rows it corrects, the entries that form z and their
normalisation, and which parameters describe the plant. The learner state is a pytree
carried in the problem parameters, ``params["learner"]`` = one state per phase (the same
state in every slot for a model shared by all phases), so re-planning after training is a
traced change and never recompiles; the learner config is static and closed over. iLQR
linearises f_c by autodiff through the learner's prediction. Transition maps stay analytic.

Training data: the states and commands visited by the feedback law u_bar + L (x - x_bar)
executed on the "true" plant (another parameter set of the same model); the residual target
at a visited (x, u) is y = f_true(x, u) - f_model(x, u) in the corrected rows, computed
exactly from the two dynamics functions (the thesis uses measured accelerations).

Algorithm 3 (``learn``):

1. before learning: the plan of the current model (the analytic one for empty learners)
   executed on the true plant (its data are the first training batch);
2. pre-training: ``pretrain_targets`` random task variants near the task (``perturb``, e.g.
   targets jittered), each planned with the composite model and executed closed loop on
   the true plant with ``pretrain_sequences`` noise-perturbed command sequences;
3. iLQG-LD episodes: plan with f_c (warm started from the previous plan) -> execute
   u_bar + L (x - x_bar) on the true plant -> train on the visited data -> re-plan, until the
   task error of the executed trajectory is below ``eps_T`` and the nMSE has settled, or
   ``max_episodes``.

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
from collections.abc import Callable, Iterable
from concurrent.futures import Executor, Future
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..arraytypes import Array, ArrayLike, ProgressReporter, PyTree
from ..ilqr import ILQROptions, Solution, closed_loop_rollout, lower_solve, solve
from ..multistart import smooth_noise
from ..problem import HybridProblem
from . import local_regression as lr


def _indices(values, name: str) -> tuple[int, ...]:
    out = tuple(int(v) for v in values)
    if not out or min(out) < 0 or len(set(out)) != len(out):
        raise ValueError(f"{name} must be distinct non-negative indices, got {values!r}")
    return out


def _take(a, idx: tuple[int, ...]):
    """a[..., idx]: a slice where the indices are contiguous (no gather in the program)."""
    if idx == tuple(range(idx[0], idx[0] + len(idx))):
        return a[..., idx[0]:idx[0] + len(idx)]
    return a[..., jnp.asarray(idx)]


@dataclasses.dataclass(frozen=True)
class Residual:
    """What the learner of the composite model (6.1) corrects, and from what.

    Attributes:
        state_rows: rows of x' = f(x, u) that receive the learned correction (the outputs;
            for the brachiator its joint accelerations q'', rows 2 and 3).
        state_inputs: entries of x that form the learner's input z.
        control_inputs: entries of u that follow them in z.
        norm_in: the learner's input normalisation z~ = z / norm_in (one per entry of z), or
            None for none.
        plant_keys: the entries of the params dict that describe the plant (masses,
            springs): the true plant's params for model params p are p with these entries
            taken from the true plant (how a pre-training variant, e.g. a moved target, is
            executed on the true plant).
    """

    state_rows: tuple[int, ...]
    state_inputs: tuple[int, ...]
    control_inputs: tuple[int, ...]
    norm_in: tuple[float, ...] | None = None
    plant_keys: tuple[str, ...] = ("robot",)

    def __post_init__(self):
        for name in ("state_rows", "state_inputs"):
            object.__setattr__(self, name, _indices(getattr(self, name), name))
        controls = tuple(int(v) for v in self.control_inputs)
        object.__setattr__(self, "control_inputs", _indices(controls, "control_inputs") if controls else ())
        object.__setattr__(self, "plant_keys", tuple(str(k) for k in self.plant_keys))
        if self.norm_in is not None:
            norm = tuple(float(v) for v in self.norm_in)
            if len(norm) != self.n_in:
                raise ValueError(f"norm_in must hold {self.n_in} numbers (one per input), got {len(norm)}")
            object.__setattr__(self, "norm_in", norm)

    @property
    def n_in(self) -> int:
        return len(self.state_inputs) + len(self.control_inputs)

    @property
    def n_out(self) -> int:
        return len(self.state_rows)

    def inputs(self, x, u):
        """z = [x[state_inputs], u[control_inputs]] (..., n_in) from x (..., n) and u (..., m)."""
        parts = [_take(x, self.state_inputs)]
        if self.control_inputs:
            parts.append(_take(u, self.control_inputs))
        return jnp.concatenate(parts, axis=-1)

    def outputs(self, xdot):
        """The corrected rows of x' (..., n_out)."""
        return _take(xdot, self.state_rows)

    def config(self, **settings) -> lr.LocalRegressionConfig:
        """A learner config of this residual's dimensions and normalisation; ``settings`` are
        the other :class:`~vsa_jax.learning.local_regression.LocalRegressionConfig` fields."""
        return lr.LocalRegressionConfig(n_in=self.n_in, n_out=self.n_out, norm_in=self.norm_in, **settings)

    def plant_params(self, params: dict, true_params: dict) -> dict:
        """The true plant's params for the model params ``params`` (a task variant):
        ``params`` with the ``plant_keys`` entries of ``true_params``."""
        return dict(params, **{k: true_params[k] for k in self.plant_keys})

    def check(self, problem: HybridProblem, config: lr.LocalRegressionConfig) -> None:
        """ValueError unless the indices fit ``problem`` and ``config`` has n_in, n_out."""
        n, m = problem.state_dim, problem.control_dim
        if max(self.state_rows + self.state_inputs) >= n or max(self.control_inputs, default=-1) >= m:
            raise ValueError(f"residual indices out of range for state_dim {n}, control_dim {m}: {self}")
        if (config.n_in, config.n_out) != (self.n_in, self.n_out):
            raise ValueError(f"the learner config has n_in={config.n_in}, n_out={config.n_out}; the residual "
                             f"needs n_in={self.n_in}, n_out={self.n_out}")


@functools.cache
def composite_problem(problem: HybridProblem, residual: Residual,
                      config: lr.LocalRegressionConfig) -> HybridProblem:
    """The problem with every phase's dynamics replaced by the composite model (6.1).

    Phase j adds ``lr.predict(params["learner"][j], residual.inputs(x, u))`` to the rows
    ``residual.state_rows`` of x'. Built once per (problem, residual, config) (cached: the
    solver compiles per problem object).
    """
    residual.check(problem, config)
    rows = jnp.asarray(residual.state_rows)

    def make(j, dynamics):
        def composite(x, u, params):
            correction = lr.predict(params["learner"][j], residual.inputs(x, u), config)
            return dynamics(x, u, params).at[rows].add(correction)

        return composite

    phases = tuple(dataclasses.replace(ph, dynamics=make(j, ph.dynamics), name=f"{ph.name} (learned)")
                   for j, ph in enumerate(problem.phases))
    return dataclasses.replace(problem, phases=phases)


def with_learners(params: dict, learners: Iterable[lr.LocalRegressionState]) -> dict:
    """params with ``"learner"`` set: a tuple of per-phase states."""
    return dict(params, learner=tuple(learners))


def _residual_targets(problem: HybridProblem, residual: Residual, x, u, model_params, true_params):
    """y = f_true - f_model in the corrected rows at every step; phase j's steps use phase j's dynamics."""
    out = []
    for j, ph in enumerate(problem.phases):
        sl = problem.phase_slice(j)

        def err(xk, uk, f=ph.dynamics):
            return residual.outputs(f(xk, uk, true_params)) - residual.outputs(f(xk, uk, model_params))

        out.append(jax.vmap(err)(x[sl], u[sl]))
    return jnp.concatenate(out)


@functools.partial(jax.jit, static_argnums=(0, 1))
def training_samples(problem: HybridProblem, residual: Residual, x: ArrayLike, u: ArrayLike, model_params: PyTree,
                     true_params: PyTree) -> tuple[Array, Array, Array]:
    """The learner's training samples along a trajectory (x (N+1, n), u (N, m)) of the
    analytic ``problem``: inputs z = ``residual.inputs(x[:-1], u)`` (N, n_in), targets
    y = f_true(x, u) - f_model(x, u) in the corrected rows (N, n_out) (the exact model error)
    and each step's phase (N,)."""
    y = _residual_targets(problem, residual, x, u, model_params, true_params)
    return residual.inputs(x[:-1], u), y, jnp.asarray(problem.phase_of_step)


_execute = jax.jit(closed_loop_rollout, static_argnums=0)


@functools.partial(jax.jit, static_argnums=0)
def execute_noisy(problem: HybridProblem, x0: ArrayLike, u_bar: ArrayLike, x_bar: ArrayLike, gains: ArrayLike,
                  noise: ArrayLike, params: PyTree, durations: ArrayLike) -> tuple[Array, Array, Array, Array]:
    """Closed-loop rollouts of u_bar + noise_i + L (x - x_bar) for a batch of command noise
    (S, N, m): (x (S, N+1, n), x_pre, u (S, N, m) applied, cost (S,))."""
    def one(du):
        return closed_loop_rollout(problem, x0, u_bar + du, x_bar, gains, params, durations)

    return jax.vmap(one)(noise)


def execute_on_plant(problem: HybridProblem, solution: Solution, x0: ArrayLike, true_params: PyTree,
                     durations: ArrayLike) -> tuple[Array, Array, Array, Array]:
    """Run u_bar + L (x - x_bar) of ``solution`` on the true plant: (x, x_pre, u applied, cost)."""
    return _execute(problem, jnp.asarray(x0), solution.u, solution.x, solution.gains, true_params,
                    jnp.asarray(durations))


def nmse(y: ArrayLike, y_hat: ArrayLike) -> np.ndarray:
    """nMSE per output, mean((y - y_hat)^2) / var(y): (B, n_out) -> (n_out,)."""
    y, y_hat = np.asarray(y), np.asarray(y_hat)
    return np.mean((y - y_hat) ** 2, axis=0) / np.maximum(np.var(y, axis=0), 1e-300)


@dataclasses.dataclass(frozen=True)
class ILQGLDOptions:
    """Settings of Algorithm 3.

    Attributes:
        max_episodes: iLQG-LD episodes after pre-training (a cap).
        eps_T: task-error threshold (in the task error's unit, e.g. m): learning stops once
            the executed trajectory's largest task error is below it and the nMSE has settled.
        settle_rtol: the nMSE has settled when the mean over outputs changed by less than
            this (relative) since the previous episode.
        pretrain_targets: p, random task variants of the pre-training.
        pretrain_sequences: noise-perturbed command sequences per variant.
        noise_scale: standard deviation of the command noise, one number per control, in
            the control's unit (the default is the brachiator's: 0.15 and 0.1 rad).
        noise_knots: knots of the smooth (linearly interpolated) noise.
        stride: train on every stride-th visited sample of the pre-training rollouts
            (episode rollouts are used in full).
        ilqr: options of the planning solves (static; the same in every episode, so no
            recompiles). The default uses the sequential line search: the parallel one
            vmaps the rollout over all step sizes, i.e. evaluates the learner's prediction 8
            times per step, which makes every composite solve far slower. It also stops a
            plan once a step lowers the cost by less than 1e-5 relative (``stall_tol``,
            ``stall_iterations=1``; status ``STALLED`` unless stationary first): on a
            learned model a plan is as good as the model long before it is stationary.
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
    ilqr: ILQROptions = ILQROptions(max_iter=100, parallel_line_search=False, stall_tol=1e-5, stall_iterations=1)
    seed: int = 0


class LearningTask(NamedTuple):
    """A task to learn: the analytic problem, what its learner corrects, its start,
    parameters and the true plant.

    Attributes:
        problem: the analytic HybridProblem.
        residual: the :class:`Residual` the learner predicts.
        x0: (n,) start.
        params: the analytic model's parameters (a dict).
        true_params: the true plant's parameters (same structure).
        durations: (K+1,) phase durations (s), fixed.
        u_init: (N, m) the analytic model's plan (warm start).
        task_error: ``(x, x_pre, params) -> (K+1,)`` errors at the phase ends (e.g.
            gripper misses, m).
        perturb: ``(params, rng) -> params`` a random task variant for pre-training (e.g.
            jittered targets), or None.
    """

    problem: HybridProblem
    residual: Residual
    x0: Any
    params: dict
    true_params: dict
    durations: Any
    u_init: Any
    task_error: Callable
    perturb: Callable | None = None


@dataclasses.dataclass(frozen=True)
class LearningResult:
    """Outcome of ``learn``.

    Attributes:
        episodes: one dict per iLQG-LD episode (``episode``, ``error`` per phase,
            ``error_max``, ``nmse`` per output, ``nmse_mean``, ``fields``, ``true_cost``,
            ``plan_cost``, ``iterations``, ``status``, ``seconds``).
        before: the same for the current model's plan executed on the true plant before
            learning (``nmse`` of the initial learners).
        pretrain: counts and nMSE after pre-training.
        solution: the last plan (composite model).
        learner: the final learner states, one per phase (the same state in every slot for
            a shared model).
        executed: (x, u) on the true plant per episode, index 0 = before learning; u is
            what the feedback law applied.
        data: all training samples (z (S, n_in), y (S, n_out), phase (S,)).
        oracle: the true plant's optimal Solution (the nMSE test trajectory).
        converged: the stop rule fired (not the cap).
        episodes_to_target: the first episode whose largest task error is below ``eps_T``
            (None if none).
    """

    episodes: tuple
    before: dict
    pretrain: dict
    solution: Solution
    learner: tuple
    executed: tuple
    data: dict
    oracle: Solution
    converged: bool
    episodes_to_target: int | None

    @property
    def final(self) -> dict:
        """The record of the last episode (``before`` if there was none)."""
        return self.episodes[-1] if self.episodes else self.before


def _samples(task: LearningTask, x, u, stride: int = 1):
    """(z, y, phase) of a trajectory of the task's analytic problem, every stride-th step
    (numpy arrays: one compiled program for every stride)."""
    samples = training_samples(task.problem, task.residual, x, u, task.params, task.true_params)
    return tuple(np.asarray(a)[::stride] for a in samples)


def _concatenate(batches) -> dict:
    """One {"z", "y", "phase"} dict of numpy arrays from a list of (z, y, phase) batches."""
    z, y, phase = zip(*batches)
    return {"z": np.concatenate([np.asarray(a) for a in z]), "y": np.concatenate([np.asarray(a) for a in y]),
            "phase": np.concatenate([np.asarray(a) for a in phase])}


def train(learners: tuple, config: lr.LocalRegressionConfig, z: ArrayLike, y: ArrayLike, phase: ArrayLike,
          shared: bool) -> tuple:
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


def unified_learner(results: Iterable[LearningResult], config: lr.LocalRegressionConfig,
                    chunk: int) -> lr.LocalRegressionState:
    """One learner trained on the data of several learning runs, e.g. the runs of a task's
    phases, for a model shared by all phases (``learn(..., shared=True)``).

    Args:
        results: ``LearningResult``s; their ``data`` (z (S_i, n_in), y (S_i, n_out)) are
            learned in the order given.
        config: the learner settings of those runs.
        chunk: samples per update (the last update takes the rest).

    Returns:
        The learner state, trained from empty.
    """
    results = list(results)
    z_all = np.concatenate([r.data["z"] for r in results])
    y_all = np.concatenate([r.data["y"] for r in results])
    state = lr.init_state(config)
    for i in range(0, len(z_all), chunk):
        state = lr.update(state, z_all[i:i + chunk], y_all[i:i + chunk], config)
    return state


def _unique(learners):
    seen, out = set(), []
    for s in learners:
        if id(s) not in seen:
            seen.add(id(s))
            out.append(s)
    return out


def _record(task, executed, test, learners, config) -> dict:
    """Task errors, true-plant cost, nMSE on the test set and field counts of one episode."""
    x, x_pre, _, cost = executed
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


def _plan_record(plan: Solution, t0: float, episode: int) -> dict:
    return {"plan_cost": float(plan.cost), "iterations": int(plan.iterations), "status": int(plan.status),
            "seconds": time.perf_counter() - t0, "episode": episode}


def empty_learners(problem: HybridProblem, config: lr.LocalRegressionConfig) -> tuple:
    """One empty learner state per phase: the composite model then equals the analytic one
    exactly (the prediction is 0 where no field is active)."""
    empty = lr.init_state(config)
    return tuple(empty for _ in range(problem.num_phases))


def analytic_solve(problem: HybridProblem, residual: Residual, config: lr.LocalRegressionConfig, x0: ArrayLike,
                   u_init: ArrayLike, params: dict, durations: ArrayLike, options: ILQROptions) -> Solution:
    """iLQR on the analytic model of ``problem`` (with parameters ``params``), solved with the
    composite problem and empty learners: the same compiled program as the iLQG-LD plans, so
    the analytic problem's solver never needs compiling (saves one solver compile per problem)."""
    return solve(composite_problem(problem, residual, config), jnp.asarray(x0), u_init,
                 with_learners(params, empty_learners(problem, config)), durations, options=options)


def _batch_sizes(task: LearningTask, options: ILQGLDOptions, shared: bool, pretraining: bool) -> set:
    """The sample counts ``learn`` trains on: a trajectory (a shared learner) or each phase's
    steps of it (per-phase learners), and a pre-training variant's noisy rollouts."""
    phase = np.asarray(task.problem.phase_of_step)
    if shared:
        sizes = {len(phase)}
        if pretraining:
            sizes.add(options.pretrain_sequences * len(phase[::options.stride]))
        return sizes
    sizes = set(task.problem.steps)
    if pretraining:
        sizes |= {options.pretrain_sequences * int(np.sum(phase[::options.stride] == j))
                  for j in range(task.problem.num_phases)}
    return sizes


def _lowerings(task: LearningTask, config, options: ILQGLDOptions, shared: bool | None) -> list:
    """Functions that lower each program ``learn`` runs on ``task``: the composite solver, the
    execution on the true plant and its training samples, the noisy pre-training rollouts,
    the learner's update for every batch size and its prediction on the test set."""
    problem, residual = task.problem, task.residual
    N, n, m = problem.num_steps, problem.state_dim, problem.control_dim
    x0, durations = jnp.asarray(task.x0), jnp.asarray(task.durations)
    u, x, gains = jnp.zeros((N, m)), jnp.zeros((N + 1, n)), jnp.zeros((N, m, n))
    pretraining = task.perturb is not None and options.pretrain_targets > 0
    out = [lambda: lower_solve(composite_problem(problem, residual, config), x0, u,
                               with_learners(task.params, empty_learners(problem, config)), durations,
                               options=options.ilqr),
           lambda: training_samples.lower(problem, residual, x, u, task.params, task.true_params),
           lambda: _execute.lower(problem, x0, u, x, gains, task.true_params, durations)]
    if pretraining:
        noise = jnp.zeros((options.pretrain_sequences, N, m))
        out.append(lambda: execute_noisy.lower(problem, x0, u, x, gains, noise, task.true_params, durations))
    layouts = (False, True) if shared is None else (shared,)
    sizes = set().union(*(_batch_sizes(task, options, s, pretraining) for s in layouts))
    out += [functools.partial(lr.lower_update, config, b) for b in sorted(sizes)]
    return out + [functools.partial(lr.lower_predict, config, b) for b in sorted(set(problem.steps))]


def compile_ahead(task: LearningTask, config: lr.LocalRegressionConfig, options: ILQGLDOptions = ILQGLDOptions(),
                  *, shared: bool | None = False, executor: Executor) -> list[Future]:
    """Compile the programs ``learn(task, config, options, shared=shared)`` runs (``shared``
    None: for both learner layouts) in ``executor``'s worker threads.

    JAX traces and XLA compiles there, so with free cores the compiles run in parallel with
    each other and with the caller's work; a program is found compiled by its first use if
    its Future is done by then (wait for them, ``concurrent.futures.wait``, else that use
    compiles it once more). Only the shapes of ``task`` matter (u_init, the values of x0,
    params and durations do not). Returns the Futures, one per program.
    """
    lowerings = _lowerings(task, config, options, shared)
    return [executor.submit(lambda lower=lower: lower().compile()) for lower in lowerings]


def oracle_solution(task: LearningTask, options: ILQROptions, config: lr.LocalRegressionConfig) -> Solution:
    """The true plant's optimum (warm started from the analytic plan): the nMSE test set,
    solved through ``analytic_solve`` (the composite program)."""
    return analytic_solve(task.problem, task.residual, config, task.x0, task.u_init, task.true_params,
                          task.durations, options)


class _Learning(NamedTuple):
    """What every step of one ``learn`` call shares."""

    task: LearningTask
    composite: HybridProblem
    config: lr.LocalRegressionConfig
    options: ILQGLDOptions
    test: tuple
    shared: bool
    progress: Any

    def plan(self, u_init, params, learners) -> Solution:
        return solve(self.composite, jnp.asarray(self.task.x0), u_init, with_learners(params, learners),
                     jnp.asarray(self.task.durations), options=self.options.ilqr)

    def execute(self, plan: Solution):
        return execute_on_plant(self.task.problem, plan, self.task.x0, self.task.true_params, self.task.durations)

    def record(self, executed, learners) -> dict:
        return _record(self.task, executed, self.test, learners, self.config)

    def train(self, learners, z, y, phase) -> tuple:
        return train(learners, self.config, z, y, phase, self.shared)

    def counted(self, n: int, desc: str):
        return range(n) if self.progress is None else self.progress.bar(range(n), desc)


def _before_learning(run: _Learning, learners):
    """Step 1: the current model's plan on the true plant; its data are the first batch."""
    t0 = time.perf_counter()
    plan = run.plan(run.task.u_init, run.task.params, learners)
    executed = run.execute(plan)
    before = {**run.record(executed, learners), **_plan_record(plan, t0, 0)}
    batch = _samples(run.task, executed[0], executed[2])
    return plan, executed, before, batch, run.train(learners, *batch)


def _pretrain(run: _Learning, plan: Solution, learners, rng):
    """Step 2: task variants planned with the composite model, executed closed loop on the
    true plant with noisy commands. Returns (learners, training batches)."""
    task, opts = run.task, run.options
    batches = []
    if task.perturb is None or opts.pretrain_targets <= 0:
        return learners, batches
    problem = task.problem
    for _ in run.counted(opts.pretrain_targets, "pre-training"):
        variant = task.perturb(task.params, rng)
        sol = run.plan(plan.u, variant, learners)  # the episodes' options: the same compiled program
        noise = np.stack([smooth_noise(rng, problem.num_steps, opts.noise_knots, opts.noise_scale)
                          for _ in range(opts.pretrain_sequences)])
        xs, _, us, _ = execute_noisy(problem, jnp.asarray(task.x0), sol.u, sol.x, sol.gains, jnp.asarray(noise),
                                     task.residual.plant_params(variant, task.true_params),
                                     jnp.asarray(task.durations))
        arr = _concatenate([_samples(task, xi, ui, opts.stride) for xi, ui in zip(xs, us)])
        batches.append(tuple(arr.values()))
        learners = run.train(learners, *arr.values())
    return learners, batches


class _Episodes(NamedTuple):
    plan: Solution
    learners: tuple
    records: tuple
    executed: tuple
    batches: tuple
    converged: bool
    to_target: int | None


def _episodes(run: _Learning, plan: Solution, learners, pretrain_nmse: float) -> _Episodes:
    """Step 3: plan, execute on the true plant, train, until the stop rule or the cap."""
    opts = run.options
    records, executed, batches, converged, to_target = [], [], [], False, None
    prev = pretrain_nmse
    for ep in run.counted(opts.max_episodes, "iLQG-LD episodes"):
        t0 = time.perf_counter()
        plan = run.plan(plan.u, run.task.params, learners)
        ex = run.execute(plan)
        executed.append(ex)
        batches.append(_samples(run.task, ex[0], ex[2]))
        learners = run.train(learners, *batches[-1])
        rec = {**run.record(ex, learners), **_plan_record(plan, t0, ep + 1)}
        records.append(rec)
        if rec["error_max"] < opts.eps_T and to_target is None:
            to_target = ep + 1
        settled = abs(rec["nmse_mean"] - prev) <= opts.settle_rtol * max(prev, 1e-12)
        prev = rec["nmse_mean"]
        if rec["error_max"] < opts.eps_T and settled:
            converged = True
            break
    return _Episodes(plan, learners, tuple(records), tuple(executed), tuple(batches), converged, to_target)


def _check(task: LearningTask, config, options: ILQGLDOptions) -> None:
    task.residual.check(task.problem, config)
    m = task.problem.control_dim
    if task.perturb is not None and options.pretrain_targets > 0 and len(np.atleast_1d(options.noise_scale)) != m:
        raise ValueError(f"ILQGLDOptions.noise_scale needs one standard deviation per control ({m}), "
                         f"got {options.noise_scale!r}")


def _initial_learners(task: LearningTask, config, learners) -> tuple:
    if learners is None:
        return empty_learners(task.problem, config)
    learners = tuple(learners)
    if len(learners) != task.problem.num_phases:
        raise ValueError(f"learners must hold one state per phase ({task.problem.num_phases}), got {len(learners)}")
    return learners


def learn(task: LearningTask, config: lr.LocalRegressionConfig, options: ILQGLDOptions = ILQGLDOptions(), *,
          learners: tuple | None = None, shared: bool = False, oracle: Solution | None = None,
          progress: ProgressReporter | None = None) -> LearningResult:
    """Algorithm 3 on ``task`` (module docstring).

    Args:
        task: ``LearningTask``.
        config: learner settings (static; the same for every episode), of the dimensions of
            ``task.residual`` (``Residual.config``).
        options: ``ILQGLDOptions``.
        learners: initial learner states, one per phase (default: empty ones).
        shared: one learner for all phases (trained on every phase's data).
        oracle: the true plant's optimum if already known (else solved here).
        progress: a :class:`~vsa_jax.arraytypes.ProgressReporter` (its ``bar``), such as
            the experiments' ``Progress``, or None.

    Returns:
        ``LearningResult``.
    """
    _check(task, config, options)
    learners = _initial_learners(task, config, learners)
    if oracle is None:
        oracle = oracle_solution(task, options.ilqr, config)
    test = tuple(np.asarray(a) for a in _samples(task, oracle.x, oracle.u))
    run = _Learning(task, composite_problem(task.problem, task.residual, config), config, options, test, shared,
                    progress)
    plan, executed, before, first, learners = _before_learning(run, learners)
    t0 = time.perf_counter()
    learners, pre_batches = _pretrain(run, plan, learners, np.random.default_rng(options.seed))
    pre = run.record(executed, learners)
    pretrain = {"samples": int(sum(len(b[0]) for b in pre_batches)), "nmse": pre["nmse"], "fields": pre["fields"],
                "seconds": time.perf_counter() - t0}
    eps = _episodes(run, plan, learners, float(np.mean(pretrain["nmse"])))
    runs = (executed,) + eps.executed
    return LearningResult(episodes=eps.records, before=before, pretrain=pretrain, solution=eps.plan,
                          learner=eps.learners, executed=tuple((np.asarray(x), np.asarray(u)) for x, _, u, _ in runs),
                          data=_concatenate([first, *pre_batches, *eps.batches]), oracle=oracle,
                          converged=eps.converged, episodes_to_target=eps.to_target)
