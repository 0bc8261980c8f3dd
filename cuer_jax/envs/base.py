"""Common functional interface for vectorised JAX-native environments.

An environment is a :class:`VecEnv`: a few static facts plus two pure functions that step
``num_envs`` (E) copies of one task at once. Both functions are jittable, can be vmapped over
an outer seed axis and used inside ``lax.scan``::

    env = make_env("pendulum", num_envs=8)
    state, obs = env.reset(key)                       # obs [E, obs_dim]
    state, ts = env.step(state, action, step_key)     # action [E, action_dim] in [-1, 1]

Episodes end by termination (the MDP reached an absorbing state: do not bootstrap) or by
truncation at the time limit (bootstrap from ``ts.next_obs``). Finished envs are reset in the
same call with fresh keys: ``ts.obs`` is the observation to act on next (a reset observation
where an episode just ended), while ``ts.next_obs`` is always the true next observation of the
transition, so ``(obs_t, a_t, r_t, ts.next_obs, ts.terminated)`` is a correct replay tuple.

:func:`build_vec_env` turns a single-env ``reset``/``step`` pair into a :class:`VecEnv` and owns
the time limit, the auto-reset and the episode statistics; the task modules only write the
single-env physics.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


class EnvState(NamedTuple):
    """Pytree carried between ``step`` calls. Every leaf has a leading axis of size E.

    Attributes:
        core: the backend's own state pytree (e.g. a brax ``State``), leaves ``[E, ...]``.
        obs: ``[E, obs_dim]`` float32, the observation to act on next (same as the last
            returned ``obs``).
        step_count: ``[E]`` int32, steps taken in the current episode (its running length).
        episode_return: ``[E]`` float32, undiscounted return of the current episode so far.
    """

    core: Any
    obs: jax.Array
    step_count: jax.Array
    episode_return: jax.Array


class EnvStep(NamedTuple):
    """What one vectorised step returns (all leading axes are E).

    Attributes:
        obs: ``[E, obs_dim]`` observation to act on next; for envs whose episode just ended it
            is the first observation of the fresh episode.
        next_obs: ``[E, obs_dim]`` the true next observation of this transition (the real final
            observation where an episode ended).
        reward: ``[E]`` float32.
        terminated: ``[E]`` float32, 1.0 where the MDP terminated (no bootstrap).
        truncated: ``[E]`` float32, 1.0 where the time limit was hit without terminating.
        episode_return: ``[E]`` float32, return of the episode that just ended (0 elsewhere).
        episode_length: ``[E]`` int32, length of the episode that just ended (0 elsewhere).
    """

    obs: jax.Array
    next_obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    episode_return: jax.Array
    episode_length: jax.Array


ResetFn = Callable[[jax.Array], tuple[EnvState, jax.Array]]
StepFn = Callable[[EnvState, jax.Array, jax.Array], tuple[EnvState, EnvStep]]


class VecEnv(NamedTuple):
    """Static facts and pure functions of E vectorised envs (the config is closed over).

    ``reset(key) -> (state, obs [E, obs_dim])``;
    ``step(state, action [E, action_dim] in [-1, 1], key) -> (state, EnvStep)``.
    Actions outside [-1, 1] are clipped. ``step`` is deterministic given ``(state, action,
    key)``; the key is only used for the resets of envs that finish in this step.

    A ``VecEnv`` is itself a NamedTuple (so a pytree holding strings and functions): close over
    it in jitted code rather than passing it as a traced argument.
    """

    name: str
    obs_dim: int
    action_dim: int
    num_envs: int
    episode_length: int
    reset: ResetFn
    step: StepFn


# Single-env functions that a task provides (no leading E axis):
#   reset(key) -> (core, obs [obs_dim])
#   step(core, action [action_dim] in [-1, 1])
#       -> (core, next_obs [obs_dim], reward [], terminated [] (float or bool))
SingleReset = Callable[[jax.Array], tuple[Any, jax.Array]]
SingleStep = Callable[[Any, jax.Array], tuple[Any, jax.Array, jax.Array, jax.Array]]


def _select(mask: jax.Array, on_true: Any, on_false: Any) -> Any:
    """Per-env ``where`` over two pytrees whose leaves have a leading E axis; keeps the dtypes
    of ``on_false`` so a ``lax.scan`` carry keeps its type."""

    def sel(x: jax.Array, y: jax.Array) -> jax.Array:
        m = mask.reshape(mask.shape + (1,) * (jnp.ndim(y) - 1))
        return jnp.where(m, x, y).astype(jnp.result_type(y))

    return jax.tree.map(sel, on_true, on_false)


def build_vec_env(
    name: str,
    obs_dim: int,
    action_dim: int,
    num_envs: int,
    episode_length: int,
    single_reset: SingleReset,
    single_step: SingleStep,
    lazy_reset: bool = True,
) -> VecEnv:
    """Vectorise a single-env ``reset``/``step`` pair over ``num_envs`` with time limit,
    auto-reset and episode statistics.

    A ``step`` in which any env finishes runs one ``jax.vmap``-ed reset over E fresh keys split
    from the step key and keeps it only for the envs that just finished (``jnp.where`` over the
    state pytree), so every episode starts from its own random initial state. With
    ``lazy_reset`` (default) that reset sits in a ``lax.cond`` on "any env done" and is skipped
    on the other steps; the results are the same either way. Under an outer ``jax.vmap`` (over
    seeds) the cond becomes a select, i.e. the reset is computed every step. Measured cost of
    the reset on this 2-core CPU, hopper/spring E=64: raw brax 37.5k env-steps/s, lazy 32.5k,
    always-reset 29.7k; pendulum E=64: lazy 6.1M, always-reset 3.8M.

    Args:
        name: env name reported in ``VecEnv.name``.
        obs_dim, action_dim: flat observation / action sizes.
        num_envs: E, static.
        episode_length: time limit; an episode that survives ``episode_length`` steps is
            truncated on its last step.
        single_reset: ``key -> (core, obs [obs_dim])``.
        single_step: ``(core, action [action_dim]) -> (core, next_obs, reward, terminated)``;
            it must be deterministic (randomness only through reset keys).
        lazy_reset: skip the reset computation on steps where no env finished.
    """
    if not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
    if not isinstance(episode_length, int) or episode_length < 1:
        raise ValueError(f"episode_length must be a positive int, got {episode_length!r}")
    v_reset = jax.vmap(single_reset)
    v_step = jax.vmap(single_step)

    def reset(key: jax.Array) -> tuple[EnvState, jax.Array]:
        """key -> (state, obs [E, obs_dim])."""
        core, obs = v_reset(jax.random.split(key, num_envs))
        obs = obs.astype(jnp.float32)
        state = EnvState(
            core=core,
            obs=obs,
            step_count=jnp.zeros((num_envs,), jnp.int32),
            episode_return=jnp.zeros((num_envs,), jnp.float32),
        )
        return state, obs

    def step(state: EnvState, action: jax.Array, key: jax.Array) -> tuple[EnvState, EnvStep]:
        """(state, action [E, action_dim] in [-1, 1], key) -> (state, EnvStep)."""
        if jnp.shape(action) != (num_envs, action_dim):
            raise ValueError(
                f"{name}: action must have shape {(num_envs, action_dim)}, got {jnp.shape(action)}"
            )
        action = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
        core, next_obs, reward, term = v_step(state.core, action)
        next_obs = next_obs.astype(jnp.float32)
        reward = reward.astype(jnp.float32).reshape(num_envs)
        terminated = term.reshape(num_envs) > 0.5
        step_count = state.step_count + 1
        truncated = (step_count >= episode_length) & ~terminated
        done = terminated | truncated
        episode_return = state.episode_return + reward

        def with_resets(operand):
            core, next_obs = operand
            reset_core, reset_obs = v_reset(jax.random.split(key, num_envs))
            core = _select(done, reset_core, core)
            return core, _select(done, reset_obs.astype(jnp.float32), next_obs)

        if lazy_reset:
            core, obs = jax.lax.cond(jnp.any(done), with_resets, lambda o: o, (core, next_obs))
        else:
            core, obs = with_resets((core, next_obs))
        # keep the carried dtypes stable for lax.scan
        core = jax.tree.map(lambda new, old: new.astype(jnp.result_type(old)), core, state.core)
        new_state = EnvState(
            core=core,
            obs=obs,
            step_count=jnp.where(done, 0, step_count).astype(jnp.int32),
            episode_return=jnp.where(done, 0.0, episode_return).astype(jnp.float32),
        )
        ts = EnvStep(
            obs=obs,
            next_obs=next_obs,
            reward=reward,
            terminated=terminated.astype(jnp.float32),
            truncated=truncated.astype(jnp.float32),
            episode_return=jnp.where(done, episode_return, 0.0).astype(jnp.float32),
            episode_length=jnp.where(done, step_count, 0).astype(jnp.int32),
        )
        return new_state, ts

    return VecEnv(
        name=name,
        obs_dim=int(obs_dim),
        action_dim=int(action_dim),
        num_envs=num_envs,
        episode_length=episode_length,
        reset=reset,
        step=step,
    )
