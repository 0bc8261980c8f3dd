"""Adapter from raw brax environments to :class:`~cuer_jax.envs.base.VecEnv`.

The raw env from ``brax.envs.get_environment(name, backend=...)`` is used WITHOUT brax's
``EpisodeWrapper``/``AutoResetWrapper``: brax's ``AutoResetWrapper`` overwrites the final
observation with the reset one (so the true ``s_T`` of a truncated episode is lost, which breaks
bootstrapping at the time limit) and resets every env to ONE cached first state drawn at
``reset`` time (so all later episodes of an env start identically). Here the raw
``reset``/``step`` are vmapped over E, the time limit and auto-reset live in
:func:`~cuer_jax.envs.base.build_vec_env`, ``terminated`` is the raw env's ``done`` (e.g. the
unhealthy check of hopper/walker2d/ant/humanoid), ``truncated`` is "hit the time limit and not
terminated", and finished envs restart from a fresh vmapped reset over new keys every time.

Cost: a reset is a forward pass of the physics (for MJX one ``mjx.forward``, against a
step's 4-5 physics substeps); how often it is computed is ``resets`` (see
:func:`~cuer_jax.envs.base.build_vec_env`): for all E envs on every step, on steps where
any env finished, or once per E finished episodes from a pool computed ahead.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from cuer_jax.envs.base import VecEnv, build_vec_env

BRAX_TASKS: tuple[str, ...] = ("ant", "halfcheetah", "hopper", "humanoid", "walker2d", "fast")
BRAX_BACKENDS: tuple[str, ...] = ("generalized", "mjx", "positional", "spring")
DEFAULT_EPISODE_LENGTH = 1000

# brax envs whose own step already maps a [-1, 1] action onto the actuator ctrl_range (e.g.
# humanoid, ctrl_range [-0.4, 0.4]); rescaling them here would scale twice.
_SELF_SCALING = frozenset({"humanoid", "humanoidstandup", "inverted_pendulum", "pusher"})


def action_bounds(name: str, ctrl_range: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """Per-actuator ``(low, high)`` to which a [-1, 1] action must be rescaled, or None when the
    env takes [-1, 1] directly (its ctrl_range is [-1, 1], unbounded, or it scales itself)."""
    if name in _SELF_SCALING or ctrl_range is None:
        return None
    cr = np.asarray(ctrl_range, np.float64)
    if cr.ndim != 2 or cr.shape[1] != 2 or not np.all(np.isfinite(cr)):
        return None
    low, high = cr[:, 0], cr[:, 1]
    if np.allclose(low, -1.0) and np.allclose(high, 1.0):
        return None
    return low.astype(np.float32), high.astype(np.float32)


def check_mujoco(name: str, backend: str | None) -> None:
    """Refuse a mujoco that brax 0.14's own pipelines cannot load, before brax fails deep
    inside ``reset`` with an AttributeError: its generalized, positional and spring
    pipelines check ``MjModel.geom_solmix``, which mujoco 4.1 removed (MJX does not read it;
    'fast' has no physics)."""
    if name == "fast" or backend == "mjx":
        return
    import mujoco

    if not hasattr(mujoco.MjModel, "geom_solmix"):
        raise ValueError(
            f"brax's {backend or 'generalized'} pipeline (brax 0.14) reads MjModel.geom_solmix, "
            f"which mujoco {mujoco.__version__} no longer has: install mujoco 3.x "
            "(pip install 'mujoco>=3.3,<4' 'mujoco-mjx>=3.3,<4', as pyproject.toml pins)")


def make_brax_env(
    name: str,
    num_envs: int,
    episode_length: int = DEFAULT_EPISODE_LENGTH,
    backend: str | None = None,
    resets: str = "pool",
) -> VecEnv:
    """E vectorised copies of brax task ``name`` on physics ``backend`` (None: brax's default
    for that env, 'generalized' in brax 0.14). The core state is the raw brax ``State``
    with leaves ``[E, ...]``. Brax's 'fast' test env ignores the backend."""
    if name not in BRAX_TASKS:
        raise ValueError(f"unknown brax env {name!r}; valid: {', '.join(BRAX_TASKS)}")
    if backend is not None and backend not in BRAX_BACKENDS:
        raise ValueError(f"unknown brax backend {backend!r}; valid: {', '.join(BRAX_BACKENDS)}")
    check_mujoco(name, backend)
    from brax import envs as brax_envs

    kwargs = {} if backend is None else {"backend": backend}
    env = brax_envs.get_environment(name, **kwargs)

    obs_shape = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
    if not hasattr(obs_shape, "shape") or len(obs_shape.shape) != 1:
        raise ValueError(f"brax env {name!r} must have a flat array observation, got {obs_shape}")
    obs_dim = int(obs_shape.shape[0])
    action_dim = int(env.action_size)
    sys = getattr(env, "sys", None)
    bounds = action_bounds(name, None if sys is None else sys.actuator.ctrl_range)

    def single_reset(key: jax.Array) -> tuple[Any, jax.Array]:
        s = env.reset(key)
        return s, s.obs

    def single_step(s: Any, action: jax.Array) -> tuple[Any, jax.Array, jax.Array, jax.Array]:
        if bounds is not None:
            low, high = jnp.asarray(bounds[0]), jnp.asarray(bounds[1])
            action = low + (action + 1.0) * 0.5 * (high - low)
        # brax envs update ``state.metrics`` in place; hand them a copy.
        s = s.replace(metrics=dict(s.metrics), info=dict(s.info))
        s = env.step(s, action)
        return s, s.obs, s.reward, s.done

    return build_vec_env(
        name=name,
        obs_dim=obs_dim,
        action_dim=action_dim,
        num_envs=num_envs,
        episode_length=episode_length,
        single_reset=single_reset,
        single_step=single_step,
        resets=resets,
    )
