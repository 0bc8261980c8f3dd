"""A functional k-ary sum-tree stored as a tuple of fixed-size jnp arrays.

Layout: ``levels[0]`` is the root (shape ``[1]``), ``levels[-1]`` the leaves. Every level except
the root is padded to a multiple of the arity ``k``, so the children of node ``i`` on level ``d``
are ``levels[d + 1][i * k : (i + 1) * k]``. Padding leaves hold zero and are never drawn. Any
capacity works; memory is ``capacity * k / (k - 1)`` nodes plus at most ``k - 1`` pad per level.

Updates write leaves, then *recompute* every touched parent as the sum of its children, level by
level. Deltas are never propagated, so float32 trees do not drift: the root is always a fresh
float32 sum of the current leaves. Parent writes with duplicate indices all carry the same value,
so they need no atomics and their order does not matter.

Sampling is a batched descent: one number ``u`` in ``[0, total)`` per draw; at each level the
child is the first whose inclusive prefix sum exceeds ``u`` (half-open intervals), so a
zero-weight child can never be chosen. When float rounding puts ``u`` past the last prefix sum,
the draw falls back to the last child with positive weight, which keeps that guarantee.

All functions are pure and shape-static: they jit, vmap (over a leading seed axis) and scan.
Leaf indices passed in must lie in ``[0, capacity)``: scatters are compiled as in-bounds
(without that promise XLA guards them with a select over the whole array, an O(N) copy).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cuer_jax.replay import gpu_tree, native, points
from cuer_jax.replay.base import TREE_KERNELS

Array = jax.Array


# 8 children per node: XLA:CPU pays per op, and a wider tree has fewer levels (BENCHMARKS.md,
# "Sum-tree sample + update").
DEFAULT_ARITY = 8


class SumTree(NamedTuple):
    """Node values of every level, root first. All static facts follow from the shapes."""

    levels: tuple[Array, ...]


def level_sizes(capacity: int, arity: int) -> tuple[int, ...]:
    """Sizes of each level, root first, for ``capacity`` leaves and branching factor ``arity``."""
    if capacity < 1:
        raise ValueError(f"sum-tree capacity must be >= 1, got {capacity}")
    if arity < 2:
        raise ValueError(f"sum-tree arity must be >= 2, got {arity}")
    sizes = []
    n = capacity
    while True:
        parents = -(-n // arity)
        sizes.append(parents * arity)
        n = parents
        if parents == 1:
            break
    return (1, *reversed(sizes))


def init(capacity: int, dtype=jnp.float32, arity: int = DEFAULT_ARITY) -> SumTree:
    """An all-zero tree with ``capacity`` usable leaves (int32 for exact counts, float32 else)."""
    dtype = jnp.dtype(dtype)
    if dtype not in (jnp.dtype(jnp.int32), jnp.dtype(jnp.float32)):
        raise ValueError(f"sum-tree dtype must be int32 or float32, got {dtype}")
    return SumTree(tuple(jnp.zeros((n,), dtype) for n in level_sizes(capacity, arity)))


def arity(tree: SumTree) -> int:
    """Branching factor (static)."""
    return tree.levels[1].shape[-1] // tree.levels[0].shape[-1]


def depth(tree: SumTree) -> int:
    """Number of edges from the root to a leaf (static)."""
    return len(tree.levels) - 1


def total(tree: SumTree) -> Array:
    """The root value, shape ``[]``."""
    return tree.levels[0][0]


def leaves(tree: SumTree, capacity: int | None = None) -> Array:
    """Leaf values ``[num_leaves]`` (padding included unless ``capacity`` is given)."""
    leaf = tree.levels[-1]
    return leaf if capacity is None else leaf[:capacity]


def get(tree: SumTree, index: Array) -> Array:
    """Leaf values at ``index`` (any shape)."""
    return tree.levels[-1][index]


def _pallas_by_default(k: int) -> bool:
    """"auto" on a GPU: the Pallas kernels (power-of-two arity only): fewer, fused launches
    beat XLA's per-level kernels (BENCHMARKS.md, "Training iteration")."""
    return jax.default_backend() == "gpu" and k & (k - 1) == 0


# The Pallas update combines duplicates by comparing every entry with every other inside one
# program (quadratic in the entries): fine for a batch, not for the 32,768 entries of CUER's
# whole-iteration consume, which XLA's scatter-add does in a few parallel kernels.
PALLAS_MAX_UPDATE = 4096


def _update_method(method: str, k: int, n: int = 0) -> str:
    """``method`` resolved for arity ``k`` and ``n`` entries: "native" (XLA:CPU custom call),
    "pallas" (GPU kernel, up to ``PALLAS_MAX_UPDATE`` entries) or "jax"."""
    if method not in UPDATE_METHODS:
        raise ValueError(f"update method must be one of {UPDATE_METHODS}, got {method!r}")
    if method == "auto":
        if _pallas_by_default(k):
            method = "pallas"
        else:
            return "native" if jax.default_backend() == "cpu" and native.available() else "jax"
    if method == "pallas" and n > PALLAS_MAX_UPDATE:
        return "jax"
    return method


def _recompute_parents(levels: list[Array], index: Array) -> list[Array]:
    """Rewrite each ancestor of the leaves at ``index`` [B] as the sum of its children."""
    k = levels[1].shape[0] // levels[0].shape[0]
    for d in range(len(levels) - 2, -1, -1):
        index = index // k
        children = levels[d + 1].reshape(-1, k)[index]  # [B, k]
        levels[d] = levels[d].at[index].set(children.sum(axis=-1), mode="promise_in_bounds")
    return levels


def set_leaves(tree: SumTree, index: Array, value: Array, method: str = "auto") -> SumTree:
    """Set leaves ``index`` [B] to ``value`` [B] and recompute their ancestors.

    Duplicate indices are well defined: the largest of their values is written. ``method``
    picks how ancestors are recomputed (see ``UPDATE_METHODS``).
    """
    index = jnp.asarray(index, jnp.int32)
    levels = list(tree.levels)
    leaf = levels[-1]
    value = jnp.asarray(value, leaf.dtype)
    method = _update_method(method, arity(tree), index.size)
    if method == "native":
        return SumTree(native.update(tree.levels, index, value, native.SET_MAX))
    if method == "pallas":
        return SumTree(gpu_tree.update(tree.levels, index, value, gpu_tree.SET))
    # Clear, then scatter-max: deterministic whatever the scatter order (max commutes).
    lowest = jnp.iinfo(leaf.dtype).min if leaf.dtype == jnp.int32 else -jnp.inf
    leaf = leaf.at[index].set(lowest, mode="promise_in_bounds")
    leaf = leaf.at[index].max(value, mode="promise_in_bounds")
    levels[-1] = leaf
    return SumTree(tuple(_recompute_parents(levels, index)))


def add_to_leaves(tree: SumTree, index: Array, delta: Array | int | float,
                  floor: float | int | None = 0, method: str = "auto") -> SumTree:
    """Add ``delta`` [B] (or one Python number for all) to leaves ``index`` [B], then clamp at
    ``floor`` and recompute ancestors.

    Duplicate indices accumulate (a leaf named twice receives both deltas) before the clamp;
    for float trees the order of that sum is the method's (XLA's GPU scatter-add has none).
    """
    index = jnp.asarray(index, jnp.int32)
    levels = list(tree.levels)
    leaf = levels[-1]
    method = _update_method(method, arity(tree), index.size)
    if method == "pallas":
        return SumTree(gpu_tree.update(tree.levels, index, delta, gpu_tree.ADD, floor))
    delta = jnp.broadcast_to(jnp.asarray(delta, leaf.dtype), index.shape)
    if method == "native":
        op = native.ADD if floor is None else native.ADD_CLAMP
        return SumTree(native.update(tree.levels, index, delta, op, 0 if floor is None else floor))
    leaf = leaf.at[index].add(delta, mode="promise_in_bounds")
    if floor is not None:
        # Every duplicate writes the same clamped value, so plain `set` is deterministic.
        floor_value = jnp.asarray(floor, leaf.dtype)
        leaf = leaf.at[index].set(jnp.maximum(leaf[index], floor_value), mode="promise_in_bounds")
    levels[-1] = leaf
    return SumTree(tuple(_recompute_parents(levels, index)))


def from_leaves(values: Array, arity: int = DEFAULT_ARITY) -> SumTree:
    """Build a tree whose leaves are ``values`` [capacity] (a full bottom-up recompute)."""
    values = jnp.asarray(values)
    sizes = level_sizes(values.shape[0], arity)
    leaf = jnp.zeros((sizes[-1],), values.dtype).at[: values.shape[0]].set(values)
    levels = [leaf]
    for n in reversed(sizes[:-1]):
        sums = levels[-1].reshape(-1, arity).sum(axis=-1)
        levels.append(jnp.zeros((n,), values.dtype).at[: sums.shape[0]].set(sums))
    return SumTree(tuple(reversed(levels)))


# Above this batch size the int32 stratified points' arithmetic (see draw_points) overflows.
STRATIFIED_INT_MAX_BATCH = 2**16


def draw_points(tree: SumTree, key: Array, batch_size: int, stratified: bool = False) -> Array:
    """``batch_size`` points in ``[0, total)``: float32 (float trees) or exact int32 (int trees).

    ``stratified``: point i lies in the i-th of B equal strata of ``[0, total)``; for an int32
    tree each unit of the total is drawn with rate exactly B / total."""
    tot = total(tree)
    if jnp.issubdtype(tot.dtype, jnp.integer):
        if not stratified:
            return jax.random.randint(key, (batch_size,), 0, jnp.maximum(tot, 1), jnp.int32)
        # Stratum i is [i*T/B, (i+1)*T/B) with real-valued edges, so every unit has
        # marginal rate exactly B/T: the point is floor((i*T + v) / B), v uniform in [0, T),
        # and over the B strata each unit gets B of the B*T equally likely values of
        # i*T + v. (Integer-width strata, q or q+1 units each, drew a unit with rate 1/q or
        # 1/(q+1) instead.) In int32: with T = q*B + r and v = a*B + b the point is
        # i*q + a + (i*r + b) // B, and i*r + b < B**2 fits uint32 for B < 2**16.
        if batch_size >= STRATIFIED_INT_MAX_BATCH:
            raise ValueError(f"stratified draws from an int32 tree need batch_size < "
                             f"{STRATIFIED_INT_MAX_BATCH}, got {batch_size}")
        span = jnp.maximum(tot, 1)
        words = points.draw_words(key, (batch_size,))
        v = points.below(words[0], words[1], span)
        i = jnp.arange(batch_size, dtype=jnp.int32)
        q, r = span // batch_size, span % batch_size
        low = (i.astype(jnp.uint32) * r.astype(jnp.uint32)
               + (v % batch_size).astype(jnp.uint32)) // batch_size
        return i * q + v // batch_size + low.astype(jnp.int32)
    return _fractions(key, batch_size, stratified) * tot


def _fractions(key: Array, batch_size: int, stratified: bool) -> Array:
    """Float32 points [B] in [0, 1) that a float tree's draw scales by its total."""
    u = jax.random.uniform(key, (batch_size,), jnp.float32)
    if stratified:
        u = (jnp.arange(batch_size, dtype=jnp.float32) + u) / batch_size
    return u


# How a descent computes each level's inclusive prefix sums over the k children (all exact for
# int32): "native" does the whole descent in one XLA:CPU custom call (cuer_jax.replay.native;
# XLA:CPU's per-op cost dominates the op-by-op descent); "matmul" multiplies by an upper-
# triangular ones matrix (on CPU faster than a cumsum, which lowers to a reduce-window);
# "masked" sums a [B, k, k] masked broadcast, one fusible reduction with no library call (for
# GPUs, where a matmul is a separate cuBLAS launch); "cumsum" is jnp.cumsum; "pallas" does the
# whole descent in one GPU kernel (cuer_jax.replay.gpu_tree; power-of-two arity). "auto" picks
# per backend, from BENCHMARKS.md's measurements: native on CPU (matmul if it cannot be
# built), pallas on a GPU for a power-of-two arity, masked otherwise.
PREFIX_METHODS = ("auto", "native", "matmul", "masked", "cumsum", "pallas")
# How set_leaves / add_to_leaves write: "native" (leaves and ancestors in one XLA:CPU custom
# call), "pallas" (leaves and ancestors in one GPU kernel), "jax" (XLA scatters for the
# leaves, then a gather, sum and scatter per level); "auto": native on CPU when available,
# pallas on a GPU for a power-of-two arity, else jax.
UPDATE_METHODS = ("auto", "native", "pallas", "jax")
# A sampler's one knob for both halves (``tree_kernel``): "jax" is the pure-JAX descent (the
# backend's prefix-sum choice) and update; the others name the same method for both.
KERNELS = TREE_KERNELS


def kernel_methods(kernel: str, arity: int = DEFAULT_ARITY, backend: str | None = None
                   ) -> tuple[str, str]:
    """``(prefix method, update method)`` for a sampler's ``tree_kernel`` on ``backend``
    (default: ``jax.default_backend()``), no "auto" left: a sampler resolves them once, when
    it is built, so its traced code never asks which backend it runs on."""
    if kernel not in KERNELS:
        raise ValueError(f"tree kernel must be one of {KERNELS}, got {kernel!r}")
    backend = backend or jax.default_backend()
    cpu = backend == "cpu"
    if kernel == "jax":
        return ("matmul" if cpu else "masked"), "jax"
    if kernel == "auto":
        if backend == "gpu" and arity & (arity - 1) == 0:
            return "pallas", "pallas"
        if cpu and native.available():
            return "native", "native"
        return ("matmul" if cpu else "masked"), "jax"
    return kernel, kernel


def _prefix_method(method: str, k: int) -> str:
    if method not in PREFIX_METHODS:
        raise ValueError(f"prefix method must be one of {PREFIX_METHODS}, got {method!r}")
    if method == "auto":
        if jax.default_backend() != "cpu":
            return "pallas" if _pallas_by_default(k) else "masked"
        return "native" if native.available() else "matmul"
    return method


def _inclusive_prefix(children: Array, method: str) -> Array:
    """Inclusive prefix sums of ``children`` [B, k] along the last axis."""
    k = children.shape[-1]
    if method == "matmul":
        # HIGHEST keeps float32 exact (no TF32 on GPU).
        upper = jnp.triu(jnp.ones((k, k), children.dtype))
        return jnp.matmul(children, upper, precision=jax.lax.Precision.HIGHEST)
    if method == "masked":
        lower = jnp.arange(k)[:, None] >= jnp.arange(k)[None, :]  # [i, j]: j <= i
        return jnp.sum(jnp.where(lower, children[:, None, :], 0), axis=-1)
    return jnp.cumsum(children, axis=-1)


def descend(tree: SumTree, u: Array, prefix: str = "auto") -> Array:
    """Leaf index [..., B] holding each point ``u`` [..., B] of ``[0, total)`` (half-open
    intervals). Leading axes are batches drawn from the same tree (with "pallas", one
    program per batch in one launch; otherwise one flat descent).

    At each level the chosen child is the first one with positive weight whose inclusive
    prefix sum exceeds ``u``; the explicit positivity mask (not rounding luck) is what makes
    zero-weight leaves unreachable. If rounding leaves no such child, the last positive one
    is taken. ``prefix`` picks how prefix sums are computed (see ``PREFIX_METHODS``).
    """
    k = arity(tree)
    method = _prefix_method(prefix, k)
    if u.ndim > 1:
        if method == "pallas":  # a grid of programs, each batch's walk in its own
            return jax.vmap(lambda x: descend(tree, x, prefix))(u)
        return descend(tree, u.reshape(-1), prefix).reshape(u.shape)
    if method == "native":
        return native.descend(tree.levels, u.astype(tree.levels[0].dtype))
    if method == "pallas":
        return gpu_tree.descend(tree.levels, u)
    child_ids = jnp.arange(k, dtype=jnp.int32)
    node = jnp.zeros(u.shape, jnp.int32)
    for level in tree.levels[1:]:  # unrolled: the depth is static and small
        children = level.reshape(-1, k)[node]  # [B, k]
        prefix_sums = _inclusive_prefix(children, method)
        positive = children > 0
        first = jnp.min(jnp.where(positive & (prefix_sums > u[:, None]), child_ids, k), axis=-1)
        last_positive = jnp.max(jnp.where(positive, child_ids, 0), axis=-1)
        j = jnp.where(first < k, first, last_positive)
        chosen = jnp.take_along_axis(children, j[:, None], axis=-1)[:, 0]
        left_mass = jnp.take_along_axis(prefix_sums, j[:, None], axis=-1)[:, 0] - chosen
        # Past the right edge stays past the right edge (u = the child's mass) all the way down.
        u = jnp.where(first < k, jnp.maximum(u - left_mass, 0), chosen)
        node = node * k + j
    return node


def sample(tree: SumTree, key: Array, batch_size: int, stratified: bool = False,
           prefix: str = "auto") -> Array:
    """Draw ``batch_size`` leaf indices [B] with probability leaf / total by batched descent.

    ``stratified`` splits ``[0, total)`` into B equal strata, one draw each (lower variance,
    fewer duplicates). A draw never lands on a zero-weight leaf while ``total > 0``; with
    ``total == 0`` the result is meaningless (callers handle that case, e.g. CUER's fallback).
    """
    return descend(tree, draw_points(tree, key, batch_size, stratified), prefix)


def set_then_sample(tree: SumTree, index: Array, value: Array, key: Array, batch_size: int,
                    stratified: bool = False, prefix: str = "auto", update: str = "auto"
                    ) -> tuple[SumTree, Array, Array, Array]:
    """``set_leaves(tree, index [B], value [B])`` then ``sample(tree', key, batch_size)`` from
    the new float tree. Returns (tree', indices int32 [D], their leaf values [D], total []).
    With both methods "pallas" (``auto`` on a GPU) it is one kernel (PER's priority write and
    the next draw: one launch per gradient step instead of two, and no gathers after)."""
    if not jnp.issubdtype(tree.levels[0].dtype, jnp.floating):
        raise ValueError(f"set_then_sample needs a float tree, got {tree.levels[0].dtype}")
    k = arity(tree)
    if _prefix_method(prefix, k) == "pallas" and _update_method(update, k) == "pallas":
        levels, indices, mass, tot = gpu_tree.set_then_descend(
            tree.levels, index, value, _fractions(key, batch_size, stratified))
        return SumTree(levels), indices, mass, tot
    tree = set_leaves(tree, index, value, update)
    indices = sample(tree, key, batch_size, stratified, prefix)
    return tree, indices, get(tree, indices), total(tree)


def draw_and_consume(tree: SumTree, words: Array, size: Array, prefix: str = "auto",
                     update: str = "auto") -> tuple[SumTree, Array, Array]:
    """G batches of CUER draws from an integer tree, each lowering its leaves before the next.

    Step ``t``: points ``points.below(*words[t], total)`` (``words`` uint32 [G, 2, B]),
    descent, then ``add_to_leaves(-1, floor=0)`` at the drawn leaves; with a zero total the
    points below ``size`` (int32 []) are the indices and nothing changes. Returns (tree,
    indices int32 [G, B], totals before each step int32 [G]). With both methods "pallas"
    (``auto`` on a GPU) all G steps run in one kernel; otherwise a scan of the same steps.
    """
    if tree.levels[0].dtype != jnp.int32:
        raise ValueError(f"draw_and_consume needs an int32 tree, got {tree.levels[0].dtype}")
    k = arity(tree)
    if _prefix_method(prefix, k) == "pallas" and _update_method(update, k) == "pallas":
        levels, indices, before = gpu_tree.draw_and_consume(tree.levels, words, size)
        return SumTree(levels), indices, before

    def step(tree: SumTree, step_words: Array):
        before = total(tree)
        point = points.below(step_words[0], step_words[1], jnp.where(before > 0, before, size))
        index = jnp.where(before > 0, descend(tree, point, prefix), point)
        return add_to_leaves(tree, index, -1, 0, update), (index, before)

    tree, (indices, before) = jax.lax.scan(step, tree, words)
    return tree, indices, before
