"""Time per training iteration for uniform, PER and CUER on the same config, in one run.

One iteration = E env steps + storage add + G gradient steps (sample, gather, TD3/SAC update,
sampler update), inside the jitted, vmapped chunk the trainer uses. Reports env-steps/s,
gradient-steps/s and each sampler's time relative to uniform (median of repeats).

    python benchmarks/train_step.py                                  # pendulum, TD3, 2x256, 1M
    python benchmarks/train_step.py algo=sac buffer_capacity=100000 env.num_envs=4 grad_steps=4
"""

from __future__ import annotations

import statistics
import sys
import time

import jax

from cuer_jax import config as C
from cuer_jax import loop

BASE = ["total_steps=4000", "warmup_steps=1000", "log_every=1000", "eval_every=1000",
        "eval_episodes=1", "buffer_capacity=1000000", "progress=false"]


def time_sampler(sampler: str, overrides: list[str], repeats: int):
    cfg = C.load([*BASE, f"sampler={sampler}", *overrides])
    trainer = loop.make_train(cfg)
    fns = loop.compile_trainer(trainer)
    state = fns.init(loop.seed_keys(0, cfg.seeds))
    state, _ = fns.warmup_chunk(state)
    state, metrics = fns.train_chunk(state)  # compile + warm
    jax.block_until_ready(metrics)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, metrics = fns.train_chunk(state)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) / trainer.iters_per_chunk, cfg


def main() -> None:
    overrides = sys.argv[1:]
    device = jax.devices()[0]
    print(f"# train iteration, {device.platform} ({device.device_kind}), jax {jax.__version__}, "
          f"{time.strftime('%Y-%m-%d')}; overrides: {' '.join(BASE + overrides)}\n")
    print("| sampler | ms / iteration | env-steps/s | grad-steps/s | vs uniform |")
    print("|---|---|---|---|---|")
    base = None
    for sampler in ("uniform", "per", "cuer"):
        seconds, cfg = time_sampler(sampler, overrides, repeats=3)
        base = base or seconds
        env_sps = cfg.env.num_envs * cfg.seeds / seconds
        grad_sps = cfg.grad_steps * cfg.seeds / seconds
        print(f"| {sampler} | {seconds * 1e3:.2f} | {env_sps:.0f} | {grad_sps:.0f} | "
              f"{seconds / base:.3f}x |", flush=True)


if __name__ == "__main__":
    main()
