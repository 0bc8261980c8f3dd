"""What both backends build from a config: the agent and the sampler (by name, from
``cuer_jax.registry``), the per-seed state and the per-seed keys.

The jitted loop (``loop.py``) and the Gymnasium host loop (``host_loop.py``) each supply a
collector to the one driver (``driver.py``), which the plan (``plan.py``) picks.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax

from cuer_jax import registry, replay
from cuer_jax.agents import Agent
from cuer_jax.config import ConfigError, TrainConfig, replay_sizes
from cuer_jax.replay import storage as replay_storage

Array = jax.Array


class TrainState(NamedTuple):
    """One seed's whole training state (every leaf gets a leading seed axis under vmap)."""

    agent: Any
    sampler: Any
    storage: replay_storage.Storage
    env: Any
    key: Array
    env_steps: Array  # int32 []
    grad_steps: Array  # int32 []


class Restored(NamedTuple):
    """What a trainer's ``resume_from`` hands back: the vmapped state, the env steps done
    and, for the host loop, the host envs' state saved beside it (JSON-able; None for the
    jitted loop, whose env state is part of ``state``)."""

    state: Any
    steps: int
    host: dict | None = None


def build_agent(config: TrainConfig, obs_dim: int, action_dim: int) -> Agent:
    """The agent ``config.algo.name`` names, from its own config section."""
    return registry.agent(config.algo.name).build(config.algo, obs_dim, action_dim)


def build_sampler(config: TrainConfig) -> replay.Sampler:
    """The sampler ``config.sampler.name`` names, with CER on top when ``sampler.cer``.
    A size it cannot serve is a ConfigError naming the key."""
    s = config.sampler
    try:
        sampler = registry.sampler(s.name).build(s, replay_sizes(config))
        if s.cer:
            sampler = replay.cer(sampler, num_recent=s.cer_num_recent
                                 or min(config.env.num_envs, config.batch_size))
    except replay.ReplayConfigError as err:
        raise ConfigError(f"sampler: {err} (config keys: capacity is buffer_capacity; "
                          "initial_quota is sampler.initial_quota)") from None
    return sampler


def seed_keys(seed: int, seeds: int, first: int = 0, count: int | None = None) -> Array:
    """Independent per-seed keys: split of one root key (never the same key twice).

    ``first``/``count`` select a block of the global seeds (a process's share): seed i gets
    the same key wherever it runs.
    """
    keys = jax.random.split(jax.random.PRNGKey(seed), seeds)
    return keys[first:first + (seeds - first if count is None else count)]


def map_seeds(init: Callable[[Array], Any]) -> Callable[[Array], Any]:
    """``init(key) -> state`` over keys ``[S, 2]``: a ``lax.map``, one seed after another.

    The same numbers as ``jax.vmap(init)`` in less compile time on CPU (vmapped, every
    parameter initialiser's random draw compiles as a batched threefry of its own). An init
    runs once per run, so running the seeds in sequence costs nothing that shows."""
    return lambda keys: jax.lax.map(init, keys)
