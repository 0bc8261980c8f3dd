"""XLA compile time of each trainer program, for configs given as override lists.

What a user waits for before the first chunk runs, and most of the test suite's time on CPU.
Each program is lowered and compiled with the persistent compilation cache off, ``--repeats``
times from fresh jit objects (XLA's in-memory cache does not carry over); the table shows the
median seconds per program and the sum.

    python benchmarks/compile_time.py                       # the configs below
    python benchmarks/compile_time.py --config "algo=sac sampler=per seeds=2"
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("JAX_ENABLE_COMPILATION_CACHE", "false")

import jax  # noqa: E402

from cuer_jax import config as C  # noqa: E402
from cuer_jax import loop, xla_flags  # noqa: E402

xla_flags.apply()  # the training command's XLA:CPU flags

TINY = "algo.hidden_sizes=[16,16] buffer_capacity=3000 batch_size=32 log_every=250"
CONFIGS = {
    "td3 cuer (default), 4 seeds": f"{TINY} seeds=4",
    "td3 cuer, G=4, policy_delay=3": f"{TINY} seeds=2 grad_steps=4 algo.policy_delay=3",
    "sac per, 2 seeds": f"{TINY} seeds=2 algo=sac sampler=per",
    "td3 cuer, 256x256 (the default run)": "seeds=1",
}
PROGRAMS = ("init", "warmup_chunk", "train_chunk", "evaluate")


def compile_seconds(overrides: list[str]) -> dict[str, float]:
    """Seconds to lower and compile each program once (fresh jit objects)."""
    cfg = C.load(overrides)
    trainer = loop.make_train(cfg)
    keys = loop.seed_keys(cfg.seed, cfg.seeds)
    # Seeds' inits as the trainer compiles them (lax.map; a vmap in releases before
    # loop.map_seeds).
    over_seeds = getattr(loop, "map_seeds", jax.vmap)
    jitted = {"init": (jax.jit(over_seeds(trainer.init)), (keys,))}
    state = jax.eval_shape(jitted["init"][0], keys)
    jitted["warmup_chunk"] = (jax.jit(jax.vmap(trainer.warmup_chunk)), (state,))
    jitted["train_chunk"] = (jax.jit(loop.vmap_train_chunk(trainer.train_chunk)), (state,))
    jitted["evaluate"] = (jax.jit(jax.vmap(trainer.evaluate)), (state.agent, keys))
    out = {}
    for name in PROGRAMS:
        fn, args = jitted[name]
        start = time.perf_counter()
        fn.lower(*args).compile()
        out[name] = time.perf_counter() - start
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", action="append", help="overrides, space-separated "
                        "(repeatable); default: the configs in this file")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    configs = {c: c for c in args.config} if args.config else CONFIGS
    print(f"# jax {jax.__version__}, {jax.devices()[0].platform}; median of {args.repeats} "
          "compiles, seconds (lowering included)")
    print("| config | " + " | ".join(PROGRAMS) + " | all |")
    print("|---|" + "---:|" * (len(PROGRAMS) + 1))
    for label, overrides in configs.items():
        runs = [compile_seconds(overrides.split()) for _ in range(args.repeats)]
        median = {p: statistics.median(r[p] for r in runs) for p in PROGRAMS}
        cells = " | ".join(f"{median[p]:.2f}" for p in PROGRAMS)
        print(f"| {label} | {cells} | {sum(median.values()):.2f} |", flush=True)


if __name__ == "__main__":
    main()
