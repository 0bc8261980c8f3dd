"""A peer for issue 43 goal 4: a one-file JAX TD3 in CleanRL's style, one seed per process.

flax.linen MLPs, optax adam, a NumPy ring replay buffer on the host, one Gymnasium env stepped
in Python and one jitted update (critic step, and every ``policy_delay`` steps the actor and
Polyak target step) per env step. The thesis's settings: 2x256 MLPs, batch 256, a 1M buffer,
25k random warm-up steps, lr 3e-4, gamma 0.99, tau 0.005, policy delay 2, target noise 0.2
clipped at 0.5, exploration noise 0.1.

    python benchmarks/peer_td3.py --steps 27000 --warmup 25000 --json /tmp/td3.json

Prints (and with --json writes) env-steps/s of the warm-up (random actions, no updates) and of
the training phase, timed after its first ``--compile-steps`` steps (they compile the update
and the policy). With ``--eval-every N`` it is also a reference for learning: every N env steps
``--eval-episodes`` deterministic episodes on an env of its own, a JSON line each (then the
timings include them):

    python benchmarks/peer_td3.py --env Walker2d-v4 --steps 300000 --eval-every 25000
"""

from __future__ import annotations

import argparse
import json
import time
from functools import partial

import flax
import flax.linen as nn
import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import optax
from barrier import wait_for_peers
from flax.training.train_state import TrainState


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="Hopper-v4")
    p.add_argument("--steps", type=int, default=1_000_000, help="env steps in all")
    p.add_argument("--warmup", type=int, default=25_000, help="random-action steps first")
    p.add_argument("--compile-steps", type=int, default=100,
                   help="training steps left out of the training phase's timing")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--json", default=None, help="write the figures here")
    p.add_argument("--barrier", default=None,
                   help="DIR:N: start the loop once N processes reached it (benchmarks/peers.py)")
    p.add_argument("--buffer-size", type=int, default=1_000_000)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--tau", type=float, default=0.005)
    p.add_argument("--policy-delay", type=int, default=2)
    p.add_argument("--target-noise", type=float, default=0.2)
    p.add_argument("--noise-clip", type=float, default=0.5)
    p.add_argument("--exploration-noise", type=float, default=0.1)
    p.add_argument("--eval-every", type=int, default=0, help="env steps; 0: no evaluations")
    p.add_argument("--eval-episodes", type=int, default=5)
    return p.parse_args(argv)


def evaluate(env, policy, params, episodes: int) -> float:
    """Mean return of ``episodes`` deterministic episodes (the actor's action, no noise)."""
    total = 0.0
    for _ in range(episodes):
        obs, _ = env.reset()
        done = False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(np.asarray(policy(params, obs)))
            total += float(reward)
            done = terminated or truncated
    return total / episodes



class Critic(nn.Module):
    @nn.compact
    def __call__(self, obs, action):
        x = jnp.concatenate([obs, action], -1)
        x = nn.relu(nn.Dense(256)(x))
        x = nn.relu(nn.Dense(256)(x))
        return nn.Dense(1)(x).squeeze(-1)


class Actor(nn.Module):
    action_dim: int
    scale: np.ndarray
    bias: np.ndarray

    @nn.compact
    def __call__(self, obs):
        x = nn.relu(nn.Dense(256)(obs))
        x = nn.relu(nn.Dense(256)(x))
        return nn.tanh(nn.Dense(self.action_dim)(x)) * self.scale + self.bias


class State(TrainState):
    target_params: flax.core.FrozenDict


class Buffer:
    """A ring of the last ``capacity`` transitions, sampled uniformly with replacement."""

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, rng):
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros((capacity, action_dim), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.done = np.zeros(capacity, np.float32)  # terminated only: time-outs bootstrap
        self.capacity, self.pos, self.size, self.rng = capacity, 0, 0, rng

    def add(self, obs, action, reward, next_obs, terminated):
        i = self.pos
        self.obs[i], self.action[i], self.reward[i] = obs, action, reward
        self.next_obs[i], self.done[i] = next_obs, terminated
        self.pos, self.size = (i + 1) % self.capacity, min(self.size + 1, self.capacity)

    def sample(self, batch_size: int):
        i = self.rng.integers(0, self.size, batch_size)
        return self.obs[i], self.action[i], self.reward[i], self.next_obs[i], self.done[i]


def make_update(args, actor: Actor, critic: Critic, low, high):
    """The jitted update: a critic step, and with ``update_actor`` (every ``policy_delay``
    steps) an actor step and the Polyak step of both targets."""

    @partial(jax.jit, static_argnames="update_actor")
    def update(actor_state, critic_state, batch, key, update_actor):
        obs, action, reward, next_obs, done = batch
        key, noise_key = jax.random.split(key)
        noise = jax.random.normal(noise_key, action.shape) * args.target_noise
        noise = jnp.clip(noise, -args.noise_clip, args.noise_clip) * actor.scale
        next_action = jnp.clip(actor.apply(actor_state.target_params, next_obs) + noise, low, high)
        next_q = jnp.minimum(critic.apply(critic_state.target_params["q1"], next_obs, next_action),
                             critic.apply(critic_state.target_params["q2"], next_obs, next_action))
        target = reward + (1.0 - done) * args.gamma * next_q

        def critic_loss(params):
            return sum(((critic.apply(params[q], obs, action) - target) ** 2).mean()
                       for q in ("q1", "q2"))

        q_loss, grads = jax.value_and_grad(critic_loss)(critic_state.params)
        critic_state = critic_state.apply_gradients(grads=grads)
        actor_loss = jnp.float32(jnp.nan)
        if update_actor:
            def actor_loss_fn(params):
                q = critic.apply(critic_state.params["q1"], obs, actor.apply(params, obs))
                return -q.mean()

            actor_loss, grads = jax.value_and_grad(actor_loss_fn)(actor_state.params)
            actor_state = actor_state.apply_gradients(grads=grads)
            actor_state = actor_state.replace(target_params=optax.incremental_update(
                actor_state.params, actor_state.target_params, args.tau))
            critic_state = critic_state.replace(target_params=optax.incremental_update(
                critic_state.params, critic_state.target_params, args.tau))
        return actor_state, critic_state, key, q_loss, actor_loss

    return update


def main(argv=None) -> dict:
    args = parse_args(argv)
    rng = np.random.default_rng(args.seed)
    key = jax.random.PRNGKey(args.seed)
    env = gym.make(args.env)
    env.action_space.seed(args.seed)
    obs_dim, action_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low, env.action_space.high
    scale, bias = (high - low) / 2.0, (high + low) / 2.0

    actor = Actor(action_dim, scale, bias)
    critic = Critic()
    obs, _ = env.reset(seed=args.seed)
    key, actor_key, q1_key, q2_key = jax.random.split(key, 4)
    actor_params = actor.init(actor_key, obs)
    critic_params = {"q1": critic.init(q1_key, obs, env.action_space.sample()),
                     "q2": critic.init(q2_key, obs, env.action_space.sample())}
    actor_state = State.create(apply_fn=actor.apply, params=actor_params,
                               target_params=actor_params, tx=optax.adam(args.lr))
    critic_state = State.create(apply_fn=critic.apply, params=critic_params,
                                target_params=critic_params, tx=optax.adam(args.lr))
    buffer = Buffer(args.buffer_size, obs_dim, action_dim, rng)

    @jax.jit
    def policy(params, obs):
        return actor.apply(params, obs)

    update = make_update(args, actor, critic, low, high)

    eval_env = gym.make(args.env) if args.eval_every else None
    if eval_env is not None:
        eval_env.reset(seed=args.seed + 10_000)
    evals: list[list[float]] = []
    wait_for_peers(args.barrier)
    returns, episode_return = [], 0.0
    losses = {"critic": float("nan"), "actor": float("nan")}
    t_start = time.perf_counter()
    t_warm = t_train = None
    for step in range(args.steps):
        if step == args.warmup:
            t_warm = time.perf_counter()
        if step == args.warmup + args.compile_steps:
            t_train = time.perf_counter()
        if step < args.warmup:
            action = env.action_space.sample()
        else:
            action = np.asarray(policy(actor_state.params, obs))
            action = np.clip(action + rng.normal(0.0, scale * args.exploration_noise), low, high)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buffer.add(obs, action, reward, next_obs, terminated)
        episode_return += float(reward)
        if terminated or truncated:
            returns.append(episode_return)
            episode_return = 0.0
            obs, _ = env.reset()
        else:
            obs = next_obs
        if step >= args.warmup:
            delayed = (step - args.warmup) % args.policy_delay == 0
            actor_state, critic_state, key, q_loss, a_loss = update(
                actor_state, critic_state, buffer.sample(args.batch_size), key, delayed)
            if (step - args.warmup) % 1000 == 0 or step == args.steps - 1:  # a sync: rarely
                losses["critic"] = float(q_loss)
                if delayed:
                    losses["actor"] = float(a_loss)
        if eval_env is not None and (step + 1) % args.eval_every == 0:
            evals.append([step + 1, evaluate(eval_env, policy, actor_state.params,
                                             args.eval_episodes)])
            print(json.dumps({"env_steps": evals[-1][0], "eval_return_mean": evals[-1][1]}),
                  flush=True)
    jax.block_until_ready(actor_state.params)
    t_end = time.perf_counter()

    warm_steps = min(args.warmup, args.steps)
    train_steps = args.steps - args.warmup - args.compile_steps
    out = {
        "peer": "cleanrl_td3_jax", "env": args.env, "seed": args.seed, "steps": args.steps,
        "warmup": args.warmup, "compile_steps": args.compile_steps,
        "device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(),
        "warmup_sps": warm_steps / ((t_warm or t_end) - t_start) if warm_steps else None,
        "train_sps": train_steps / (t_end - t_train) if t_train and train_steps > 0 else None,
        "compile_s": (t_train - t_warm) if t_train and t_warm else None,
        "wall_s": t_end - t_start, "critic_loss": losses["critic"], "actor_loss": losses["actor"],
        "episodes": len(returns),
        "return_last10": float(np.mean(returns[-10:])) if returns else None,
        "evals": evals,
    }
    print(json.dumps(out))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f)
    return out


if __name__ == "__main__":
    main()
