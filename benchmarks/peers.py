"""Issue 43 goal 4: the peers' env-steps/s, N processes at once on one machine (one GPU shared).

For each peer (td3: benchmarks/peer_td3.py, a JAX TD3 in CleanRL's style; sbx: SBX's TD3,
benchmarks/peer_sbx.py) and each process count N, starts N copies with seeds 1..N at once,
each pinned (taskset) to its own cores where N <= the CPUs this process may use, with
XLA_PYTHON_CLIENT_PREALLOCATE=false and XLA_PYTHON_CLIENT_MEM_FRACTION=0.9/N so that they share
the card, and one persistent compilation cache (--cache); a barrier starts their loops together
after imports and setup. Prints one markdown
row per (peer, N) as it finishes:

    python benchmarks/peers.py --peers td3 sbx --procs 1 8 16 --steps 27000 --warmup 25000

per process: the median over the N processes of training-phase env-steps/s (after the warm-up
and its first --compile-steps training steps); total: their sum (the processes' training
phases overlap: each starts after the same barrier and the same warm-up); warm-up: the median
of the processes' random-action env-steps/s. Logs and JSON of each process go to --out.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
SCRIPTS = {"td3": "peer_td3.py", "sbx": "peer_sbx.py"}
NAMES = {"td3": "JAX TD3, CleanRL's style (peer_td3.py)", "sbx": "SBX TD3 (sbx-rl)"}


def core_sets(n: int) -> list[list[int] | None]:
    """Process i's CPUs: an equal share of those available when n <= their count, else none."""
    cpus = sorted(os.sched_getaffinity(0))
    if n > len(cpus):
        return [None] * n
    k = len(cpus) // n
    return [cpus[i * k:(i + 1) * k] for i in range(n)]


def launch(peer: str, n: int, args, out_dir: str, deadline: float) -> list[dict | None]:
    """Start n copies of a peer, wait (until the deadline: ``time.time()``), return their JSON
    (None for a process that failed or ran out of time)."""
    barrier = tempfile.mkdtemp(prefix=f"peers_{peer}_{n}_")
    env = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false",
               XLA_PYTHON_CLIENT_MEM_FRACTION=f"{0.9 / n:.3f}",
               JAX_COMPILATION_CACHE_DIR=args.cache, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    procs, paths = [], []
    with contextlib.ExitStack() as logs:
        for i, cores in enumerate(core_sets(n)):
            path = os.path.join(out_dir, f"{peer}_n{n}_seed{i + 1}")
            cmd = [sys.executable, os.path.join(HERE, SCRIPTS[peer]), "--steps", str(args.steps),
                   "--warmup", str(args.warmup), "--compile-steps", str(args.compile_steps),
                   "--seed", str(i + 1), "--json", path + ".json", "--barrier",
                   f"{barrier}:{n}", *args.extra]
            if cores is not None:
                cmd = ["taskset", "-c", ",".join(map(str, cores)), *cmd]
            log = logs.enter_context(open(path + ".log", "w"))
            procs.append(subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env))
            paths.append(path)
        for p in procs:
            try:
                p.wait(timeout=max(deadline - time.time(), 0.1))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    shutil.rmtree(barrier, ignore_errors=True)
    results = []
    for p, path in zip(procs, paths, strict=True):
        ok = p.returncode == 0 and os.path.exists(path + ".json")
        if ok:
            with open(path + ".json") as f:
                results.append(json.load(f))
        else:
            results.append(None)
            with open(path + ".log") as f:
                print(f"{path}: exit {p.returncode}; last lines:\n"
                      + "".join(f.readlines()[-5:]), file=sys.stderr)
    return results


def row(peer: str, n: int, results: list[dict | None]) -> dict:
    done = [r for r in results if r and r.get("train_sps")]
    train = [r["train_sps"] for r in done]
    warm = [r["warmup_sps"] for r in done if r.get("warmup_sps")]
    return {"peer": peer, "processes": n, "finished": len(done),
            "train_sps_median": statistics.median(train) if train else None,
            "train_sps_min": min(train) if train else None,
            "train_sps_total": sum(train) if len(done) == n else None,
            "warmup_sps_median": statistics.median(warm) if warm else None,
            "compile_s_median": statistics.median(r["compile_s"] for r in done) if done else None,
            "device": done[0]["device"] if done else None, "runs": results}


def fmt(x, spec=",.0f"):
    return "-" if x is None else format(x, spec)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--peers", nargs="+", default=["td3", "sbx"], choices=sorted(SCRIPTS))
    p.add_argument("--procs", nargs="+", type=int, default=[1, 8, 16])
    p.add_argument("--steps", type=int, default=27_000)
    p.add_argument("--warmup", type=int, default=25_000)
    p.add_argument("--compile-steps", type=int, default=100)
    p.add_argument("--limit", type=float, default=300, help="seconds for one (peer, N) run")
    p.add_argument("--total", type=float, default=None,
                   help="seconds for all runs: a run gets at most what is left; none starts "
                        "with less than 30 s left")
    p.add_argument("--out", default=None, help="folder for the processes' logs and JSON")
    p.add_argument("--cache", default=os.path.join(tempfile.gettempdir(), "peers_jax_cache"),
                   help="JAX's persistent compilation cache, shared by all runs: the first run "
                        "of a peer compiles, later ones load (a process pinned to one core "
                        "compiles for a minute or more)")
    p.add_argument("--json", default=None, help="write all rows here")
    p.add_argument("extra", nargs="*", help="after --: more arguments for every peer process")
    args = p.parse_args(argv)
    out_dir = args.out or tempfile.mkdtemp(prefix="peers_")
    os.makedirs(out_dir, exist_ok=True)
    print(f"# Hopper-v4 unless --env; {args.steps} env steps per process, {args.warmup} of them "
          f"random warm-up, training timed after {args.compile_steps} more; "
          f"{len(os.sched_getaffinity(0))} CPUs; logs in {out_dir}")
    print("| peer | processes | env-steps/s per process (train, median) | slowest process "
          "| total env-steps/s (train) | warm-up env-steps/s per process (median) "
          "| compile s (median) | device |")
    print("|---|---:|---:|---:|---:|---:|---:|---|", flush=True)
    rows, end = [], time.time() + (args.total or float("inf"))
    for n in args.procs:  # both peers at one count before the next: a run cut short loses the last
        for peer in args.peers:
            if end - time.time() < 30:
                print(f"# {peer} at {n} processes: skipped, --total {args.total} s spent")
                continue
            r = row(peer, n, launch(peer, n, args, out_dir, min(time.time() + args.limit, end)))
            rows.append(r)
            note = "" if r["finished"] == n else f" ({r['finished']} of {n} finished)"
            print(f"| {NAMES[peer]} | {n}{note} | {fmt(r['train_sps_median'])} "
                  f"| {fmt(r['train_sps_min'])} | {fmt(r['train_sps_total'])} "
                  f"| {fmt(r['warmup_sps_median'])} | {fmt(r['compile_s_median'], '.1f')} "
                  f"| {r['device'] or '-'} |", flush=True)
            if args.json:  # after every row: a stage cut short keeps the rows it has
                with open(args.json, "w") as f:
                    json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
