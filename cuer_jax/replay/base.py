"""The sampler contract: an optax-style NamedTuple of pure functions over a state pytree.

Every sampler state is a NamedTuple with a ``stats`` field (:class:`SlotStats`), so the
diagnostics and the CER combinator work on any of them. Static sizes are closed over when
the sampler is built (kernels chosen then, for the default backend); the state holds only
arrays.

Data flow per gradient step::

    slots = storage.add(...)            -> state = sampler.on_add(state, slots)
    batch = sampler.sample(state, key)  -> data = storage.gather(batch.indices)
    td_error = agent.update(data, batch.weights)
    state = sampler.on_sampled(state, batch.indices, td_error)

The trainer runs an iteration's G gradient steps through the sampler's :class:`StepPlan`
(``Sampler.plan``); the default, :func:`sequential`, is exactly the loop above. A sampler
whose batches can be drawn before their TD errors exist (uniform, CUER: one GPU kernel for
all G draws), or whose priority write can be fused with the next draw (PER), gives a plan
of its own with the same results.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array
SamplerState = Any


class SampleBatch(NamedTuple):
    indices: Array  # int32 [B] storage slots
    weights: Array  # float32 [B] importance weights (ones unless the sampler corrects bias)


class StepPlan(NamedTuple):
    """How a sampler serves an iteration's G gradient steps, run by the trainer as::

        held, carry, inputs = begin(state, keys)              # keys [G]: one per step
        for t in range(G):
            batch = draw(carry, inputs[t])                    # SampleBatch [B]
            ...  agent update on batch -> td_error [B]  ...
            carry, record = feed(carry, inputs[t], batch, td_error)
        state = end(held, carry, records)                     # records: feed's, stacked [G]

    ``held`` stays outside the update loop, ``carry`` goes through it; ``record`` is a
    pytree of arrays (``()`` when ``end`` needs nothing of the steps). ``sequential``: True
    when the batches are those of G calls of ``sample`` then ``on_sampled``;
    ``draws_at_begin``: True when ``begin`` draws and consumes every batch (``draw`` only
    hands them out), so a wrapper that changes batches (CER) cannot reuse the plan.
    """

    begin: Callable[[SamplerState, Array], tuple[Any, Any, Any]]
    draw: Callable[[Any, Any], SampleBatch]
    feed: Callable[[Any, Any, SampleBatch, Array], tuple[Any, Any]]
    end: Callable[[Any, Any, Any], SamplerState]
    sequential: bool = True
    draws_at_begin: bool = False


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
    plan: StepPlan | None = None  # None: sequential(sample, on_sampled)


def step_plan(sampler: Sampler) -> StepPlan:
    """The sampler's plan for an iteration's G steps (its own, or the sequential default)."""
    return sampler.plan or sequential(sampler.sample, sampler.on_sampled)


def sequential(sample: Callable[[SamplerState, Array], SampleBatch],
               on_sampled: Callable[[SamplerState, Array, Array], SamplerState]) -> StepPlan:
    """Each step draws with its key, then gives the batch's TD errors back."""
    return StepPlan(
        begin=lambda state, keys: (None, state, keys),
        draw=sample,
        feed=lambda state, key, batch, td_error: (on_sampled(state, batch.indices, td_error),
                                                   ()),
        end=lambda held, state, records: state)


def drawn_ahead(draw_all: Callable[[SamplerState, Array], tuple[SamplerState, SampleBatch]],
                write: Callable[[SamplerState, Array, Array], SamplerState] | None = None,
                sequential: bool = True) -> StepPlan:
    """All G batches drawn before the first update (``draw_all(state, keys [G]) -> (state,
    batches [G, B])``), so the update loop carries no sampler state; ``write(state,
    indices [G, B], td_error [G, B])``, if given, takes their TD errors after the last."""
    def feed(carry, batch_in, batch, td_error):
        return carry, (() if write is None else (batch.indices, td_error))

    def end(held, carry, records):
        return held if write is None else write(held, *records)

    def begin(state, keys):
        state, batches = draw_all(state, keys)
        return state, None, batches

    return StepPlan(begin=begin, draw=lambda carry, batch: batch, feed=feed, end=end,
                    sequential=sequential, draws_at_begin=True)


def scan_ahead(sample: Callable[[SamplerState, Array], SampleBatch],
               on_sampled: Callable[[SamplerState, Array, Array], SamplerState]
               ) -> Callable[[SamplerState, Array], tuple[SamplerState, SampleBatch]]:
    """A ``draw_all`` for :func:`drawn_ahead`: a scan of ``sample`` then ``on_sampled`` (TD
    errors of zero) for a sampler that ignores them; batches ``[G, B]``."""
    def draw_all(state: SamplerState, keys: Array) -> tuple[SamplerState, SampleBatch]:
        def step(state, key):
            batch = sample(state, key)
            return on_sampled(state, batch.indices, jnp.zeros(batch.weights.shape)), batch

        return jax.lax.scan(step, state, keys)

    return draw_all


class ReplaySizes(NamedTuple):
    """What the trainer tells a sampler's builder (all static)."""

    capacity: int  # storage slots M
    batch_size: int  # B
    num_envs: int  # E: transitions added per iteration
    grad_steps: int  # G: batches drawn per iteration
    total_grad_steps: int  # gradient steps the whole run takes (PER's beta schedule)


UPDATE_EVERY = ("batch", "iteration")
# How a tree is read and written (the sum-tree's KERNELS).
TREE_KERNELS = ("auto", "jax", "native", "pallas")


@dataclass
class SamplerConfig:
    """The keys every sampler has (the ``sampler`` config section); a sampler's own config
    subclasses it. ``validate`` refuses values that cannot work, naming the key."""

    name: str = "uniform"  # a registered sampler: cuer | per | uniform (cuer_jax.registry)
    cer: bool = False  # add the newest transition(s) to every batch (CER)
    cer_num_recent: int | None = None  # None = num_envs (the whole newest add)
    # when draws change the tree (PER, CUER): batch (after each batch, the papers' rule) |
    # iteration (all grad_steps batches of an iteration drawn from the tree at its start,
    # then the TD-error priorities / quota uses written at once)
    update_every: str = "batch"

    def validate(self, batch_size: int) -> None:
        if self.cer_num_recent is not None and not 1 <= self.cer_num_recent <= batch_size:
            raise ReplayConfigError(f"sampler.cer_num_recent must be in [1, batch_size="
                                    f"{batch_size}]")
        if self.update_every not in UPDATE_EVERY:
            raise ReplayConfigError(f"sampler.update_every must be batch or iteration, got "
                                    f"{self.update_every!r}")
        if self.update_every != "batch" and self.cer:
            raise ReplayConfigError(
                "sampler.update_every=iteration with sampler.cer=true is not built (CER draws "
                "its batches one after another): use update_every=batch with CER")

    def check_sizes(self, sizes: ReplaySizes) -> None:
        """Refuse what the sampler's builder would refuse for ``sizes`` (a quota total past
        int32, say), checked when a config is loaded, before anything is built or written.
        Nothing by default."""


@dataclass
class TreeSamplerConfig(SamplerConfig):
    """The keys of samplers over a sum-tree (PER, CUER)."""

    # one draw per equal stratum of the tree's total (default true for PER, false for CUER)
    stratified: bool = False
    arity: int = 8  # sum-tree fan-out
    # how the tree is read and written: auto (per backend) | jax | native (CPU) | pallas (GPU)
    tree_kernel: str = "auto"

    def validate(self, batch_size: int) -> None:
        super().validate(batch_size)
        if self.arity < 2:
            raise ReplayConfigError(f"sampler.arity must be >= 2, got {self.arity}")
        if self.tree_kernel not in TREE_KERNELS:
            raise ReplayConfigError(f"sampler.tree_kernel must be one of {TREE_KERNELS}, got "
                                    f"{self.tree_kernel!r}")
        if self.tree_kernel == "pallas" and self.arity & (self.arity - 1):
            raise ReplayConfigError(f"sampler.tree_kernel=pallas needs a power-of-two "
                                    f"sampler.arity, got {self.arity}")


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
