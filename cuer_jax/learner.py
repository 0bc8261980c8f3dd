"""What happens to a step's transitions after the env step, shared by both env backends.

The jitted loop (``loop.py``: env stepped inside ``lax.scan``) and the host loop
(``host_loop.py``: Gymnasium stepped on the host, one jitted call per iteration) build their
iteration from the same :class:`Learner`: ``store`` (warm-up: register the E new transitions
with the sampler and write them) and ``learn`` (register them, G gradient steps whose batches
already see them through ``storage.gather_pending``, then write them). Neither touches the
env state, so the backends differ only in how a :class:`~cuer_jax.agents.Transition` is made.

The functions take and return the trainer's ``TrainState`` (fields ``agent``, ``sampler``,
``storage``, ``env_steps``, ``grad_steps``; see ``loop.TrainState``) for one seed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp

from cuer_jax import replay
from cuer_jax.agents import Agent, Transition
from cuer_jax.replay import storage as replay_storage

Array = jax.Array

# Up to this many gradient steps per iteration are unrolled (see grad_steps below); beyond,
# a scan keeps compile time bounded and amortises its buffer copy over the steps.
UNROLL_GRAD_STEPS = 8


class Learner(NamedTuple):
    """Pure single-seed functions over the trainer state (static sizes closed over)."""

    init: Callable[[Array], tuple[Any, Any, replay_storage.Storage]]
    store: Callable[[Any, Transition], Any]
    learn: Callable[[Any, Transition, Array], tuple[Any, dict[str, Array]]]
    summarise: Callable[[Any, dict[str, Array]], tuple[Any, dict[str, Array]]]
    num_envs: int
    grad_steps: int


def make_learner(agent: Agent, sampler: replay.Sampler, obs_dim: int, action_dim: int,
                 num_envs: int, grad_steps: int, capacity: int) -> Learner:
    """Build the shared learner for E = ``num_envs`` transitions and G = ``grad_steps``."""
    e, g = num_envs, grad_steps

    def init(key: Array) -> tuple[Any, Any, replay_storage.Storage]:
        """``key -> (agent_state, sampler_state, storage)``; the storage holds transitions
        with float32 ``obs [obs_dim]`` and ``action [action_dim]``."""
        obs = jnp.zeros((obs_dim,), jnp.float32)
        example = Transition(obs=obs, action=jnp.zeros((action_dim,), jnp.float32),
                             reward=jnp.zeros((), jnp.float32), next_obs=obs,
                             terminal=jnp.zeros((), jnp.float32))
        return agent.init(key), sampler.init(), replay_storage.init(example, capacity)

    def register(state: Any) -> tuple[Any, Array]:
        """Tell the sampler which slots this step's E transitions will occupy."""
        with jax.named_scope("replay_add"):
            slots = replay_storage.next_slots(state.storage, e)
            sampler_state = sampler.on_add(state.sampler, slots)
        return state._replace(sampler=sampler_state, env_steps=state.env_steps + e), slots

    def run_grad_steps(agent_state, sampler_state, storage, pending, pending_slots, key):
        """G gradient steps reading the buffer as if ``pending`` were already stored."""
        def grad_step(carry, step_key):
            agent_state, sampler_state = carry
            k_sample, k_update = jax.random.split(step_key)
            # Named scopes only label the compiled ops (benchmarks/profile_step.py groups
            # device time by them); they change no computation.
            with jax.named_scope("replay_sample"):
                batch = sampler.sample(sampler_state, k_sample)
            with jax.named_scope("replay_gather"):
                data = replay_storage.gather_pending(storage, batch.indices, pending,
                                                     pending_slots)
            with jax.named_scope("agent_update"):
                agent_state, info = agent.update(agent_state, data, batch.weights, k_update)
            with jax.named_scope("replay_update"):
                sampler_state = sampler.on_sampled(sampler_state, batch.indices,
                                                   info["td_error"])
            # One float32 vector per step (scalars, then the token): a scan writes each output
            # once per step, and on GPU every write is a kernel launch.
            names = [k for k, v in info.items() if jnp.ndim(v) == 0]
            packed = jnp.stack([*(info[k].astype(jnp.float32) for k in names),
                                read_token(data).astype(jnp.float32)])
            return (agent_state, sampler_state), packed, names

        keys = jax.random.split(key, g)
        if g > UNROLL_GRAD_STEPS:
            names = []  # the info keys, learnt when the scan traces its body

            def scan_step(carry, step_key):
                carry, packed, step_names = grad_step(carry, step_key)
                names[:] = step_names
                return carry, packed

            carry, packed = jax.lax.scan(scan_step, (agent_state, sampler_state), keys)
            infos = {k: packed[:, i] for i, k in enumerate(names)}
            return carry, infos, packed[:, -1].sum().astype(jnp.int32)
        # Unrolled: a nested while loop that reads the storage makes XLA copy the whole buffer
        # into it every iteration.
        carry, rows = (agent_state, sampler_state), []
        for i in range(g):
            carry, packed, names = grad_step(carry, keys[i])
            rows.append(packed)
        packed = jnp.stack(rows)
        infos = {k: packed[:, i] for i, k in enumerate(names)}
        return carry, infos, packed[:, -1].sum().astype(jnp.int32)

    def check(transition: Transition) -> None:
        chex.assert_shape([transition.obs, transition.next_obs], (e, obs_dim))
        chex.assert_shape(transition.action, (e, action_dim))
        chex.assert_shape([transition.reward, transition.terminal], (e,))

    def store(state: Any, transition: Transition) -> Any:
        """Warm-up: register and write E transitions, no learning."""
        check(transition)
        state, _ = register(state)
        storage, _ = replay_storage.add(state.storage, transition)
        return state._replace(storage=storage)

    def learn(state: Any, transition: Transition, key: Array) -> tuple[Any, dict[str, Array]]:
        """Register E transitions, take G gradient steps, then write them.

        Learn first (the batch sees this step's transitions through gather_pending), write
        after: reading the buffer after writing it in the same step made XLA:CPU copy the
        whole buffer every iteration (6.6 vs 1.4 ms per step at 1M vs 10k capacity).
        Returns the state and the mean over the G steps of the agent's scalar infos.
        """
        check(transition)
        state, slots = register(state)
        (agent_state, sampler_state), infos, token = run_grad_steps(
            state.agent, state.sampler, state.storage, transition, slots, key)
        # cursor + token == cursor: the write now depends on every batch read (see read_token).
        storage = state.storage._replace(cursor=state.storage.cursor + token)
        with jax.named_scope("replay_add"):
            storage, _ = replay_storage.add(storage, transition)
        state = state._replace(agent=agent_state, sampler=sampler_state, storage=storage,
                               grad_steps=state.grad_steps + g)
        return state, jax.tree.map(jnp.mean, infos)

    def summarise(state: Any, per_iter: dict[str, Array]) -> tuple[Any, dict[str, Array]]:
        """Chunk metrics from per-iteration values (leading axis: iterations), plus the
        sampler's diagnostics; returns the sampler state with its window reset."""
        metrics = {k: v.mean() for k, v in per_iter.items()
                   if k not in ("episode_return_sum", "episodes")}
        metrics["episodes"] = per_iter["episodes"].sum()
        metrics["train_episode_return"] = (per_iter["episode_return_sum"].sum()
                                           / jnp.maximum(metrics["episodes"], 1.0))
        metrics.update({f"replay/{k}": v for k, v in sampler.diagnostics(state.sampler).items()})
        metrics["env_steps"] = state.env_steps
        metrics["grad_steps"] = state.grad_steps
        return replay.reset_window(state.sampler), metrics

    return Learner(init, store, learn, summarise, e, g)


def read_token(data: Any) -> Array:
    """An int32 zero computed from every leaf of a gathered batch (``|x|`` summed is never
    below -1, NaN included), which XLA cannot fold to a constant.

    Adding it to the storage cursor makes the buffer write depend on the batch reads. Without
    that dependency XLA:CPU cannot order "gather, then update in place" and copies each
    storage array every iteration (five [capacity, ...] copies per step: HalfCheetah-v4 at 1M
    capacity spent ~160 ms per step in them; an ``optimization_barrier`` did not help)."""
    return sum((jnp.abs(x).sum() < -1.0).astype(jnp.int32) for x in jax.tree.leaves(data))


def episode_stats(reward: Array, done: Array, episode_return: Array) -> dict[str, Array]:
    """Per-iteration episode metrics: ``episode_return`` [E] holds the return of the episodes
    that ended in this step (``done`` [E], 1.0 where one did)."""
    return {"episode_return_sum": jnp.sum(episode_return * done), "episodes": jnp.sum(done),
            "reward_mean": reward.mean()}
