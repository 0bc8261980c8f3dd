"""Pure-function TD3 and SAC agents (flax linen + optax)."""

from cuer_jax.agents.networks import polyak, tanh_gaussian_log_prob, tanh_gaussian_sample
from cuer_jax.agents.sac import SACConfig, make_sac, sac_target
from cuer_jax.agents.td3 import TD3Config, make_td3, td3_target
from cuer_jax.agents.types import (
    Agent,
    AgentState,
    SACState,
    TD3State,
    Transition,
    deterministic_policy,
)

__all__ = [
    "Agent",
    "AgentState",
    "SACConfig",
    "SACState",
    "TD3Config",
    "TD3State",
    "Transition",
    "deterministic_policy",
    "make_sac",
    "make_td3",
    "polyak",
    "sac_target",
    "tanh_gaussian_log_prob",
    "tanh_gaussian_sample",
    "td3_target",
]
