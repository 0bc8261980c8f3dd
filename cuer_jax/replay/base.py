"""The sampler interface: an optax-style NamedTuple of pure functions over a state pytree.

Every sampler state is a NamedTuple with a ``stats`` field (:class:`SlotStats`), so the
diagnostics and the CER combinator work on any of them. Static sizes are closed over when
the sampler is built; the state holds only arrays.

Data flow per gradient step::

    slots = storage.add(...)            -> state = sampler.on_add(state, slots)
    batch = sampler.sample(state, key)  -> data = storage.gather(batch.indices)
    td_error = agent.update(data, batch.weights)
    state = sampler.on_sampled(state, batch.indices, td_error)

A sampler whose ``on_sampled`` ignores the TD errors (uniform, CUER) also has
``sample_ahead``: the G batches of an iteration drawn (and consumed) before the G agent
updates, with the same results; the trainer then leaves the sampler out of the update loop.
A sampler that needs the TD errors (PER) may have ``update_then_sample``: the part of one
step's ``on_sampled`` that the next draw depends on and the next step's ``sample`` in one
call, which the trainer's update loop makes once per step (each step's batch drawn at the
end of the step before), and ``record_sampled``: the rest of the G steps' ``on_sampled``
(counters, stats), once after the loop. A sampler may also pair ``sample_ahead`` with
``record_sampled`` (PER with ``update_every="iteration"``): the G batches drawn first, their
TD errors all written after the G updates.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array
SamplerState = Any


class SampleBatch(NamedTuple):
    indices: Array  # int32 [B] storage slots
    weights: Array  # float32 [B] importance weights (ones unless the sampler corrects bias)


class Sampler(NamedTuple):
    """Pure functions; all of them jit, vmap over a leading seed axis, and scan."""

    init: Callable[[], SamplerState]
    on_add: Callable[[SamplerState, Array], SamplerState]  # (state, slots [E]) -> state
    sample: Callable[[SamplerState, Array], SampleBatch]  # (state, key) -> batch
    on_sampled: Callable[[SamplerState, Array, Array], SamplerState]  # (state, idx [B], td [B])
    diagnostics: Callable[[SamplerState], dict[str, Array]]  # scalars only
    batch_size: int
    capacity: int
    name: str
    # (state, keys [G]) -> (state, SampleBatch [G, B]): G x (sample(keys[t]), on_sampled) in
    # one call (or, with record_sampled, G draws whose TD errors record_sampled takes after
    # the updates). None when each draw depends on the TD errors before it (PER's default).
    sample_ahead: Callable[[SamplerState, Array], tuple[SamplerState, SampleBatch]] | None = None
    # (state, idx [B], td [B], key) -> (state, SampleBatch): what the next draw needs of
    # on_sampled, then sample(key) of the new state (PER: one GPU kernel for both); with
    # record_sampled (state, idx [G, B], td [G, B]) -> state, the rest of G on_sampled calls
    # (counters and stats), once after G such steps. Both or neither (record_sampled may
    # also follow sample_ahead, see above); None: the trainer calls on_sampled and sample.
    update_then_sample: Callable[[SamplerState, Array, Array, Array],
                                 tuple[SamplerState, SampleBatch]] | None = None
    record_sampled: Callable[[SamplerState, Array, Array], SamplerState] | None = None


def scan_ahead(sample: Callable[[SamplerState, Array], SampleBatch],
               on_sampled: Callable[[SamplerState, Array, Array], SamplerState]
               ) -> Callable[[SamplerState, Array], tuple[SamplerState, SampleBatch]]:
    """``sample_ahead`` as a scan of ``sample`` then ``on_sampled`` (TD errors of zero) for a
    sampler that ignores them; batches ``[G, B]``."""
    def sample_ahead(state: SamplerState, keys: Array) -> tuple[SamplerState, SampleBatch]:
        def step(state, key):
            batch = sample(state, key)
            return on_sampled(state, batch.indices, jnp.zeros(batch.weights.shape)), batch

        return jax.lax.scan(step, state, keys)

    return sample_ahead


class ReplayConfigError(ValueError):
    """A sampler setting that cannot work; the message names the setting to change."""


class NonFinitePriorityError(FloatingPointError):
    """A NaN or inf priority (TD error) reached a prioritised sampler."""


def validate_sizes(capacity: int, batch_size: int) -> None:
    """Refuse sizes no sampler can serve, naming the setting to change."""
    if not isinstance(capacity, (int, np.integer)) or capacity < 1:
        raise ReplayConfigError(f"capacity must be an integer >= 1, got {capacity!r}: "
                                "set capacity to the number of transitions to keep")
    if not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        raise ReplayConfigError(f"batch_size must be an integer >= 1, got {batch_size!r}")
    if batch_size > capacity:
        raise ReplayConfigError(f"batch_size ({batch_size}) is larger than capacity ({capacity}): "
                                "lower batch_size or raise capacity")


def raise_if_unhealthy(diagnostics: dict[str, Any], where: str = "") -> None:
    """Host-side check of a sampler's diagnostics; raises on recorded NaN/inf priorities."""
    bad = diagnostics.get("nonfinite_priorities")
    if bad is not None and np.any(np.asarray(bad) > 0):
        counts = np.asarray(bad).reshape(-1)
        seeds = [int(i) for i in np.nonzero(counts > 0)[0]]
        raise NonFinitePriorityError(
            f"PER received {int(counts.sum())} NaN/inf TD errors{where}"
            + (f" (seed index {seeds})" if counts.size > 1 else "")
            + ": the critic diverged; lower the learning rate or check rewards/observations. "
            "The affected leaves kept their previous priority.")


def is_concrete(x: Any) -> bool:
    """True when ``x`` is a concrete array (eager call), False while being traced."""
    return not isinstance(x, jax.core.Tracer)
