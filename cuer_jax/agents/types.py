"""Shared types for the TD3 / SAC agents.

All states are ``NamedTuple`` pytrees of arrays, so they can be passed through ``jax.jit``,
stacked along a leading seed axis with ``jax.vmap`` and carried through ``jax.lax.scan``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import jax
import optax

Params = Any  # a flax variable dict, e.g. ``{"params": {...}}``


class Transition(NamedTuple):
    """A batch of transitions; every field has leading dim ``B``.

    Fields:
        obs: ``[B, obs_dim]`` float32.
        action: ``[B, act_dim]`` float32, in policy space ``[-1, 1]``.
        reward: ``[B]`` float32.
        next_obs: ``[B, obs_dim]`` float32, the *true* next observation (the final observation
            at an episode end, not the reset observation).
        terminal: ``[B]`` float32; 1.0 = true termination (do not bootstrap), 0.0 otherwise
            (including time-limit truncation).
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminal: jax.Array


class TD3State(NamedTuple):
    """TD3 learner state (all leaves are arrays).

    ``critic_params`` holds *both* critics stacked on a leading ensemble axis of size 2
    (see :class:`cuer_jax.agents.networks.DoubleCritic`). ``step`` is the number of completed
    ``update`` calls (int32 scalar). ``actor_loss`` (float32 scalar) is the loss of the last
    actor update, reported again by the critic-only steps between actor updates.
    """

    actor_params: Params
    critic_params: Params
    target_actor_params: Params
    target_critic_params: Params
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    step: jax.Array
    actor_loss: jax.Array


class SACState(NamedTuple):
    """SAC learner state (all leaves are arrays).

    ``critic_params`` holds both critics on a leading ensemble axis of size 2; there is no
    target actor. ``log_alpha`` is a float32 scalar (``alpha = exp(log_alpha)``). ``step`` is
    the number of completed ``update`` calls (int32 scalar).
    """

    actor_params: Params
    critic_params: Params
    target_critic_params: Params
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    log_alpha: jax.Array
    alpha_opt_state: optax.OptState
    step: jax.Array


AgentState = TD3State | SACState


class Agent(NamedTuple):
    """optax-style bundle of pure functions; all hyperparameters are closed over (static).

    Fields:
        init: ``key -> state``.
        act: ``(state, obs [..., obs_dim], key, deterministic) -> action [..., act_dim]`` in
            ``[-1, 1]``. ``deterministic`` is a static Python bool (use ``static_argnums=3`` or
            ``functools.partial`` when jitting).
        update: ``(state, batch, weights [B], key, phase=None) -> (new_state, info)``;
            ``weights`` are importance weights multiplying the per-sample critic loss.
            ``info`` is a dict of float32 arrays, including ``td_error`` ``[B]`` for
            prioritised replay. ``phase``: a static Python int, ``state.step %
            update_period`` when the caller knows it at trace time, so a step-dependent
            branch (TD3's delayed actor update) is chosen while tracing; None: chosen at run
            time from ``state.step`` by ``lax.cond``, which under a vmap over seeds is a
            select that computes both branches. Same phase, same update.
        update_period: the schedule's period in update calls (TD3: ``policy_delay``; SAC: 1,
            every update is the same). Phase 0 may differ from the others; phases 1 ..
            ``update_period - 1`` must be one and the same update (TD3: critic only), which
            the learner relies on to trace fewer copies of it.
    """

    init: Callable[[jax.Array], Any]
    act: Callable[[Any, jax.Array, jax.Array, bool], jax.Array]
    update: Callable[..., tuple[Any, dict[str, jax.Array]]]
    update_period: int = 1


@dataclass
class AgentConfig:
    """The keys every agent has (the ``algo`` config section); an agent's own config
    subclasses it. ``validate`` refuses values that cannot work, naming the key."""

    name: str = "td3"  # a registered agent: td3 | sac (cuer_jax.registry)
    hidden_sizes: list[int] = field(default_factory=lambda: [256, 256])  # MLP widths
    actor_lr: float = 3e-4  # Adam learning rate of the actor
    critic_lr: float = 3e-4  # Adam learning rate of the twin critics
    gamma: float = 0.99  # discount
    tau: float = 0.005  # Polyak rate of the target networks

    def validate(self) -> None:
        need(len(self.hidden_sizes) >= 1 and all(h >= 1 for h in self.hidden_sizes),
             f"algo.hidden_sizes must list one or more layer widths >= 1, got "
             f"{list(self.hidden_sizes)}")
        for key in ("actor_lr", "critic_lr"):
            need(getattr(self, key) > 0, f"algo.{key} must be > 0, got {getattr(self, key)}")
        need(0 < self.gamma <= 1, f"algo.gamma must be in (0, 1], got {self.gamma}")
        need(0 < self.tau <= 1, f"algo.tau must be in (0, 1], got {self.tau}")


class AgentConfigError(ValueError):
    """An agent setting that cannot work; the message names the key to change."""


def need(ok: bool, message: str) -> None:
    if not ok:
        raise AgentConfigError(message)
