"""Ring buffer of transitions: a pytree of ``[capacity, ...]`` arrays plus a write cursor.

The ring wraps at ``limit`` (int32 ``[]``, at most the allocated capacity): a swept run
(``cuer_jax.sweep``) gives each lane its own buffer size inside one allocation."""

from __future__ import annotations

from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp

Array = jax.Array
PyTree = Any


class Storage(NamedTuple):
    """``data`` leaves are ``[capacity, ...]``; ``cursor`` is the next slot to write."""

    data: PyTree
    cursor: Array  # int32 []
    size: Array  # int32 [], number of filled slots (<= limit)
    limit: Array  # int32 [], the ring's length: slots [0, limit) are used, then it wraps


def capacity_of(storage: Storage) -> int:
    """Static capacity, read from the leading axis of the data."""
    return jax.tree_util.tree_leaves(storage.data)[0].shape[0]


def init(example: PyTree, capacity: int) -> Storage:
    """Zeroed storage holding ``capacity`` items shaped like ``example`` (one unbatched item)."""
    if capacity < 1:
        raise ValueError(f"storage capacity must be >= 1, got {capacity}: raise the capacity")
    data = jax.tree_util.tree_map(
        lambda x: jnp.zeros((capacity, *jnp.shape(x)), jnp.asarray(x).dtype), example)
    zero = jnp.zeros((), jnp.int32)
    return Storage(data, zero, zero, jnp.asarray(capacity, jnp.int32))


def next_slots(storage: Storage, num: int) -> Array:
    """The slots the next ``add`` of ``num`` items will write, int32 ``[num]``."""
    return (storage.cursor + jnp.arange(num, dtype=jnp.int32)) % storage.limit


def add(storage: Storage, batch: PyTree) -> tuple[Storage, Array]:
    """Write a batch of E items (leading axis E <= capacity) at the cursor, wrapping around.

    Returns the new storage and the slots written, int32 ``[E]`` in insertion order.
    """
    capacity = capacity_of(storage)
    num = jax.tree_util.tree_leaves(batch)[0].shape[0]
    if num > capacity:
        raise ValueError(
            f"cannot add {num} transitions at once to a storage of capacity {capacity}: "
            "raise the capacity or add fewer at a time")
    chex.assert_tree_shape_prefix(batch, (num,))
    slots = next_slots(storage, num)
    # In-bounds by construction; without the promise XLA guards the write with an O(N) select.
    data = jax.tree_util.tree_map(
        lambda buf, x: buf.at[slots].set(x.astype(buf.dtype), mode="promise_in_bounds"),
        storage.data, batch)
    cursor = (storage.cursor + num) % storage.limit
    size = jnp.minimum(storage.size + num, storage.limit)
    return Storage(data, cursor, size, storage.limit), slots


def gather(storage: Storage, indices: Array) -> PyTree:
    """Items at ``indices`` [B]: a pytree with leaves ``[B, ...]``."""
    return jax.tree_util.tree_map(lambda buf: buf[indices], storage.data)


def gather_pending(storage: Storage, indices: Array, pending: PyTree) -> PyTree:
    """``gather`` as if ``pending`` (leading axis E) were already written by the next ``add``
    (at the E slots from the cursor, ``next_slots``).

    Lets a jitted step read the buffer before writing this step's transitions into it: XLA:CPU
    otherwise fuses the write into the gather and copies the whole buffer every step. Which
    index is pending follows from its distance past the cursor (elementwise, no [B, E]
    compare and reduction: one GPU kernel fewer per gradient step).
    """
    gathered = gather(storage, indices)
    num = jax.tree_util.tree_leaves(pending)[0].shape[0]
    offset = (indices - storage.cursor) % storage.limit  # >= 0
    hit = offset < num

    def patch(old: Array, new: Array) -> Array:
        mask = hit.reshape(hit.shape + (1,) * (old.ndim - 1))
        return jnp.where(mask, new[jnp.minimum(offset, num - 1)].astype(old.dtype), old)

    return jax.tree_util.tree_map(patch, gathered, pending)


def read_token(data: PyTree) -> Array:
    """An int32 zero computed from every leaf of a gathered batch (``|x|`` summed is never
    below -1, NaN included), which XLA cannot fold to a constant.

    :func:`add_after` adds it to the cursor, so the write depends on the batch reads. Without
    that dependency XLA:CPU cannot order "gather, then update in place" and copies each
    storage array every iteration (five [capacity, ...] copies per step; an
    ``optimization_barrier`` does not order them)."""
    return sum((jnp.abs(x).sum() < -1.0).astype(jnp.int32) for x in jax.tree.leaves(data))


def add_after(storage: Storage, batch: PyTree, token: Array) -> tuple[Storage, Array]:
    """:func:`add`, ordered after the reads whose :func:`read_token` (summed) is ``token``
    (cursor + 0 == cursor: nothing else changes)."""
    return add(storage._replace(cursor=storage.cursor + token), batch)
