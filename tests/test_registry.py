"""A sampler added from outside the package: one registration, then it trains by name."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cuer_jax import config as C
from cuer_jax import driver, registry, replay
from cuer_jax.replay import stats as slot_stats


@dataclass
class RecentConfig(replay.SamplerConfig):
    """A toy rule: uniform over the newest ``window`` transitions."""

    name: str = "toy_recent"
    window: int = 64  # how many of the newest transitions a batch draws from

    def validate(self, batch_size: int) -> None:
        super().validate(batch_size)
        if self.window < 1:
            raise replay.ReplayConfigError(f"sampler.window must be >= 1, got {self.window}")


class RecentState(NamedTuple):
    stats: slot_stats.SlotStats  # every sampler state has one (diagnostics, CER)


def build_recent(config: RecentConfig, sizes: replay.ReplaySizes) -> replay.Sampler:
    capacity, batch = sizes.capacity, sizes.batch_size

    def sample(state, key):
        window = jnp.minimum(slot_stats.size(state.stats), config.window)
        back = jax.random.randint(key, (batch,), 0, jnp.maximum(window, 1), jnp.int32)
        indices = (state.stats.num_added - 1 - back) % state.stats.capacity
        return replay.SampleBatch(indices, jnp.ones((batch,), jnp.float32))

    return replay.Sampler(
        init=lambda: RecentState(slot_stats.init(capacity)),
        on_add=lambda state, slots: RecentState(slot_stats.on_add(state.stats, slots)),
        sample=sample,
        on_sampled=lambda state, idx, td: RecentState(slot_stats.on_sampled(state.stats, idx)),
        diagnostics=lambda state: slot_stats.diagnostics(state.stats),
        batch_size=batch, capacity=capacity, name="toy_recent")


def test_a_sampler_registered_from_a_test_file_trains_by_name() -> None:
    """No YAML, no edit to the package: ``sampler=toy_recent`` composes, its own key is typed
    and checked by its dataclass, and the trainer draws with it (the batches' mean age stays
    inside the window, where uniform replay over the same buffer is far older)."""
    registry.register_sampler("toy_recent", RecentConfig, build_recent)
    base = ["sampler=toy_recent", "algo.hidden_sizes=[16,16]", "batch_size=16",
            "buffer_capacity=1000", "warmup_steps=200", "total_steps=800", "log_every=200",
            "eval_every=400", "eval_episodes=2", "progress=false", "tensorboard=false"]
    with pytest.raises(C.ConfigError, match="sampler.window must be >= 1, got 0"):
        C.load([*base, "sampler.window=0"])
    with pytest.raises(C.ConfigError, match="unknown config key 'sampler.initial_quota'"):
        C.load([*base, "sampler.initial_quota=3"])
    config = C.load([*base, "sampler.window=20"])
    assert isinstance(config.sampler, RecentConfig) and config.sampler.window == 20
    _, history = driver.run(config)
    trained = [m for m, _ in history if int(np.asarray(m["grad_steps"])[0]) > 0]
    assert len(trained) == 3
    for metrics in trained:
        assert np.isfinite(np.asarray(metrics["critic_loss"])).all()
        assert 0 < float(np.asarray(metrics["replay/mean_sample_age"])[0]) < 20
