"""Flax (linen) networks and the tanh-Gaussian distribution used by TD3 and SAC."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from cuer_jax import flat_random

LOG_STD_MIN = -20.0
LOG_STD_MAX = 2.0
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def default_kernel_init(key: jax.Array, shape: Sequence[int], dtype: Any = jnp.float32
                        ) -> jax.Array:
    """U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for a Dense kernel ``[fan_in, fan_out]``: the PyTorch
    ``nn.Linear`` default used by the TD3 reference implementation (biases are zero here).

    Exactly the numbers of ``nn.initializers.variance_scaling(1/3, "fan_in", "uniform")``,
    drawn flat (``cuer_jax.flat_random``: one draw for all layers, which compiles faster)."""
    if len(shape) != 2:
        raise ValueError(f"default_kernel_init is for Dense kernels [in, out], got {shape}")
    variance = jnp.array((1.0 / 3.0) / shape[0], dtype=dtype)
    return flat_random.uniform(key, shape, dtype, -1) * jnp.sqrt(3 * variance)


class MLP(nn.Module):
    """ReLU MLP: ``[..., in] -> [..., out_dim]``; layers are named ``hidden_i`` and ``out``."""

    hidden_sizes: Sequence[int]
    out_dim: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, size in enumerate(self.hidden_sizes):
            x = nn.relu(nn.Dense(size, kernel_init=default_kernel_init, name=f"hidden_{i}")(x))
        return nn.Dense(self.out_dim, kernel_init=default_kernel_init, name="out")(x)


class DeterministicActor(nn.Module):
    """TD3 policy: ``obs [..., obs_dim] -> tanh(MLP(obs)) [..., action_dim]``."""

    action_dim: int
    hidden_sizes: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return jnp.tanh(MLP(self.hidden_sizes, self.action_dim, name="mlp")(obs))


class GaussianActor(nn.Module):
    """SAC policy head: ``obs [..., obs_dim] -> (mean, log_std)``, each ``[..., action_dim]``.

    These parametrise the *pre-tanh* Gaussian; ``log_std`` is clipped to
    ``[LOG_STD_MIN, LOG_STD_MAX]``.
    """

    action_dim: int
    hidden_sizes: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = MLP(self.hidden_sizes, 2 * self.action_dim, name="mlp")(obs)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class Critic(nn.Module):
    """Q network: ``(obs [..., obs_dim], action [..., act_dim]) -> q [...]``."""

    hidden_sizes: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        return MLP(self.hidden_sizes, 1, name="mlp")(x)[..., 0]


class DoubleCritic(nn.Module):
    """An ensemble of ``num_qs`` independent critics evaluated in one batched call.

    ``(obs [..., obs_dim], action [..., act_dim]) -> q [num_qs, ...]``. Parameters carry a
    leading ensemble axis of size ``num_qs`` (under the submodule name ``critics``).
    """

    hidden_sizes: Sequence[int] = (256, 256)
    num_qs: int = 2

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        ensemble = nn.vmap(
            Critic,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num_qs,
        )
        return ensemble(self.hidden_sizes, name="critics")(obs, action)


def tanh_gaussian_log_prob(pre_tanh: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """Log-density of ``a = tanh(u)``, ``u ~ N(mean, exp(log_std)^2)``, at ``u = pre_tanh``.

    Change of variables: ``log p(a) = sum_i [log N(u_i) - log(1 - tanh(u_i)^2)]``, with the
    stable identity ``log(1 - tanh(u)^2) = 2 * (log 2 - u - softplus(-2u))``.
    Inputs ``[..., d]``; returns ``[...]``.
    """
    z = (pre_tanh - mean) * jnp.exp(-log_std)
    gauss = -0.5 * jnp.square(z) - log_std - _HALF_LOG_2PI
    log_det = 2.0 * (math.log(2.0) - pre_tanh - jax.nn.softplus(-2.0 * pre_tanh))
    return jnp.sum(gauss - log_det, axis=-1)


def tanh_gaussian_sample(
    mean: jax.Array, log_std: jax.Array, key: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Reparameterised sample of the tanh-Gaussian and its log-prob.

    ``mean``, ``log_std``: ``[..., d]``. Returns ``(action [..., d] in (-1, 1), log_prob [...])``.
    Gradients flow to ``mean`` and ``log_std`` through the sample.
    """
    eps = jax.random.normal(key, mean.shape, mean.dtype)
    pre_tanh = mean + jnp.exp(log_std) * eps
    return jnp.tanh(pre_tanh), tanh_gaussian_log_prob(pre_tanh, mean, log_std)


def polyak(online: Any, target: Any, tau: float) -> Any:
    """Soft update ``target <- tau * online + (1 - tau) * target``, leaf-wise over pytrees."""
    return jax.tree.map(lambda o, t: tau * o + (1.0 - tau) * t, online, target)


def adam(**kwargs: Any) -> optax.GradientTransformation:
    """Adam's moment scaling on the flattened parameters (one vector per network: one
    kernel per moment update on a GPU); the learning rate comes with each step
    (:func:`adam_step`), so it can be a traced value of the state."""
    return optax.flatten(optax.scale_by_adam(**kwargs))


def adam_step(optimizer: optax.GradientTransformation, learning_rate: jax.Array, grads: Any,
              opt_state: Any, params: Any) -> tuple[Any, Any]:
    """``params - learning_rate * adam_direction``: ``(params, opt_state)``."""
    updates, opt_state = optimizer.update(grads, opt_state, params)
    step_size = -learning_rate
    updates = jax.tree.map(lambda u: step_size * u, updates)
    return optax.apply_updates(params, updates), opt_state


def critic_step(critic: nn.Module, optimizer: Any, learning_rate: jax.Array, params: Any,
                opt_state: Any, batch: Any, target: jax.Array, weights: jax.Array):
    """One importance-weighted step on the twin critics (shared by TD3 and SAC).

    Loss ``mean(w * sum_i (target - Q_i)^2)`` over ``[B]``; returns ``(params, opt_state,
    loss, q [2, B], td_error [B])`` with ``td_error = max_i |target - Q_i|`` (pre-update Q).
    """
    def loss_fn(p: Any) -> tuple[jax.Array, jax.Array]:
        q = critic.apply(p, batch.obs, batch.action)  # [2, B]
        per_sample = jnp.sum(jnp.square(q - target), axis=0)  # [B]
        return jnp.mean(weights * per_sample), q

    (loss, q), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    params, opt_state = adam_step(optimizer, learning_rate, grads, opt_state, params)
    return params, opt_state, loss, q, jnp.max(jnp.abs(target - q), axis=0)
