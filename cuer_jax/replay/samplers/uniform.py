"""Uniform replay: every stored transition equally likely; no tree needed."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cuer_jax import registry
from cuer_jax.replay import stats as slot_stats
from cuer_jax.replay.base import (
    Array,
    ReplayConfigError,
    ReplaySizes,
    SampleBatch,
    Sampler,
    SamplerConfig,
    drawn_ahead,
    validate_sizes,
)


class UniformState(NamedTuple):
    stats: slot_stats.SlotStats


def uniform(capacity: int, batch_size: int, hist_bins: int = 4096) -> Sampler:
    """Draw B slots uniformly (with replacement) from the filled part of the buffer.

    Args:
        capacity: M, the buffer's slots.
        batch_size: B, slots per batch.
        hist_bins: bins of the per-slot lifetime-use histogram (``stats.init``).
    """
    validate_sizes(capacity, batch_size)

    def init() -> UniformState:
        return UniformState(slot_stats.init(capacity, hist_bins))

    def on_add(state: UniformState, slots: Array) -> UniformState:
        return UniformState(slot_stats.on_add(state.stats, slots))

    def sample(state: UniformState, key: Array) -> SampleBatch:
        size = jnp.maximum(slot_stats.size(state.stats), 1)
        indices = jax.random.randint(key, (batch_size,), 0, size, jnp.int32)
        return SampleBatch(indices, jnp.ones((batch_size,), jnp.float32))

    def on_sampled(state: UniformState, indices: Array, td_error: Array) -> UniformState:
        del td_error
        return UniformState(slot_stats.on_sampled(state.stats, indices))

    def sample_ahead(state: UniformState, keys: Array) -> tuple[UniformState, SampleBatch]:
        """``G = keys.shape[0]`` batches at once (the same draws as G calls of ``sample``)."""
        batches = jax.vmap(sample, in_axes=(None, 0))(state, keys)
        return UniformState(slot_stats.on_sampled_many(state.stats, batches.indices)), batches

    def diagnostics(state: UniformState) -> dict[str, Array]:
        return slot_stats.diagnostics(state.stats)

    # The G batches of an iteration do not depend on each other: all drawn before the updates.
    return Sampler(init, on_add, sample, on_sampled, diagnostics, batch_size, capacity, "uniform",
                   drawn_ahead(sample_ahead))


@dataclass
class UniformConfig(SamplerConfig):
    name: str = "uniform"

    def validate(self, batch_size: int) -> None:
        super().validate(batch_size)
        if self.update_every != "batch":
            raise ReplayConfigError(
                f"sampler.update_every={self.update_every} is a PER / CUER setting; "
                f"sampler.name is {self.name}: drop it or pick per or cuer")


def build(config: UniformConfig, sizes: ReplaySizes) -> Sampler:
    return uniform(sizes.capacity, sizes.batch_size)


registry.register_sampler("uniform", UniformConfig, build)
