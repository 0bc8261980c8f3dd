"""The trainer for a config: the jitted loop for JAX envs, the host loop for Gymnasium ids.

Both implement ``run(config, on_chunk=None, resume_from=None, where=None) -> (state,
history)`` (see ``loop.run``).
"""

from __future__ import annotations

from collections.abc import Callable
from types import ModuleType
from typing import Any

from cuer_jax.config import TrainConfig
from cuer_jax.envs import uses_host_loop


def trainer_for(config: TrainConfig) -> ModuleType:
    """``host_loop`` for a Gymnasium env, else ``loop``."""
    if uses_host_loop(config.env.name, config.env.backend):
        from cuer_jax import host_loop

        return host_loop
    from cuer_jax import loop

    return loop


def run(config: TrainConfig, on_chunk: Callable | None = None,
        resume_from: Callable | None = None, where: Any = None):
    """Train ``config`` with its trainer (``trainer_for``); the arguments as ``loop.run``'s."""
    return trainer_for(config).run(config, on_chunk, resume_from, where)
