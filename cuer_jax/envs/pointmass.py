"""PointMass: a tiny 2-D goal-reaching task WITH termination, for terminal-vs-truncation tests.

A point at ``pos`` in the box ``[-1, 1]^2`` must reach a goal drawn in the same box. The action
in [-1, 1]^2 is a velocity: ``pos' = clip(pos + max_step * a, -1, 1)``. The reward is
``-|pos' - goal|`` every step; the episode terminates (``terminated=1``) when
``|pos' - goal| < goal_radius`` and is truncated at the time limit (50 by default).
Observation ``[px, py, gx, gy]``. Initial position and goal are ``U[-1, 1]^2`` each, drawn from
the reset key; the dynamics are deterministic. A greedy policy
``a = clip((goal - pos) / max_step, -1, 1)`` reaches any goal within 29 steps (box diagonal
2.83 / 0.1); a random policy rarely does.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from cuer_jax.envs.base import VecEnv, build_vec_env

DEFAULT_EPISODE_LENGTH = 50


def make_pointmass(
    num_envs: int,
    episode_length: int = DEFAULT_EPISODE_LENGTH,
    max_step: float = 0.1,
    goal_radius: float = 0.1,
    resets: str = "pool",
) -> VecEnv:
    """E vectorised PointMass envs: obs_dim 4, action_dim 2, core state ``[E, 4]`` (pos, goal)."""

    def reset(key: jax.Array) -> tuple[jax.Array, jax.Array]:
        state = jax.random.uniform(key, (4,), jnp.float32, minval=-1.0, maxval=1.0)
        return state, state

    def step(
        state: jax.Array, action: jax.Array
    ) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        pos, goal = state[:2], state[2:]
        pos = jnp.clip(pos + max_step * action, -1.0, 1.0)
        dist = jnp.linalg.norm(pos - goal)
        new_state = jnp.concatenate([pos, goal])
        return new_state, new_state, -dist, (dist < goal_radius).astype(jnp.float32)

    return build_vec_env(
        name="pointmass",
        obs_dim=4,
        action_dim=2,
        num_envs=num_envs,
        episode_length=episode_length,
        single_reset=reset,
        single_step=step,
        resets=resets,
    )
