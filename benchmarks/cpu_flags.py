"""What the training command's XLA:CPU flags (``cuer_jax.xla_flags``) cost a run on a CPU.

    python benchmarks/cpu_flags.py --rounds 2

16 vmapped seeds of TD3 on the JAX Pendulum (64x64, batch 256, 5,000 steps, chunks of 500),
trained under each flag set in a fresh process, the sets alternating round by round: the
shipped flags; XLA:CPU's MLIR fusion emitters on (jaxlib 0.10's classic emitters off);
loop unrolling on; both. Prints the median training chunk (compilation excluded) and the
first training chunk (with its compilation) per set and round.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

VARIANTS = {
    "shipped": "",
    "fusion emitters on": "--xla_cpu_use_fusion_emitters=true",
    "loop unrolling on": "--xla_backend_extra_options=xla_none",
    "both": "--xla_cpu_use_fusion_emitters=true --xla_backend_extra_options=xla_none",
}
CONFIG = ["seeds=16", "algo.hidden_sizes=[64,64]", "batch_size=256", "total_steps=5000",
          "warmup_steps=1000", "log_every=500", "eval_every=5000", "progress=false"]


def child() -> None:
    """One run in this process: prints the chunk times (seconds), comma-separated."""
    from cuer_jax import xla_flags

    xla_flags.apply()  # keeps what XLA_FLAGS already sets
    import jax

    from cuer_jax import config as C
    from cuer_jax import driver

    times, last = [], [time.perf_counter()]

    def on_chunk(state, metrics, returns, host_state, ended_at) -> None:
        jax.block_until_ready(state)
        now = time.perf_counter()
        times.append(now - last[0])
        last[0] = now

    driver.run(C.load(CONFIG), on_chunk)
    print(",".join(f"{t:.4f}" for t in times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child()
        return
    import jax

    print(f"# XLA:CPU flags, {jax.devices()[0].device_kind}, jax {jax.__version__}, "
          f"{os.cpu_count()} CPUs, {time.strftime('%Y-%m-%d')}; {' '.join(CONFIG)}\n")
    print("| flags | XLA_FLAGS | round | training chunk (median) | vs shipped | first training "
          "chunk (compiles) |")
    print("|---|---|---|---|---|---|")
    for r in range(1, args.rounds + 1):
        shipped = None
        for name, flags in VARIANTS.items():
            env = dict(os.environ, XLA_FLAGS=flags)
            out = subprocess.run([sys.executable, __file__, "--child"], env=env, check=True,
                                 capture_output=True, text=True).stdout.strip().splitlines()[-1]
            times = [float(t) for t in out.split(",")]
            # chunks 0-1: warm-up (the first compiles); 2: the first training chunk (compiles)
            median = statistics.median(times[3:])
            shipped = shipped or median
            print(f"| {name} | `{flags or '(none)'}` | {r} | {median * 1e3:.0f} ms | "
                  f"{median / shipped:.2f}x | {times[2]:.1f} s |", flush=True)


if __name__ == "__main__":
    main()
