"""Which transfer pattern of the host loop makes JAX abort on a GPU.

    python benchmarks/pinned_abort.py --iters 200000 --limit 150 -- env=hopper_v4

An 18-lane run with ``env.host_pinned=true env.host_overlap=exact`` (jax 0.11.2, an H100)
aborted after ~100,000 training iterations: ``Attempting to decrease reference on a buffer
with zero reference count``, raised while freeing the NumPy view of an action held in pinned
host memory (``PjRtCApiExternalReference``, from ``GetCopyToHostState``). This script repeats
the host loop's calls (``host_loop.compile_host``'s ``train_act`` / ``train_step_given`` /
``train_step``, alternating as ``exact`` overlap does with TD3's policy delay 2, the same packed
env output every iteration, the action pickled as the env pool's pipe sends it) for up to
``--iters`` iterations per pattern, each pattern in a process of its own:

- ``pinned+async``: pinned transfers, ``copy_to_host_async`` of the action (the run that aborted);
- ``pinned``: pinned transfers, no ``copy_to_host_async``;
- ``pinned+copy``: pinned transfers, the action copied out of the pinned buffer at once;
- ``device+async``: no pinned memory (the default since), ``copy_to_host_async``.

Prints one row per pattern: iterations reached, seconds, and the process's exit status
(0: all iterations ran; -6 / 134: the abort; "limit": still running at ``--limit`` seconds).
"""

from __future__ import annotations

import argparse
import pickle
import subprocess
import sys
import time

PATTERNS = ("pinned+async", "pinned", "pinned+copy", "device+async")


def loop(pattern: str, seeds: int, iters: int, overrides: list[str]) -> None:
    """Run ``iters`` iterations of ``pattern``, printing the count every 10,000."""
    import numpy as np
    from host_call import prepare

    fns, state, packed_host = prepare(seeds, overrides, pinned=pattern.startswith("pinned"))
    packed_state = fns.pack(state)
    action = None
    t0 = time.perf_counter()
    for i in range(iters):
        sent = pickle.dumps(action)  # the env pool's pipe send of the previous action
        del sent
        packed = fns.put(packed_host)
        if i % 2 == 0:  # exact overlap: TD3's critic-only iterations are split in two
            policy_action, out = fns.train_act(packed_state, packed)
            if pattern.endswith("async"):
                out.copy_to_host_async()
            packed_state = fns.train_step_given(packed_state, packed, policy_action)
        else:
            packed_state, out = fns.train_step(packed_state, packed)
        action = np.array(out) if pattern.endswith("copy") else np.asarray(out)
        if (i + 1) % 10_000 == 0:
            print(f"reached {i + 1} {time.perf_counter() - t0:.1f}", flush=True)
    print(f"reached {iters} {time.perf_counter() - t0:.1f}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--patterns", nargs="+", default=list(PATTERNS), choices=PATTERNS)
    parser.add_argument("--seeds", type=int, default=18)
    parser.add_argument("--iters", type=int, default=200_000)
    parser.add_argument("--limit", type=float, default=150.0, help="seconds per pattern")
    parser.add_argument("--child", choices=PATTERNS, help=argparse.SUPPRESS)
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    if args.child:
        loop(args.child, args.seeds, args.iters, args.overrides)
        return
    import jax

    device = jax.devices()[0]
    print(f"# host-loop transfer patterns, {device.platform} ({device.device_kind}), jax "
          f"{jax.__version__}, {time.strftime('%Y-%m-%d')}; {args.seeds} lanes, up to "
          f"{args.iters} iterations or {args.limit:.0f} s each; {' '.join(args.overrides)}\n")
    print("| pattern | iterations reached | seconds | exit |")
    print("|---|---|---|---|")
    for pattern in args.patterns:
        cmd = [sys.executable, __file__, "--child", pattern, "--seeds", str(args.seeds),
               "--iters", str(args.iters), "--", *args.overrides]
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.limit)
            out, code = proc.stdout, str(proc.returncode)
            if proc.returncode != 0:
                sys.stderr.write(proc.stderr[-2000:])
        except subprocess.TimeoutExpired as stopped:
            out = stopped.stdout.decode() if isinstance(stopped.stdout, bytes) else (
                stopped.stdout or "")
            code = "limit"
        reached = [line.split() for line in out.splitlines() if line.startswith("reached")]
        count, secs = (reached[-1][1], reached[-1][2]) if reached else ("0", "-")
        print(f"| {pattern} | {count} | {secs} (wall {time.perf_counter() - t0:.0f}) | {code} |",
              flush=True)


if __name__ == "__main__":
    main()
