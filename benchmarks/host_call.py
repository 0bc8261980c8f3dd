"""Where a Gymnasium host-loop iteration's jitted call spends its time (no env step).

    python benchmarks/host_call.py --seeds 1 18 --samplers uniform cuer -- env=hopper_v4

Per sampler and lane count: the warm-up and the training call with the same packed env
output each time, blocked on the action (device time + dispatch); the same call with the
action copied to the host (what the host loop does); a donated identity over the state as
the steps take it (``host_loop.PackedState``) and over its leaves (the per-call cost of the
buffers alone); a tiny call (host->device->host round trip);
the number of state leaves and of kernels (fusions, custom calls, library calls) in the
compiled training program.
"""

from __future__ import annotations

import argparse
import re
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from cuer_jax import config as C
from cuer_jax import host_loop, plan, xla_flags

xla_flags.apply()  # the training command's XLA:CPU flags

BASE = ["env=hopper_v4", "algo=td3", "batch_size=256", "buffer_capacity=1000000",
        "total_steps=20000", "warmup_steps=10000", "log_every=5000", "eval_every=5000",
        "eval_episodes=1", "progress=false"]


def per_call(fn, repeats: int = 5, iters: int = 100) -> float:
    """Median over ``repeats`` of the mean seconds per call of ``fn()``."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(iters):
            fn()
        times.append((time.perf_counter() - t0) / iters)
    return statistics.median(times)


def kernels(compiled_text: str) -> int:
    """Kernel launches of a compiled XLA program, roughly: the fusions, custom calls, copies,
    scatters, gathers and dots of every computation that is not itself a fusion's body."""
    count, in_fusion = 0, False
    for line in compiled_text.splitlines():
        head = HEADER.match(line)
        if head:
            in_fusion = "fused" in head.group(1) or "fusion" in head.group(1)
        elif not in_fusion and OP.search(line):
            count += 1
    return count


HEADER = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
OP = re.compile(r"=\s*\S+\s+(fusion|custom-call|copy|scatter|gather|dot|dynamic-update-slice)\(")


def prepare(seeds: int, overrides: list[str], small_leaf: int = host_loop.SMALL_LEAF,
            pinned: bool | None = None) -> tuple[host_loop.CompiledHost, object, np.ndarray]:
    """The compiled host functions for ``seeds`` lanes (``pinned``: ``compile_host``'s; None:
    the config's ``env.host_pinned``, as the run would use it), the train state past the
    warm-up's first batch, and one packed env output ``[S, E, 2*obs_dim+3]`` on the host."""
    cfg = C.load([*BASE, f"seeds={seeds}", "env.host_workers=0", *overrides])
    run_plan = plan.make(cfg)
    trainer = host_loop.make_host_train(cfg)
    fns = host_loop.compile_host(trainer, host_loop.state_template(run_plan), small_leaf,
                                 host_loop.transfer_modes(cfg)[0] if pinned is None else pinned)
    s, e = run_plan.local_lanes, cfg.env.num_envs
    envs, eval_envs = host_loop.make_envs(run_plan, trainer.spec)
    try:
        state, action = host_loop.start(run_plan, fns, envs, trainer.agent)
        state, action, _, _ = host_loop.iterate(fns, False, state, action, envs,
                                                cfg.batch_size // e + 2, s, e)
        packed = np.asarray(envs.step_packed(action).reshape(s, e, -1))
    finally:
        envs.close()
        eval_envs.close()
    return fns, state, packed


def measure(seeds: int, overrides: list[str], small_leaf: int) -> dict[str, float]:
    fns, state, packed_host = prepare(seeds, overrides, small_leaf)
    packed = jnp.asarray(packed_host)
    identity = jax.jit(lambda st: st, donate_argnums=0)
    box = {"state": state}

    def noop():
        box["state"] = identity(box["state"])
        jax.block_until_ready(box["state"])

    identity_leaves = per_call(noop)  # the state's leaves, as the call took them unpacked
    state = box["state"]
    box = {"state": fns.pack(state)}

    def call(fn, to_host: bool, arg=packed):
        def go():
            box["state"], act = fn(box["state"], arg)
            (np.asarray(act) if to_host else act.block_until_ready())
        return go

    out = {"leaves": len(jax.tree_util.tree_leaves(state)),
           "buffers": len(jax.tree_util.tree_leaves(box["state"]))}
    out["warmup"] = per_call(call(fns.warmup_step, False))
    out["warmup_host"] = per_call(call(fns.warmup_step, True, packed_host))
    out["train"] = per_call(call(fns.train_step, False))
    out["train_host"] = per_call(call(fns.train_step, True, packed_host))
    out["identity"] = per_call(noop)
    out["identity_leaves"] = identity_leaves
    tiny = jax.jit(lambda p: p[..., :3] * 2.0)
    out["roundtrip"] = per_call(lambda: np.asarray(tiny(packed_host)))
    text = fns.train_step.lower(box["state"], packed).compile().as_text()
    out["kernels"] = kernels(text)
    text = fns.warmup_step.lower(box["state"], packed).compile().as_text()
    out["warmup_kernels"] = kernels(text)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 18])
    parser.add_argument("--samplers", nargs="+", default=["uniform", "cuer"])
    parser.add_argument("--small-leaf", type=int, nargs="+", default=[host_loop.SMALL_LEAF],
                        help="host_loop.PackedState's threshold (elements per lane) to time")
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    device = jax.devices()[0]
    print(f"# host-loop jitted call, {device.platform} ({device.device_kind}), jax "
          f"{jax.__version__}, {time.strftime('%Y-%m-%d')}; {' '.join(BASE + args.overrides)}\n")
    print("| sampler | lanes | warm-up call | + action to host | training call | + action to "
          "host | donated identity, packed (leaves) | tiny round trip | state leaves (buffers "
          "passed) | kernels (train / warm-up) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for sampler, small in ((s, n) for s in args.samplers for n in args.small_leaf):
        for seeds in args.seeds:
            r = measure(seeds, [f"sampler={sampler}", *args.overrides], small)
            ms = {k: f"{v * 1e3:.3f} ms" for k, v in r.items() if isinstance(v, float)}
            print(f"| {sampler} (packed <= {small}) | {seeds} | {ms['warmup']} | "
                  f"{ms['warmup_host']} | "
                  f"{ms['train']} | {ms['train_host']} | {ms['identity']} "
                  f"({ms['identity_leaves']}) | "
                  f"{ms['roundtrip']} | {r['leaves']} ({r['buffers']}) | {r['kernels']} / "
                  f"{r['warmup_kernels']} |", flush=True)


if __name__ == "__main__":
    main()
