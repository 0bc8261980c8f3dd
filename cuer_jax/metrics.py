"""The trainers' metrics: per iteration (episodes that ended) and per chunk (means, sums and
the sampler's diagnostics)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from cuer_jax import replay

Array = jax.Array


def episode_stats(reward: Array, done: Array, episode_return: Array) -> dict[str, Array]:
    """Per-iteration episode metrics: ``episode_return`` [E] holds the return of the episodes
    that ended in this step (``done`` [E], 1.0 where one did)."""
    return {"episode_return_sum": jnp.sum(episode_return * done), "episodes": jnp.sum(done),
            "reward_mean": reward.mean()}


def summarise(sampler: replay.Sampler, state: Any, per_iter: dict[str, Array]
              ) -> tuple[Any, dict[str, Array]]:
    """Chunk metrics of one seed's ``state`` from per-iteration values (leading axis:
    iterations), plus the sampler's diagnostics; returns the sampler state with its window
    reset."""
    metrics = {k: v.mean() for k, v in per_iter.items()
               if k not in ("episode_return_sum", "episodes")}
    metrics["episodes"] = per_iter["episodes"].sum()
    metrics["train_episode_return"] = (per_iter["episode_return_sum"].sum()
                                       / jnp.maximum(metrics["episodes"], 1.0))
    metrics.update({f"replay/{k}": v for k, v in sampler.diagnostics(state.sampler).items()})
    metrics["env_steps"] = state.env_steps
    metrics["grad_steps"] = state.grad_steps
    return replay.reset_window(state.sampler), metrics
