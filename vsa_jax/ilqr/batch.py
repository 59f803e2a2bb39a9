"""Batch multi-start optimisation.

iLQR is local; the thesis escapes poor local minima by solving from several
initialisations and keeping the best. Here a batch of initial control sequences — and,
optionally, of initial states, parameter sets (targets, masses) and durations — is solved
in one compiled program. With several devices the batch axis is sharded over them
(``jax.sharding``), which needs no change on one device.

Two ways to run the members on a device (``strategy``):

- ``"vmap"``: the solver ``vmap``-ed over the batch. Every operation works on all members
  at once, which is what a GPU needs. A vmapped ``lax.while_loop`` runs until its slowest
  member stops: members that have converged are carried along unchanged (their results
  stay exact) but still cost arithmetic, so ``max_iter`` is a shared iteration budget.
- ``"map"``: the members one after another inside the program (``lax.map``), each with its
  own iteration count and the single-solve program. On a CPU vmapping gains nothing: a
  single solve already runs each scan as one loop kernel, and the batched per-op kernels
  ran at 0.25-0.37x the single-solve throughput for B >= 8 (acrobot,
  benchmarks/bench_batch.py), so there this is faster.

``"auto"`` (default) picks ``"map"`` on CPU devices and ``"vmap"`` elsewhere. Mapped members
equal their single solves bit for bit, vmapped ones to rounding.

With several devices each device runs its own share of the batch independently
(``shard_map``): no communication while solving, and a vmapped device stops when its own
members have. A batch that does not divide by the device count is padded with copies of
member 0, which are dropped from the result.

Several processes and hosts (``jax.distributed``, see :mod:`vsa_jax.distributed`): when
``jax.process_count() > 1`` the batch is split over the devices of every process
(``jax.devices()``). The contract is that every process calls :func:`solve_batch` with the
same, complete arguments, and all processes make the same ``solve_batch`` calls in the
same order (each is a collective operation; a process that skips one leaves the others
waiting). Each process builds its own members from its copy of the inputs, solves them on
its devices, and the results are gathered so that every process returns the same full
:class:`BatchResult`, equal to a one-process run (mapped members bit for bit). The inputs
are checked to agree across processes (a hash of them is compared) before solving.

A batch is the single solve repeated: every member runs the program of :func:`~vsa_jax.solve`
(with its implicit gradient), so :func:`solve_batch` composes with ``jax.jit``,
``jax.grad`` and ``jax.vmap`` like ``solve``: the gradient of a loss on the batch is the
sum of the members' implicit gradients. Each member may start from its own state guess
(multiple shooting) or warm start. The XLA:CPU compiler options of :mod:`vsa_jax.xla_tuning`
apply at the top level only; inside a caller's transformation the batch runs without them.
The best member is chosen by the library's one rule (:mod:`.selection`).
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from .. import compilation, xla_tuning
from ..arraytypes import Array, ArrayLike, PyTree
from ..checks import ArgumentTypeError, option_enum, real_array
from ..problem import HybridProblem
from .options import ILQROptions, Shooting
from .program import implicit_solve, prepare_arguments, under_transformation
from .selection import best_index as select_best
from .sharding import check_same_inputs, gather, mesh_devices, pad, shard
from .status import Status
from .types import Solution

try:  # jax >= 0.6
    from jax import shard_map as _shard_map

    _NO_REPLICATION_CHECK = {"check_vma": False}
except ImportError:  # pragma: no cover - older jax
    from jax.experimental.shard_map import shard_map as _shard_map

    _NO_REPLICATION_CHECK = {"check_rep": False}

__all__ = ["SMALL_BATCH", "BatchResult", "BatchStrategy", "best_index", "resolve_strategy", "solve_batch", "take"]


class BatchStrategy(enum.Enum):
    """How the members of a batch run on a device (module docstring); strings accepted."""

    AUTO = "auto"  # MAP on CPU devices, VMAP on accelerators
    VMAP = "vmap"  # the solver vmapped over the batch
    MAP = "map"  # the members one after another (lax.map), each with its own iterations


class BatchResult(NamedTuple):
    """All solutions (a batched :class:`~vsa_jax.ilqr.Solution`), the index of the best
    one by the rule of :mod:`~vsa_jax.ilqr.selection` (-1 if none is usable), that solution
    unbatched (None if none) and its status (the status of member 0 if none is usable).
    Inside a caller's transformation ``best_index`` and ``status`` are traced arrays and
    ``best`` is member ``max(best_index, 0)``."""

    solutions: Solution
    best_index: int | Array
    best: Solution | None
    status: int | Array = Status.RUNNING


# The arguments of a member, in the order of the solver's programs.
_ARGS = ("x0", "u_init", "params", "durations", "x_init", "x_pre_init")


def _members(problem, options, axes, args):
    """The members one after another (``lax.map``), each with its own solver loop."""
    batched = [i for i, ax in enumerate(axes) if ax is not None]

    def member(leaves):
        full = list(args)
        for i, leaf in zip(batched, leaves):
            full[i] = leaf
        return implicit_solve(problem, options, *full)

    return jax.lax.map(member, [args[i] for i in batched])


def _batched_solve(problem, options, axes, strategy, mesh, *args):
    """All members, vmapped or mapped; with a ``mesh`` the batch is split over its devices
    by ``shard_map``, so every device runs its own members independently (no collective
    inside the solver loop: with vmap each device stops when its own members have)."""
    if strategy is BatchStrategy.VMAP:
        run = lambda *a: jax.vmap(lambda *m: implicit_solve(problem, options, *m), in_axes=axes)(*a)  # noqa: E731
    else:
        run = lambda *a: _members(problem, options, axes, a)  # noqa: E731
    if mesh is None:
        return run(*args)
    specs = tuple(PartitionSpec("batch") if ax is not None else PartitionSpec() for ax in axes)
    return _shard_map(run, mesh=mesh, in_specs=specs, out_specs=PartitionSpec("batch"),
                      **_NO_REPLICATION_CHECK)(*args)


_STATIC = (0, 1, 2, 3, 4)
_counted = compilation.counted("solve_batch")(_batched_solve)
_batched_solve_jit = jax.jit(_counted, static_argnums=_STATIC)
# Small vmapped batches: the scan bodies stay under the single-kernel loop threshold (see
# ``xla_tuning.SMALL_LOOP_BYTES``) and, like a single solve, are compiled without YNNPACK
# fusions; large ones keep XLA's per-op kernels over the batch axis (what an accelerator
# runs well; on CPU they are slower than mapping, module docstring). Mapped members always
# run the single-solve program, so they are compiled like one.
SMALL_BATCH = 8
_single_like_batched_solve_jit = jax.jit(_counted, static_argnums=_STATIC, **xla_tuning.jit_kwargs())


def _program(batch: int, strategy: BatchStrategy, traced: bool):
    """The batched program for a batch of this size and (resolved) strategy; inside a
    caller's transformation the one without compiler options (legal at the top only)."""
    if traced:
        return _batched_solve_jit
    if strategy is BatchStrategy.MAP or batch <= SMALL_BATCH:
        return _single_like_batched_solve_jit
    return _batched_solve_jit


def resolve_strategy(strategy: BatchStrategy | str, devices: Sequence[jax.Device]) -> BatchStrategy:
    """The strategy that runs on ``devices``: ``AUTO`` -> ``MAP`` on CPU devices, ``VMAP`` on
    accelerators; ``VMAP`` and ``MAP`` as given."""
    strategy = option_enum("strategy", strategy, BatchStrategy)
    if strategy is BatchStrategy.AUTO:
        return BatchStrategy.MAP if all(d.platform == "cpu" for d in devices) else BatchStrategy.VMAP
    return strategy


def best_index(solutions: Solution) -> int:
    """Index of the best member of a (concrete) batch of solutions by the rule of
    :mod:`~vsa_jax.ilqr.selection` (-1 if none is usable)."""
    return int(select_best(np.asarray(solutions.cost, np.float64), np.asarray(solutions.status)))


def take(solutions: Solution, i: int | Array) -> Solution:
    """Member i of a batched solution."""
    return jax.tree_util.tree_map(lambda a: a[i], solutions)


def _batch_size(u_init, warm_start) -> tuple[int, Array | None]:
    """(B, the initial controls as an array or None) from ``u_init`` or a batched warm start."""
    if warm_start is not None:
        if not isinstance(warm_start, Solution):
            raise ArgumentTypeError(f"warm_start must be a batched Solution (or None), got {type(warm_start).__name__}")
        if u_init is not None:
            raise ValueError("give either u_init or warm_start, not both")
        u = real_array(warm_start.u, "warm_start.u")[0]
        name = "warm_start.u"
    elif u_init is None:
        raise ArgumentTypeError("u_init must be a (B, N, m) array of initial control sequences, got None")
    else:
        u, name = real_array(u_init, "u_init")[0], "u_init"
    if u.ndim != 3:
        raise ValueError(f"{name} must have shape (B, N, m), got {u.shape}")
    if u.shape[0] < 1:
        raise ValueError(f"{name} must hold at least one initial control sequence")
    return u.shape[0], u


# The number of axes of a batched argument whose members are arrays of a fixed rank.
_BATCHED_NDIM = {"x0": 2, "x_init": 3, "x_pre_init": 3}


def _check_batched(name: str, tree: PyTree, B: int) -> None:
    """Every leaf of the argument ``name`` has the leading batch axis of length B (and, for
    x0 and the state guesses, one axis more than a member: an unbatched (n,) x0 whose n
    happens to equal B is refused as well)."""
    ndim = _BATCHED_NDIM.get(name)
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        shape = np.shape(leaf)
        if len(shape) < 1 or shape[0] != B or (ndim is not None and len(shape) != ndim):
            flagged = name in ("x0", "params", "durations")  # batched by a batch_* flag, not always
            flag = f"batch_{name}=True" if flagged else "one guess per member"
            share = f"; pass batch_{name}=False to share one {name} by every member" if flagged else ""
            rank = f" and {ndim} axes in all" if ndim is not None else ""
            raise ValueError(f"{name}{jax.tree_util.keystr(path)} has shape {shape}, but {flag} needs a leading "
                             f"batch axis of length B = {B} (the number of initial control sequences){rank}, i.e. "
                             f"shape ({B}, ...){share}")


def _prepare_members(problem: HybridProblem, options: ILQROptions, B: int, args: dict, batched: dict) -> dict:
    """Every member's arguments checked (and cleaned) as by :func:`~vsa_jax.solve`, before
    anything compiles; returns the arguments, batched along axis 0 where ``batched``."""
    for name in ("x0", "params", "durations", "x_init", "x_pre_init"):
        if batched[name] and args[name] is not None:
            _check_batched(name, args[name], B)
    member = lambda name, i: (jax.tree_util.tree_map(lambda a: a[i], args[name])  # noqa: E731
                              if batched[name] and args[name] is not None else args[name])
    cleaned = [prepare_arguments(problem, member("x0", i), member("u_init", i), member("params", i),
                                 member("durations", i), options, None, member("x_init", i), member("x_pre_init", i))
               for i in range(B)]
    out = {}
    for k, name in enumerate(_ARGS):
        if name == "params" or cleaned[0][k] is None:
            out[name] = args[name] if name == "params" else None
        elif batched[name]:
            out[name] = jnp.stack([c[k] for c in cleaned])
        else:
            out[name] = cleaned[0][k]
    return out


def _place(args: dict, batched: dict, devices: list, B: int) -> tuple[dict, Mesh | None]:
    """The arguments placed on ``devices`` (padded and sharded over a mesh when there are
    several, or several processes); returns them and the mesh (None on one device)."""
    local = all(d.process_index == jax.process_index() for d in devices)
    if not local:
        processes = {d.process_index for d in devices}
        if processes != set(range(jax.process_count())):
            raise ValueError("devices spanning several processes must include devices of every process "
                             f"(got processes {sorted(processes)} of {jax.process_count()})")
        check_same_inputs(*(args[n] for n in _ARGS), np.asarray([batched[n] for n in _ARGS]))
    if not local or (len(devices) > 1 and B > 1):
        count = -B % len(devices)
        mesh = Mesh(np.asarray(mesh_devices(devices)), ("batch",))
        return {n: shard(pad(args[n], batched[n], count), batched[n], mesh) for n in _ARGS}, mesh
    if devices[0] != jax.local_devices()[0]:  # one chosen device
        return jax.device_put(args, devices[0]), None
    return args, None


def solve_batch(problem: HybridProblem, x0: ArrayLike, u_init: ArrayLike | None, params: PyTree,
                durations: ArrayLike, *, options: ILQROptions = ILQROptions(), batch_x0: bool = False,
                batch_params: bool = False, batch_durations: bool = False,
                devices: Sequence[jax.Device] | None = None, strategy: BatchStrategy | str = BatchStrategy.AUTO,
                x_init: ArrayLike | None = None, x_pre_init: ArrayLike | None = None,
                warm_start: Solution | None = None) -> BatchResult:
    """Solve a batch of problems in one compiled call.

    Args:
        problem: the static task structure.
        x0: (n,) or, with ``batch_x0``, (B, n).
        u_init: (B, N, m) initial control sequences (always batched); None with
            ``warm_start`` or ``x_init``.
        params: parameter pytree; with ``batch_params`` every leaf has a leading B axis.
        durations: (K+1,) or, with ``batch_durations``, (B, K+1).
        options: solver options shared by all members.
        devices: devices to split the batch over. Default: ``jax.devices()`` over
            several processes (``jax.distributed``), else this process's local devices.
            Pass ``jax.local_devices()`` to have each process solve a batch of its own.
            With several devices a B that does not divide by their number is padded
            with copies of member 0, solved and dropped (a single member on one
            process runs on one device).
        strategy: a :class:`BatchStrategy` or its value, ``"auto"``, ``"vmap"`` or ``"map"``
            (module docstring).
        x_init, x_pre_init: multiple shooting only: (B, N+1, n) and (B, K, n) state
            guesses, one per member, as for :func:`~vsa_jax.solve`.
        warm_start: a batched :class:`~vsa_jax.ilqr.Solution` of this problem (e.g. a
            previous ``BatchResult.solutions``) whose controls (and, in multiple shooting,
            states) start the members; instead of ``u_init``.

    Every member is checked as :func:`~vsa_jax.solve` checks its arguments (errors name
    the argument), and solved by the same program, with the same implicit gradient:
    ``jax.grad`` of a loss on the batch equals the sum of the members' gradients, and
    ``solve_batch`` may run inside ``jax.jit``/``jax.vmap``/``jax.grad`` (on the devices
    of one process).

    Several processes: every process passes the same full arguments (not its own slice)
    and all processes call ``solve_batch`` the same number of times in the same order;
    each solves the members of its own devices and every process gets back the same
    complete result, equal to a one-process run. Processes passing different inputs
    raise ``ValueError``.

    Returns:
        :class:`BatchResult`, the same in every process.
    """
    devices = list(devices if devices is not None else
                   (jax.devices() if jax.process_count() > 1 else jax.local_devices()))
    if not devices:
        raise ValueError("devices must name at least one device")
    strategy = resolve_strategy(strategy, devices)
    if warm_start is not None and (x_init is not None or x_pre_init is not None):
        raise ValueError("give either warm_start or x_init / x_pre_init, not both")
    if warm_start is None and u_init is None and x_init is not None:
        x_guess = real_array(x_init, "x_init")[0]
        u_init = jnp.zeros((x_guess.shape[0], problem.num_steps, problem.control_dim))
    B, u = _batch_size(u_init, warm_start)
    if warm_start is not None and options.shooting is Shooting.MULTIPLE:
        x_init, x_pre_init = warm_start.x, warm_start.x_pre
    args = {"x0": x0, "u_init": u, "params": params, "durations": durations, "x_init": x_init,
            "x_pre_init": x_pre_init}
    batched = {"x0": batch_x0, "u_init": True, "params": batch_params, "durations": batch_durations,
               "x_init": True, "x_pre_init": True}
    traced = under_transformation(args)
    args = _prepare_members(problem, options, B, args, batched)
    local = all(d.process_index == jax.process_index() for d in devices)
    if traced and not local:
        raise ArgumentTypeError("solve_batch over several processes needs concrete inputs: call it outside "
                                "jit/vmap/grad, or pass devices=jax.local_devices()")
    placed, mesh = _place(args, batched, devices, B)
    axes = tuple(0 if batched[n] and args[n] is not None else None for n in _ARGS)
    # The program is chosen by the caller's B (not the padded one), as a one-device run would.
    sols = _program(B, strategy, traced)(problem, options, axes, strategy, mesh, *(placed[n] for n in _ARGS))
    if not local:  # every process gets the whole batch
        sols = gather(sols, mesh)
    if sols.u.shape[0] != B:
        sols = jax.tree_util.tree_map(lambda a: a[:B], sols)
    return _result(sols, traced)


def _result(sols: Solution, traced: bool) -> BatchResult:
    """The :class:`BatchResult` of the solved batch (traced or concrete)."""
    if traced:
        i = select_best(sols.cost, sols.status)
        best = take(sols, jnp.maximum(i, 0))
        return BatchResult(sols, i, best, best.status)
    i = best_index(sols)
    best = take(sols, i) if i >= 0 else None
    return BatchResult(sols, i, best, int(best.status if best is not None else sols.status[0]))
