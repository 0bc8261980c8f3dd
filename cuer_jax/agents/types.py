"""Shared types for the TD3 / SAC agents.

All states are ``NamedTuple`` pytrees of arrays, so they can be passed through ``jax.jit``,
stacked along a leading seed axis with ``jax.vmap`` and carried through ``jax.lax.scan``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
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


class TD3Hyper(NamedTuple):
    """TD3's numeric settings, traced (float32 ``[]`` each): a swept run
    (``cuer_jax.sweep``) gives each lane its own."""

    actor_lr: jax.Array
    critic_lr: jax.Array
    gamma: jax.Array
    tau: jax.Array
    policy_noise: jax.Array
    noise_clip: jax.Array
    exploration_noise: jax.Array


class SACHyper(NamedTuple):
    """SAC's numeric settings, traced (float32 ``[]`` each); ``init_alpha`` only sets the
    initial ``log_alpha``."""

    actor_lr: jax.Array
    critic_lr: jax.Array
    alpha_lr: jax.Array
    gamma: jax.Array
    tau: jax.Array
    init_alpha: jax.Array


def hyper_of(hyper_type: type, config: Any) -> Any:
    """``hyper_type`` (a NamedTuple of float32 scalars) filled from the config's fields."""
    return hyper_type(*(jnp.asarray(getattr(config, name), jnp.float32)
                        for name in hyper_type._fields))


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
    hyper: TD3Hyper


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
    hyper: SACHyper


AgentState = TD3State | SACState


class Agent(NamedTuple):
    """optax-style bundle of pure functions; sizes are closed over (static), the numeric
    settings are traced in ``state.hyper``.

    Fields:
        init: ``key -> state``.
        act: ``(state, obs [..., obs_dim], key, deterministic) -> action [..., act_dim]`` in
            ``[-1, 1]``. ``deterministic`` is a static Python bool (use ``static_argnums=3`` or
            ``functools.partial`` when jitting).
        update: ``(state, batch, weights [B], key, phase=None) -> (new_state, info)``;
            ``weights`` are importance weights multiplying the per-sample critic loss.
            ``info`` is a dict of float32 arrays, including ``td_error`` ``[B]`` for
            prioritised replay. ``phase``: ``state.step % update_period``, a static Python
            int when the caller knows it at trace time, so a step-dependent branch (TD3's
            delayed actor update) is chosen while tracing; a traced int32 ``[]`` that is
            every seed's (unbatched under a vmap over seeds): chosen at run time by
            ``lax.cond`` on it, which stays a conditional; None: chosen at run time from
            ``state.step`` by ``lax.cond``, which under a vmap over seeds is a select that
            computes both branches. Same phase, same update.
        update_period: the schedule's period in update calls (TD3: ``policy_delay``; SAC: 1,
            every update is the same). Phase 0 may differ from the others; phases 1 ..
            ``update_period - 1`` must be one and the same update (TD3: critic only), which
            the learner relies on to trace fewer copies of it, and must leave ``policy(state)``
            as it is, which the host loop's ``env.host_overlap=exact`` relies on.
        with_hyper: ``(state, {name: value}) -> state`` with those ``state.hyper`` fields
            set, and whatever they initialise (SAC's ``log_alpha`` from ``init_alpha``);
            only right on a freshly initialised state (a swept run's lanes).
        policy: ``state -> policy``, the part of the state the deterministic action reads
            (the actor's parameters), so that evaluation elsewhere is given only that.
        act_deterministic: ``(policy, obs [..., obs_dim]) -> action`` in ``[-1, 1]``, equal to
            ``act(state, obs, key, True)``. None for both: the whole state is the policy
            (:func:`deterministic_policy`).
    """

    init: Callable[[jax.Array], Any]
    act: Callable[[Any, jax.Array, jax.Array, bool], jax.Array]
    update: Callable[..., tuple[Any, dict[str, jax.Array]]]
    update_period: int = 1
    with_hyper: Callable[[Any, dict[str, Any]], Any] | None = None  # None: set the fields
    policy: Callable[[Any], Any] | None = None
    act_deterministic: Callable[[Any, jax.Array], jax.Array] | None = None


def deterministic_policy(agent: Agent) -> tuple[Callable[[Any], Any],
                                                Callable[[Any, jax.Array], jax.Array]]:
    """``(policy, act_deterministic)`` of ``agent``: its own, or the whole state and its
    ``act`` with ``deterministic=True`` where it gives none."""
    if agent.policy is not None and agent.act_deterministic is not None:
        return agent.policy, agent.act_deterministic
    return (lambda state: state), (lambda state, obs: agent.act(state, obs,
                                                                jax.random.PRNGKey(0), True))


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
    # Keys a swept run may vary per lane (sweep.algo.KEY=[...]): fields of the state's hyper.
    sweepable: ClassVar[tuple[str, ...]] = ("actor_lr", "critic_lr", "gamma", "tau")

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
