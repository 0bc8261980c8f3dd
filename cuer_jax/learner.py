"""What happens to a step's transitions after the env step, shared by both env backends.

The jitted loop (``loop.py``: env stepped inside ``lax.scan``) and the host loop
(``host_loop.py``: Gymnasium stepped on the host, one jitted call per iteration) build their
iteration from the same :class:`Learner`: ``store`` (warm-up: register the E new transitions
with the sampler and write them) and ``learn`` (register them, G gradient steps whose batches
already see them through ``storage.gather_pending``, then write them). Neither touches the
env state, so the backends differ only in how a :class:`~cuer_jax.agents.Transition` is made.

The functions take and return the trainer's ``TrainState`` (fields ``agent``, ``sampler``,
``storage``, ``env_steps``, ``grad_steps``; see ``build.TrainState``) for one seed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from cuer_jax import replay, schedule
from cuer_jax.agents import Agent, Transition
from cuer_jax.replay import storage as replay_storage

Array = jax.Array

class Learner(NamedTuple):
    """Pure single-seed functions over the trainer state (static sizes closed over)."""

    init: Callable[[Array], tuple[Any, Any, replay_storage.Storage]]
    store: Callable[[Any, Transition], Any]
    learn: Callable[..., tuple[Any, dict[str, Array]]]  # (state, transition, key, phase=None)
    summarise: Callable[[Any, dict[str, Array]], tuple[Any, dict[str, Array]]]
    num_envs: int
    grad_steps: int


def make_learner(agent: Agent, sampler: replay.Sampler, obs_dim: int, action_dim: int,
                 num_envs: int, grad_steps: int, capacity: int) -> Learner:
    """Build the shared learner for E = ``num_envs`` transitions and G = ``grad_steps``."""
    e, g = num_envs, grad_steps
    plan = replay.step_plan(sampler)
    # XLA:CPU needs the read token (see read_token); on a GPU it would cost a kernel a step.
    ordered_write = jax.default_backend() == "cpu"

    def init(key: Array) -> tuple[Any, Any, replay_storage.Storage]:
        """``key -> (agent_state, sampler_state, storage)``; the storage holds transitions
        with float32 ``obs [obs_dim]`` and ``action [action_dim]``."""
        obs = jnp.zeros((obs_dim,), jnp.float32)
        example = Transition(obs=obs, action=jnp.zeros((action_dim,), jnp.float32),
                             reward=jnp.zeros((), jnp.float32), next_obs=obs,
                             terminal=jnp.zeros((), jnp.float32))
        return agent.init(key), sampler.init(), replay_storage.init(example, capacity)

    def register(state: Any) -> Any:
        """Tell the sampler which slots this step's E transitions will occupy."""
        with jax.named_scope("replay_add"):
            slots = replay_storage.next_slots(state.storage, e)
            sampler_state = sampler.on_add(state.sampler, slots)
        return state._replace(sampler=sampler_state, env_steps=state.env_steps + e)

    def run_grad_steps(agent_state, sampler_state, storage, pending, key, phase):
        """G gradient steps through the sampler's plan, reading the buffer as if ``pending``
        were stored. Returns the agent and sampler states, the per-step scalar infos [G]
        and the read token."""
        keys = jax.random.split(key, g)
        sample_keys, update_keys = jnp.moveaxis(jax.vmap(jax.random.split)(keys), 1, 0)
        with jax.named_scope("replay_sample"):
            held, plan_carry, plan_inputs = plan.begin(sampler_state, sample_keys)
        layout = []  # the row's scalar names and the record's structure, learnt when traced

        def step(carry, step_input, phase):
            agent_state, plan_carry = carry
            k_update, plan_input = step_input
            # Named scopes only label the compiled ops (benchmarks/profile_step.py groups
            # device time by them).
            with jax.named_scope("replay_sample"):
                batch = plan.draw(plan_carry, plan_input)
            with jax.named_scope("replay_gather"):
                data = replay_storage.gather_pending(storage, batch.indices, pending)
            with jax.named_scope("agent_update"):
                agent_state, info = agent.update(agent_state, data, batch.weights, k_update,
                                                 phase)
            with jax.named_scope("replay_update"):
                plan_carry, record = plan.feed(plan_carry, plan_input, batch, info["td_error"])
            # One float32 row per step (scalars, the token, the record): a scan writes each
            # output once per step, and on a GPU every write is a kernel launch.
            names = [k for k, v in info.items() if jnp.ndim(v) == 0]
            token = read_token(data) if ordered_write else jnp.zeros((), jnp.int32)
            layout[:] = [names, jax.tree.structure(record),
                         [(x.shape, x.dtype) for x in jax.tree.leaves(record)]]
            row = jnp.concatenate([jnp.stack([*(info[k].astype(jnp.float32) for k in names),
                                              token.astype(jnp.float32)]),
                                   *(_as_float32(x).reshape(-1) for x in jax.tree.leaves(record))])
            return (agent_state, plan_carry), row

        (agent_state, plan_carry), rows = schedule.run(
            step, (agent_state, plan_carry), (update_keys, plan_inputs), g,
            agent.update_period, phase)
        names, record_tree, record_leaves = layout
        n = len(names)
        records, offset = [], n + 1
        for shape, dtype in record_leaves:
            size = int(np.prod(shape))
            column = rows[:, offset:offset + size].reshape(g, *shape)
            records.append(_from_float32(column, dtype))
            offset += size
        with jax.named_scope("replay_update"):
            sampler_state = plan.end(held, plan_carry,
                                     jax.tree.unflatten(record_tree, records))
        infos = {k: rows[:, i] for i, k in enumerate(names)}
        return agent_state, sampler_state, infos, rows[:, n].sum().astype(jnp.int32)

    def check(transition: Transition) -> None:
        chex.assert_shape([transition.obs, transition.next_obs], (e, obs_dim))
        chex.assert_shape(transition.action, (e, action_dim))
        chex.assert_shape([transition.reward, transition.terminal], (e,))

    def store(state: Any, transition: Transition) -> Any:
        """Warm-up: register and write E transitions, no learning."""
        check(transition)
        state = register(state)
        storage, _ = replay_storage.add(state.storage, transition)
        return state._replace(storage=storage)

    def learn(state: Any, transition: Transition, key: Array, phase: Array | None = None
              ) -> tuple[Any, dict[str, Array]]:
        """Register E transitions, take G gradient steps, then write them.

        ``phase``: int32 ``[]``, the agent's step count modulo ``agent.update_period`` before
        these steps, when every seed shares it (seeds run in lockstep; passed unbatched under
        the vmap over seeds): the updates' phases are then static (``schedule.run``). None:
        each update branches on its own step counter.

        Learn first (the batch sees this step's transitions through gather_pending), write
        after: reading the buffer after writing it in the same step made XLA:CPU copy the
        whole buffer every iteration (6.6 vs 1.4 ms per step at 1M vs 10k capacity).
        Returns the state and the mean over the G steps of the agent's scalar infos.
        """
        check(transition)
        # The new slots are next_slots(state.storage): gather_pending finds them from the cursor.
        state = register(state)
        agent_state, sampler_state, infos, token = run_grad_steps(
            state.agent, state.sampler, state.storage, transition, key, phase)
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


def _as_float32(x: Array) -> Array:
    """A row entry: int32 bit-cast (exact), floats converted."""
    return jax.lax.bitcast_convert_type(x, jnp.float32) if x.dtype == jnp.int32 \
        else x.astype(jnp.float32)


def _from_float32(x: Array, dtype) -> Array:
    return jax.lax.bitcast_convert_type(x, jnp.int32) if dtype == jnp.int32 else x.astype(dtype)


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
