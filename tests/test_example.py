"""The single-file reference (examples/td3_cuer.py) is the trainer, written out: on CPU, with
the commands' XLA flags (tests/conftest.py sets them, as the example's ``main`` does), its
final state and evaluation returns are the trainer's bit for bit."""

from __future__ import annotations

import importlib.util
import json
from functools import reduce
from pathlib import Path

import jax
import numpy as np
import pytest

from cuer_jax import config as C
from cuer_jax import driver, replay

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "td3_cuer.py"

# Every key of the example's CONFIG -> the trainer's key for the same setting.
TRAINER_KEYS = {
    "env": "env.name", "num_envs": "env.num_envs", "total_steps": "total_steps",
    "warmup_steps": "warmup_steps", "batch_size": "batch_size", "grad_steps": "grad_steps",
    "buffer_capacity": "buffer_capacity", "initial_quota": "sampler.initial_quota",
    "hidden_sizes": "algo.hidden_sizes", "actor_lr": "algo.actor_lr",
    "critic_lr": "algo.critic_lr", "gamma": "algo.gamma", "tau": "algo.tau",
    "policy_noise": "algo.policy_noise", "noise_clip": "algo.noise_clip",
    "policy_delay": "algo.policy_delay", "exploration_noise": "algo.exploration_noise",
    "eval_episodes": "eval_episodes", "seed": "seed", "seeds": "seeds",
}


@pytest.fixture(scope="module")
def example():
    spec = importlib.util.spec_from_file_location("td3_cuer", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_example_config_is_the_trainers_defaults(example) -> None:
    """CONFIG says it holds the trainer's defaults (algo=td3, sampler=cuer): it does, key
    for key, so the defaults test below trains the trainer's default run."""
    assert set(example.CONFIG) == set(TRAINER_KEYS)
    defaults = C.load(["algo=td3", "sampler=cuer"])
    for key, trainer_key in TRAINER_KEYS.items():
        value = reduce(getattr, trainer_key.split("."), defaults)
        assert value == example.CONFIG[key], (key, value, example.CONFIG[key])


def assert_trains_like_the_trainer(example, overrides: dict, log_every: int) -> None:
    """The example with CONFIG | ``overrides`` against ``python -m cuer_jax.train`` given
    every one of those settings: every leaf of the final state (agent parameters, targets,
    optimiser states; the sampler's quotas and counters; the replay buffer; the env state;
    the key) and the final evaluation returns equal exactly. ``log_every``, the trainer's
    chunk length, changes no number."""
    config = dict(example.CONFIG, **overrides)
    carry, returns = example.train_seeds(config)
    trained, history = driver.run(C.load([
        "algo=td3", "sampler=cuer",
        *(f"{TRAINER_KEYS[k]}={json.dumps(v, separators=(',', ':'))}" for k, v in config.items()),
        f"log_every={log_every}", f"eval_every={config['total_steps']}",
        "progress=false", "tensorboard=false"]))
    agent, sampler, buffer, env_state, key = carry
    # The trainer starts a new mean-age window (a diagnostic) at every chunk's end.
    ours = {"agent": agent, "sampler": replay.reset_window(sampler), "storage": buffer,
            "env": env_state, "key": key}
    for name, mine in ours.items():
        theirs = getattr(trained, name)
        assert jax.tree.structure(mine) == jax.tree.structure(theirs), name
        for (path, x), y in zip(jax.tree.leaves_with_path(mine), jax.tree.leaves(theirs),
                                strict=True):
            np.testing.assert_array_equal(x, y, err_msg=f"{name}{jax.tree_util.keystr(path)}")
    np.testing.assert_array_equal(returns, history[-1][1])
    e, g = config["num_envs"], config["grad_steps"]
    updates = (config["total_steps"] - config["warmup_steps"]) // e * g
    assert (np.asarray(trained.grad_steps) == updates).all()
    assert (np.asarray(agent.step) == updates).all()
    assert np.asarray(returns).shape == (config["seeds"], config["eval_episodes"])
    assert np.isfinite(np.asarray(returns)).all()


def test_td3_cuer_example_at_its_defaults_is_the_trainer_bit_for_bit(example) -> None:
    """The example's defaults (one env, one seed, 256x256 nets, batch 256, 100,000 slots,
    2,000 warm-up steps, G = 1 with a policy delay of 2, so each update's phase is a run-time
    value) except total_steps: 2,200 instead of 12,000 (200 updates) to keep the suite fast.
    At one env a run that compiled init and train as one program differed within these 200
    updates (the exploration noise 0.1 folded into the loop as a constant: its product
    reassociated); the full 12,000 steps were checked by hand."""
    assert example.CONFIG["num_envs"] == 1 and example.CONFIG["seeds"] == 1
    assert_trains_like_the_trainer(example, {"total_steps": 2_200}, log_every=100)


@pytest.mark.parametrize("num_envs, grad_steps", [(2, 2), (1, 3)], ids=["E2-G2", "E1-G3"])
def test_td3_cuer_example_at_small_sizes_is_the_trainer_bit_for_bit(
        example, num_envs: int, grad_steps: int) -> None:
    """Two seeds, vmapped; 32x32 nets, batch 32, 500 slots, 800 steps after 200 warm-up,
    policy delay 2. E = 2, G = 2: two transitions per iteration, and every update's phase is
    fixed while tracing. E = 1, G = 3: each update's phase is a run-time value, on which only
    the actor step branches (an example whose whole update sat in both branches of a cond
    rounded the critic's bias gradients differently within these updates)."""
    sizes = {"total_steps": 1_000, "warmup_steps": 200, "batch_size": 32,
             "buffer_capacity": 500, "hidden_sizes": [32, 32], "eval_episodes": 2,
             "num_envs": num_envs, "grad_steps": grad_steps, "seeds": 2}
    assert_trains_like_the_trainer(example, sizes, log_every=200)
