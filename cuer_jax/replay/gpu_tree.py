"""The sum-tree's descent and update as single GPU kernels (Pallas, Triton backend).

The pure-JAX descent and update launch a few XLA kernels per tree level (a gather, a prefix
sum, a compare; a gather, a sum, a scatter), and at B = 256 each kernel is mostly launch
latency. Here each half is one kernel:

* ``descend``: every draw walks root to leaf inside the kernel; per level it reads its node's
  k children one by one and keeps a running sum, so the dependent chain is one global load
  per child per level and nothing else leaves registers.
* ``update``: one program per tree (per seed under vmap) writes the leaves (set: clear, then
  atomic max, so duplicates keep the largest as in ``sumtree.set_leaves``; add: atomic add,
  then the clamp), then recomputes every touched ancestor as the sum of its children, level by
  level with a block barrier in between. Duplicate parents all write the same sum, so the
  parent writes need no atomics.

Semantics equal ``sumtree``'s pure-JAX path except how ``u`` moves down a level: here ``u``
minus the sequential running sum before the chosen child (as the CPU kernels do), there
prefix minus child. Float32 trees may differ by one rounding step at an interval edge; int32
trees agree exactly. Zero-weight leaves are unreachable in both.

Arity must be a power of two (Triton's block shapes); batches are padded to a power of two.
``interpret=True`` runs the same kernels through Pallas's interpreter (any backend; tests);
the default (None) interprets everywhere but on a GPU.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

SET_MAX, ADD, ADD_CLAMP = 0, 1, 2
_MIN_BLOCK = 32  # one warp: smaller Triton blocks gain nothing


def supported(arity: int) -> bool:
    """Whether the kernels handle this branching factor (a power of two)."""
    return arity >= 2 and arity & (arity - 1) == 0


def _interpret(interpret: bool | None) -> bool:
    return jax.default_backend() != "gpu" if interpret is None else interpret


def _padded(n: int) -> int:
    return max(_MIN_BLOCK, 1 << (max(n, 1) - 1).bit_length())


def _pallas():
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plgpu

    return pl, plgpu


def _load(ref, index: Array, interpret: bool) -> Array:
    """``ref[index]`` (a gather); on the GPU past L1 (``.cg``), so that values written by other
    threads of the block before a barrier are seen."""
    if interpret:
        return ref[index]
    _, plgpu = _pallas()
    return plgpu.load(ref.at[index], cache_modifier=".cg")


def _atomic(kind: str, ref, index: Array, value: Array, interpret: bool) -> None:
    """``ref[index] = max(ref[index], value)`` / ``+= value``, duplicates combined."""
    if interpret:  # the interpreter's atomics gather then scatter: duplicates would be lost
        whole = ref[...]
        ref[...] = getattr(whole.at[index], kind)(value)
        return
    _, plgpu = _pallas()
    (plgpu.atomic_max if kind == "max" else plgpu.atomic_add)(ref, index, value)


def _barrier(interpret: bool) -> None:
    if not interpret:  # the interpreter runs the block's lanes in lockstep already
        _pallas()[1].debug_barrier()


def _descend_kernel(*refs, arity: int, depth: int, interpret: bool):
    levels, u_ref, out_ref = refs[:depth], refs[depth], refs[depth + 1]
    u = u_ref[...]
    zero = jnp.zeros_like(u)
    node = jnp.zeros(u.shape, jnp.int32)
    for level in levels:
        base = node * arity
        run, left, last_mass = zero, zero, zero
        first = jnp.full(u.shape, arity, jnp.int32)
        last_positive = jnp.zeros(u.shape, jnp.int32)
        for j in range(arity):
            child = _load(level, base + j, interpret)
            after = run + child
            positive = child > 0
            hit = positive & (after > u) & (first == arity)
            first = jnp.where(hit, j, first)
            left = jnp.where(hit, run, left)
            last_positive = jnp.where(positive, j, last_positive)
            last_mass = jnp.where(positive, child, last_mass)
            run = after
        found = first < arity
        # Past the right edge stays past the right edge (u = the child's mass), as in sumtree.
        u = jnp.where(found, jnp.maximum(u - left, 0), last_mass)
        node = base + jnp.where(found, first, last_positive)
    out_ref[...] = node


def descend(levels: tuple[Array, ...], u: Array, interpret: bool | None = None) -> Array:
    """Leaf index [B] (int32) of each point ``u`` [B] in ``[0, total)``; ``levels`` root first."""
    pl, plgpu = _pallas()
    interpret = _interpret(interpret)
    arity = levels[1].shape[0] // levels[0].shape[0]
    if not supported(arity):
        raise ValueError(f"the GPU sum-tree kernels need a power-of-two arity, got {arity}")
    batch = u.shape[0]
    u = jnp.pad(u.astype(levels[0].dtype), (0, _padded(batch) - batch))
    kernel = functools.partial(_descend_kernel, arity=arity, depth=len(levels) - 1,
                               interpret=interpret)
    out = pl.pallas_call(
        kernel, out_shape=jax.ShapeDtypeStruct(u.shape, jnp.int32), interpret=interpret,
        compiler_params=None if interpret else plgpu.CompilerParams(num_warps=4),
        name="cuer_sumtree_descend")(*levels[1:], u)
    return out[:batch]


def _update_kernel(*refs, arity: int, n: int, op: int, floor, interpret: bool):
    index_ref, value_ref, levels = refs[n], refs[n + 1], refs[n + 2:]
    index, value = index_ref[...], value_ref[...]
    leaf = levels[-1]
    if op == SET_MAX:
        lowest = (jnp.iinfo(jnp.int32).min if leaf.dtype == jnp.int32 else -jnp.inf)
        leaf[index] = jnp.full(index.shape, lowest, leaf.dtype)
        _barrier(interpret)
        _atomic("max", leaf, index, value, interpret)
    else:
        _atomic("add", leaf, index, value, interpret)
        if op == ADD_CLAMP:
            _barrier(interpret)
            # Duplicates read the same sum and write the same clamped value.
            leaf[index] = jnp.maximum(_load(leaf, index, interpret), floor)
    node = index
    for d in range(n - 2, -1, -1):
        _barrier(interpret)
        node = node // arity
        base = node * arity
        total = _load(levels[d + 1], base, interpret)
        for j in range(1, arity):
            total = total + _load(levels[d + 1], base + j, interpret)
        levels[d][node] = total


def update(levels: tuple[Array, ...], index: Array, value: Array, op: int, floor=0,
           interpret: bool | None = None) -> tuple[Array, ...]:
    """Write leaves ``index`` [B] (``op``: SET_MAX sets, duplicates keep the largest; ADD adds;
    ADD_CLAMP adds then clamps at ``floor``) and recompute their ancestors. In place when the
    levels are donated (every level is aliased to its output)."""
    pl, plgpu = _pallas()
    interpret = _interpret(interpret)
    arity = levels[1].shape[0] // levels[0].shape[0]
    if not supported(arity):
        raise ValueError(f"the GPU sum-tree kernels need a power-of-two arity, got {arity}")
    dtype = levels[0].dtype
    batch = index.shape[0]
    pad = _padded(batch) - batch
    index = jnp.asarray(index, jnp.int32)
    value = jnp.asarray(value, dtype)
    # Padding repeats the first leaf: with its own value (set) or a zero delta (add) it
    # changes nothing.
    index = jnp.concatenate([index, jnp.broadcast_to(index[:1], (pad,))])
    filler = value[:1] if op == SET_MAX else jnp.zeros((1,), dtype)
    value = jnp.concatenate([value, jnp.broadcast_to(filler, (pad,))])
    n = len(levels)
    kernel = functools.partial(_update_kernel, arity=arity, n=n, op=op,
                               floor=np.asarray(floor, dtype).item(), interpret=interpret)
    out = pl.pallas_call(
        kernel, out_shape=[jax.ShapeDtypeStruct(x.shape, x.dtype) for x in levels],
        input_output_aliases={i: i for i in range(n)}, interpret=interpret,
        compiler_params=None if interpret else plgpu.CompilerParams(num_warps=4),
        name="cuer_sumtree_update")(*levels, index, value)
    return tuple(out)
