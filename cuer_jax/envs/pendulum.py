"""Pendulum-v1 (gymnasium's classic-control swing-up) in pure JAX.

Same equations and constants as gymnasium's ``Pendulum-v1``: ``max_speed=8``, ``max_torque=2``,
``dt=0.05``, ``g=10``, ``m=1``, ``l=1``; observation ``[cos th, sin th, thdot]``; reward
``-(angle_normalize(th)^2 + 0.1 thdot^2 + 0.001 u^2)`` computed from the state *before* the
update; initial ``th ~ U[-pi, pi]``, ``thdot ~ U[-1, 1]``. It never terminates and is truncated
at the time limit (200 by default). The action in [-1, 1] is scaled to a torque in [-2, 2].

A uniformly random policy scores about -1200..-1500 per episode; a trained one about -150..-200.
Computation is in float32 (gymnasium uses float64 for the state).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from cuer_jax.envs.base import VecEnv, build_vec_env

MAX_SPEED = 8.0
MAX_TORQUE = 2.0
DT = 0.05
G = 10.0
M = 1.0
L = 1.0
DEFAULT_EPISODE_LENGTH = 200


def angle_normalize(x: jax.Array) -> jax.Array:
    """Wrap an angle to [-pi, pi)."""
    return ((x + jnp.pi) % (2 * jnp.pi)) - jnp.pi


def pendulum_obs(state: jax.Array) -> jax.Array:
    """``state [..., 2] = (th, thdot)`` -> ``obs [..., 3] = (cos th, sin th, thdot)``."""
    th, thdot = state[..., 0], state[..., 1]
    return jnp.stack([jnp.cos(th), jnp.sin(th), thdot], axis=-1)


def pendulum_dynamics(state: jax.Array, torque: jax.Array) -> tuple[jax.Array, jax.Array]:
    """One Pendulum-v1 step for a single env.

    Args:
        state: ``[2]`` (th, thdot).
        torque: ``[]`` or ``[1]`` torque; clipped to [-max_torque, max_torque].

    Returns:
        ``(new_state [2], reward [])``.
    """
    th, thdot = state[0], state[1]
    u = jnp.clip(jnp.reshape(torque, ()), -MAX_TORQUE, MAX_TORQUE)
    cost = angle_normalize(th) ** 2 + 0.1 * thdot**2 + 0.001 * u**2
    new_thdot = thdot + (3 * G / (2 * L) * jnp.sin(th) + 3.0 / (M * L**2) * u) * DT
    new_thdot = jnp.clip(new_thdot, -MAX_SPEED, MAX_SPEED)
    new_th = th + new_thdot * DT
    return jnp.stack([new_th, new_thdot]), -cost


def _reset(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    high = jnp.array([jnp.pi, 1.0], jnp.float32)
    state = jax.random.uniform(key, (2,), jnp.float32, minval=-high, maxval=high)
    return state, pendulum_obs(state)


def _step(state: jax.Array, action: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    new_state, reward = pendulum_dynamics(state, action[0] * MAX_TORQUE)
    return new_state, pendulum_obs(new_state), reward, jnp.zeros((), jnp.float32)


def make_pendulum(
    num_envs: int, episode_length: int = DEFAULT_EPISODE_LENGTH, resets: str = "pool"
) -> VecEnv:
    """E vectorised Pendulum-v1 envs: obs_dim 3, action_dim 1, core state ``[E, 2]``."""
    return build_vec_env(
        name="pendulum",
        obs_dim=3,
        action_dim=1,
        num_envs=num_envs,
        episode_length=episode_length,
        single_reset=_reset,
        single_step=_step,
        resets=resets,
    )
