"""Combined experience replay (Zhang & Sutton 2017) on top of any sampler.

The last ``num_recent`` entries of the inner sampler's batch are replaced by the newest
``num_recent`` transitions (newest first), with importance weight 1. The inner sampler's
``on_sampled`` then sees the whole batch, so those uses count (CUER lowers their quota too).
"""

from __future__ import annotations

import jax.numpy as jnp

from cuer_jax.replay.base import Array, ReplayConfigError, SampleBatch, Sampler, step_plan


def cer(inner: Sampler, num_recent: int = 1) -> Sampler:
    """Wrap ``inner`` so every batch contains the newest ``num_recent`` transitions."""
    if not 1 <= num_recent <= inner.batch_size:
        raise ReplayConfigError(f"cer num_recent must be in [1, batch_size={inner.batch_size}], "
                                f"got {num_recent}")
    if not step_plan(inner).sequential:
        raise ReplayConfigError(f"cer over {inner.name!r} with its batches drawn ahead of their "
                                "TD errors (update_every='iteration') is not built: use "
                                "update_every='batch'")
    capacity, batch_size = inner.capacity, inner.batch_size

    def with_recent(state, batch: SampleBatch) -> SampleBatch:
        newest = state.stats.num_added - 1 - jnp.arange(num_recent, dtype=jnp.int32)
        # Before num_recent transitions exist, repeat the oldest one rather than read empty slots.
        newest = jnp.maximum(newest, 0) % capacity
        indices = batch.indices.at[batch_size - num_recent:].set(newest)
        weights = batch.weights.at[batch_size - num_recent:].set(1.0)
        return SampleBatch(indices, weights)

    def sample(state, key: Array) -> SampleBatch:
        return with_recent(state, inner.sample(state, key))

    # The inner sampler consumes the whole batch, the newest included, one batch at a time
    # (the default plan): the inner plan's fused kernels do not know about the newest.
    return inner._replace(sample=sample, name=f"{inner.name}+cer", plan=None)
