"""The jitted training loop: ``make_train(config)`` builds pure functions over one seed's state.

One iteration: E env steps -> sampler.on_add(slots) -> G x (sampler.sample -> gather ->
agent.update -> sampler.on_sampled) -> storage write; everything after the env step is the
shared :class:`~cuer_jax.learner.Learner`, which the Gymnasium host loop (``host_loop.py``)
uses too. The batch already sees this step's
transitions (``storage.gather_pending``); writing them after the gradient steps is only an
ordering that lets XLA update the buffer in place. A chunk is a ``lax.scan`` over
``log_every / E`` iterations; the host vmaps chunks over seeds, jits them with the state
donated, and only logs, evaluates and shows progress between chunks. Warm-up chunks act
uniformly at random and take no gradient steps (a separate compiled function, so the
schedule is static and no ``cond`` runs both branches under vmap).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp

from cuer_jax import flat_random, replay, sweep
from cuer_jax import learner as shared
from cuer_jax.agents import Agent, Transition
from cuer_jax.build import (
    Restored,
    TrainState,
    build_agent,
    build_sampler,
    map_seeds,
    seed_keys,  # noqa: F401  (re-exported: loop.seed_keys is the trainers' public name)
)
from cuer_jax.collector import Collector
from cuer_jax.config import ConfigError, TrainConfig
from cuer_jax.envs import VecEnv, make_env
from cuer_jax.learner import Learner
from cuer_jax.metrics import episode_stats
from cuer_jax.plan import RunPlan

Array = jax.Array


class Trainer(NamedTuple):
    """Pure single-seed functions plus the static pieces they close over."""

    init: Callable[[Array], TrainState]
    warmup_chunk: Callable[[TrainState], tuple[TrainState, dict[str, Array]]]
    train_chunk: Callable[..., tuple[TrainState, dict[str, Array]]]  # (state, grad_steps=None)
    evaluate: Callable[[Any, Array], Array]  # (agent_state, key) -> returns [eval_episodes]
    agent: Agent
    sampler: replay.Sampler
    env: VecEnv
    eval_env: VecEnv
    iters_per_chunk: int
    learner: Learner  # the post-env-step code shared with the host loop (learner.py)


def make_train(config: TrainConfig) -> Trainer:
    """Build the single-seed functions for ``config`` (static); state is all traced."""
    e = config.env.num_envs
    try:
        env = make_env(config.env.name, e, config.env.episode_length, config.env.backend,
                       resets=config.env.resets)
        # evaluation reads one episode per env: what it restarts to is never used
        eval_env = make_env(config.env.name, config.eval_episodes, config.env.episode_length,
                            config.env.backend, resets="every_step")
    except ValueError as err:
        raise ConfigError(f"env: {err} (config keys env.name, env.backend, "
                          "env.episode_length)") from None
    agent = build_agent(config, env.obs_dim, env.action_dim)
    sampler = build_sampler(config)
    iters = config.log_every // e
    learner = shared.make_learner(agent, sampler, env.obs_dim, env.action_dim, e,
                                  config.grad_steps, config.buffer_capacity)

    def init(key: Array) -> TrainState:
        k_agent, k_env, key = jax.random.split(key, 3)
        env_state, _ = env.reset(k_env)
        agent_state, sampler_state, storage = learner.init(k_agent)
        return TrainState(agent_state, sampler_state, storage, env_state, key,
                          jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))

    def collect(state: TrainState, action: Array, key: Array):
        """Step the envs; the transition goes to the shared learner (``learner.py``)."""
        obs = state.env.obs
        with jax.named_scope("env_step"):
            env_state, ts = env.step(state.env, action, key)
        transition = Transition(obs=obs, action=action, reward=ts.reward, next_obs=ts.next_obs,
                                terminal=ts.terminated)
        episodes = episode_stats(ts.reward, jnp.maximum(ts.terminated, ts.truncated),
                                 ts.episode_return)
        return state._replace(env=env_state), transition, episodes

    def warmup_iteration(state: TrainState, _):
        key, k_act, k_env = jax.random.split(state.key, 3)
        action = flat_random.uniform(k_act, (e, env.action_dim), jnp.float32, -1.0, 1.0)
        state, transition, episodes = collect(state._replace(key=key), action, k_env)
        return learner.store(state, transition), episodes

    def train_iteration(state: TrainState, phase):
        key, k_act, k_env, k_update = jax.random.split(state.key, 4)
        with jax.named_scope("agent_act"):
            action = agent.act(state.agent, state.env.obs, k_act, False)
        state, transition, episodes = collect(state._replace(key=key), action, k_env)
        state, infos = learner.learn(state, transition, k_update, phase)
        return state, {**episodes, **infos}

    summarise = learner.summarise

    def warmup_chunk(state: TrainState):
        state, per_iter = jax.lax.scan(warmup_iteration, state, None, length=iters)
        sampler_state, metrics = summarise(state, per_iter)
        return state._replace(sampler=sampler_state), metrics

    def train_chunk(state: TrainState, grad_steps: Array | None = None):
        """``grad_steps``: ``state.grad_steps`` when every seed shares it, passed unbatched
        under the seed vmap (``vmap_train_chunk``); it fixes the agent's update schedule
        while tracing (``Learner.learn``). None: each update branches at run time."""
        phases = None if grad_steps is None else (
            (grad_steps + config.grad_steps * jnp.arange(iters, dtype=jnp.int32))
            % agent.update_period)
        state, per_iter = jax.lax.scan(train_iteration, state, phases, length=iters)
        sampler_state, metrics = summarise(state, per_iter)
        return state._replace(sampler=sampler_state), metrics

    def evaluate(agent_state: Any, key: Array) -> Array:
        k_reset, key = jax.random.split(key)
        env_state, _ = eval_env.reset(k_reset)
        k = config.eval_episodes

        def body(carry, step_key):
            env_state, finished, returns = carry
            action = agent.act(agent_state, env_state.obs, step_key, True)
            env_state, ts = eval_env.step(env_state, action, step_key)
            done = jnp.maximum(ts.terminated, ts.truncated) > 0
            returns = jnp.where(done & ~finished, ts.episode_return, returns)
            return (env_state, finished | done, returns), None

        init_carry = (env_state, jnp.zeros((k,), bool), jnp.zeros((k,), jnp.float32))
        (_, finished, returns), _ = jax.lax.scan(
            body, init_carry, jax.random.split(key, eval_env.episode_length))
        chex.assert_shape(returns, (k,))
        return jnp.where(finished, returns, jnp.nan)

    return Trainer(init, warmup_chunk, train_chunk, evaluate, agent, sampler, env, eval_env,
                   iters, learner)


class Compiled(NamedTuple):
    """The vmapped (over seeds), jitted, donated host-facing functions."""

    init: Callable
    warmup_chunk: Callable
    train_chunk: Callable
    evaluate: Callable


def split_seeds(tree: Any, devices: list) -> list:
    """A seed-sharded pytree -> one pytree per device (in ``devices`` order) of its block."""
    leaves, treedef = jax.tree.flatten(tree)
    by_device = [{shard.device: shard.data for shard in leaf.addressable_shards}
                 for leaf in leaves]
    return [jax.tree.unflatten(treedef, [blocks[d] for blocks in by_device]) for d in devices]


def merge_seeds(parts: list, sharding: jax.sharding.NamedSharding) -> Any:
    """Inverse of ``split_seeds``: per-device blocks -> one array per leaf, seed-sharded."""
    def merge(*blocks: Array) -> Array:
        shape = (sum(b.shape[0] for b in blocks), *blocks[0].shape[1:])
        return jax.make_array_from_single_device_arrays(shape, sharding, list(blocks))

    return jax.tree.map(merge, *parts)


def vmap_train_chunk(train_chunk: Callable) -> Callable:
    """A single-seed ``train_chunk`` vmapped over the leading seed axis of the state.

    Seeds run in lockstep, so seed 0's gradient-step count is every seed's; it goes in
    unbatched, which keeps the agent's step schedule (TD3's delayed actor update) static inside
    the vmap instead of a select that computes the actor update at every step."""
    def seeds_chunk(state: TrainState):
        return jax.vmap(train_chunk, in_axes=(0, None))(state, state.grad_steps[0])

    return seeds_chunk


def compile_trainer(trainer: Trainer, sharding: jax.sharding.NamedSharding | None = None
                    ) -> Compiled:
    """vmap over the leading seed axis (``init``: ``map_seeds``); donate the state; each is
    traced at most once.

    ``sharding`` (from ``cuer_jax.sharding``) places the seed axis of every input and output
    leaf over devices; None keeps everything on the default device. Sharded, every device
    runs the single-device program on its own block of seeds, dispatched asynchronously, so
    the devices run concurrently and a seed's numbers are bit for bit those of a one-device
    run. (Seeds never communicate, so there is nothing to partition. Compiling one SPMD
    program instead, by ``in_shardings`` or by ``shard_map``, sends it through XLA's SPMD
    pipeline, which rewrites the float arithmetic, e.g. Adam's (m / c1) / d as m / (c1 * d):
    such runs agree with one-device runs only to rounding.)
    The program is compiled once per device; on GPU jax's persistent compilation cache
    ignores the device, so with the cache on the later devices load it.
    """
    devices = None if sharding is None else list(sharding.mesh.devices.flat)

    def spread(fn: Callable) -> Callable:
        if sharding is None:
            return fn

        def on_each_device(*args):
            args = jax.device_put(args, sharding)  # no-op for already-placed state
            parts = [fn(*part) for part in split_seeds(args, devices)]
            return merge_seeds(parts, sharding)

        return on_each_device

    def traced_once(chunk, name):
        # chex.assert_max_traces counts per code object (process-wide), which would fire when
        # a second trainer is built; this counts per compiled function instead.
        traces = 0

        def seeds_chunk(state):
            nonlocal traces
            traces += 1
            if traces > 1:
                raise AssertionError(f"{name} was traced {traces} times: a shape or dtype of "
                                     "the train state changed between chunks")
            return chunk(state)

        return spread(jax.jit(seeds_chunk, donate_argnums=0))

    return Compiled(
        init=spread(jax.jit(map_seeds(trainer.init))),
        warmup_chunk=traced_once(jax.vmap(trainer.warmup_chunk), "warmup_chunk"),
        train_chunk=traced_once(vmap_train_chunk(trainer.train_chunk), "train_chunk"),
        evaluate=spread(jax.jit(jax.vmap(trainer.evaluate))),
    )


def eval_keys(root: Array, seed_index: Array, env_steps: int) -> Array:
    """Per-lane evaluation keys for the evaluation at ``env_steps`` (a separate stream),
    from each lane's global seed index ``seed_index`` int ``[lanes]``."""
    return jax.vmap(lambda i: jax.random.fold_in(jax.random.fold_in(root, i), env_steps))(
        jnp.asarray(seed_index))


def state_template(plan: RunPlan) -> TrainState:
    """Shapes and dtypes of the vmapped train state of this process's lanes (nothing
    compiled)."""
    return jax.eval_shape(jax.vmap(make_train(plan.program).init), plan.keys())


def collector(plan: RunPlan):
    """The jitted loop's part of a run (``driver.Collector``): each chunk one compiled call
    over this process's lanes, evaluation a compiled call too; the carry is the train state."""
    config = plan.config
    trainer = make_train(plan.program)  # swept keys: see cuer_jax.sweep
    fns = compile_trainer(trainer, plan.where.sharding)
    keys = plan.keys()
    seed_index = plan.lane_seeds[plan.local]
    eval_root = jax.random.fold_in(jax.random.PRNGKey(config.seed), 0x5EED)

    def start(restored: Restored | None) -> TrainState:
        if restored is None:
            return sweep.apply(fns.init(keys), plan.lane_points[plan.local], trainer.agent)
        return jax.device_put(restored.state, plan.where.sharding)

    def chunk(state: TrainState, learn: bool) -> tuple[TrainState, dict]:
        state, metrics = (fns.train_chunk if learn else fns.warmup_chunk)(state)
        return state, jax.device_get(metrics)

    def evaluate(state: TrainState, env_steps: int):
        keys = eval_keys(eval_root, seed_index, env_steps)
        result = jax.device_get(fns.evaluate(state.agent, keys)), {}
        return lambda: result

    return Collector(jax.eval_shape(jax.vmap(trainer.init), keys), start, chunk, evaluate,
                     lambda state: state, lambda state: None, lambda: None)
