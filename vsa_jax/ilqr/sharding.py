"""Placing a batch on the devices of one or several processes.

A batch is split along its leading axis over a one-dimensional mesh of devices named
``"batch"``: each device holds a contiguous block of members (devices ordered by process,
then id, so every process's members are one block), a batch that does not divide by the
device count is padded with copies of member 0, and over several processes the result is
gathered so that every process holds the whole batch, bit for bit.
"""

from __future__ import annotations

import hashlib

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from ..arraytypes import PyTree
from .types import Solution

__all__ = ["check_same_inputs", "gather", "mesh_devices", "pad", "shard"]


def shard(tree: PyTree, batched: bool, mesh: jax.sharding.Mesh) -> PyTree:
    """Place ``tree`` on the mesh, split along the batch axis or replicated. Over several
    processes every process builds its own devices' pieces from its (identical) copy."""
    sharding = NamedSharding(mesh, PartitionSpec("batch") if batched else PartitionSpec())
    if sharding.is_fully_addressable:
        return jax.device_put(tree, sharding)

    def put(leaf):
        host = np.asarray(leaf)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree_util.tree_map(put, tree)


def pad(tree: PyTree, batched: bool, count: int) -> PyTree:
    """Append ``count`` copies of member 0 to a batched tree (unbatched trees unchanged)."""
    if not batched or count == 0:
        return tree
    return jax.tree_util.tree_map(lambda a: jnp.concatenate([a, jnp.repeat(a[:1], count, axis=0)]), tree)


def mesh_devices(devices: list) -> list:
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


def gather(sols: Solution, mesh: jax.sharding.Mesh) -> Solution:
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


def check_same_inputs(*trees: PyTree) -> None:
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
