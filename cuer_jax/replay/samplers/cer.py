"""Combined experience replay (Zhang & Sutton 2017) on top of any sampler.

The last ``num_recent`` entries of the inner sampler's batch are replaced by the newest
``num_recent`` transitions (newest first), with importance weight 1. The inner sampler's
``on_sampled`` then sees the whole batch, so those uses count (CUER lowers their quota too).
"""

from __future__ import annotations

import jax.numpy as jnp

from cuer_jax.replay.base import (
    Array,
    ReplayConfigError,
    SampleBatch,
    Sampler,
    StepPlan,
    step_plan,
)


def cer(inner: Sampler, num_recent: int = 1) -> Sampler:
    """Wrap ``inner`` so every batch contains the newest ``num_recent`` transitions.

    Args:
        inner: the sampler whose batches get the newest transitions as their last entries.
        num_recent: how many of the batch's last entries are the newest transitions, in
            ``[1, inner.batch_size]``.
    """
    if not 1 <= num_recent <= inner.batch_size:
        raise ReplayConfigError(f"cer num_recent must be in [1, batch_size={inner.batch_size}], "
                                f"got {num_recent}")
    if not step_plan(inner).sequential:
        raise ReplayConfigError(f"cer over {inner.name!r} with its batches drawn ahead of their "
                                "TD errors (update_every='iteration') is not built: use "
                                "update_every='batch'")
    batch_size = inner.batch_size

    def newest(state) -> Array:
        """The newest ``num_recent`` slots [num_recent], newest first; before that many
        transitions exist, the oldest one repeated rather than empty slots."""
        slots = state.stats.num_added - 1 - jnp.arange(num_recent, dtype=jnp.int32)
        return jnp.maximum(slots, 0) % state.stats.capacity  # the lane's ring length

    def with_recent(slots: Array, batch: SampleBatch) -> SampleBatch:
        indices = batch.indices.at[batch_size - num_recent:].set(slots)
        weights = batch.weights.at[batch_size - num_recent:].set(1.0)
        return SampleBatch(indices, weights)

    def sample(state, key: Array) -> SampleBatch:
        return with_recent(newest(state), inner.sample(state, key))

    return inner._replace(sample=sample, name=f"{inner.name}+cer",
                          plan=with_recent_plan(step_plan(inner), newest, with_recent))


def with_recent_plan(plan: StepPlan, newest, with_recent) -> StepPlan | None:
    """CER's plan: the inner plan, each drawn batch given the newest slots before its update
    and its ``feed`` (no slot is added during an iteration's steps: the same slots for all of
    them; PER keeps its fused write-and-draw). A plan that draws and consumes all G batches
    at ``begin`` would not count the newest: CER then runs the default plan (None)."""
    if plan.draws_at_begin:
        return None

    def begin(state, keys):
        held, carry, inputs = plan.begin(state, keys)
        return held, (carry, newest(state)), inputs

    def draw(carry, step_input):
        return with_recent(carry[1], plan.draw(carry[0], step_input))

    def feed(carry, step_input, batch, td_error):
        inner_carry, record = plan.feed(carry[0], step_input, batch, td_error)
        return (inner_carry, carry[1]), record

    return StepPlan(begin, draw, feed, lambda held, carry, records: plan.end(held, carry[0],
                                                                              records))
