"""Where a training iteration's device time goes: a profiler trace grouped by named scope.

Runs one jitted, vmapped train chunk of a config per sampler under ``jax.profiler``, reads the
trace's device events (GPU kernels; on CPU, XLA's thunks), maps each to its HLO instruction in
the compiled program and that instruction's ``op_name`` metadata, and groups the time by the
named scopes the trainer sets (``env_step``, ``agent_act``, ``replay_add``, ``replay_sample``,
``replay_gather``, ``agent_update``, ``replay_update``; anything else is ``other``, kernels
without an HLO match are ``unmatched``, e.g. library GEMMs). Prints per sampler: ms of device
time per iteration per scope, the chunk's wall time, and the top kernels of the replay scopes.

    python benchmarks/profile_step.py --preset rejax_hopper --iters 4
    python benchmarks/profile_step.py --samplers uniform,cuer env=pendulum env.num_envs=4
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import tempfile
import time

import jax

from cuer_jax import config as C
from cuer_jax import loop, xla_flags

xla_flags.apply()  # the training command's XLA:CPU flags

SCOPES = ("env_step", "agent_act", "replay_add", "replay_sample", "replay_gather",
          "agent_update", "replay_update")
REPLAY = ("replay_add", "replay_sample", "replay_gather", "replay_update")
_CONTAINER = re.compile(r"\s(?:while|conditional|call)\(")  # the opcode, not custom-call
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?op_name=\"([^\"]*)\"")


def op_names(hlo_text: str) -> dict[str, str]:
    """HLO instruction name -> its op_name metadata; also under '_' for '.' and '-'
    (GPU kernels are named after their fusion with those replaced)."""
    names = {}
    for line in hlo_text.splitlines():
        m = _INSTR.match(line)
        if m:
            name, op = m.groups()
            if _CONTAINER.search(line):
                op = ""  # a loop or branch: XLA:CPU traces it around its body's own events
            names[name] = op
            names.setdefault(re.sub(r"[.\-]", "_", name), op)
    return names


def scope_of(op_name: str) -> str:
    parts = op_name.split("/")
    for scope in SCOPES:
        if scope in parts:
            return scope
    return "other"


def trace_file(trace_dir: str) -> str:
    return sorted(glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"), recursive=True))[-1]


def device_events(path: str) -> list[dict]:
    """Complete events of the device's stream lines (on CPU: every '/host:CPU' event)."""
    with gzip.open(path) as f:
        events = json.load(f)["traceEvents"]
    meta = [e for e in events if e.get("ph") == "M"]
    pids = {e["pid"]: e["args"]["name"] for e in meta if e.get("name") == "process_name"}
    threads = {(e["pid"], e["tid"]): e["args"]["name"] for e in meta
               if e.get("name") == "thread_name"}
    device = {p for p, n in pids.items() if n.startswith("/device:")}
    if not device:
        return [e for e in events if e.get("ph") == "X"]
    # Kernels sit on "Stream #..." lines; derived lines (XLA Ops / Modules) would count twice.
    streams = {k for k, n in threads.items() if k[0] in device and n.startswith("Stream")}
    totals = collections.Counter()
    for e in events:
        if e.get("ph") == "X" and e["pid"] in device:
            totals[threads.get((e["pid"], e["tid"]), str(e["tid"]))] += e.get("dur", 0.0)
    print("# device lines (total µs):", dict(totals.most_common(8)))
    return [e for e in events if e.get("ph") == "X" and e["pid"] in device
            and (not streams or (e["pid"], e["tid"]) in streams)]


def trace_chunk(fn, state, save: str | None = None, tag: str = "") -> tuple:
    """Run ``state, metrics = fn(state)`` once under the profiler: (state, trace path, wall s)."""
    trace_dir = tempfile.mkdtemp(prefix="cuer_prof_")
    jax.profiler.start_trace(trace_dir)
    t0 = time.perf_counter()
    state, metrics = fn(state)
    jax.block_until_ready(metrics)
    wall = time.perf_counter() - t0
    jax.profiler.stop_trace()
    path = trace_file(trace_dir)
    if save:
        os.makedirs(save, exist_ok=True)
        with open(path, "rb") as src, open(os.path.join(save, f"trace_{tag}.json.gz"),
                                           "wb") as dst:
            dst.write(src.read())
    return state, path, wall


def group(path: str, names: dict[str, str]) -> dict:
    """Device time (µs) and launches of a trace, by scope and by (scope, kernel)."""
    by_scope, by_kernel, launches = (collections.Counter() for _ in range(3))
    unmatched_args = collections.Counter()  # the event fields of unmatched kernels, to debug
    for e in device_events(path):
        name = e.get("args", {}).get("hlo_op") or e["name"]
        op = names.get(name)
        op = names.get(re.sub(r"[.\-]", "_", name)) if op is None else op
        if op == "":
            continue  # a container: its body's events are counted themselves
        if op is None:
            # XLA:CPU's thunk executor and host bookkeeping lines are not kernels.
            if "::" in name or name.startswith(("$", "Pjit", "Thunk")):
                continue
            scope = "unmatched"
            if len(unmatched_args) < 5:
                unmatched_args[repr(sorted(e.get("args", {}).items()))[:300]] += 1
        else:
            scope = scope_of(op)
        by_scope[scope] += e.get("dur", 0.0)
        by_kernel[(scope, name)] += e.get("dur", 0.0)
        launches[scope] += 1
    return {"by_scope": by_scope, "by_kernel": by_kernel, "launches": launches,
            "unmatched_args": list(unmatched_args), "hlo_names": len(names)}


def profile(sampler: str, overrides: list[str], iters: int, save: str | None) -> dict:
    from train_step import sampler_overrides

    base = C.load([*overrides, *sampler_overrides(sampler)])
    chunk = base.env.num_envs * iters
    warm_chunks = -(-base.batch_size // chunk)  # the first batch needs batch_size transitions
    cfg = C.load([*overrides, *sampler_overrides(sampler), f"log_every={chunk}",
                  f"warmup_steps={warm_chunks * chunk}", f"eval_every={chunk}",
                  f"total_steps={(warm_chunks + 3) * chunk}", "progress=false"])
    trainer = loop.make_train(cfg)
    state = jax.jit(jax.vmap(trainer.init))(loop.seed_keys(0, cfg.seeds))
    warm = jax.jit(jax.vmap(trainer.warmup_chunk), donate_argnums=0)
    for _ in range(warm_chunks):
        state, _ = warm(state)
    train = jax.jit(loop.vmap_train_chunk(trainer.train_chunk), donate_argnums=0)
    train = train.lower(state).compile()
    names = op_names(train.as_text())
    state, metrics = train(state)  # warm
    jax.block_until_ready(metrics)
    state, path, wall = trace_chunk(train, state, save, sampler)
    return {"sampler": sampler, "iters": iters, "wall_us": wall * 1e6, **group(path, names)}


def print_tables(results: list[dict], top: int = 8) -> None:
    """Per-scope table (ms of device time per iteration) and each sampler's top replay kernels."""
    cols = [*SCOPES, "other", "unmatched"]
    print("| sampler | wall ms/iter | device busy ms/iter | " + " | ".join(cols) + " |")
    print("|---|---|---|" + "---|" * len(cols))
    for r in results:
        per = {k: v / r["iters"] / 1e3 for k, v in r["by_scope"].items()}
        busy = sum(per.values())
        print(f"| {r['sampler']} | {r['wall_us'] / r['iters'] / 1e3:.3f} | {busy:.3f} | "
              + " | ".join(f"{per.get(c, 0.0):.3f} ({r['launches'][c] // r['iters']})"
                           for c in cols) + " |")
    print("\n(cells: ms of device time per iteration (kernel launches per iteration))\n")
    for r in results:
        print(f"| {r['sampler']}: top replay kernels | µs/iter | share of busy |")
        print("|---|---|---|")
        busy = sum(r["by_scope"].values())
        ranked = [(k, v) for k, v in r["by_kernel"].most_common() if k[0] in REPLAY][:top]
        for (scope, name), v in ranked:
            print(f"| {scope}: {name} | {v / r['iters']:.1f} | {v / busy:.1%} |")
        print()
        if r["launches"]["unmatched"]:
            # Kernels whose name is no HLO instruction of the program: show what the trace
            # calls them, so the matching in ``group`` can be mended.
            top_unmatched = [(n, v) for (sc, n), v in r["by_kernel"].most_common()
                             if sc == "unmatched"][:top]
            print(f"# {r['sampler']}: unmatched kernels (of {r['hlo_names']} HLO names): "
                  + "; ".join(f"{n} {v / r['iters']:.1f} µs/iter" for n, v in top_unmatched))
            for args in r["unmatched_args"]:
                print(f"#   event args: {args}")


def main() -> None:
    from train_step import PRESETS  # benchmarks/ is on sys.path when run as a script

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default=None)
    parser.add_argument("--samplers", default="uniform,per,cuer")
    parser.add_argument("--iters", type=int, default=4, help="iterations in the traced chunk")
    parser.add_argument("--top", type=int, default=8)
    parser.add_argument("--save", default=None, help="copy each trace into this folder")
    args, overrides = parser.parse_known_args()
    overrides = [*(PRESETS[args.preset] if args.preset else []), *overrides]
    device = jax.devices()[0]
    print(f"# device time per iteration by scope, {device.platform} ({device.device_kind}), "
          f"jax {jax.__version__}, {time.strftime('%Y-%m-%d')}; {' '.join(overrides)}\n")
    results = [profile(s, overrides, args.iters, args.save) for s in args.samplers.split(",")]
    print_tables(results, args.top)


if __name__ == "__main__":
    main()
