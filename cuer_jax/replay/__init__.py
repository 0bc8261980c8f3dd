"""The replay layer: a functional sum-tree, a ring-buffer storage, and the samplers."""

from cuer_jax.replay import storage, sumtree
from cuer_jax.replay.base import (
    NonFinitePriorityError,
    ReplayConfigError,
    ReplaySizes,
    SampleBatch,
    Sampler,
    SamplerConfig,
    StepPlan,
    TreeSamplerConfig,
    drawn_ahead,
    raise_if_unhealthy,
    sequential,
    step_plan,
)
from cuer_jax.replay.samplers.cer import cer
from cuer_jax.replay.samplers.cuer import cuer, default_quota
from cuer_jax.replay.samplers.per import per
from cuer_jax.replay.samplers.uniform import uniform
from cuer_jax.replay.stats import SlotStats, reset_window

__all__ = [
    "NonFinitePriorityError",
    "ReplayConfigError",
    "ReplaySizes",
    "SampleBatch",
    "Sampler",
    "SamplerConfig",
    "StepPlan",
    "TreeSamplerConfig",
    "SlotStats",
    "cer",
    "cuer",
    "default_quota",
    "drawn_ahead",
    "per",
    "raise_if_unhealthy",
    "reset_window",
    "sequential",
    "step_plan",
    "storage",
    "sumtree",
    "uniform",
]
