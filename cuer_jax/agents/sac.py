"""SAC (Haarnoja et al., 2018, "applications" version) as pure functions.

Twin critics with clipped double-Q soft targets, a tanh-Gaussian actor with the exact
change-of-variables log-prob, automatic entropy tuning (``log_alpha`` learned towards a target
entropy, default ``-action_dim``) and no separate value network. Every ``update`` call does, in
order: one critic step, one actor step (against the just-updated critics, with the pre-update
alpha), one ``log_alpha`` step, and a Polyak update of the target critics.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import optax

from cuer_jax import registry
from cuer_jax.agents.networks import (
    DoubleCritic,
    GaussianActor,
    adam,
    adam_step,
    critic_step,
    polyak,
    tanh_gaussian_sample,
)
from cuer_jax.agents.types import (
    Agent,
    AgentConfig,
    SACHyper,
    SACState,
    Transition,
    hyper_of,
    need,
)


@dataclass
class SACConfig(AgentConfig):
    """SAC hyperparameters (defaults from the paper); the ``algo`` section for algo=sac."""

    name: str = "sac"
    alpha_lr: float = 3e-4  # SAC: learning rate of the temperature
    init_alpha: float = 1.0  # SAC: initial temperature
    target_entropy: float | None = None  # SAC; None = -action_dim
    sweepable: ClassVar[tuple[str, ...]] = (*AgentConfig.sweepable, "alpha_lr", "init_alpha")

    def validate(self) -> None:
        super().validate()
        for key in ("alpha_lr", "init_alpha"):
            need(getattr(self, key) > 0, f"algo.{key} must be > 0, got {getattr(self, key)}")


def sac_target(
    reward: jax.Array,
    terminal: jax.Array,
    next_q1: jax.Array,
    next_q2: jax.Array,
    next_log_prob: jax.Array,
    alpha: jax.Array | float,
    gamma: float,
) -> jax.Array:
    """Soft target ``r + gamma * (1 - terminal) * (min(Q1', Q2') - alpha * log pi(a'|s'))``.

    All array inputs ``[B]``; ``alpha`` scalar.
    """
    soft_v = jnp.minimum(next_q1, next_q2) - alpha * next_log_prob
    return reward + gamma * (1.0 - terminal) * soft_v


def initial_log_alpha(init_alpha: Any) -> jax.Array:
    """``log(init_alpha)`` of the config's value(s), in float64, rounded to float32."""
    return jnp.asarray(np.log(np.asarray(init_alpha, np.float64)).astype(np.float32))


def make_sac(obs_dim: int, action_dim: int, config: SACConfig | None = None) -> Agent:
    """Build a SAC :class:`Agent` for ``obs [.., obs_dim]`` and actions ``[.., action_dim]``.

    The returned functions are pure and un-jitted; wrap them in ``jax.jit`` (``act`` with
    ``static_argnums=3``), ``jax.vmap`` or ``lax.scan`` as needed. State: :class:`SACState`.
    """
    cfg = SACConfig() if config is None else config
    cfg.validate()
    target_entropy = -float(action_dim) if cfg.target_entropy is None else float(cfg.target_entropy)
    actor = GaussianActor(action_dim, tuple(cfg.hidden_sizes))
    critic = DoubleCritic(tuple(cfg.hidden_sizes))
    # Flattened: one vector per network, so one Adam kernel each on a GPU (see td3.py); the
    # learning rates come from state.hyper.
    actor_opt, critic_opt = adam(), adam()
    alpha_opt = optax.scale_by_adam()

    def init(key: jax.Array) -> SACState:
        """``key -> SACState`` (target critics start as copies; ``log_alpha = log(init_alpha)``)."""
        k_actor, k_critic = jax.random.split(key)
        obs = jnp.zeros((1, obs_dim), jnp.float32)
        act = jnp.zeros((1, action_dim), jnp.float32)
        actor_params = actor.init(k_actor, obs)
        critic_params = critic.init(k_critic, obs, act)
        log_alpha = initial_log_alpha(cfg.init_alpha)
        return SACState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=jax.tree.map(jnp.copy, critic_params),
            actor_opt_state=actor_opt.init(actor_params),
            critic_opt_state=critic_opt.init(critic_params),
            log_alpha=log_alpha,
            alpha_opt_state=alpha_opt.init(log_alpha),
            step=jnp.zeros((), jnp.int32),
            hyper=hyper_of(SACHyper, cfg),
        )

    def with_hyper(state: SACState, values: dict[str, Any]) -> SACState:
        """``state.hyper`` fields set from the config values (any leading lane axes);
        ``init_alpha`` also sets ``log_alpha`` as ``init`` computes it from the config."""
        state = state._replace(hyper=state.hyper._replace(
            **{k: jnp.asarray(np.asarray(v), jnp.float32) for k, v in values.items()}))
        if "init_alpha" in values:
            state = state._replace(log_alpha=initial_log_alpha(values["init_alpha"]))
        return state

    def act(
        state: SACState, obs: jax.Array, key: jax.Array, deterministic: bool = False
    ) -> jax.Array:
        """``obs [..., obs_dim] -> action [..., action_dim]`` in ``[-1, 1]``.

        Stochastic: a tanh-Gaussian sample; deterministic: ``tanh(mean)``.
        """
        mean, log_std = actor.apply(state.actor_params, obs)
        if deterministic:
            return jnp.tanh(mean)
        action, _ = tanh_gaussian_sample(mean, log_std, key)
        return action

    def update(
        state: SACState, batch: Transition, weights: jax.Array, key: jax.Array,
        phase: int | None = None,
    ) -> tuple[SACState, dict[str, jax.Array]]:
        """One SAC step on a batch of ``B`` transitions with importance ``weights [B]``.

        Critic loss: ``mean_b(w_b * sum_i (y_b - Q_i(s_b, a_b))^2)``. Actor loss (unweighted):
        ``mean_b(alpha * log pi(a~|s) - min_i Q_i(s, a~))``. Alpha loss:
        ``-log_alpha * mean_b(log pi(a~|s) + target_entropy)``. Every step is the same
        (``update_period`` 1), so ``phase`` is not needed.
        """
        del phase
        weights = jax.lax.stop_gradient(weights.astype(jnp.float32))
        k_next, k_actor = jax.random.split(key)
        alpha = jnp.exp(state.log_alpha)
        h = state.hyper

        # --- critic -------------------------------------------------------------------------
        next_mean, next_log_std = actor.apply(state.actor_params, batch.next_obs)
        next_action, next_log_prob = tanh_gaussian_sample(next_mean, next_log_std, k_next)
        next_q = critic.apply(state.target_critic_params, batch.next_obs, next_action)
        target = sac_target(
            batch.reward, batch.terminal, next_q[0], next_q[1], next_log_prob, alpha, h.gamma
        )
        target = jax.lax.stop_gradient(target)

        critic_params, critic_opt_state, critic_loss, q, td_error = critic_step(
            critic, critic_opt, h.critic_lr, state.critic_params, state.critic_opt_state, batch,
            target, weights)

        # --- actor --------------------------------------------------------------------------
        def actor_loss_fn(params: Any) -> tuple[jax.Array, jax.Array]:
            mean, log_std = actor.apply(params, batch.obs)
            action, log_prob = tanh_gaussian_sample(mean, log_std, k_actor)
            q_pi = critic.apply(critic_params, batch.obs, action)
            return jnp.mean(alpha * log_prob - jnp.min(q_pi, axis=0)), log_prob

        (actor_loss, log_prob), actor_grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(
            state.actor_params
        )
        actor_params, actor_opt_state = adam_step(actor_opt, h.actor_lr, actor_grads,
                                                  state.actor_opt_state, state.actor_params)

        # --- temperature --------------------------------------------------------------------
        log_prob = jax.lax.stop_gradient(log_prob)

        def alpha_loss_fn(log_alpha: jax.Array) -> jax.Array:
            return -log_alpha * jnp.mean(log_prob + target_entropy)

        alpha_loss, alpha_grad = jax.value_and_grad(alpha_loss_fn)(state.log_alpha)
        log_alpha, alpha_opt_state = adam_step(alpha_opt, h.alpha_lr, alpha_grad,
                                               state.alpha_opt_state, state.log_alpha)

        new_state = SACState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=polyak(critic_params, state.target_critic_params, h.tau),
            actor_opt_state=actor_opt_state,
            critic_opt_state=critic_opt_state,
            log_alpha=log_alpha,
            alpha_opt_state=alpha_opt_state,
            step=state.step + 1,
            hyper=h,
        )
        info = {
            "td_error": td_error.astype(jnp.float32),
            "critic_loss": critic_loss.astype(jnp.float32),
            "actor_loss": actor_loss.astype(jnp.float32),
            "q_mean": jnp.mean(q[0]).astype(jnp.float32),
            "alpha": alpha.astype(jnp.float32),
            "alpha_loss": alpha_loss.astype(jnp.float32),
            "entropy": -jnp.mean(log_prob).astype(jnp.float32),
        }
        return new_state, info

    return Agent(init=init, act=act, update=update, with_hyper=with_hyper,
                 policy=lambda state: state.actor_params,
                 act_deterministic=lambda params, obs: jnp.tanh(actor.apply(params, obs)[0]))


registry.register_agent("sac", SACConfig,
                        lambda config, obs_dim, action_dim: make_sac(obs_dim, action_dim, config))
