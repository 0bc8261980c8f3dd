"""Sum-tree sample+update cost: cuer_jax (several arities) against flashbax 0.1.3, same run.

One step = draw B indices (stratified) from a float32 tree of N leaves, then write B new
priorities there (PER's workload). The new priorities are a function of the drawn indices,
as TD errors are a function of the batch in a trainer, so no RNG is spent on them;
``--randoms in-step`` (default) has the sampler draw its points from a key inside the step
(as in training), ``--randoms given`` feeds precomputed stratified points, timing the trees
alone. S steps run jitted inside one ``lax.scan``; the time per step is the median of R
repeats (interleaved across implementations) divided by S. ``--seeds 16`` vmaps 16 trees.

    python benchmarks/sumtree.py                       # the full table (B x N x seeds)
    python benchmarks/sumtree.py --batch 256 --capacity 1048576 --seeds 1 --steps 200

Prints a markdown table; ``--json PATH`` also writes the rows.
"""

from __future__ import annotations

import argparse
import functools
import json
import platform
import statistics
import sys
import time

import jax
import jax.numpy as jnp

from cuer_jax import xla_flags
from cuer_jax.replay import sumtree

xla_flags.apply()  # the training command's XLA:CPU flags

try:  # optional peer, in the `bench` extra
    from flashbax.buffers import sum_tree as fbx_tree

    FLASHBAX = True
except ImportError:  # pragma: no cover - depends on the environment
    FLASHBAX = False


def new_priority(idx: jax.Array) -> jax.Array:
    """Stand-in TD-error priorities [B] in [0.1, 2.0), computed from the batch (no RNG)."""
    return 0.1 + (idx % 19).astype(jnp.float32) * 0.1


def ours(capacity: int, batch: int, arity: int, prefix: str = "auto", given: bool = False):
    # "native" / "pallas": the XLA:CPU / GPU kernels for both halves; another prefix method:
    # pure JAX for both.
    update = prefix if prefix in ("auto", "native", "pallas") else "jax"

    def init(key):
        values = jax.random.uniform(key, (capacity,), jnp.float32, 0.1, 1.0)
        return sumtree.from_leaves(values, arity)

    def step(tree, x):
        if given:  # stratified points in [0, 1), drawn beforehand
            idx = sumtree.descend(tree, x * sumtree.total(tree), prefix)
        else:
            idx = sumtree.sample(tree, x, batch, stratified=True, prefix=prefix)
        return sumtree.set_leaves(tree, idx, new_priority(idx), update)

    return init, step


def flashbax(capacity: int, batch: int, given: bool = False):
    # flashbax's own choice per platform (prioritised_trajectory_buffer.py): scan on CPU.
    set_batch = (fbx_tree.set_batch_scan if jax.default_backend() == "cpu"
                 else fbx_tree.set_batch_bincount)

    def init(key):
        state = fbx_tree.init(capacity)
        values = jax.random.uniform(key, (capacity,), jnp.float32, 0.1, 1.0)
        return set_batch(state, jnp.arange(capacity), values)

    def step(state, x):
        if given:  # flashbax's stratified_sample without its key splitting: sample(query)
            idx = jax.vmap(fbx_tree.sample, in_axes=(None, None, 0))(state, None, x)
        else:
            idx = fbx_tree.stratified_sample(state, batch, x)
        return set_batch(state, idx, new_priority(idx))

    return init, step


def step_inputs(key, steps: int, seeds: int, batch: int, given: bool):
    """Per-step keys, or (given) stratified points in [0, 1) [steps, (seeds,) B]."""
    keys = jax.random.split(key, steps * seeds).reshape(steps, seeds, -1)
    if given:
        keys = jax.vmap(jax.vmap(
            lambda k: (jnp.arange(batch) + jax.random.uniform(k, (batch,))) / batch))(keys)
    return keys[:, 0] if seeds == 1 else keys


def prepare(init, step, seeds: int, steps: int, repeats: int, batch: int, given: bool):
    """A compiled, warmed runner: each call times one scan of ``steps`` steps (seconds)."""
    vstep = step if seeds == 1 else jax.vmap(step)

    def run(state, xs):
        state, _ = jax.lax.scan(lambda s, x: (vstep(s, x), None), state, xs)
        return state

    run = jax.jit(run, donate_argnums=0)
    key = jax.random.PRNGKey(0)
    box = [init(key) if seeds == 1 else jax.vmap(init)(jax.random.split(key, seeds))]
    inputs = [jax.block_until_ready(step_inputs(jax.random.PRNGKey(r), steps, seeds, batch,
                                                given)) for r in range(repeats + 1)]
    box[0] = jax.block_until_ready(run(box[0], inputs[0]))  # compile + warm
    calls = iter(range(1, repeats + 1))

    def timed() -> float:
        xs = inputs[next(calls)]
        t0 = time.perf_counter()
        box[0] = jax.block_until_ready(run(box[0], xs))
        return time.perf_counter() - t0

    return timed


def time_all(makers: dict, seeds: int, steps: int, repeats: int, batch: int, given: bool
             ) -> dict[str, float]:
    """Microseconds per step for each implementation. Repeats are interleaved round-robin,
    so load from other processes on a shared machine hits every implementation alike."""
    runners = {}
    for name, make in makers.items():
        try:
            runners[name] = prepare(*make(), seeds, steps, repeats, batch, given)
        except Exception as err:  # one implementation failing (e.g. a kernel that does
            # not compile on this card) must not cost the rest of the table
            print(f"# {name} failed: {type(err).__name__}: {str(err)[:300]}", file=sys.stderr)
    times: dict[str, list[float]] = {name: [] for name in runners}
    for _ in range(repeats):
        for name, timed in runners.items():
            times[name].append(timed())
    return {name: (statistics.median(times[name]) / steps * 1e6 if name in runners
                   else float("nan")) for name in makers}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[256, 4096])
    parser.add_argument("--capacity", type=int, nargs="+", default=[2**17, 2**20])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 16])
    parser.add_argument("--arity", type=int, nargs="+", default=[2, 4, 16])
    parser.add_argument("--prefix", type=str, nargs="+", default=["auto"],
                        help="prefix-sum methods to compare (sumtree.PREFIX_METHODS)")
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--randoms", choices=["in-step", "given"], default="in-step",
                        help="in-step: each step draws its points and priorities (threefry "
                             "inside the loop, as a trainer does); given: drawn beforehand, "
                             "so only the trees are timed")
    parser.add_argument("--no-flashbax", action="store_true")
    parser.add_argument("--json", type=str, default=None)
    args = parser.parse_args()

    device = jax.devices()[0]
    print(f"# sum-tree sample+update, {device.platform} ({device.device_kind}), jax "
          f"{jax.__version__}, {platform.node()}, {time.strftime('%Y-%m-%d')}")
    print(f"# {args.steps} steps per scan, median of {args.repeats}; us per step (all seeds); "
          f"random numbers {args.randoms}\n")
    given = args.randoms == "given"
    impls = [(f"cuer_jax k={k}" + ("" if p == "auto" else f" {p}"),
              lambda n, b, k=k, p=p: ours(n, b, k, p, given))
             for k in args.arity for p in args.prefix]
    if FLASHBAX and not args.no_flashbax:
        impls.append(("flashbax 0.1.3", lambda n, b: flashbax(n, b, given)))
    header = "| B | N | seeds | " + " | ".join(name for name, _ in impls) + " | best vs flashbax |"
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    rows = []
    for batch in args.batch:
        for capacity in args.capacity:
            for seeds in args.seeds:
                # Heavier cells take fewer steps so the whole table stays a few minutes.
                steps = max(10, args.steps * 256 // batch // max(1, seeds // 4))
                makers = {name: functools.partial(make, capacity, batch)
                          for name, make in impls}
                us = time_all(makers, seeds, steps, args.repeats, batch, given)
                ours_best = min((v for k, v in us.items()
                                 if k.startswith("cuer_jax") and v == v), default=float("nan"))
                ratio = (f"{us['flashbax 0.1.3'] / ours_best:.1f}x" if "flashbax 0.1.3" in us
                         else "-")
                print(f"| {batch} | 2^{capacity.bit_length() - 1} | {seeds} | "
                      + " | ".join(f"{v:.1f}" for v in us.values()) + f" | {ratio} |",
                      flush=True)
                rows.append({"batch": batch, "capacity": capacity, "seeds": seeds,
                             "randoms": args.randoms,
                             "us_per_step": us, "device": device.device_kind})
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
