"""Env-steps/s of our brax adapter against raw brax with its own training wrappers, same run.

Ours: ``cuer_jax.envs.make_env`` (true final observation, termination vs truncation, fresh
start states) as the trainer runs it, under a ``vmap`` over one seed, once per ``--resets``
mode (``every_step``: a fresh vmapped reset on every step; ``lazy``: only on steps where an
env finished; ``pool``: E start states computed ahead, refilled when used up). Raw brax:
``brax.envs.training.wrap`` (vmap + episode limit + auto-reset that reuses the first reset
state). All step random actions in a jitted ``lax.scan`` of S steps; median of R rounds, each
round timing one scan of every variant in turn (a slow spell hits all alike).

    python benchmarks/env_throughput.py --envs ant hopper --num-envs 128 4096 --backend mjx
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp

from cuer_jax import xla_flags
from cuer_jax.envs import RESET_MODES, make_env

xla_flags.apply()  # the training command's XLA:CPU flags


def scan_runner(step, carry, steps: int):
    """A compiled, warmed-up ``() -> seconds`` that runs ``steps`` scan steps from the last
    carry (so each call continues the rollout)."""

    def run(carry, key):
        return jax.lax.scan(step, carry, jax.random.split(key, steps))[0]

    run = jax.jit(run, donate_argnums=0)
    # Reset states share buffers between leaves (brax keeps the first obs twice); donating
    # one buffer twice is an error, so give every leaf its own first.
    box = [jax.block_until_ready(run(jax.tree.map(jnp.copy, carry), jax.random.PRNGKey(0)))]
    calls = [0]

    def timed() -> float:
        calls[0] += 1
        t0 = time.perf_counter()
        box[0] = jax.block_until_ready(run(box[0], jax.random.PRNGKey(calls[0])))
        return time.perf_counter() - t0

    return timed


def ours(name: str, n: int, backend: str, steps: int, resets: str):
    env = make_env(name, n, backend=backend, resets=resets)
    state, _ = jax.vmap(env.reset)(jax.random.PRNGKey(0)[None])  # one seed, as trained

    def step(state, key):
        k_act, k_env = jax.random.split(key)
        action = jax.random.uniform(k_act, (1, n, env.action_dim), jnp.float32, -1.0, 1.0)
        state, ts = jax.vmap(env.step)(state, action, k_env[None])
        return state, None

    return scan_runner(step, state, steps)


def raw_brax(name: str, n: int, backend: str, steps: int):
    from brax import envs as brax_envs

    env = brax_envs.training.wrap(brax_envs.get_environment(name, backend=backend),
                                  episode_length=1000)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), n))

    def step(state, key):
        action = jax.random.uniform(key, (n, env.action_size), jnp.float32, -1.0, 1.0)
        return env.step(state, action), None

    return scan_runner(step, state, steps)


def interleaved(runners: dict, repeats: int) -> dict[str, float]:
    """Median seconds per call of each runner, timed in rounds (one call of each per
    round) so that a slow spell of a shared machine hits all of them alike."""
    times: dict[str, list[float]] = {k: [] for k in runners}
    for _ in range(repeats):
        for k, timed in runners.items():
            times[k].append(timed())
    return {k: statistics.median(v) for k, v in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", nargs="+", default=["ant", "hopper"])
    parser.add_argument("--num-envs", type=int, nargs="+", default=[128, 4096])
    parser.add_argument("--backend", default="mjx")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--resets", nargs="+", default=list(RESET_MODES), choices=RESET_MODES)
    args = parser.parse_args()
    device = jax.devices()[0]
    print(f"# env throughput, backend {args.backend}, {device.platform} ({device.device_kind}), "
          f"jax {jax.__version__}, {time.strftime('%Y-%m-%d')}, {args.steps} steps per scan\n")
    print("| env | num envs | raw brax env-steps/s | "
          + " | ".join(f"ours `{m}` env-steps/s (time / raw)" for m in args.resets) + " |")
    print("|---|---|---|" + "---|" * len(args.resets))
    for name in args.envs:
        for n in args.num_envs:
            runners = {"raw": raw_brax(name, n, args.backend, args.steps)}
            for mode in args.resets:
                runners[mode] = ours(name, n, args.backend, args.steps, mode)
            t = {k: v / args.steps for k, v in interleaved(runners, args.repeats).items()}
            t_raw = t["raw"]
            cells = [f"{n / t[m]:,.0f} ({t[m] / t_raw:.3f}x)" for m in args.resets]
            print(f"| {name} | {n} | {n / t_raw:,.0f} | " + " | ".join(cells) + " |",
                  flush=True)


if __name__ == "__main__":
    main()
