"""TD3 + CUER in one file, from the library's public pieces.

Corrected Uniform Experience Replay (CUER; arXiv 2406.09030) as integer quotas: every new
transition gets K = B * G / E draws, each draw spends one, and a batch draws slots in
proportion to what they have left, so every transition is replayed about K times in its life.
This file writes out the loop that ``python -m cuer_jax.train`` runs for TD3 + CUER on a JAX
env (``cuer_jax/loop.py`` with ``cuer_jax/learner.py``): the same keys, the same order, the same
numbers. Where that holds to the last bit: on CPU (one machine), with the same jax and
jaxlib, and with the XLA:CPU flags the trainer's command sets (``cuer_jax.xla_flags``; ``main``
below sets them too). There, for the same settings, the final state (parameters, targets,
optimiser states, the sampler's quotas and counters, the replay buffer, the env state, the
key) and the final evaluation returns equal the trainer's bit for bit. ``tests/test_example.py``
checks it at the defaults (total_steps shortened) and at small sizes with E = 2, G = 2 and
E = 1, G = 3; the full defaults were compared on jaxlib 0.10.2 and 0.12.1. Without those flags
(jaxlib 0.10: XLA's MLIR fusion emitters, whose rounding depends on the program around a
fusion) some settings, e.g. G = 3, differ in the last bits; on a GPU the trainer runs G's
phases in loops of their own (``cuer_jax/schedule.py``), so the two compute the same thing
but need not round alike.

    python examples/td3_cuer.py                   # TD3 + CUER on Pendulum, one seed
    python examples/td3_cuer.py seeds=4 total_steps=20000

Each seed's mean return printed is the one on the ``seeds  final returns`` line of
``python -m cuer_jax.train`` given the same settings (there: ``seeds=4 total_steps=20000``).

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

from cuer_jax import xla_flags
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
        """TD3 update t of ``iteration`` (int32 ``[]``, the same for every seed). TD3 trains
        its actor on steps that are a multiple of policy_delay: with G a multiple of the
        delay the step's phase is t % delay, known while tracing, and only its branch is
        compiled; otherwise the phase is a traced int32 and only the actor step branches on
        it (the critic step is compiled once, outside the branch), as in the trainer on CPU."""
        delay = c["policy_delay"]
        if g % delay == 0:  # every iteration starts at phase 0: the phase is t % delay
            return agent.update(agent_state, data, weights, key, t % delay)
        return agent.update(agent_state, data, weights, key, (iteration * g + t) % delay)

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

    def init(key):
        """One seed's starting carry: (agent, sampler, buffer, env state, key)."""
        k_agent, k_env, rng = jax.random.split(key, 3)
        env_state, _ = env.reset(k_env)
        return (agent.init(k_agent), sampler.init(), storage.init(example, c["buffer_capacity"]),
                env_state, rng)

    def train(carry, eval_key):
        carry, _ = jax.lax.scan(warmup_iteration, carry, None, c["warmup_steps"] // e)
        iterations = jnp.arange((c["total_steps"] - c["warmup_steps"]) // e, dtype=jnp.int32)
        carry, _ = jax.lax.scan(train_iteration, carry, iterations)
        return carry, evaluate(carry[0], eval_key)

    return init, train


def train_seeds(c: dict):
    """Every seed: (final carries, final eval returns ``[seeds, eval_episodes]``)."""
    init, train = make_train(c)
    keys = jax.random.split(jax.random.PRNGKey(c["seed"]), c["seeds"])
    # The trainer's evaluation keys: a stream of their own, per seed and env step.
    eval_root = jax.random.fold_in(jax.random.PRNGKey(c["seed"]), 0x5EED)
    eval_keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.fold_in(eval_root, i),
                                                      c["total_steps"]))(
        jnp.arange(c["seeds"]))
    # Two programs, as in the trainer: the settings init puts in the states (learning rates,
    # noise scales, quota) reach the loops as per-seed arrays. In one program they would be
    # constants, which XLA sinks into the loops and reassociates products with: the
    # exploration noise came out (0.1 * sqrt2) * erfinv(u), an ulp off the trainer's.
    carry = jax.jit(jax.vmap(init))(keys)
    return jax.jit(jax.vmap(train))(carry, eval_keys)


def main(argv: list[str]) -> None:
    xla_flags.apply()  # the trainer's XLA:CPU flags, before the first JAX computation
    config = dict(CONFIG)
    for item in argv:  # key=value overrides of CONFIG, values as Python literals
        key, _, value = item.partition("=")
        if key not in config:
            raise SystemExit(f"unknown key {key!r}; keys: {', '.join(config)}")
        config[key] = ast.literal_eval(value)
    _, returns = train_seeds(config)
    for seed, r in enumerate(np.asarray(returns)):
        print(f"seed {seed}: mean return of {r.size} deterministic episodes {r.mean():.1f}")


if __name__ == "__main__":
    main(sys.argv[1:])
