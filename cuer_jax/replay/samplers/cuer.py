"""Corrected Uniform Experience Replay (CUER) as exact integer quotas.

Reading of the thesis (arXiv 2406.09030, "Corrected Uniform Experience Replay for Off-Policy
Continuous Deep Reinforcement Learning Algorithms"; Eq. 3.2-3.5, Algorithm 1) in raw units: a
new transition arrives with quota ``K`` (Eq. 3.2: the initial priority is the batch size,
``P = B / total``); each draw lowers its quota by one
(Eq. 3.3: ``P' = (P * total - 1) / total``); the draw probability is quota / total (Eq. 3.4).
Algorithm 1's "max(P) + eps" is the same rule, since no quota ever exceeds ``K``. Default
``K = B * G / E`` (batch x gradient steps per iteration / envs), so the quota added per
iteration equals the quota consumed and every transition gets about ``K`` uses in its life. A
slot drawn twice in one batch loses two; quotas clamp at 0; with a zero total the batch is
uniform. No importance weights. The int32 tree makes all of this exact.

``update_every``: when a batch's draws lower the quotas. "batch" (the thesis's rule): after
each batch, before the next is drawn; an iteration's G batches are a chain of G dependent
(draw, consume) steps. "iteration": the G batches of an iteration are all drawn from the
quotas at its start, then every drawn slot loses its count over all of them (clamped at 0),
as a replay buffer that samples ``[G, B]`` at once does (brax's SAC). With G = 1 the two are
the same. With G > 1 a slot's probability within an iteration ignores its own earlier draws
in it: with the default K each iteration consumes about 1/(mean age in iterations) of the
total, so a slot's quota moves by a few units of K within one. On a GPU it turns G serial
steps into one parallel descent and one update (BENCHMARKS.md, "Training iteration").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from cuer_jax import registry
from cuer_jax.replay import points, sumtree
from cuer_jax.replay import stats as slot_stats
from cuer_jax.replay.base import (
    UPDATE_EVERY,
    Array,
    ReplayConfigError,
    ReplaySizes,
    SampleBatch,
    Sampler,
    TreeSamplerConfig,
    drawn_ahead,
    scan_ahead,
    validate_sizes,
)

INT32_MAX = 2**31 - 1


class CUERHyper(NamedTuple):
    """CUER's numeric setting, traced: a swept run (``cuer_jax.sweep``) gives each lane its
    own."""

    initial_quota: Array  # int32 [] K, the quota a new transition gets


class CUERState(NamedTuple):
    tree: sumtree.SumTree  # int32 quotas
    quota_added: Array  # int32 [] K * transitions added (wraps past 2**31; compare mod 2**32)
    quota_consumed: Array  # int32 [] quota removed by draws (after the clamp at 0)
    quota_evicted: Array  # int32 [] quota still held by transitions when overwritten
    fallback_batches: Array  # int32 [] batches drawn uniformly because the total was 0
    stats: slot_stats.SlotStats
    hyper: CUERHyper


def default_quota(batch_size: int, grad_steps: int = 1, num_envs: int = 1) -> int:
    """``ceil(B * G / E)``: rounding up keeps the total from draining when E does not divide."""
    return max(1, math.ceil(batch_size * grad_steps / num_envs))


def check_sizes(capacity: int, batch_size: int, quota: int, stratified: bool) -> None:
    """Refuse sizes the int32 tree cannot hold: the quota total ``capacity x quota`` past
    int32, a stratified draw of ``batch_size >= sumtree.STRATIFIED_INT_MAX_BATCH``."""
    if stratified and batch_size >= sumtree.STRATIFIED_INT_MAX_BATCH:
        raise ReplayConfigError(f"stratified CUER draws need batch_size < "
                                f"{sumtree.STRATIFIED_INT_MAX_BATCH}, got {batch_size}: lower "
                                "batch_size or set stratified=false")
    if not isinstance(quota, int) or quota < 1:
        raise ReplayConfigError(f"initial_quota must be an integer >= 1, got {quota!r}")
    if capacity * quota > INT32_MAX:
        raise ReplayConfigError(
            f"capacity x initial_quota = {capacity} x {quota} = {capacity * quota} can overflow "
            f"the int32 quota total (max {INT32_MAX}): lower initial_quota (or batch_size) or "
            f"capacity to at most {INT32_MAX // quota}")


def cuer(capacity: int, batch_size: int, initial_quota: int | None = None, grad_steps: int = 1,
         num_envs: int = 1, stratified: bool = False, arity: int = sumtree.DEFAULT_ARITY,
         hist_bins: int = 4096, tree_kernel: str = "auto", update_every: str = "batch"
         ) -> Sampler:
    """CUER over an int32 sum-tree.

    Args:
        capacity: M, the buffer's slots.
        batch_size: B, slots per batch.
        initial_quota: K, a new transition's quota; None means ``default_quota(B, G, E)``.
        grad_steps: G, batches per iteration (for the default K).
        num_envs: E, transitions added per iteration (for the default K).
        stratified: one draw in each of B equal strata of the total (needs
            ``batch_size < sumtree.STRATIFIED_INT_MAX_BATCH``).
        arity: the sum-tree's fan-out.
        hist_bins: bins of the per-slot lifetime-use histogram (``stats.init``).
        tree_kernel: how the tree is read and written (``sumtree.KERNELS``).
        update_every: "batch" or "iteration" (module docstring).
    """
    validate_sizes(capacity, batch_size)
    if update_every not in UPDATE_EVERY:
        raise ReplayConfigError(f"update_every must be one of {UPDATE_EVERY}, got "
                                f"{update_every!r}")
    if tree_kernel not in sumtree.KERNELS:
        raise ReplayConfigError(f"tree_kernel must be one of {sumtree.KERNELS}, got "
                                f"{tree_kernel!r}")
    if grad_steps < 1 or num_envs < 1:
        raise ReplayConfigError(f"grad_steps and num_envs must be >= 1, got {grad_steps}, "
                                f"{num_envs}")
    quota = default_quota(batch_size, grad_steps, num_envs) if initial_quota is None \
        else initial_quota
    check_sizes(capacity, batch_size, quota, stratified)

    # Kernels chosen now, for the default backend (traced code never asks).
    prefix, update = sumtree.kernel_methods(tree_kernel, arity)

    def init() -> CUERState:
        zero = jnp.zeros((), jnp.int32)
        return CUERState(sumtree.init(capacity, jnp.int32, arity), zero, zero, zero, zero,
                         slot_stats.init(capacity, hist_bins),
                         CUERHyper(jnp.asarray(quota, jnp.int32)))

    def on_add(state: CUERState, slots: Array) -> CUERState:
        quota = state.hyper.initial_quota
        index, real = slot_stats.scatter_slots(slots)  # in-place leaf update for E = 1
        left = sumtree.get(state.tree, index) * real  # quota still held by the overwritten slots
        # A delta from what was just read (slots are distinct): exact in int32, and the data
        # dependency lets XLA update the leaves in place.
        tree = sumtree.add_to_leaves(state.tree, index, (quota - left) * real, floor=None,
                                     method=update)
        evicted = left.sum()
        return state._replace(
            tree=tree,
            quota_added=state.quota_added + quota * slots.shape[0],
            quota_evicted=state.quota_evicted + evicted,
            stats=slot_stats.on_add(state.stats, slots))

    def draw_points(state: CUERState, key: Array) -> tuple[Array, Array]:
        """(points [B] to descend while the total is positive, the slots [B] to take when it
        is zero)."""
        total = sumtree.total(state.tree)
        size = jnp.maximum(slot_stats.size(state.stats), 1)
        if stratified:
            tree_key, uniform_key = jax.random.split(key)
            return (sumtree.draw_points(state.tree, tree_key, batch_size, stratified=True),
                    jax.random.randint(uniform_key, (batch_size,), 0, size, jnp.int32))
        # One exact draw serves both cases (under jit both sides of the `where` run): units
        # of quota while the total is positive, filled slots once it is zero. The same
        # mapping of random words as sample_ahead's kernel (points.below).
        words = points.draw_words(key, (batch_size,))
        point = points.below(words[0], words[1], jnp.where(total > 0, total, size))
        return point, point

    def sample(state: CUERState, key: Array) -> SampleBatch:
        point, fallback = draw_points(state, key)
        drawn = sumtree.descend(state.tree, point, prefix)
        indices = jnp.where(sumtree.total(state.tree) > 0, drawn, fallback)
        return SampleBatch(indices, jnp.ones((batch_size,), jnp.float32))

    def on_sampled(state: CUERState, indices: Array, td_error: Array) -> CUERState:
        del td_error  # CUER's quotas do not depend on the data
        before = sumtree.total(state.tree)
        # A Python -1: the GPU kernel compiles it in instead of reading a [B] operand.
        tree = sumtree.add_to_leaves(state.tree, indices, -1, floor=0,
                                     method=update)
        return state._replace(
            tree=tree,
            quota_consumed=state.quota_consumed + (before - sumtree.total(tree)),
            fallback_batches=state.fallback_batches + (before == 0).astype(jnp.int32),
            stats=slot_stats.on_sampled(state.stats, indices))

    def sample_ahead(state: CUERState, keys: Array) -> tuple[CUERState, SampleBatch]:
        """``G = keys.shape[0]`` batches, each as ``sample`` then ``on_sampled`` would draw
        and consume it (the quotas ignore TD errors); on a GPU one kernel for all of them."""
        if stratified:
            return scan_ahead(sample, on_sampled)(state, keys)
        before_all = sumtree.total(state.tree)
        words = jax.vmap(lambda k: points.draw_words(k, (batch_size,)))(keys)
        tree, indices, before = sumtree.draw_and_consume(
            state.tree, words, jnp.maximum(slot_stats.size(state.stats), 1), prefix, update)
        state = state._replace(
            tree=tree,
            quota_consumed=state.quota_consumed + (before_all - sumtree.total(tree)),
            fallback_batches=state.fallback_batches + (before == 0).sum(dtype=jnp.int32),
            stats=slot_stats.on_sampled_many(state.stats, indices))
        return state, SampleBatch(indices, jnp.ones(indices.shape, jnp.float32))

    def sample_from_start(state: CUERState, keys: Array) -> tuple[CUERState, SampleBatch]:
        """``update_every="iteration"``: ``G = keys.shape[0]`` batches ``sample(keys[t])`` of
        the same state, then one consume of all of them (a slot drawn m times loses m)."""
        point, fallback = jax.vmap(draw_points, in_axes=(None, 0))(state, keys)  # [G, B]
        before = sumtree.total(state.tree)
        indices = jnp.where(before > 0, sumtree.descend(state.tree, point, prefix), fallback)
        # Above sumtree.PALLAS_MAX_UPDATE entries even "pallas" writes with XLA's scatter.
        tree = sumtree.add_to_leaves(state.tree, indices.reshape(-1), -1, floor=0,
                                     method=update)
        state = state._replace(
            tree=tree,
            quota_consumed=state.quota_consumed + (before - sumtree.total(tree)),
            fallback_batches=state.fallback_batches
            + (before == 0).astype(jnp.int32) * keys.shape[0],
            stats=slot_stats.on_sampled_many(state.stats, indices))
        return state, SampleBatch(indices, jnp.ones(indices.shape, jnp.float32))

    def diagnostics(state: CUERState) -> dict[str, Array]:
        tot = sumtree.total(state.tree)
        leaf_sum = sumtree.leaves(state.tree).sum()
        return {
            **slot_stats.diagnostics(state.stats),
            "tree_total": tot,
            "root_error": jnp.abs(tot - leaf_sum).astype(jnp.float32),
            "expected_sample_age": tot.astype(jnp.float32) * num_envs / (batch_size * grad_steps),
            "fallback_batches": state.fallback_batches,
        }

    # The quotas ignore TD errors, so an iteration's G batches are all drawn (and consumed)
    # before its updates: on a GPU one kernel for the G draws.
    plan = (drawn_ahead(sample_from_start, sequential=False) if update_every == "iteration"
            else drawn_ahead(sample_ahead))
    return Sampler(init, on_add, sample, on_sampled, diagnostics, batch_size, capacity, "cuer",
                   plan)


@dataclass
class CUERConfig(TreeSamplerConfig):
    name: str = "cuer"
    initial_quota: int | None = None  # CUER: quota K; None = batch_size * grad_steps / num_envs
    stratified: bool = False  # plain draws, as the thesis's code
    # Keys a swept run may vary per lane (sweep.sampler.KEY=[...]): fields of CUERHyper.
    sweepable: ClassVar[tuple[str, ...]] = ("initial_quota",)

    def validate(self, batch_size: int) -> None:
        super().validate(batch_size)
        if self.initial_quota is not None and self.initial_quota < 1:
            raise ReplayConfigError(f"sampler.initial_quota must be >= 1, got "
                                    f"{self.initial_quota}")

    def check_sizes(self, sizes: ReplaySizes) -> None:
        quota = (default_quota(sizes.batch_size, sizes.grad_steps, sizes.num_envs)
                 if self.initial_quota is None else self.initial_quota)
        check_sizes(sizes.capacity, sizes.batch_size, quota, self.stratified)


def build(config: CUERConfig, sizes: ReplaySizes) -> Sampler:
    return cuer(sizes.capacity, sizes.batch_size, initial_quota=config.initial_quota,
                grad_steps=sizes.grad_steps, num_envs=sizes.num_envs,
                stratified=config.stratified, arity=config.arity,
                tree_kernel=config.tree_kernel, update_every=config.update_every)


registry.register_sampler("cuer", CUERConfig, build)
