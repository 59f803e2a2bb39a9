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
"""

from __future__ import annotations

import enum
import hashlib
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .. import compilation, xla_tuning
from ..arraytypes import ArrayLike, PyTree
from ..checks import ArgumentTypeError, option_enum, real_array
from ..problem import HybridProblem
from .loop import iterate
from .options import ILQROptions
from .status import Status
from .types import Solution
from .validation import validate_inputs

try:  # jax >= 0.6
    from jax import shard_map as _shard_map

    _NO_REPLICATION_CHECK = {"check_vma": False}
except ImportError:  # pragma: no cover - older jax
    from jax.experimental.shard_map import shard_map as _shard_map

    _NO_REPLICATION_CHECK = {"check_rep": False}



class BatchStrategy(enum.Enum):
    """How the members of a batch run on a device (module docstring); strings accepted."""

    AUTO = "auto"  # MAP on CPU devices, VMAP on accelerators
    VMAP = "vmap"  # the solver vmapped over the batch
    MAP = "map"  # the members one after another (lax.map), each with its own iterations


class BatchResult(NamedTuple):
    """All solutions (a batched :class:`~vsa_jax.ilqr.Solution`), the index of the best
    finite one (-1 if none) and that solution unbatched."""

    solutions: Solution
    best_index: int
    best: Solution | None


def _map_members(problem, options, axes, x0, u_init, params, durations):
    """The members one after another (``lax.map``), each with its own solver loop."""
    args = [x0, u_init, params, durations]
    batched = [i for i, ax in enumerate(axes) if ax is not None]

    def member(leaves):
        full = list(args)
        for i, leaf in zip(batched, leaves):
            full[i] = leaf
        return iterate(problem, options, *full)

    return jax.lax.map(member, [args[i] for i in batched])


def _batched_solve(problem, options, axes, strategy, mesh, x0, u_init, params, durations):
    """All members, vmapped or mapped; with a ``mesh`` the batch is split over its devices
    by ``shard_map``, so every device runs its own members independently (no collective
    inside the solver loop: with vmap each device stops when its own members have)."""
    if strategy is BatchStrategy.VMAP:
        one = lambda *a: iterate(problem, options, *a)  # noqa: E731
        run = lambda *a: jax.vmap(one, in_axes=axes)(*a)  # noqa: E731
    else:
        run = lambda *a: _map_members(problem, options, axes, *a)  # noqa: E731
    if mesh is None:
        return run(x0, u_init, params, durations)
    specs = tuple(PartitionSpec("batch") if ax is not None else PartitionSpec() for ax in axes)
    return _shard_map(run, mesh=mesh, in_specs=specs, out_specs=PartitionSpec("batch"),
                      **_NO_REPLICATION_CHECK)(x0, u_init, params, durations)


_batched_solve_jit = jax.jit(compilation.counted("solve_batch")(_batched_solve), static_argnums=(0, 1, 2, 3, 4))
# Small vmapped batches: the scan bodies stay under the single-kernel loop threshold (see
# ``xla_tuning.SMALL_LOOP_BYTES``) and, like a single solve, are compiled without YNNPACK
# fusions; large ones keep XLA's per-op kernels over the batch axis (what an accelerator
# runs well; on CPU they are slower than mapping, module docstring). Mapped members always
# run the single-solve program, so they are compiled like one.
SMALL_BATCH = 8
_single_like_batched_solve_jit = jax.jit(compilation.counted("solve_batch")(_batched_solve),
                                         static_argnums=(0, 1, 2, 3, 4),
                                         **xla_tuning.jit_kwargs())


def _batched_jit(batch: int, strategy: BatchStrategy):
    """The compiled batched solver used for a batch of this size and (resolved) strategy."""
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
    """Index of the lowest finite cost whose solve did not fail (-1 if none)."""
    cost = np.asarray(solutions.cost, dtype=np.float64)
    status = np.asarray(solutions.status)
    ok = np.isfinite(cost) & (status != Status.NON_FINITE) & (status != Status.INVALID_INPUT)
    if not ok.any():
        return -1
    return int(np.argmin(np.where(ok, cost, np.inf)))


def take(solutions: Solution, i: int) -> Solution:
    """Member i of a batched solution."""
    return jax.tree_util.tree_map(lambda a: a[i], solutions)


def _shard(tree, batched: bool, mesh):
    """Place ``tree`` on the mesh, split along the batch axis or replicated. Over several
    processes every process builds its own devices' pieces from its (identical) copy."""
    sharding = NamedSharding(mesh, PartitionSpec("batch") if batched else PartitionSpec())
    if sharding.is_fully_addressable:
        return jax.device_put(tree, sharding)

    def put(leaf):
        host = np.asarray(leaf)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree_util.tree_map(put, tree)


def _pad(tree, batched: bool, pad: int):
    """Append ``pad`` copies of member 0 to a batched tree (unbatched trees unchanged)."""
    if not batched or pad == 0:
        return tree
    return jax.tree_util.tree_map(
        lambda a: jnp.concatenate([a, jnp.repeat(a[:1], pad, axis=0)]), tree)


def _mesh_devices(devices) -> list:
    """The devices in mesh order: by process, then id, so that each process's members
    form one contiguous block of the batch."""
    return sorted(devices, key=lambda d: (d.process_index, d.id))


def _pack(mesh, leaves):
    """The batched ``leaves`` as one (B, bytes) uint8 array, replicated over ``mesh``: one
    all-gather moves every result (per-leaf gathers cost a collective each)."""
    rows = []
    for a in leaves:
        a = a.reshape(a.shape[0], -1)
        a = a.astype(jnp.uint8) if a.dtype == jnp.bool_ else jax.lax.bitcast_convert_type(a, jnp.uint8)
        rows.append(a.reshape(a.shape[0], -1))
    return jax.lax.with_sharding_constraint(jnp.concatenate(rows, axis=1), NamedSharding(mesh, PartitionSpec()))


_pack_jit = jax.jit(_pack, static_argnums=0)


def _gather(sols: Solution, mesh) -> Solution:
    """A batch sharded over several processes, whole on every process (the same bits)."""
    leaves, treedef = jax.tree_util.tree_flatten(sols)
    packed = np.asarray(_pack_jit(mesh, leaves).addressable_data(0))
    out, start = [], 0
    for a in leaves:
        dtype = np.dtype(a.dtype)
        width = int(np.prod(a.shape[1:], dtype=np.int64)) * (1 if dtype == np.bool_ else dtype.itemsize)
        chunk = np.ascontiguousarray(packed[:, start:start + width])
        start += width
        host = chunk.astype(np.bool_) if dtype == np.bool_ else chunk.view(dtype)
        out.append(jnp.asarray(host.reshape(a.shape)))
    return jax.tree_util.tree_unflatten(treedef, out)


def _check_same_inputs(*trees) -> None:
    """Every process must pass the same inputs: compare a hash of them across processes."""
    from jax.experimental import multihost_utils

    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(trees):
        arr = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{arr.dtype.str}{arr.shape}".encode())
        h.update(arr.tobytes())
    mine = np.frombuffer(h.digest()[:8], dtype=np.uint32)
    every = np.asarray(multihost_utils.process_allgather(mine))
    differ = [p for p in range(every.shape[0]) if not np.array_equal(every[p], every[0])]
    if differ:
        raise ValueError("solve_batch over several processes needs the same inputs (x0, u_init, params, "
                         f"durations and the batch flags) in every process; processes {differ} passed "
                         "different ones than process 0")


def solve_batch(problem: HybridProblem, x0: ArrayLike, u_init: ArrayLike, params: PyTree, durations: ArrayLike,
                *, options: ILQROptions = ILQROptions(), batch_x0: bool = False,
                batch_params: bool = False, batch_durations: bool = False,
                devices: Sequence[jax.Device] | None = None,
                strategy: BatchStrategy | str = BatchStrategy.AUTO) -> BatchResult:
    """Solve a batch of problems in one compiled call.

    Args:
        problem: the static task structure.
        x0: (n,) or, with ``batch_x0``, (B, n).
        u_init: (B, N, m) initial control sequences (always batched).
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

    Several processes: every process passes the same full arguments (not its own slice)
    and all processes call ``solve_batch`` the same number of times in the same order;
    each solves the members of its own devices and every process gets back the same
    complete result, equal to a one-process run. Processes passing different inputs
    raise ``ValueError``.

    Returns:
        :class:`BatchResult`, the same in every process.
    """
    if devices is None:
        devices = jax.devices() if jax.process_count() > 1 else jax.local_devices()
    devices = list(devices)
    if not devices:
        raise ValueError("devices must name at least one device")
    strategy = resolve_strategy(strategy, devices)
    if u_init is None:
        raise ArgumentTypeError("u_init must be a (B, N, m) array of initial control sequences, got None")
    u_init = real_array(u_init, "u_init")[0]  # refuses strings, complex numbers, bools
    if u_init.ndim != 3:
        raise ValueError(f"u_init must have shape (B, N, m), got {u_init.shape}")
    B = u_init.shape[0]
    if B < 1:
        raise ValueError("u_init must hold at least one initial control sequence")

    def member(tree, batched, i):
        return jax.tree_util.tree_map(lambda a: a[i], tree) if batched else tree

    # Validate every member up front (cheap, before compiling), reusing the single-solve checks.
    x0 = jnp.asarray(x0, jnp.float64)
    durations = jnp.asarray(durations, jnp.float64)
    for name, arr, batched in (("x0", x0, batch_x0), ("durations", durations, batch_durations)):
        if batched and (arr.ndim < 1 or arr.shape[0] != B):
            raise ValueError(f"{name} is batched, so its leading axis must be B = {B}, got {arr.shape}")
    if batch_params:
        for leaf in jax.tree_util.tree_leaves(params):
            if np.ndim(leaf) < 1 or np.shape(leaf)[0] != B:
                raise ValueError(f"params is batched, so every leaf needs a leading axis B = {B}; "
                                 f"got a leaf of shape {np.shape(leaf)}")
    cleaned_u = []
    for i in range(B):
        xi, ui, di = validate_inputs(problem, member(x0, batch_x0, i), u_init[i],
                                     member(params, batch_params, i), member(durations, batch_durations, i))
        cleaned_u.append(ui)
    u_init = jnp.stack(cleaned_u)
    if not batch_x0:
        x0 = xi
    if not batch_durations:
        durations = di
    elif durations.ndim == 1:
        durations = durations[:, None]

    axes = (0 if batch_x0 else None, 0, 0 if batch_params else None, 0 if batch_durations else None)
    mesh = None
    local = all(d.process_index == jax.process_index() for d in devices)
    if not local:
        processes = {d.process_index for d in devices}
        if processes != set(range(jax.process_count())):
            raise ValueError("devices spanning several processes must include devices of every process "
                             f"(got processes {sorted(processes)} of {jax.process_count()})")
        _check_same_inputs(x0, u_init, params, durations, np.asarray([batch_x0, batch_params, batch_durations]))
    if not local or (len(devices) > 1 and B > 1):
        pad = -B % len(devices)
        x0 = _pad(x0, batch_x0, pad)
        u_init = _pad(u_init, True, pad)
        params = _pad(params, batch_params, pad)
        durations = _pad(durations, batch_durations, pad)
        mesh = Mesh(np.asarray(_mesh_devices(devices)), ("batch",))
        x0 = _shard(x0, batch_x0, mesh)
        u_init = _shard(u_init, True, mesh)
        params = _shard(params, batch_params, mesh)
        durations = _shard(durations, batch_durations, mesh)
    elif devices[0] != jax.local_devices()[0]:  # one chosen device
        x0, u_init, params, durations = jax.device_put((x0, u_init, params, durations), devices[0])
    # The program is chosen by the caller's B (not the padded one), as a one-device run would.
    sols = _batched_jit(B, strategy)(problem, options, axes, strategy, mesh, x0, u_init, params, durations)
    if not local:  # every process gets the whole batch
        sols = _gather(sols, mesh)
    if sols.u.shape[0] != B:
        sols = jax.tree_util.tree_map(lambda a: a[:B], sols)
    i = best_index(sols)
    return BatchResult(sols, i, take(sols, i) if i >= 0 else None)
