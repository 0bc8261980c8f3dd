"""Vectorised JAX-native environments behind one functional interface (see ``base.py``).

``make_env(name, num_envs, episode_length=None, backend=None) -> VecEnv``:

* ``'pendulum'``: gymnasium Pendulum-v1 in JAX (never terminates, time limit 200).
* ``'pointmass'``: 2-D goal reaching with termination (time limit 50).
* brax tasks ``'ant'``, ``'halfcheetah'``, ``'hopper'``, ``'humanoid'``, ``'walker2d'`` and the
  trivial test env ``'fast'`` (time limit 1000), ``backend`` one of ``'generalized'``,
  ``'mjx'``, ``'positional'``, ``'spring'`` (None: brax's default, 'generalized'). brax is
  imported only when a brax env is made.

The thesis's exact Gymnasium tasks (:data:`GYM_ENV_IDS`, e.g. ``'HalfCheetah-v4'``) are not
jittable ``VecEnv``s: they run on the host in the host loop (``cuer_jax/host_loop.py``, envs in
``gym_env.py``); :func:`uses_host_loop` tells which backend a config needs.
"""

from __future__ import annotations

from cuer_jax.envs.base import (
    RESET_MODES,
    EnvState,
    EnvStep,
    ResetPool,
    VecEnv,
    build_vec_env,
)
from cuer_jax.envs.gym_env import GYM_BACKEND, GYM_ENV_IDS
from cuer_jax.envs.pendulum import make_pendulum
from cuer_jax.envs.pointmass import make_pointmass

NATIVE_ENVS: tuple[str, ...] = ("pendulum", "pointmass")
NATIVE_BACKENDS: tuple[str, ...] = ("jax",)
# Kept in sync with brax_env.BRAX_TASKS / BRAX_BACKENDS (duplicated so that importing this
# package does not import brax).
BRAX_TASKS: tuple[str, ...] = ("ant", "halfcheetah", "hopper", "humanoid", "walker2d", "fast")
BRAX_BACKENDS: tuple[str, ...] = ("generalized", "mjx", "positional", "spring")
ENV_NAMES: tuple[str, ...] = NATIVE_ENVS + BRAX_TASKS

__all__ = [
    "GYM_BACKEND",
    "GYM_ENV_IDS",
    "uses_host_loop",
    "BRAX_BACKENDS",
    "BRAX_TASKS",
    "ENV_NAMES",
    "EnvState",
    "RESET_MODES",
    "ResetPool",
    "EnvStep",
    "VecEnv",
    "build_vec_env",
    "check_env",
    "make_env",
    "make_pendulum",
    "make_pointmass",
]


def uses_host_loop(name: str, backend: str | None) -> bool:
    """True for the Gymnasium host-loop backend: ``backend='gymnasium'``, or a Gymnasium id
    with no backend given."""
    return backend == GYM_BACKEND or (backend is None and name in GYM_ENV_IDS)


def make_env(
    name: str,
    num_envs: int,
    episode_length: int | None = None,
    backend: str | None = None,
    resets: str = "pool",
) -> VecEnv:
    """Build E vectorised envs of task ``name``.

    Args:
        name: one of :data:`ENV_NAMES`.
        num_envs: E (static).
        episode_length: time limit; None for the env's default (pendulum 200, pointmass 50,
            brax tasks 1000).
        backend: brax physics pipeline (one of :data:`BRAX_BACKENDS`, None for brax's default);
            for the native envs only None or 'jax'.
        resets: how finished envs get fresh start states, one of :data:`RESET_MODES`
            (see :func:`~cuer_jax.envs.base.build_vec_env`).

    Raises:
        ValueError: unknown ``name`` or ``backend`` (the message lists the valid ones).
    """
    check_env(name, backend)
    if name in NATIVE_ENVS:
        maker = make_pendulum if name == "pendulum" else make_pointmass
        if episode_length is None:
            return maker(num_envs, resets=resets)
        return maker(num_envs, episode_length, resets=resets)
    from cuer_jax.envs.brax_env import DEFAULT_EPISODE_LENGTH, make_brax_env

    length = DEFAULT_EPISODE_LENGTH if episode_length is None else episode_length
    return make_brax_env(name, num_envs, length, backend, resets=resets)


def check_env(name: str, backend: str | None) -> None:
    """Raise ValueError (naming the valid choices) unless ``make_env(name, ..., backend)``
    can build a jittable env; cheap: imports and builds nothing."""
    if name in NATIVE_ENVS:
        if backend is not None and backend not in NATIVE_BACKENDS:
            raise ValueError(
                f"unknown backend {backend!r} for env {name!r}; valid: None, "
                f"{', '.join(NATIVE_BACKENDS)}"
            )
        return
    if name in BRAX_TASKS:
        if backend is not None and backend not in BRAX_BACKENDS:
            raise ValueError(
                f"unknown backend {backend!r} for brax env {name!r}; valid: None, "
                f"{', '.join(BRAX_BACKENDS)}"
            )
        return
    if uses_host_loop(name, backend):
        raise ValueError(f"{name!r} is a Gymnasium env: it runs in the host loop "
                         "(cuer_jax.host_loop), not as a jittable VecEnv")
    raise ValueError(f"unknown env {name!r}; valid: {', '.join(ENV_NAMES)} (jitted), "
                     f"{', '.join(GYM_ENV_IDS)} (Gymnasium, host loop)")
