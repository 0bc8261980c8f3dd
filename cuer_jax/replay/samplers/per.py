"""Prioritised experience replay (Schaul et al. 2016), as used with TD3 in the LAP/PAL code.

Priority of a transition: ``(|delta| + eps) ** alpha`` with ``delta`` the larger absolute TD
error of the twin critics. New transitions get the running maximum priority. Importance
weights ``(N * P(i)) ** -beta`` are normalised by the batch maximum (so they are <= 1), with
``beta`` annealed linearly from ``beta_start`` to 1 over ``beta_steps`` sampled batches.
NaN/inf TD errors never enter the tree: eager calls raise at once; under jit the leaf keeps
its old priority and ``nonfinite_priorities`` counts them (see ``raise_if_unhealthy``).

``update_every``: "batch" (the paper's rule) writes each batch's priorities before the next
batch is drawn. "iteration" draws all G batches of an iteration from the priorities at its
start (their weights from those, beta advancing per batch as before) and writes the G
batches' priorities once after the G updates, in step order (a slot drawn in several steps
keeps its last step's priority), as distributed PER (Ape-X) writes priorities late. A slot
drawn in step 1 keeps its old priority until the iteration ends, so with G > 1 a high-
priority slot can be drawn again within the iteration before its TD error has been seen.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cuer_jax import registry
from cuer_jax.replay import stats as slot_stats
from cuer_jax.replay import sumtree
from cuer_jax.replay.base import (
    UPDATE_EVERY,
    Array,
    NonFinitePriorityError,
    ReplayConfigError,
    ReplaySizes,
    SampleBatch,
    Sampler,
    StepPlan,
    TreeSamplerConfig,
    drawn_ahead,
    is_concrete,
    validate_sizes,
)


class PERHyper(NamedTuple):
    """PER's numeric settings, traced: a swept run (``cuer_jax.sweep``) gives each lane its
    own."""

    alpha: Array  # float32 [] priority exponent
    eps: Array  # float32 [] added to |TD error|
    beta_start: Array  # float32 [] importance exponent at the first batch


class PERState(NamedTuple):
    tree: sumtree.SumTree  # float32 priorities
    max_priority: Array  # float32 [] running max, given to new transitions
    num_batches: Array  # int32 [] sampled batches so far (drives the beta schedule)
    nonfinite: Array  # int32 [] NaN/inf TD errors received (never written to the tree)
    stats: slot_stats.SlotStats
    hyper: PERHyper


def beta_at(num_batches: Array, beta_start: Array | float, beta_steps: int) -> Array:
    """Linear beta schedule: ``beta_start`` at 0 batches, 1.0 from ``beta_steps`` on."""
    frac = jnp.minimum(num_batches.astype(jnp.float32) / float(beta_steps), 1.0)
    return beta_start + (1.0 - beta_start) * frac


def per(capacity: int, batch_size: int, alpha: float = 0.6, eps: float = 1e-6,
        beta_start: float = 0.4, beta_steps: int = 1_000_000, stratified: bool = True,
        arity: int = sumtree.DEFAULT_ARITY, hist_bins: int = 4096,
        tree_kernel: str = "auto", update_every: str = "batch") -> Sampler:
    """PER over a float32 sum-tree.

    Args:
        capacity: M, the buffer's slots.
        batch_size: B, slots per batch.
        alpha: priority exponent, ``(|delta| + eps) ** alpha``.
        eps: added to ``|delta|`` so no transition's priority is 0.
        beta_start: the importance-weight exponent at the first batch.
        beta_steps: batches over which beta reaches 1.
        stratified: one draw in each of B equal strata of the total (the LAP/PAL code's).
        arity: the sum-tree's fan-out.
        hist_bins: bins of the per-slot lifetime-use histogram (``stats.init``).
        tree_kernel: how the tree is read and written (``sumtree.KERNELS``).
        update_every: "batch" or "iteration" (module docstring).
    """
    validate_sizes(capacity, batch_size)
    if update_every not in UPDATE_EVERY:
        raise ReplayConfigError(f"update_every must be 'batch' or 'iteration', got "
                                f"{update_every!r}")
    if tree_kernel not in sumtree.KERNELS:
        raise ReplayConfigError(f"tree_kernel must be one of {sumtree.KERNELS}, got "
                                f"{tree_kernel!r}")
    if not alpha >= 0:
        raise ReplayConfigError(f"alpha must be >= 0, got {alpha}")
    if not eps > 0:
        raise ReplayConfigError(f"eps must be > 0 (it keeps every priority positive), got {eps}")
    if not 0.0 <= beta_start <= 1.0:
        raise ReplayConfigError(f"beta_start must be in [0, 1], got {beta_start}")
    if beta_steps < 1:
        raise ReplayConfigError(f"beta_steps must be >= 1, got {beta_steps}")

    # Kernels chosen now, for the default backend (traced code never asks).
    prefix, update = sumtree.kernel_methods(tree_kernel, arity)

    def init() -> PERState:
        return PERState(sumtree.init(capacity, jnp.float32, arity), jnp.ones((), jnp.float32),
                        jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32),
                        slot_stats.init(capacity, hist_bins),
                        PERHyper(*(jnp.asarray(v, jnp.float32)
                                   for v in (alpha, eps, beta_start))))

    def on_add(state: PERState, slots: Array) -> PERState:
        value = jnp.broadcast_to(state.max_priority, slots.shape)
        return state._replace(tree=sumtree.set_leaves(state.tree, slots, value, update),
                              stats=slot_stats.on_add(state.stats, slots))

    def weights(state: PERState, mass: Array, tot: Array, batches_before: Array | None = None
                ) -> Array:
        """Importance weights [D] of draws whose leaves hold ``mass`` [D] of ``tot``; beta of
        ``batches_before`` sampled batches (None: the state's count)."""
        prob = mass / tot
        n = slot_stats.size(state.stats).astype(jnp.float32)
        count = state.num_batches if batches_before is None else batches_before
        beta = beta_at(count, state.hyper.beta_start, beta_steps)
        # log-space keeps (N P)^-beta finite for tiny P; normalising by the max gives <= 1.
        log_w = -beta * jnp.log(jnp.maximum(n * prob, 1e-30))
        return jnp.exp(log_w - log_w.max())

    def sample(state: PERState, key: Array) -> SampleBatch:
        indices = sumtree.sample(state.tree, key, batch_size, stratified, prefix)
        return SampleBatch(indices, weights(state, sumtree.get(state.tree, indices),
                                            sumtree.total(state.tree)))

    def raw_priorities(state: PERState, td_error: Array) -> tuple[Array, Array]:
        """((|delta| + eps) ** alpha, finite), both shaped like ``td_error``."""
        finite = jnp.isfinite(td_error)
        h = state.hyper
        return (jnp.abs(jnp.where(finite, td_error, 0.0)) + h.eps) ** h.alpha, finite

    def priorities(state: PERState, indices: Array, td_error: Array) -> Array:
        """The priorities [B] to write for the batch's TD errors."""
        if is_concrete(td_error) and not np.all(np.isfinite(np.asarray(td_error))):
            raise NonFinitePriorityError(
                "PER received NaN/inf TD errors: the critic diverged; lower the learning rate "
                "or check rewards/observations")
        priority, finite = raw_priorities(state, td_error)
        # Non-finite entries rewrite the leaf's current value: the tree never sees NaN.
        return jnp.where(finite, priority, sumtree.get(state.tree, indices))

    def on_sampled(state: PERState, indices: Array, td_error: Array) -> PERState:
        priority = priorities(state, indices, td_error)
        tree = sumtree.set_leaves(state.tree, indices, priority, update)
        state = state._replace(tree=tree, num_batches=state.num_batches + 1)
        return record_sampled(state, indices[None], td_error[None])

    def update_then_sample(state: PERState, indices: Array, td_error: Array, key: Array
                           ) -> tuple[PERState, SampleBatch]:
        """The part of ``on_sampled`` the next draw needs (the priorities, the beta
        schedule's count), then ``sample(key)``; on a GPU the priority write and the draw
        are one kernel (``sumtree.set_then_sample``). ``record_sampled`` does the rest."""
        priority = priorities(state, indices, td_error)
        tree, drawn, mass, tot = sumtree.set_then_sample(
            state.tree, indices, priority, key, batch_size, stratified, prefix, update)
        state = state._replace(tree=tree, num_batches=state.num_batches + 1)
        return state, SampleBatch(drawn, weights(state, mass, tot))

    def record_sampled(state: PERState, indices: Array, td_error: Array) -> PERState:
        """The rest of G ``on_sampled`` calls, for batches ``indices`` [G, B] and their TD
        errors [G, B]: use counts and ages, the running max priority, the NaN/inf count.
        (A NaN entry's leaf kept a value already <= the running max, so the max over the
        finite priorities alone is the same.)"""
        priority, finite = raw_priorities(state, td_error)
        top = jnp.where(finite, priority, 0.0).max()
        return state._replace(
            max_priority=jnp.maximum(state.max_priority, top),
            nonfinite=state.nonfinite + jnp.sum(~finite).astype(jnp.int32),
            stats=slot_stats.on_sampled_many(state.stats, indices),
        )

    def sample_from_start(state: PERState, keys: Array) -> tuple[PERState, SampleBatch]:
        """``update_every="iteration"``: ``G = keys.shape[0]`` batches ``sample(keys[t])`` of
        the same tree (batch t's beta that of ``num_batches + t``); the priorities come with
        ``write_priorities`` after the G updates."""
        g = keys.shape[0]
        point = jax.vmap(lambda k: sumtree.draw_points(state.tree, k, batch_size, stratified))(
            keys)  # [G, B]
        indices = sumtree.descend(state.tree, point, prefix)
        counts = state.num_batches + jnp.arange(g, dtype=jnp.int32)
        w = jax.vmap(lambda m, c: weights(state, m, sumtree.total(state.tree), c))(
            sumtree.get(state.tree, indices), counts)
        return state._replace(num_batches=state.num_batches + g), SampleBatch(indices, w)

    def write_priorities(state: PERState, indices: Array, td_error: Array) -> PERState:
        """G batches' priorities (``indices``, ``td_error`` [G, B]) written as G
        ``on_sampled`` calls in step order would leave them (per slot the largest finite
        priority of the last step with one; a slot with only NaN/inf entries keeps its
        leaf), then ``record_sampled``."""
        g = indices.shape[0]
        step = jnp.broadcast_to(jnp.arange(g, dtype=jnp.int32)[:, None], indices.shape)
        flat, step, td = indices.reshape(-1), step.reshape(-1), td_error.reshape(-1)
        priority = priorities(state, flat, td)  # NaN entries: the leaf's current value
        finite = jnp.isfinite(td)
        last = jnp.full((capacity,), -1, jnp.int32).at[flat].max(
            jnp.where(finite, step, -1), mode="promise_in_bounds")[flat]
        # Entries other than the last finite step's lose under the write's max rule.
        value = jnp.where(jnp.where(finite, step == last, last < 0), priority, -jnp.inf)
        tree = sumtree.set_leaves(state.tree, flat, value, update)
        return record_sampled(state._replace(tree=tree), indices, td_error)

    def diagnostics(state: PERState) -> dict[str, Array]:
        leaf_sum = sumtree.leaves(state.tree).sum()
        tot = sumtree.total(state.tree)
        return {
            **slot_stats.diagnostics(state.stats),
            "tree_total": tot,
            "root_error": jnp.abs(tot - leaf_sum) / jnp.maximum(leaf_sum, 1e-30),
            "max_priority": state.max_priority,
            "beta": beta_at(state.num_batches, state.hyper.beta_start, beta_steps),
            "nonfinite_priorities": state.nonfinite,
        }

    def fused_plan() -> StepPlan:
        """Each step's batch drawn at the end of the step before, by ``update_then_sample``
        (on a GPU the priority write and the next draw are one kernel); the rest of the G
        ``on_sampled`` calls (``record_sampled``) once after the last step."""
        def begin(state, keys):
            # Step t draws step t + 1's batch with its key; the last step's draw (with a key
            # of its own) is discarded, so every step runs the same fused call.
            next_keys = jnp.concatenate([keys[1:], jax.random.fold_in(keys[-1], 1)[None]])
            return None, (state, sample(state, keys[0])), next_keys

        def feed(carry, next_key, batch, td_error):
            carry = update_then_sample(carry[0], batch.indices, td_error, next_key)
            return carry, (batch.indices, td_error)

        return StepPlan(begin=begin, draw=lambda carry, key: carry[1], feed=feed,
                        end=lambda held, carry, records: record_sampled(carry[0], *records))

    # "iteration": the G batches drawn from the tree at the iteration's start, their
    # priorities written after the G updates.
    plan = (drawn_ahead(sample_from_start, write=write_priorities, sequential=False)
            if update_every == "iteration" else fused_plan())
    return Sampler(init, on_add, sample, on_sampled, diagnostics, batch_size, capacity, "per",
                   plan)


@dataclass
class PERConfig(TreeSamplerConfig):
    name: str = "per"
    alpha: float = 0.6  # PER: priority exponent
    eps: float = 1e-6  # PER: added to |TD error|
    beta_start: float = 0.4  # PER: importance exponent, annealed to 1 over training
    stratified: bool = True  # one draw per stratum, as the LAP/PAL code
    # Keys a swept run may vary per lane (sweep.sampler.KEY=[...]): fields of PERHyper.
    sweepable: ClassVar[tuple[str, ...]] = ("alpha", "eps", "beta_start")

    def validate(self, batch_size: int) -> None:
        super().validate(batch_size)
        if not self.alpha >= 0:
            raise ReplayConfigError(f"sampler.alpha must be >= 0, got {self.alpha}")
        if not self.eps > 0:
            raise ReplayConfigError(f"sampler.eps must be > 0 (it keeps every priority "
                                    f"positive), got {self.eps}")
        if not 0.0 <= self.beta_start <= 1.0:
            raise ReplayConfigError(f"sampler.beta_start must be in [0, 1], got "
                                    f"{self.beta_start}")


def build(config: PERConfig, sizes: ReplaySizes) -> Sampler:
    return per(sizes.capacity, sizes.batch_size, alpha=config.alpha, eps=config.eps,
               beta_start=config.beta_start, beta_steps=max(1, sizes.total_grad_steps),
               stratified=config.stratified, arity=config.arity,
               tree_kernel=config.tree_kernel, update_every=config.update_every)


registry.register_sampler("per", PERConfig, build)
