"""The replay layer: a functional sum-tree, a ring-buffer storage, and the samplers."""

from cuer_jax.replay import storage, sumtree
from cuer_jax.replay.base import (
    NonFinitePriorityError,
    ReplayConfigError,
    SampleBatch,
    Sampler,
    raise_if_unhealthy,
)
from cuer_jax.replay.samplers.cer import cer
from cuer_jax.replay.samplers.cuer import cuer, default_quota
from cuer_jax.replay.samplers.per import per
from cuer_jax.replay.samplers.uniform import uniform
from cuer_jax.replay.stats import SlotStats, reset_window

__all__ = [
    "NonFinitePriorityError",
    "ReplayConfigError",
    "SampleBatch",
    "Sampler",
    "SlotStats",
    "cer",
    "cuer",
    "default_quota",
    "per",
    "raise_if_unhealthy",
    "reset_window",
    "storage",
    "sumtree",
    "uniform",
]
