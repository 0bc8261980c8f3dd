"""Drive the replay state machine of the test suite (tests/replay_machine.py) for many random
operations: batch inserts with wrap-around, PER priority writes (one batch and G at once),
CUER consumption and iteration draws (duplicates included), sampling from both, against a
float64 reference, every tree checked node by node after every operation. Capacities 1, 3, 8,
13 and arities 2, 3, 8 are drawn per run; eager, jitted and vmapped (two seeds) machines
share the budget.

    python benchmarks/fuzz_replay.py --steps 100000             # ~1e5 operations
    python benchmarks/fuzz_replay.py --steps 20000 --modes jit   # one mode

Each run is one hypothesis example of ``--run-length`` operations; a failing run is shrunk by
hypothesis, printed (with hypothesis's reproduction blob) and counted, and the fuzzing
goes on with the next run. Prints a table:
operations checked, runs, violations, per mode; exit status 1 if any violation was found.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
import traceback
from pathlib import Path

import jax
from hypothesis import HealthCheck, Phase, settings
from hypothesis.stateful import run_state_machine_as_test

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from replay_machine import ReplayMachine, machine  # noqa: E402

# Share of the budget per mode: eager dispatches every primitive from Python (~10x slower).
SHARES = {"jit": 0.6, "vmap": 0.3, "eager": 0.1}


def fuzz(mode: str, steps: int, run_length: int) -> dict:
    """Run the machine in ``mode`` until ``steps`` operations were checked."""
    cls = machine(mode)
    start_count, t0 = ReplayMachine.steps_checked, time.perf_counter()
    runs = violations = 0
    while ReplayMachine.steps_checked - start_count < steps:
        run_settings = settings(max_examples=1, stateful_step_count=run_length, deadline=None,
                                database=None, print_blob=True,
                                phases=[Phase.generate, Phase.shrink],
                                suppress_health_check=list(HealthCheck))
        try:
            # _min_steps: every run takes run_length steps (hypothesis would otherwise stop
            # some runs early); each run draws fresh randomness.
            run_state_machine_as_test(cls, settings=run_settings, _min_steps=run_length)
        except Exception:  # a violated invariant or assertion: report it and go on
            violations += 1
            print(f"--- violation in {mode} run {runs}:", file=sys.stderr)
            traceback.print_exc()
        runs += 1
    return {"mode": mode, "steps": ReplayMachine.steps_checked - start_count, "runs": runs,
            "violations": violations, "seconds": time.perf_counter() - t0}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=100_000, help="operations in all")
    parser.add_argument("--modes", nargs="+", default=list(SHARES), choices=list(SHARES))
    parser.add_argument("--run-length", type=int, default=200,
                        help="operations per hypothesis run (one tree size and arity)")
    args = parser.parse_args(argv)
    total_share = sum(SHARES[m] for m in args.modes)
    rows = [fuzz(m, int(args.steps * SHARES[m] / total_share), args.run_length)
            for m in args.modes]
    print(f"# fuzz_replay: {platform.node()}, jax {jax.__version__}, "
          f"{jax.default_backend()}, {time.strftime('%Y-%m-%d')}")
    print("| mode | operations checked | runs | violations | seconds |")
    print("|---|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['mode']} | {r['steps']} | {r['runs']} | {r['violations']} | "
              f"{r['seconds']:.0f} |")
    total = sum(r["steps"] for r in rows)
    bad = sum(r["violations"] for r in rows)
    print(f"| all | {total} | {sum(r['runs'] for r in rows)} | {bad} | "
          f"{sum(r['seconds'] for r in rows):.0f} |")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
