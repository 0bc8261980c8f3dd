"""Compile for an H100 on a machine without a GPU and count the kernels a step launches.

XLA:GPU can compile deviceless for a described card (``jax.experimental.topologies`` with a
``target_config``), so the optimised HLO that an H100 would run, Pallas/Triton kernels built
through ptxas included, can be read on a CPU-only machine. This script does that for the
sum-tree's sample+update step and for one jitted train chunk per sampler, and prints how many
kernels each gradient step launches, by named scope (``profile_step.SCOPES``). On a GPU-bound
small-network RL step, launches are most of the cost, so this is the static half of "where
the time goes"; the timed half needs the card (``gpu_suite.sh``).

Needs the CUDA plugin of the installed jax, importable but not active, e.g.

    pip install --target /tmp/cudasite "jax-cuda12-plugin[with-cuda]==$JAXVER" \
        "jax-cuda12-pjrt==$JAXVER"
    JAX_PLATFORMS=cpu JAX_SKIP_CUDA_CONSTRAINTS_CHECK=1 PYTHONPATH=/tmp/cudasite:. \
        python benchmarks/gpu_aot.py --preset rejax_hopper

Our code picks GPU methods (e.g. ``sumtree``'s "auto") from ``jax.default_backend()`` at trace
time; while tracing for the GPU target, the script makes that answer "gpu".
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import re
import sys
import time

import jax
from jax.experimental import topologies

# An H100 SXM (80 GB HBM3) as XLA's GpuTargetConfig describes it (device info as reported by
# the CUDA driver; CUDA 12.9 runtime, cuDNN 9.8).
H100 = """
gpu_device_info {
  threads_per_block_limit: 1024 threads_per_warp: 32 shared_memory_per_block: 49152
  shared_memory_per_core: 233472 threads_per_core_limit: 2048 core_count: 132
  fpus_per_core: 128 block_dim_limit_x: 2147483647 block_dim_limit_y: 65535
  block_dim_limit_z: 65535 memory_bandwidth: 3352320000000 l2_cache_size: 52428800
  clock_rate_ghz: 1.98 device_memory_size: 84929347584 shared_memory_per_block_optin: 232448
  cuda_compute_capability { major: 9 } registers_per_core_limit: 65536
  registers_per_block_limit: 65536
}
platform_name: "CUDA"
dnn_version_info { major: 9 minor: 8 }
runtime_version { major: 12 minor: 9 }
device_description_str: "NVIDIA H100 80GB HBM3"
"""

# HLO opcodes that do not launch a kernel on XLA:GPU (views, tuples, constants, control).
_FREE = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all",
         "opt-barrier", "partition-id", "replica-id", "add-dependency"}
_COMP = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*.*?\s([a-z][\w\-]*)\((.*)$")


def h100_sharding() -> jax.sharding.NamedSharding:
    topo = topologies.get_topology_desc(platform="cuda", target_config=H100, topology="1x1x1")
    mesh = topologies.make_mesh(topo, (1,), ("d",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())


@contextlib.contextmanager
def tracing_for_gpu():
    """``jax.default_backend()`` answers "gpu" inside (our per-backend choices read it)."""
    real = jax.default_backend
    jax.default_backend = lambda: "gpu"
    try:
        yield
    finally:
        jax.default_backend = real


def compile_for(fn, args, sharding, donate=(0,)) -> str:
    """Optimised HLO text of ``jit(fn)`` compiled for the target of ``sharding``."""
    specs = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sharding),
                         args)
    with tracing_for_gpu():
        lowered = jax.jit(fn, donate_argnums=donate).lower(*specs)
    return lowered.compile().as_text()


def computations(hlo: str) -> dict[str, list[tuple[str, str, str]]]:
    """Computation name -> its instructions as (name, opcode, rest of line)."""
    comps, current = {}, None
    for line in hlo.splitlines():
        if current is None:
            m = _COMP.match(line)
            if m and "=" not in line.split("(")[0]:
                current = comps.setdefault(m.group(1), [])
            continue
        if line.startswith("}"):
            current = None
            continue
        m = _INSTR.match(line)
        if m:
            current.append(m.groups())
    return comps


def _scope(rest: str) -> str:
    import profile_step

    m = re.search(r'op_name="([^"]*)"', rest)
    return profile_step.scope_of(m.group(1)) if m else "other"


def _branches(rest: str) -> list[str]:
    """The branch computations a conditional instruction's text names."""
    names = re.findall(r"%([\w.\-]+)", rest.split("branch_computations=")[-1]
                       .split("}")[0]) if "branch_computations" in rest else []
    return names + re.findall(r"(?:true|false)_computation=%?([\w.\-]+)", rest)


def launches(comps: dict, name: str, branch: str = "min", skip: frozenset | set = frozenset()
             ) -> collections.Counter:
    """Kernels one execution of computation ``name`` launches, by scope; a while loop with a
    known trip count counts its body that many times, others once, loops with a body in
    ``skip`` not at all; fusions count once; of a conditional's branches the cheapest ("min")
    or dearest ("max") is counted, plus one for the conditional itself."""
    counts = collections.Counter()
    for _, op, rest in comps[name]:
        if op in _FREE:
            continue
        if op == "while":
            body = re.search(r"body=%?([\w.\-]+)", rest).group(1)
            if body in skip:
                continue
            trips = re.search(r'"known_trip_count":\{"n":"(\d+)"', rest)
            inner = launches(comps, body, branch, skip)
            for k, v in inner.items():
                counts[k] += v * (int(trips.group(1)) if trips else 1)
            counts["while (cond)"] += int(trips.group(1)) if trips else 1
        elif op == "conditional":
            options = [launches(comps, b, branch, skip) for b in _branches(rest)]
            if options:
                pick = min if branch == "min" else max
                counts.update(pick(options, key=lambda c: sum(c.values())))
            counts[_scope(rest)] += 1
        elif op == "call":
            counts.update(launches(comps, re.search(r"to_apply=%?([\w.\-]+)", rest).group(1),
                                   branch, skip))
        else:
            counts[_scope(rest)] += 1
    return counts


def loop_bodies(comps: dict, trips: int) -> list[str]:
    """The bodies of every while loop with a known trip count of ``trips``."""
    return [re.search(r"body=%?([\w.\-]+)", rest).group(1) for comp in comps.values()
            for _, op, rest in comp
            if op == "while" and f'"known_trip_count":{{"n":"{trips}"}}' in rest]


def innermost_loops(comps: dict) -> dict[str, int]:
    """Body name -> kernels per trip, for every while loop whose body runs no other loop."""
    def has_loop(name: str, seen=()) -> bool:
        for _, op, rest in comps[name]:
            if op == "while":
                return True
            callees = (_branches(rest) if op == "conditional"
                       else re.findall(r"to_apply=%?([\w.\-]+)", rest))
            for callee in callees:
                if callee in comps and callee not in seen and has_loop(callee, (*seen, name)):
                    return True
        return False

    bodies = {re.search(r"body=%?([\w.\-]+)", rest).group(1)
              for comp in comps.values() for _, op, rest in comp if op == "while"}
    return {b: sum(launches(comps, b, "max").values()) for b in bodies if not has_loop(b)}


def grad_step_loops(comps: dict) -> tuple[str | None, list[str]]:
    """The gradient-step loops: (the period loop's body, the single-step loops' bodies).

    With G > 8 steps the learner runs a loop whose body is one period of the agent's update
    schedule (TD3: ``policy_delay`` steps, SAC: 1); G not a multiple of the period adds loops
    of 0 or 1 trips around it, one step each. Both are innermost loops with agent_update
    kernels; the period loop has the most kernels."""
    inner = {b: n for b, n in innermost_loops(comps).items()
             if any(_scope(rest) == "agent_update" for _, _, rest in comps[b])}
    if not inner:
        return None, []
    body = max(inner, key=inner.get)
    return body, sorted((b for b in inner if b != body), key=inner.get)

def entry(hlo: str) -> str:
    return re.search(r"^ENTRY\s+%?([\w.\-]+)", hlo, re.M).group(1)


def sumtree_table(sharding, arities, prefixes, batch: int, capacity: int, seeds: int) -> None:
    import sumtree as bench  # benchmarks/sumtree.py

    print(f"\n## sum-tree sample+update, B={batch}, N=2^{capacity.bit_length() - 1}, "
          f"{seeds} seed(s): kernels per step on an H100 (compiled without a GPU)\n")
    print("| arity | method | kernels | of which custom calls | compile s |")
    print("|---|---|---|---|---|")
    for k in arities:
        for p in prefixes:
            init, step = bench.ours(capacity, batch, k, p)
            if seeds > 1:
                init, step = jax.vmap(init), jax.vmap(step)
            keys = jax.random.split(jax.random.PRNGKey(0), seeds) if seeds > 1 \
                else jax.random.PRNGKey(0)
            with tracing_for_gpu():
                tree = jax.eval_shape(init, keys)
            t0 = time.perf_counter()
            try:
                hlo = compile_for(step, (tree, keys), sharding)
            except Exception as err:  # report and go on: one failure must not hide the rest
                print(f"| {k} | {p} | failed: {type(err).__name__}: {str(err)[:200]} | | |")
                continue
            comps = computations(hlo)
            n = sum(launches(comps, entry(hlo)).values())
            custom = hlo.split("ENTRY")[-1].count("custom-call(")
            print(f"| {k} | {p} | {n} | {custom} | {time.perf_counter() - t0:.1f} |",
                  flush=True)


def train_table(sharding, samplers: list[str], overrides: list[str], seeds: int,
                show: tuple[str, ...] = ()) -> None:
    import profile_step
    from train_step import make_train, sampler_overrides

    from cuer_jax import config as C
    from cuer_jax import loop

    cols = [*profile_step.SCOPES, "other", "while (cond)"]
    print(f"\n## one gradient step inside the compiled train chunk, H100 target, {seeds} "
          f"seed(s): kernels by named scope (the mean over one period of the agent's update "
          f"schedule, e.g. TD3's delayed actor update; single: the steps run outside whole "
          f"periods)\n")
    print("| sampler | kernels / grad step | " + " | ".join(cols) + " | single steps | "
          "per iteration outside the grad steps | compile s |")
    print("|---|---|" + "---|" * len(cols) + "---|---|---|")
    listings = []
    for sampler in samplers:
        cfg = C.load([*overrides, *sampler_overrides(sampler), f"seeds={seeds}"])
        with tracing_for_gpu():
            trainer = make_train(cfg, sampler)
            state = jax.eval_shape(jax.vmap(trainer.init), loop.seed_keys(0, cfg.seeds))
        t0 = time.perf_counter()
        hlo = compile_for(loop.vmap_train_chunk(trainer.train_chunk), (state,), sharding)
        comps = computations(hlo)
        per_trip = trainer.agent.update_period  # steps per trip of the period loop
        body, singles = grad_step_loops(comps)
        step = launches(comps, body, "max") if body else collections.Counter()
        single = [sum(launches(comps, b, "max").values()) for b in singles]
        chunk = loop_bodies(comps, trainer.iters_per_chunk)
        outside = (sum(launches(comps, chunk[0], "max", skip={body, *singles}).values())
                   if chunk and body else "?")
        print(f"| {sampler} | {sum(step.values()) / per_trip:.1f} | " + " | ".join(
            f"{step.get(c, 0) / per_trip:.1f}" for c in cols)
            + f" | {', '.join(map(str, single)) or '-'} | {outside} | "
            f"{time.perf_counter() - t0:.1f} |", flush=True)
        if show and body:
            listings.append((sampler, [(n, op, _scope(rest)) for n, op, rest in comps[body]
                                       if op not in _FREE and _scope(rest) in show]))
    for sampler, kernels in listings:
        print(f"\n{sampler}: kernels of one gradient step in scopes {', '.join(show)}")
        for name, op, scope in kernels:
            print(f"    {scope:14s} {op:12s} {name}")


def rejax_row(sharding, seeds: int, total_steps: int = 1_048_576) -> None:
    """The same count for rejax 0.1.3's TD3 (its whole jitted ``train``, vmapped over seeds
    as ``e2e_rejax.py`` runs it); its gradient-step scan is the loop of ``num_epochs`` trips."""
    from e2e_rejax import rejax_config
    from rejax import TD3

    cfg = rejax_config(total_steps)
    algo = TD3.create(**cfg)
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    t0 = time.perf_counter()
    hlo = compile_for(jax.vmap(algo.train), (keys,), sharding, donate=())
    comps = computations(hlo)
    # rejax runs, per env step of its 128 envs, a scan of 128 critic updates, and after
    # every policy_delay env steps a scan of 128 actor updates: two loops of 128 trips.
    loops = [sum(launches(comps, b, "max").values())
             for b in loop_bodies(comps, cfg["num_epochs"])]
    print(f"| rejax 0.1.3 td3 | loops of {cfg['num_epochs']} trips: {loops} kernels per trip | "
          f"compile {time.perf_counter() - t0:.1f} s |", flush=True)


def main() -> None:
    from train_step import PRESETS

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="rejax_hopper")
    parser.add_argument("--samplers", default="uniform,per,cuer",
                        help="comma list; sampler:kernel sets sampler.tree_kernel")
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--arity", type=int, nargs="+", default=[8, 16, 32])
    parser.add_argument("--prefix", nargs="+", default=["masked", "pallas"])
    parser.add_argument("--skip", choices=["sumtree", "train"], default=None)
    parser.add_argument("--rejax", action="store_true",
                        help="also count rejax 0.1.3's TD3 grad step (needs rejax, gymnax)")
    parser.add_argument("--show", nargs="*", default=[],
                        help="list the grad step's kernels in these scopes")
    args, overrides = parser.parse_known_args()
    if jax.default_backend() != "cpu":
        sys.exit("run this on a machine without a GPU (JAX_PLATFORMS=cpu); on a GPU, time it")
    sharding = h100_sharding()
    print(f"# kernels launched on an H100 (deviceless XLA:GPU compile), jax {jax.__version__}, "
          f"{time.strftime('%Y-%m-%d')}")
    if args.skip != "sumtree":
        for seeds in (1, 16):
            sumtree_table(sharding, args.arity, args.prefix, 256, 2**20, seeds)
    if args.skip != "train":
        train_table(sharding, args.samplers.split(","),
                    [*PRESETS[args.preset], *overrides], args.seeds, tuple(args.show))
    if args.rejax:
        rejax_row(sharding, args.seeds)


if __name__ == "__main__":
    main()
