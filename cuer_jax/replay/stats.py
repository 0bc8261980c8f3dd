"""Per-slot counters every sampler keeps: use counts, insertion steps, lifetime fairness, age.

The clock is the number of transitions ever added, so a slot's age is in env transitions.
Completed lifetime use counts (the count of a transition when it is overwritten) go into a
fixed histogram; the last bin collects counts >= ``hist_bins - 1`` (reported as overflow).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

Array = jax.Array


class SlotStats(NamedTuple):
    use_count: Array  # int32 [M] draws of the transition now in each slot
    insert_step: Array  # int32 [M] clock value when the slot was written, -1 if never
    num_added: Array  # int32 [] transitions ever added (the clock)
    lifetime_hist: Array  # int32 [H] histogram of completed lifetime use counts
    age_sum: Array  # float32 [] sum over sampled batches of the batch-mean age (window)
    age_batches: Array  # int32 [] batches in the window
    # int32 [] the ring's length: slots [0, capacity) fill before it wraps. The allocated
    # length (use_count's) unless a swept run gives this lane a smaller buffer.
    capacity: Array


def init(capacity: int, hist_bins: int = 4096) -> SlotStats:
    return SlotStats(
        use_count=jnp.zeros((capacity,), jnp.int32),
        insert_step=jnp.full((capacity,), -1, jnp.int32),
        num_added=jnp.zeros((), jnp.int32),
        lifetime_hist=jnp.zeros((hist_bins,), jnp.int32),
        age_sum=jnp.zeros((), jnp.float32),
        age_batches=jnp.zeros((), jnp.int32),
        capacity=jnp.asarray(capacity, jnp.int32),
    )


def size(stats: SlotStats) -> Array:
    """Filled slots, int32 [] (ring semantics: slots fill in order before wrapping)."""
    return jnp.minimum(stats.num_added, stats.capacity)


def scatter_slots(slots: Array) -> tuple[Array, Array]:
    """(index [E'], real [E']) to read and write ``slots`` [E] with: ``real`` is 1 for a true
    slot and 0 for padding, and every delta written must be multiplied by it.

    A single slot becomes two (the slot twice, the copy weighted 0): XLA compiles one-element
    gathers and scatters as dynamic slices and then can no longer order the reads before the
    in-place writes, so it copied the [M] arrays (use counts, insert steps, CUER's leaves)
    twice per iteration. Two elements keep them gathers/scatters, updated in place.
    """
    if slots.shape[0] == 1:
        return jnp.concatenate([slots, slots]), jnp.array([1, 0], jnp.int32)
    return slots, jnp.ones(slots.shape, jnp.int32)


def on_add(stats: SlotStats, slots: Array) -> SlotStats:
    """Record the overwrite of ``slots`` [E] (distinct): close their lifetimes, restart counts."""
    num_new = slots.shape[0]
    slots, real = scatter_slots(slots)
    hist_bins = stats.lifetime_hist.shape[0]
    was_filled = stats.insert_step[slots] >= 0
    closed = jnp.minimum(stats.use_count[slots], hist_bins - 1)  # slots are distinct
    hist = stats.lifetime_hist.at[closed].add(was_filled.astype(jnp.int32) * real,
                                              mode="promise_in_bounds")
    step = stats.num_added + jnp.arange(slots.shape[0], dtype=jnp.int32) * real
    # Written as deltas from the values just read: the data dependency orders the write after
    # the read, so XLA updates in place instead of copying the [M] arrays every call.
    old_count, old_step = stats.use_count[slots], stats.insert_step[slots]
    return stats._replace(
        use_count=stats.use_count.at[slots].add(-old_count * real, mode="promise_in_bounds"),
        insert_step=stats.insert_step.at[slots].add((step - old_step) * real,
                                                    mode="promise_in_bounds"),
        num_added=stats.num_added + num_new,
        lifetime_hist=hist,
    )


def on_sampled(stats: SlotStats, indices: Array) -> SlotStats:
    """Count one use per occurrence of each index in ``indices`` [B]; accumulate mean age."""
    age = (stats.num_added - 1 - stats.insert_step[indices]).astype(jnp.float32)
    return stats._replace(
        use_count=stats.use_count.at[indices].add(1, mode="promise_in_bounds"),
        age_sum=stats.age_sum + age.mean(),
        age_batches=stats.age_batches + 1,
    )


def on_sampled_many(stats: SlotStats, indices: Array) -> SlotStats:
    """``on_sampled`` for G batches ``indices`` [G, B] at once (no slot is added in between,
    so the ages are those of G separate calls; their sum may round differently)."""
    age = (stats.num_added - 1 - stats.insert_step[indices]).astype(jnp.float32)
    return stats._replace(
        use_count=stats.use_count.at[indices.reshape(-1)].add(1, mode="promise_in_bounds"),
        age_sum=stats.age_sum + age.mean(axis=-1).sum(),
        age_batches=stats.age_batches + indices.shape[0],
    )


def reset_window(state):
    """Start a new mean-age window; takes any sampler state (or a bare ``SlotStats``)."""
    if not isinstance(state, SlotStats):
        return state._replace(stats=reset_window(state.stats))
    return state._replace(age_sum=jnp.zeros_like(state.age_sum),
                          age_batches=jnp.zeros_like(state.age_batches))


def lifetime_moments(hist: Array) -> tuple[Array, Array, Array]:
    """(count, coefficient of variation, Gini) of the counts summarised by ``hist`` [H]."""
    h = hist.astype(jnp.float32)
    values = jnp.arange(hist.shape[0], dtype=jnp.float32)
    n = h.sum()
    s = (h * values).sum()
    mean = s / jnp.maximum(n, 1.0)
    var = (h * (values - mean) ** 2).sum() / jnp.maximum(n, 1.0)
    cv = jnp.sqrt(var) / jnp.maximum(mean, 1e-12)
    # Gini = sum_ij |x_i - x_j| / (2 n^2 mean); pairs below c add h_c * (c * N_<c - S_<c).
    n_below = jnp.cumsum(h) - h
    s_below = jnp.cumsum(h * values) - h * values
    pair_sum = (h * (values * n_below - s_below)).sum()
    gini = pair_sum / jnp.maximum(n * s, 1e-12)
    return n, cv, gini


def diagnostics(stats: SlotStats) -> dict[str, Array]:
    """Scalar replay diagnostics (float32/int32 ``[]`` each)."""
    n, cv, gini = lifetime_moments(stats.lifetime_hist)
    return {
        "mean_sample_age": stats.age_sum / jnp.maximum(stats.age_batches, 1).astype(jnp.float32),
        "lifetime_count": n,
        "lifetime_cv": cv,
        "lifetime_gini": gini,
        "lifetime_overflow": stats.lifetime_hist[-1],
        "size": size(stats),
    }
