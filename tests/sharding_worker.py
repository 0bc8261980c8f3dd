"""Run in a subprocess by test_sharding.py, under XLA_FLAGS that fake 4 CPU devices.

Trains the same small config (4 seeds) with the seeds on 1, 2 and 4 devices, and as two
halves (the two processes of a multi-host run, 2 devices each). Saves every run's final
parameters and metrics, stacked over the 4 seeds. (Two pairs of seeds on one device each, the
split without devices, is test_sharding's test of independent processes.)
"""

from __future__ import annotations

import sys

import jax
import numpy as np

from cuer_jax import config as C
from cuer_jax import driver, plan, sharding, xla_flags

xla_flags.apply()  # the commands' flags, beside the test's device count

OVER = ["total_steps=1000", "warmup_steps=500", "log_every=250", "eval_every=500",
        "algo.hidden_sizes=[16,16]", "buffer_capacity=3000", "batch_size=32",
        "eval_episodes=2", "seeds=4", "sampler=cuer"]


def flat(state, history) -> dict[str, np.ndarray]:
    out = {f"param{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(state.agent))}
    for c, (metrics, returns) in enumerate(history):
        out.update({f"chunk{c}/{k}": np.asarray(v) for k, v in metrics.items()})
        if returns is not None:
            out[f"chunk{c}/eval"] = np.asarray(returns)
    return out


def main(path: str) -> None:
    assert jax.local_device_count() == 4, jax.devices()
    results = {}
    for devices in (1, 2, 4):
        cfg = C.load([*OVER, f"devices={devices}"])
        state, history = driver.run(plan.make(cfg))
        leaf = jax.tree.leaves(state.agent)[0]
        assert len(leaf.sharding.device_set) == devices
        results.update({f"d{devices}/{k}": v for k, v in flat(state, history).items()})
    cfg = C.load([*OVER, "devices=2"])
    blocks = {"halves": [sharding.placement(cfg.seeds, cfg.devices, p, 2) for p in (0, 1)]}
    for name, wheres in blocks.items():
        parts = [flat(*driver.run(plan.make(cfg)._replace(where=where))) for where in wheres]
        for k in parts[0]:
            results[f"{name}/{k}"] = np.concatenate([part[k] for part in parts], axis=0)
    np.savez(path, **results)


if __name__ == "__main__":
    main(sys.argv[1])
