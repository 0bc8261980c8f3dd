"""The single-file reference (examples/td3_cuer.py) is the trainer, written out."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import jax
import numpy as np

from cuer_jax import config as C
from cuer_jax import loop

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "td3_cuer.py"


def test_td3_cuer_example_trains_bit_for_bit_like_the_trainer() -> None:
    """Same config, same seeds: the example's final TD3 parameters, targets and optimiser
    states equal the trainer's exactly (2 envs, 2 gradient steps per iteration with a delay
    of 2: the delayed actor update, CUER's quotas spent twice per iteration, 800 steps)."""
    spec = importlib.util.spec_from_file_location("td3_cuer", EXAMPLE)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    sizes = {"total_steps": 800, "warmup_steps": 200, "batch_size": 32, "buffer_capacity": 500,
             "num_envs": 2, "grad_steps": 2, "policy_delay": 2, "seeds": 2}
    config = dict(example.CONFIG, **sizes, hidden_sizes=[32, 32], eval_episodes=2)
    keys = jax.random.split(jax.random.PRNGKey(config["seed"]), config["seeds"])
    agent, returns = jax.jit(jax.vmap(example.make_train(config)))(keys)
    trained, _ = loop.run(C.load([
        f"total_steps={sizes['total_steps']}", f"warmup_steps={sizes['warmup_steps']}",
        f"batch_size={sizes['batch_size']}", f"buffer_capacity={sizes['buffer_capacity']}",
        f"env.num_envs={sizes['num_envs']}", f"grad_steps={sizes['grad_steps']}",
        f"algo.policy_delay={sizes['policy_delay']}", f"seeds={sizes['seeds']}",
        "algo.hidden_sizes=[32,32]", "log_every=200", "eval_every=800", "eval_episodes=2",
        "progress=false", "tensorboard=false"]))
    for x, y in zip(jax.tree.leaves(agent), jax.tree.leaves(trained.agent), strict=True):
        np.testing.assert_array_equal(x, y)
    assert int(trained.agent.step[0]) == (800 - 200) // 2 * 2
    assert np.isfinite(np.asarray(returns)).all() and np.asarray(returns).shape == (2, 2)
