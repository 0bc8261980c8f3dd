"""TD3 + CUER in one file, from the library's public pieces.

Corrected Uniform Experience Replay (CUER; arXiv 2406.09030) as integer quotas: every new
transition gets K = B * G / E draws, each draw spends one, and a batch draws slots in
proportion to what they have left, so every transition is replayed about K times in its life.
This file writes out the loop that ``python -m cuer_jax.train`` runs for TD3 + CUER on a JAX
env (``cuer_jax/loop.py`` with ``cuer_jax/learner.py``): the same keys, the same order, the same
numbers. The test suite checks the final parameters are bit for bit the trainer's on CPU when
grad_steps is a multiple of policy_delay (every update's phase is then fixed in both); with
other G the trainer runs each phase in a loop of its own and the two agree to float rounding.

    python examples/td3_cuer.py                   # TD3 + CUER on Pendulum, one seed
    python examples/td3_cuer.py seeds=4 total_steps=20000

Per iteration: E env steps -> the sampler learns the E new slots (``on_add``) -> G times:
draw a batch from the quota tree, read it (this step's transitions included), one TD3 update,
spend the batch's quotas (``on_sampled``) -> write the E transitions into the ring buffer.
"""

from __future__ import annotations

import ast
import sys

import jax
import jax.numpy as jnp
import numpy as np

from cuer_jax.agents import TD3Config, Transition, make_td3
from cuer_jax.envs import make_env
from cuer_jax.replay import cuer, storage

# All hyperparameters (the trainer's defaults: configs/config.yaml with algo=td3, sampler=cuer).
CONFIG = {
    "env": "pendulum",  # a JAX env (cuer_jax.envs.ENV_NAMES)
    "num_envs": 1,  # E: envs stepped per iteration
    "total_steps": 12_000,  # env steps per seed, warm-up included
    "warmup_steps": 2_000,  # uniformly random actions, no learning
    "batch_size": 256,  # B
    "grad_steps": 1,  # G: gradient steps per iteration
    "buffer_capacity": 100_000,
    "initial_quota": None,  # CUER's K; None = ceil(B * G / E)
    "hidden_sizes": [256, 256],
    "actor_lr": 3e-4,
    "critic_lr": 3e-4,
    "gamma": 0.99,
    "tau": 0.005,
    "policy_noise": 0.2,
    "noise_clip": 0.5,
    "policy_delay": 2,
    "exploration_noise": 0.1,
    "eval_episodes": 10,  # deterministic episodes at the end
    "seed": 0,
    "seeds": 1,  # independent seeds, vmapped
}


def make_train(c: dict):
    """``train(key) -> (agent_state, final eval returns [eval_episodes])`` for one seed."""
    e, g, b = c["num_envs"], c["grad_steps"], c["batch_size"]
    env = make_env(c["env"], e)
    eval_env = make_env(c["env"], c["eval_episodes"], resets="every_step")
    agent = make_td3(env.obs_dim, env.action_dim, TD3Config(
        hidden_sizes=c["hidden_sizes"], actor_lr=c["actor_lr"], critic_lr=c["critic_lr"],
        gamma=c["gamma"], tau=c["tau"], policy_noise=c["policy_noise"],
        noise_clip=c["noise_clip"], policy_delay=c["policy_delay"],
        exploration_noise=c["exploration_noise"]))
    sampler = cuer(c["buffer_capacity"], b, initial_quota=c["initial_quota"], grad_steps=g,
                   num_envs=e)
    obs = jnp.zeros((env.obs_dim,), jnp.float32)
    example = Transition(obs=obs, action=jnp.zeros((env.action_dim,), jnp.float32),
                         reward=jnp.zeros((), jnp.float32), next_obs=obs,
                         terminal=jnp.zeros((), jnp.float32))

    def env_step(carry, action, key):
        """E env steps; the transition keeps the true next obs, ``terminal`` only on
        termination (a time limit bootstraps)."""
        agent_state, sampler_state, buffer, env_state, rng = carry
        env_state, ts = env.step(env_state, action, key)
        transition = Transition(obs=carry[3].obs, action=action, reward=ts.reward,
                                next_obs=ts.next_obs, terminal=ts.terminated)
        # The sampler learns the slots the E transitions will take.
        sampler_state = sampler.on_add(sampler_state, storage.next_slots(buffer, e))
        return (agent_state, sampler_state, buffer, env_state, rng), transition

    def warmup_iteration(carry, _):
        rng, k_act, k_env = jax.random.split(carry[4], 3)
        action = jax.random.uniform(k_act, (e, env.action_dim), jnp.float32, -1.0, 1.0)
        carry, transition = env_step(carry[:4] + (rng,), action, k_env)
        agent_state, sampler_state, buffer, env_state, rng = carry
        buffer, _ = storage.add(buffer, transition)
        return (agent_state, sampler_state, buffer, env_state, rng), None

    def update(agent_state, data, weights, key, iteration, t):
        """TD3 update t of ``iteration`` (int32 ``[]``, the same for every seed). Only the
        branch of the update's phase is compiled: TD3 trains its actor on steps that are a
        multiple of policy_delay, and phases 1.. of the delay are one and the same update."""
        delay = c["policy_delay"]
        if g % delay == 0:  # every iteration starts at phase 0: the phase is t % delay
            return agent.update(agent_state, data, weights, key, t % delay)
        return jax.lax.cond((iteration * g + t) % delay == 0,
                            lambda: agent.update(agent_state, data, weights, key, 0),
                            lambda: agent.update(agent_state, data, weights, key, 1))

    def train_iteration(carry, iteration):
        rng, k_act, k_env, k_update = jax.random.split(carry[4], 4)
        action = agent.act(carry[0], carry[3].obs, k_act, False)
        carry, transition = env_step(carry[:4] + (rng,), action, k_env)
        agent_state, sampler_state, buffer, env_state, rng = carry
        # Each gradient step: its own draw key and update key.
        sample_keys, update_keys = jnp.moveaxis(
            jax.vmap(jax.random.split)(jax.random.split(k_update, g)), 1, 0)
        token = jnp.zeros((), jnp.int32)
        for t in range(g):
            batch = sampler.sample(sampler_state, sample_keys[t])
            # Read before this step's write: the batch sees the E new transitions too.
            data = storage.gather_pending(buffer, batch.indices, transition)
            agent_state, info = update(agent_state, data, batch.weights, update_keys[t],
                                       iteration, t)
            sampler_state = sampler.on_sampled(sampler_state, batch.indices, info["td_error"])
            token = token + storage.read_token(data)
        # Written after every read (the token), so XLA:CPU updates the buffer in place.
        buffer, _ = storage.add_after(buffer, transition, token)
        return (agent_state, sampler_state, buffer, env_state, rng), None

    def evaluate(agent_state, key):
        k_reset, key = jax.random.split(key)
        env_state, _ = eval_env.reset(k_reset)

        def step(carry, k):
            env_state, finished, returns = carry
            action = agent.act(agent_state, env_state.obs, k, True)
            env_state, ts = eval_env.step(env_state, action, k)
            done = jnp.maximum(ts.terminated, ts.truncated) > 0
            returns = jnp.where(done & ~finished, ts.episode_return, returns)
            return (env_state, finished | done, returns), None

        k = c["eval_episodes"]
        start = (env_state, jnp.zeros((k,), bool), jnp.zeros((k,), jnp.float32))
        (_, _, returns), _ = jax.lax.scan(step, start,
                                          jax.random.split(key, eval_env.episode_length))
        return returns

    def train(key):
        k_agent, k_env, rng = jax.random.split(key, 3)
        env_state, _ = env.reset(k_env)
        carry = (agent.init(k_agent), sampler.init(), storage.init(example, c["buffer_capacity"]),
                 env_state, rng)
        # The settings in the states (learning rates, quota, ...) stay run-time values, as
        # in the trainer, whose init is a program of its own: without the barrier XLA would
        # compile them into the loops as constants, which rounds some products differently.
        carry = jax.lax.optimization_barrier(carry)
        carry, _ = jax.lax.scan(warmup_iteration, carry, None, c["warmup_steps"] // e)
        iterations = jnp.arange((c["total_steps"] - c["warmup_steps"]) // e, dtype=jnp.int32)
        carry, _ = jax.lax.scan(train_iteration, carry, iterations)
        return carry[0], evaluate(carry[0], jax.random.fold_in(key, 1))

    return train


def main(argv: list[str]) -> None:
    config = dict(CONFIG)
    for item in argv:  # key=value overrides of CONFIG, values as Python literals
        key, _, value = item.partition("=")
        if key not in config:
            raise SystemExit(f"unknown key {key!r}; keys: {', '.join(config)}")
        config[key] = ast.literal_eval(value)
    keys = jax.random.split(jax.random.PRNGKey(config["seed"]), config["seeds"])
    _, returns = jax.jit(jax.vmap(make_train(config)))(keys)
    for seed, r in enumerate(np.asarray(returns)):
        print(f"seed {seed}: mean return of {r.size} deterministic episodes {r.mean():.1f}")


if __name__ == "__main__":
    main(sys.argv[1:])
