"""The thesis's sample-count figures (3.1 and 3.14) at the protocol's sizes, from the replay
layer alone.

Uniform replay and CUER choose slots without looking at the data (CUER from its quotas, which
only the insertion order and its own draws change), so how often each transition is drawn
depends on the sizes alone: the batch, the warm-up, the capacity and the number of steps. This
script runs a config's sampler (``paper=td3_ant_v4`` unless overridden: batch 256, a 25k-step
warm-up, one add and one batch per step) over its buffer for up to 1M steps without an agent,
and prints, at each of ``--at``'s steps, the use counts of the older half of the buffer (as
``python -m cuer_jax.report`` does from a run's ``replay_counters.npz``) and the mean age of
the transitions drawn over the last ``log_every`` steps (a run's ``replay/mean_sample_age``).
PER's draws follow the TD errors: it is not simulated here.

    python benchmarks/sample_counts.py --at 254000 1000000 --plot c.png -- buffer_capacity=250000
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cuer_jax import build, replay, report
from cuer_jax import config as C


def advance(sampler, warmup: int):
    """(state, key, start, stop) -> state after steps [start, stop): each step adds the slot
    ``step % capacity``, then, from ``warmup`` on, draws one batch and feeds it back."""

    def step(state, t, key):
        state = sampler.on_add(state, (t % sampler.capacity)[None].astype(jnp.int32))

        def draw(state):
            batch = sampler.sample(state, jax.random.fold_in(key, t))
            return sampler.on_sampled(state, batch.indices, jnp.zeros(sampler.batch_size))

        return jax.lax.cond(t >= warmup, draw, lambda s: s, state)

    def run(state, key, start, stop):
        return jax.lax.fori_loop(start, stop, lambda t, s: step(s, t, key), state)

    return jax.jit(run)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--samplers", nargs="+", default=["uniform", "cuer"])
    parser.add_argument("--at", nargs="+", type=int, default=[254_000, 1_000_000],
                        help="env steps at which to print the counts (the last: the end)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--plot", type=Path, default=None,
                        help="PNG of use count vs insertion time at the last step")
    parser.add_argument("overrides", nargs="*", help="config overrides after --")
    args = parser.parse_args(argv)
    base = ["paper=td3_ant_v4", *args.overrides]
    rows, profiles = [], {}
    for name in args.samplers:
        cfg = C.load([*base, f"sampler={name}"])
        if cfg.env.num_envs != 1 or cfg.grad_steps != 1:
            parser.error("one add and one batch per step only (env.num_envs=1, grad_steps=1)")
        sampler = build.build_sampler(cfg)
        run = advance(sampler, cfg.warmup_steps)
        state, key, done = sampler.init(), jax.random.PRNGKey(args.seed), 0
        for at in sorted(args.at):
            t0 = time.perf_counter()
            window = max(done, at - cfg.log_every)  # the mean age of the last log_every steps
            state = replay.reset_window(run(state, key, done, window))
            state = jax.block_until_ready(run(state, key, window, at))
            done = at
            stats = state.stats
            use, ins = np.asarray(stats.use_count)[None], np.asarray(stats.insert_step)[None]
            size = np.array([min(at, sampler.capacity)])
            mean, cv, gini = report.count_fairness(use, ins, size)
            age = float(sampler.diagnostics(state)["mean_sample_age"])
            rows.append((name, sampler.capacity, at, mean, cv, gini, age,
                         time.perf_counter() - t0))
        profiles[name] = report.count_profile(use, ins, bins=200)
    print(f"sizes: batch {cfg.batch_size}, warm-up {cfg.warmup_steps}, one add and one batch "
          f"per step; seed {args.seed}; jax {jax.__version__} on {jax.devices()[0].platform}")
    print("| sampler | capacity | at env step | older half: mean uses | CV | Gini "
          f"| mean sample age (last {cfg.log_every:,} steps) | s |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for name, cap, at, mean, cv, gini, age, secs in rows:
        print(f"| {name} | {cap:,} | {at:,} | {mean:.1f} | {cv:.3f} | {gini:.3f} | {age:,.0f} "
              f"| {secs:.0f} |")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6.5, 3.8))
        for name, (x, mean, _) in profiles.items():
            ax.plot(x, mean, lw=1.8, color=report.colour(name, list(profiles)), label=name)
        ax.set(xlabel="insertion time (transitions added before it)",
               ylabel=f"use count at env step {report.steps_label(max(args.at))}",
               title=f"draws per transition, {report.human(sampler.capacity)} buffer")
        report.steps_axis(ax)
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
        print(f"figure written to {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
