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
from jax.custom_batching import custom_vmap

#: How finished envs get their fresh start states (``build_vec_env``'s ``resets``).
RESET_MODES = ("every_step", "lazy", "pool")


class EnvState(NamedTuple):
    """Pytree carried between ``step`` calls. Every leaf has a leading axis of size E.

    Attributes:
        core: the backend's own state pytree (e.g. a brax ``State``), leaves ``[E, ...]``.
        obs: ``[E, obs_dim]`` float32, the observation to act on next (same as the last
            returned ``obs``).
        step_count: ``[E]`` int32, steps taken in the current episode (its running length).
        episode_return: ``[E]`` float32, undiscounted return of the current episode so far.
        pool: start states computed ahead (``resets="pool"`` only, else None).
    """

    core: Any
    obs: jax.Array
    step_count: jax.Array
    episode_return: jax.Array
    pool: ResetPool | None = None


class ResetPool(NamedTuple):
    """E start states computed ahead from fresh keys, handed out in order, each once.

    Attributes:
        core: backend state of the start states, leaves ``[E, ...]``.
        obs: ``[E, obs_dim]`` float32 their first observations.
        used: ``[]`` int32, how many have been handed out (E: empty).
    """

    core: Any
    obs: jax.Array
    used: jax.Array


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


@custom_vmap
def any_in_any_batch(x: jax.Array) -> jax.Array:
    """``jnp.any(x)``, taken also across every ``vmap`` axis of the caller (a scalar that is
    not batched).

    As the predicate of a ``lax.cond`` under a ``vmap`` over seeds, it keeps the cond a cond
    (run the branch if any seed needs it) where a batched predicate would turn it into a
    select that computes both branches on every call. The branch must then leave the seeds
    that did not ask for it bit-for-bit unchanged, so that a seed's numbers do not depend on
    which seeds run beside it.
    """
    return jnp.any(x)


@any_in_any_batch.def_vmap
def _any_in_any_batch_vmap(axis_size, in_batched, x):
    del axis_size, in_batched
    return jnp.any(x), False


def build_vec_env(
    name: str,
    obs_dim: int,
    action_dim: int,
    num_envs: int,
    episode_length: int,
    single_reset: SingleReset,
    single_step: SingleStep,
    resets: str = "pool",
) -> VecEnv:
    """Vectorise a single-env ``reset``/``step`` pair over ``num_envs`` with time limit,
    auto-reset and episode statistics.

    Every episode starts from its own random initial state (fresh keys; never brax's one
    cached start state). How the start states are computed (``resets``):

    - ``"every_step"``: one ``jax.vmap``-ed reset over E keys split from the step key on every
      step, kept (``jnp.where`` over the state) for the envs that just finished.
    - ``"lazy"``: the same in a ``lax.cond`` that skips it on steps where no env finished;
      its predicate is :func:`any_in_any_batch`, so under a ``vmap`` over seeds the cond
      stays a cond (skipped when no env of any seed finished). Same numbers as
      ``"every_step"``. (Slower than it on a CPU: XLA's conditional costs more than it saves.)
    - ``"pool"`` (default): E start states computed ahead (the state's :class:`ResetPool`)
      and handed out in order to the envs that finish; refilled with E fresh resets (a cond
      as above) only when a step's finished envs outnumber the states left, the leftovers
      dropped. One reset per E finished episodes instead of one per step with any finished,
      for one gather of the start states per step and a second copy of the env state in
      memory. Other start states than the other two modes (other keys), drawn from the same
      distribution; the same ones where all E episodes always end together (a time limit,
      no termination: each refill then uses the step's E keys, as ``"every_step"`` does).
      Measured (MJX hopper, 128 envs, random actions, H100): 1.01x raw brax's step time,
      against ``"every_step"``'s 1.23x.

    Args:
        name: env name reported in ``VecEnv.name``.
        obs_dim: flat observation size.
        action_dim: flat action size.
        num_envs: E, static.
        episode_length: time limit; an episode that survives ``episode_length`` steps is
            truncated on its last step.
        single_reset: ``key -> (core, obs [obs_dim])``.
        single_step: ``(core, action [action_dim]) -> (core, next_obs, reward, terminated)``;
            it must be deterministic (randomness only through reset keys).
        resets: one of :data:`RESET_MODES`.
    """
    if not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
    if not isinstance(episode_length, int) or episode_length < 1:
        raise ValueError(f"episode_length must be a positive int, got {episode_length!r}")
    if resets not in RESET_MODES:
        raise ValueError(f"unknown resets {resets!r}; valid: {', '.join(RESET_MODES)}")
    v_reset = jax.vmap(single_reset)
    v_step = jax.vmap(single_step)

    def fresh(key: jax.Array) -> tuple[Any, jax.Array]:
        core, obs = v_reset(jax.random.split(key, num_envs))
        return core, obs.astype(jnp.float32)

    def reset(key: jax.Array) -> tuple[EnvState, jax.Array]:
        """key -> (state, obs [E, obs_dim])."""
        core, obs = fresh(key)
        pool = None
        if resets == "pool":
            # Starts empty (used = E; the zeros are never read): the first finished env fills
            # it. Zeros rather than the start state itself, so no two leaves share a buffer.
            pool = ResetPool(core=jax.tree.map(jnp.zeros_like, core), obs=jnp.zeros_like(obs),
                             used=jnp.asarray(num_envs, jnp.int32))
        state = EnvState(
            core=core,
            obs=obs,
            step_count=jnp.zeros((num_envs,), jnp.int32),
            episode_return=jnp.zeros((num_envs,), jnp.float32),
            pool=pool,
        )
        return state, obs

    def restart_from_resets(core, next_obs, done, key):
        def with_resets(operand):
            core, next_obs = operand
            reset_core, reset_obs = fresh(key)
            return _select(done, reset_core, core), _select(done, reset_obs, next_obs)

        if resets == "every_step":
            return with_resets((core, next_obs))
        return jax.lax.cond(any_in_any_batch(done), with_resets, lambda o: o, (core, next_obs))

    def restart_from_pool(core, next_obs, done, pool, key):
        finished = jnp.sum(done, dtype=jnp.int32)
        short = pool.used + finished > num_envs  # per seed; [] here

        def refill(pool):
            new_core, new_obs = fresh(key)
            new = ResetPool(core=new_core, obs=new_obs, used=jnp.zeros((), jnp.int32))
            # seeds that were not short keep their pool exactly (see any_in_any_batch)
            return jax.tree.map(lambda n, o: jnp.where(short, n, o).astype(o.dtype), new, pool)

        pool = jax.lax.cond(any_in_any_batch(short), refill, lambda p: p, pool)
        # the k-th finished env (in env order) takes the pool's next-k-th start state
        src = jnp.clip(pool.used + jnp.cumsum(done, dtype=jnp.int32) - 1, 0, num_envs - 1)
        core = _select(done, jax.tree.map(lambda x: x[src], pool.core), core)
        obs = _select(done, pool.obs[src], next_obs)
        return core, obs, pool._replace(used=pool.used + finished)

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

        pool = state.pool
        if resets == "pool":
            core, obs, pool = restart_from_pool(core, next_obs, done, pool, key)
        else:
            core, obs = restart_from_resets(core, next_obs, done, key)
        # keep the carried dtypes stable for lax.scan
        core = jax.tree.map(lambda new, old: new.astype(jnp.result_type(old)), core, state.core)
        new_state = EnvState(
            core=core,
            obs=obs,
            step_count=jnp.where(done, 0, step_count).astype(jnp.int32),
            episode_return=jnp.where(done, 0.0, episode_return).astype(jnp.float32),
            pool=pool,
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
