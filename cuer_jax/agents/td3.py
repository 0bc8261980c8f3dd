"""TD3 (Fujimoto et al., 2018) as pure functions.

Twin critics with clipped double-Q targets, target policy smoothing, and delayed actor and
target-network updates. The update called with ``state.step == t`` always trains the critics
and, when ``t % policy_delay == 0``, also takes one actor step and soft-updates *both* target
networks (so the very first call, ``t = 0``, updates the actor). Otherwise actor, actor
optimiser state and targets are left untouched bit for bit. Adam runs on the flattened
parameters (``optax.flatten``: one vector, so one kernel per moment update on a GPU instead of
one per weight matrix; the arithmetic is elementwise, unchanged). A caller that knows the step's
phase while tracing passes it (``phase``) and only that branch is compiled (the learner does);
otherwise the branch is a ``lax.cond``, which under ``jax.vmap`` becomes a select (both
branches computed), still correct.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import jax
import jax.numpy as jnp

from cuer_jax import registry
from cuer_jax.agents.networks import (
    DeterministicActor,
    DoubleCritic,
    adam,
    adam_step,
    critic_step,
    polyak,
)
from cuer_jax.agents.types import (
    Agent,
    AgentConfig,
    TD3Hyper,
    TD3State,
    Transition,
    hyper_of,
    need,
)


@dataclass
class TD3Config(AgentConfig):
    """TD3 hyperparameters (defaults from the paper); the ``algo`` section for algo=td3."""

    name: str = "td3"
    policy_noise: float = 0.2  # TD3: std of the target policy smoothing noise
    noise_clip: float = 0.5  # TD3: clip of that noise
    policy_delay: int = 2  # TD3: critic updates per actor update
    exploration_noise: float = 0.1  # TD3: std of the acting noise
    sweepable: ClassVar[tuple[str, ...]] = (*AgentConfig.sweepable, "policy_noise",
                                            "noise_clip", "exploration_noise")

    def validate(self) -> None:
        super().validate()
        need(self.policy_delay >= 1, f"algo.policy_delay must be >= 1, got {self.policy_delay}")
        for key in ("policy_noise", "noise_clip", "exploration_noise"):
            need(getattr(self, key) >= 0, f"algo.{key} must be >= 0, got {getattr(self, key)}")


def td3_target(
    reward: jax.Array,
    terminal: jax.Array,
    next_q1: jax.Array,
    next_q2: jax.Array,
    gamma: float,
) -> jax.Array:
    """Clipped double-Q target ``r + gamma * (1 - terminal) * min(Q1', Q2')``; all ``[B]``."""
    return reward + gamma * (1.0 - terminal) * jnp.minimum(next_q1, next_q2)


def _copy_tree(tree: Any) -> Any:
    return jax.tree.map(jnp.copy, tree)


def make_td3(obs_dim: int, action_dim: int, config: TD3Config | None = None) -> Agent:
    """Build a TD3 :class:`Agent` for ``obs [.., obs_dim]`` and actions ``[.., action_dim]``.

    The returned functions are pure and un-jitted; wrap them in ``jax.jit`` (``act`` with
    ``static_argnums=3``), ``jax.vmap`` or ``lax.scan`` as needed. State: :class:`TD3State`.
    """
    cfg = TD3Config() if config is None else config
    cfg.validate()
    actor = DeterministicActor(action_dim, tuple(cfg.hidden_sizes))
    critic = DoubleCritic(tuple(cfg.hidden_sizes))
    actor_opt, critic_opt = adam(), adam()  # learning rates: state.hyper

    def init(key: jax.Array) -> TD3State:
        """``key -> TD3State`` (targets start as copies of the online networks)."""
        k_actor, k_critic = jax.random.split(key)
        obs = jnp.zeros((1, obs_dim), jnp.float32)
        act = jnp.zeros((1, action_dim), jnp.float32)
        actor_params = actor.init(k_actor, obs)
        critic_params = critic.init(k_critic, obs, act)
        return TD3State(
            actor_params=actor_params,
            critic_params=critic_params,
            target_actor_params=_copy_tree(actor_params),
            target_critic_params=_copy_tree(critic_params),
            actor_opt_state=actor_opt.init(actor_params),
            critic_opt_state=critic_opt.init(critic_params),
            step=jnp.zeros((), jnp.int32),
            actor_loss=jnp.zeros((), jnp.float32),  # step 0 updates the actor
            hyper=hyper_of(TD3Hyper, cfg),
        )

    def act(
        state: TD3State, obs: jax.Array, key: jax.Array, deterministic: bool = False
    ) -> jax.Array:
        """``obs [..., obs_dim] -> action [..., action_dim]`` in ``[-1, 1]``.

        Stochastic: ``clip(pi(obs) + N(0, exploration_noise^2), -1, 1)``.
        """
        action = actor.apply(state.actor_params, obs)
        if deterministic:
            return action
        noise = state.hyper.exploration_noise * jax.random.normal(key, action.shape,
                                                                 action.dtype)
        return jnp.clip(action + noise, -1.0, 1.0)

    def update(
        state: TD3State, batch: Transition, weights: jax.Array, key: jax.Array,
        phase: int | None = None,
    ) -> tuple[TD3State, dict[str, jax.Array]]:
        """One TD3 step on a batch of ``B`` transitions with importance ``weights [B]``.

        Critic loss: ``mean_b(w_b * sum_i (y_b - Q_i(s_b, a_b))^2)``. Actor loss (unweighted):
        ``-mean_b Q1(s_b, pi(s_b))`` using the just-updated critic, on an actor step; other
        steps report the last actor step's (``state.actor_loss``). ``phase``:
        ``state.step % policy_delay`` (0: an actor step), static or traced, or None to
        branch on ``state.step`` at run time (see ``Agent.update``).
        """
        traced_phase = isinstance(phase, jax.Array)
        if phase is not None and not traced_phase and not 0 <= phase < cfg.policy_delay:
            raise ValueError(f"phase must be in [0, policy_delay={cfg.policy_delay}), "
                             f"got {phase}")
        weights = jax.lax.stop_gradient(weights.astype(jnp.float32))
        h = state.hyper

        # --- critic -------------------------------------------------------------------------
        noise = h.policy_noise * jax.random.normal(key, batch.action.shape, jnp.float32)
        noise = jnp.clip(noise, -h.noise_clip, h.noise_clip)
        next_action = actor.apply(state.target_actor_params, batch.next_obs)
        next_action = jnp.clip(next_action + noise, -1.0, 1.0)
        next_q = critic.apply(state.target_critic_params, batch.next_obs, next_action)
        target = td3_target(batch.reward, batch.terminal, next_q[0], next_q[1], h.gamma)
        target = jax.lax.stop_gradient(target)

        critic_params, critic_opt_state, critic_loss, q, td_error = critic_step(
            critic, critic_opt, h.critic_lr, state.critic_params, state.critic_opt_state, batch,
            target, weights)

        # --- delayed actor + targets --------------------------------------------------------
        def actor_loss_fn(params: Any) -> jax.Array:
            q1 = critic.apply(critic_params, batch.obs, actor.apply(params, batch.obs))[0]
            return -jnp.mean(q1)

        def do_actor(_: None) -> tuple[Any, Any, Any, Any, jax.Array]:
            loss, grads = jax.value_and_grad(actor_loss_fn)(state.actor_params)
            a_params, a_opt_state = adam_step(actor_opt, h.actor_lr, grads,
                                              state.actor_opt_state, state.actor_params)
            return (
                a_params,
                a_opt_state,
                polyak(a_params, state.target_actor_params, h.tau),
                polyak(critic_params, state.target_critic_params, h.tau),
                loss.astype(jnp.float32),
            )

        def skip_actor(_: None) -> tuple[Any, Any, Any, Any, jax.Array]:
            return (
                state.actor_params,
                state.actor_opt_state,
                state.target_actor_params,
                state.target_critic_params,
                state.actor_loss,  # not recomputed: that costs two forward passes a step
            )

        if phase is None or traced_phase:
            is_actor_step = (state.step % cfg.policy_delay if phase is None else phase) == 0
            actor_params, actor_opt_state, target_actor, target_critic, actor_loss = (
                jax.lax.cond(is_actor_step, do_actor, skip_actor, None))
        else:  # chosen while tracing: only this step's branch is compiled
            is_actor_step = jnp.asarray(phase == 0)
            actor_params, actor_opt_state, target_actor, target_critic, actor_loss = (
                do_actor if phase == 0 else skip_actor)(None)

        new_state = TD3State(
            actor_params=actor_params,
            critic_params=critic_params,
            target_actor_params=target_actor,
            target_critic_params=target_critic,
            actor_opt_state=actor_opt_state,
            critic_opt_state=critic_opt_state,
            step=state.step + 1,
            actor_loss=actor_loss.astype(jnp.float32),
            hyper=h,
        )
        info = {
            "td_error": td_error.astype(jnp.float32),
            "critic_loss": critic_loss.astype(jnp.float32),
            "actor_loss": actor_loss.astype(jnp.float32),
            "q_mean": jnp.mean(q[0]).astype(jnp.float32),
            "actor_updated": is_actor_step.astype(jnp.float32),
        }
        return new_state, info

    return Agent(init=init, act=act, update=update, update_period=cfg.policy_delay,
                 policy=lambda state: state.actor_params,
                 act_deterministic=lambda params, obs: actor.apply(params, obs))


registry.register_agent("td3", TD3Config,
                        lambda config, obs_dim, action_dim: make_td3(obs_dim, action_dim, config))
