"""The sum-tree's descent and update as single GPU kernels (Pallas, Triton backend).

The pure-JAX descent and update launch a few XLA kernels per tree level (a gather, a prefix
sum, a compare; a gather, a sum, a scatter), and at B = 256 each kernel is mostly launch
latency. Here each half is one kernel:

* ``descend``: every draw walks root to leaf inside the kernel; per level it reads its node's
  k children one by one and keeps a running sum, so the dependent chain is one global load
  per child per level and nothing else leaves registers.
* ``update``: one program per tree (per seed under vmap) writes the leaves and recomputes
  every touched ancestor as the sum of its children, level by level with a block barrier in
  between. Each lane first combines the values of all lanes with the same index (a [B, 32]
  compare per step), so duplicates write equal values and no atomics are needed (jax 0.10's
  Triton lowering mis-lowers vector integer atomics anyway).
* ``draw_and_consume``: CUER's G batches of an iteration in one program per tree: a loop over
  steps of (map the step's random words onto the current total, descend, decrement the drawn
  leaves, recompute ancestors), block barriers between the phases, every node read with a
  volatile load since this kernel wrote it. One launch per iteration instead of 2G.
* ``set_then_descend``: PER's step in one program per tree: the update's priority write
  (duplicates combined, ancestors recomputed), a barrier, then the next batch's descent from
  the new total, returning the drawn leaves' values and the total too (no gathers after).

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

from cuer_jax.replay import points

Array = jax.Array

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


def _load(ref, index: Array, interpret: bool, fresh: bool = False) -> Array:
    """``ref[index]`` (a gather). ``fresh``: a volatile load (not served from L1), for values
    other threads of the block wrote before the last barrier."""
    if interpret or not fresh:
        return ref[index]
    _, plgpu = _pallas()
    return plgpu.load(ref.at[index], volatile=True)


def _barrier(interpret: bool) -> None:
    if not interpret:  # the interpreter runs the block's lanes in lockstep already
        _pallas()[1].debug_barrier()


def _arity(levels: tuple[Array, ...]) -> int:
    arity = levels[1].shape[0] // levels[0].shape[0]
    if not supported(arity):
        raise ValueError(f"the GPU sum-tree kernels need a power-of-two arity, got {arity}")
    return arity


def _call(kernel, out_shape, name: str, interpret: bool, **kwargs):
    """``pl.pallas_call`` of a whole-array kernel (one program; under vmap one per seed)."""
    pl, plgpu = _pallas()
    return pl.pallas_call(
        kernel, out_shape=out_shape, interpret=interpret, name=name,
        compiler_params=None if interpret else plgpu.CompilerParams(num_warps=4), **kwargs)


def _children(arity: int, body, carry, interpret: bool, first: int = 0):
    """``for j in range(first, arity): carry = body(j, carry)``. Unrolled for Triton
    (straight-line code on the GPU); a loop in the interpreter, where XLA:CPU would compile the
    unrolled chain of selects into one fusion that LLVM takes tens of seconds to optimise."""
    if interpret:
        return jax.lax.fori_loop(first, arity, body, carry)
    for j in range(first, arity):
        carry = body(j, carry)
    return carry


def _walk_down(levels, u: Array, arity: int, interpret: bool, fresh: bool = False,
               with_mass: bool = False):
    """Leaf index of each point ``u`` [P]; ``levels``: the refs below the root, root side
    first. ``fresh``: read nodes this kernel wrote (volatile loads). ``with_mass``: return
    (index, the chosen leaf's value)."""
    zero = jnp.zeros_like(u)
    node = jnp.zeros(u.shape, jnp.int32)
    mass = zero
    for depth, level in enumerate(levels):
        last = with_mass and depth == len(levels) - 1
        base = node * arity

        def child_step(j, carry, level=level, base=base, u=u, last=last):
            run, left, last_mass, hit_mass, first, last_positive = carry
            child = _load(level, base + j, interpret, fresh)
            after = run + child
            positive = child > 0
            hit = positive & (after > u) & (first == arity)
            first = jnp.where(hit, j, first)
            left = jnp.where(hit, run, left)
            if last:
                hit_mass = jnp.where(hit, child, hit_mass)
            last_positive = jnp.where(positive, j, last_positive)
            last_mass = jnp.where(positive, child, last_mass)
            return after, left, last_mass, hit_mass, first, last_positive

        start = (zero, zero, zero, zero, jnp.full(u.shape, arity, jnp.int32),
                 jnp.zeros(u.shape, jnp.int32))
        _, left, last_mass, hit_mass, first, last_positive = _children(
            arity, child_step, start, interpret)
        found = first < arity
        if last:
            mass = jnp.where(found, hit_mass, last_mass)
        # Past the right edge stays past the right edge (u = the child's mass), as in sumtree.
        u = jnp.where(found, jnp.maximum(u - left, 0), last_mass)
        node = base + jnp.where(found, first, last_positive)
    return (node, mass) if with_mass else node


def _descend_kernel(*refs, arity: int, depth: int, interpret: bool):
    levels, u_ref, out_ref = refs[:depth], refs[depth], refs[depth + 1]
    out_ref[...] = _walk_down(levels, u_ref[...], arity, interpret)


def descend(levels: tuple[Array, ...], u: Array, interpret: bool | None = None) -> Array:
    """Leaf index [B] (int32) of each point ``u`` [B] in ``[0, total)``; ``levels`` root first."""
    interpret = _interpret(interpret)
    arity = _arity(levels)
    batch = u.shape[0]
    u = jnp.pad(u.astype(levels[0].dtype), (0, _padded(batch) - batch))
    kernel = functools.partial(_descend_kernel, arity=arity, depth=len(levels) - 1,
                               interpret=interpret)
    out = _call(kernel, jax.ShapeDtypeStruct(u.shape, jnp.int32), "cuer_sumtree_descend",
                interpret)(*levels[1:], u)
    return out[:batch]


SET, ADD = "set", "add"  # update ops: write the largest duplicate value / accumulate deltas
_CHUNK = 32  # batch entries compared per step when combining duplicates


def _identity(op: str, dtype) -> Array:
    if op == SET:
        return jnp.asarray(jnp.iinfo(dtype).min if jnp.issubdtype(dtype, jnp.integer)
                           else -jnp.inf, dtype)
    return jnp.asarray(0, dtype)


def _combined(index: Array, window, chunks: int, op: str, dtype) -> Array:
    """For each lane, the max (SET) or sum (ADD) of the values of every lane with its index
    (its duplicates, itself included), so duplicates compute equal results and plain stores
    need no atomics. ``window(c)``: (indices, values) [CHUNK] of lanes c * CHUNK onwards."""
    identity = _identity(op, dtype)

    def combine(c, acc):
        other, vals = window(c)
        vals = jnp.where(index[:, None] == other[None, :], vals[None, :], identity)  # [P, CHUNK]
        return jnp.maximum(acc, vals.max(axis=1)) if op == SET else acc + vals.sum(axis=1)

    return jax.lax.fori_loop(0, chunks, combine, jnp.full(index.shape, identity, dtype))


def _write_up(levels, index: Array, new: Array, arity: int, interpret: bool) -> None:
    """Write leaves ``index`` = ``new`` and recompute their ancestors, level by level.
    Duplicate leaves and parents all write equal values: plain stores, no atomics."""
    levels[-1][index] = new
    node = index
    for d in range(len(levels) - 2, -1, -1):
        _barrier(interpret)  # level d + 1 was written by this kernel's threads: wait for all
        node = node // arity
        base = node * arity

        def add_child(j, total, level=levels[d + 1], base=base):
            return total + _load(level, base + j, interpret, fresh=True)

        levels[d][node] = _children(arity, add_child, _load(levels[d + 1], base, interpret,
                                                            fresh=True), interpret, first=1)


def _update_kernel(*refs, arity: int, n: int, op: str, floor, const, batch: int,
                   interpret: bool):
    pl, _ = _pallas()
    index_ref, value_ref = refs[n], (None if const is not None else refs[n + 1])
    levels = refs[n + 1 + (const is None):]
    leaf = levels[-1]
    index = index_ref[...]
    dtype = leaf.dtype
    lane = jnp.arange(_CHUNK, dtype=jnp.int32)

    def window(c):
        span = pl.ds(c * _CHUNK, _CHUNK)
        if const is None:
            return index_ref[span], value_ref[span]
        # One value for every real entry; padding (past ``batch``) adds nothing.
        return index_ref[span], jnp.where(c * _CHUNK + lane < batch, jnp.asarray(const, dtype),
                                          _identity(op, dtype))

    combined = _combined(index, window, index.shape[0] // _CHUNK, op, dtype)
    if op == SET:
        new = combined
    else:
        new = _load(leaf, index, interpret) + combined
        if floor is not None:
            new = jnp.maximum(new, jnp.asarray(floor, dtype))
        _barrier(interpret)  # every lane has read its old leaf before any lane writes
    _write_up(levels, index, new, arity, interpret)


def update(levels: tuple[Array, ...], index: Array, value: Array | int | float, op: str,
           floor=None, interpret: bool | None = None) -> tuple[Array, ...]:
    """Write leaves ``index`` [B] and recompute every ancestor, all in one kernel (one program
    per tree). ``op`` SET: each leaf becomes the largest of its duplicates' ``value`` [B]; ADD:
    each leaf gets the sum of its duplicates' deltas, then is clamped below at ``floor``
    (None: no clamp). A Python number ``value`` is the same for every entry and is compiled
    into the kernel (no operand to materialise). In place when the levels are donated."""
    if op not in (SET, ADD):
        raise ValueError(f"update op must be {SET!r} or {ADD!r}, got {op!r}")
    interpret = _interpret(interpret)
    arity = _arity(levels)
    batch = index.shape[0]
    pad = _padded(batch) - batch
    index = jnp.asarray(index, jnp.int32)
    # Padding repeats the first leaf with a value that changes nothing: its own (SET takes the
    # max) or a zero delta (ADD).
    index = jnp.concatenate([index, jnp.broadcast_to(index[:1], (pad,))])
    const = value if isinstance(value, (int, float)) else None
    operands = [index]
    if const is None:
        value = jnp.broadcast_to(jnp.asarray(value, levels[-1].dtype), (batch,))
        filler = value[:1] if op == SET else jnp.zeros((1,), value.dtype)
        operands.append(jnp.concatenate([value, jnp.broadcast_to(filler, (pad,))]))
    n = len(levels)
    kernel = functools.partial(_update_kernel, arity=arity, n=n, op=op, floor=floor,
                               const=const, batch=batch, interpret=interpret)
    out = _call(kernel, [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in levels],
                "cuer_sumtree_update", interpret,
                input_output_aliases={i: i for i in range(n)})(*levels, *operands)
    return tuple(out)


def _draw_kernel(*refs, arity: int, n: int, steps: int, batch: int, interpret: bool):
    words_ref, size_ref = refs[n], refs[n + 1]
    levels = refs[n + 2:2 * n + 2]
    index_ref, before_ref = refs[2 * n + 2], refs[2 * n + 3]
    width = index_ref.shape[0] // steps
    lane = jnp.arange(width, dtype=jnp.int32)
    chunk_lane = jnp.arange(_CHUNK, dtype=jnp.int32)
    zeros = jnp.zeros((width,), jnp.int32)
    dtype = levels[-1].dtype
    size = _load(size_ref, zeros, interpret)

    def step(t, carry):
        _barrier(interpret)  # the previous step's writes are done
        total = _load(levels[0], zeros, interpret, fresh=True)
        span = jnp.where(total > 0, total, size)
        point = points.below(_load(words_ref, 2 * t * width + lane, interpret),
                             _load(words_ref, (2 * t + 1) * width + lane, interpret), span)
        leaf = _walk_down(levels[1:], point.astype(dtype), arity, interpret, fresh=True)
        # A zero total draws filled slots uniformly and, all quotas being 0, changes nothing.
        index = jnp.where(total > 0, leaf, point)
        index_ref[t * width + lane] = index
        before_ref[t + zeros] = total
        _barrier(interpret)  # every lane's index is stored before any lane reads them back

        def window(c):
            first = c * _CHUNK + chunk_lane
            return (_load(index_ref, t * width + first, interpret, fresh=True),
                    jnp.where(first < batch, jnp.asarray(-1, dtype), jnp.asarray(0, dtype)))

        combined = _combined(index, window, width // _CHUNK, ADD, dtype)
        new = jnp.maximum(_load(levels[-1], index, interpret, fresh=True) + combined,
                          jnp.asarray(0, dtype))
        _barrier(interpret)  # every lane has read its old leaf before any lane writes
        _write_up(levels, index, new, arity, interpret)
        return carry

    jax.lax.fori_loop(0, steps, step, jnp.zeros((), jnp.int32))


def draw_and_consume(levels: tuple[Array, ...], words: Array, size: Array,
                     interpret: bool | None = None) -> tuple[tuple[Array, ...], Array, Array]:
    """CUER's ``G`` batches in one kernel: for each step, points ``points.below(hi, lo,
    total)`` from ``words`` uint32 [G, 2, B], descent, then every drawn leaf lowered by one
    (duplicates by their count, clamped at 0) with its ancestors recomputed, before the next
    step draws. With a zero total the step's indices are the points below ``size`` (int32 [],
    the filled slots) and the tree is unchanged. Returns (levels, indices int32 [G, B],
    totals before each step int32 [G]). Integer trees only."""
    interpret = _interpret(interpret)
    arity = _arity(levels)
    if not jnp.issubdtype(levels[-1].dtype, jnp.integer):
        raise ValueError(f"draw_and_consume needs an integer tree, got {levels[-1].dtype}")
    steps, _, batch = words.shape
    width = _padded(batch)
    words = jnp.pad(words.astype(jnp.uint32), ((0, 0), (0, 0), (0, width - batch)))
    n = len(levels)
    kernel = functools.partial(_draw_kernel, arity=arity, n=n, steps=steps, batch=batch,
                               interpret=interpret)
    out_shape = [*(jax.ShapeDtypeStruct(x.shape, x.dtype) for x in levels),
                 jax.ShapeDtypeStruct((steps * width,), jnp.int32),
                 jax.ShapeDtypeStruct((steps,), jnp.int32)]
    out = _call(kernel, out_shape, "cuer_sumtree_draw", interpret,
                input_output_aliases={i: i for i in range(n)})(
        *levels, words.reshape(-1), jnp.reshape(size, (1,)).astype(jnp.int32))
    return tuple(out[:n]), out[n].reshape(steps, width)[:, :batch], out[n + 1]


def _set_descend_kernel(*refs, arity: int, n: int, interpret: bool):
    pl, _ = _pallas()
    index_ref, value_ref, frac_ref = refs[n], refs[n + 1], refs[n + 2]
    levels = refs[n + 3:2 * n + 3]
    out_index, out_mass, out_total = refs[2 * n + 3], refs[2 * n + 4], refs[2 * n + 5]
    index = index_ref[...]
    dtype = levels[-1].dtype

    def window(c):
        span = pl.ds(c * _CHUNK, _CHUNK)
        return index_ref[span], value_ref[span]

    new = _combined(index, window, index.shape[0] // _CHUNK, SET, dtype)
    _write_up(levels, index, new, arity, interpret)
    _barrier(interpret)  # the root (and every level) is written before any lane reads it
    total = _load(levels[0], jnp.zeros(index.shape, jnp.int32), interpret, fresh=True)
    leaf, mass = _walk_down(levels[1:], frac_ref[...] * total, arity, interpret, fresh=True,
                            with_mass=True)
    out_index[...] = leaf
    out_mass[...] = mass
    out_total[...] = total


def set_then_descend(levels: tuple[Array, ...], index: Array, value: Array, frac: Array,
                     interpret: bool | None = None
                     ) -> tuple[tuple[Array, ...], Array, Array, Array]:
    """``update(levels, index [B], value [B], SET)`` then the descent of the points
    ``frac`` [D] x the new total (``frac`` in [0, 1)), in one kernel: PER's priority write of
    one gradient step and the next step's draw. Returns (levels, leaf index int32 [D], the
    leaf values there [D], the new total []). Float trees only; in place when the levels
    are donated."""
    interpret = _interpret(interpret)
    arity = _arity(levels)
    dtype = levels[-1].dtype
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"set_then_descend needs a float tree, got {dtype}")
    batch, draws = index.shape[0], frac.shape[0]
    width = _padded(max(batch, draws))
    index = jnp.asarray(index, jnp.int32)
    value = jnp.broadcast_to(jnp.asarray(value, dtype), (batch,))
    # Padding repeats the first entry (SET takes the max of duplicates: nothing changes).
    index = jnp.concatenate([index, jnp.broadcast_to(index[:1], (width - batch,))])
    value = jnp.concatenate([value, jnp.broadcast_to(value[:1], (width - batch,))])
    frac = jnp.pad(jnp.asarray(frac, dtype), (0, width - draws))
    n = len(levels)
    kernel = functools.partial(_set_descend_kernel, arity=arity, n=n, interpret=interpret)
    out_shape = [*(jax.ShapeDtypeStruct(x.shape, x.dtype) for x in levels),
                 jax.ShapeDtypeStruct((width,), jnp.int32),
                 jax.ShapeDtypeStruct((width,), dtype), jax.ShapeDtypeStruct((width,), dtype)]
    out = _call(kernel, out_shape, "cuer_sumtree_set_descend", interpret,
                input_output_aliases={i: i for i in range(n)})(*levels, index, value, frac)
    return tuple(out[:n]), out[n][:draws], out[n + 1][:draws], out[n + 2][0]
