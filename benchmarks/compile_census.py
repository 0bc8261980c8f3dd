"""Where the test suite's compile time goes: a pytest plugin and the table it feeds.

As a plugin, it records every XLA compile in each pytest process (workers included) against
the test that ran it: jax.monitoring's trace, lowering and backend-compile durations. The
CLI subprocesses that tests start are not counted.

    CENSUS_DIR=/tmp/census PYTHONPATH=benchmarks pytest -p compile_census
    python benchmarks/compile_census.py /tmp/census [--top 30]

The second command prints the totals and the tests with the most compile time; ``--programs``
lists the costliest single compiles by test and jitted function instead (a program compiled
under two names, or by two tests, is a candidate to share). jax times a load from the
persistent compilation cache as a (short) backend compile, so the compiles include those
loads; ``cache hits`` says how many they were.
"""

from __future__ import annotations

import argparse
import collections
import os
from pathlib import Path

EVENTS = {"backend_compile_duration": "compile", "jaxpr_trace_duration": "trace",
          "jaxpr_to_mlir_module_duration": "lower", "cache_retrieval_time_sec": "cache_hit"}
_current = ["<collection>"]
_rows: list[tuple[str, str, float, str]] = []


def _listener(name: str, seconds: float, fun_name: str = "", **_) -> None:
    kind = EVENTS.get(name.rsplit("/", 1)[-1])
    if kind:
        _rows.append((_current[0], kind, seconds, fun_name))


def pytest_configure(config) -> None:
    from jax import monitoring

    monitoring.register_event_duration_secs_listener(_listener)


def pytest_runtest_logstart(nodeid: str, location) -> None:
    _current[0] = nodeid


def pytest_unconfigure(config) -> None:
    out = Path(os.environ.get("CENSUS_DIR", "census"))
    out.mkdir(parents=True, exist_ok=True)
    with open(out / f"rows_{os.getpid()}.tsv", "w") as f:
        f.writelines(f"{test}\t{kind}\t{seconds:.4f}\t{fun}\n"
                     for test, kind, seconds, fun in _rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("census_dir", type=Path)
    parser.add_argument("--top", type=int, default=30)
    parser.add_argument("--programs", action="store_true",
                        help="the costliest compiles by test and function, not per-test totals")
    args = parser.parse_args()
    per_test: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    compiles: list[tuple[float, str, str]] = []
    for path in sorted(args.census_dir.glob("rows_*.tsv")):
        for line in path.read_text().splitlines():
            test, kind, seconds, *fun = line.split("\t")
            per_test[test][kind] += float(seconds)
            per_test[test]["programs"] += kind == "compile"
            per_test[test]["hits"] += kind == "cache_hit"
            if kind == "compile":
                compiles.append((float(seconds), test, fun[0] if fun else ""))
    total = sum(per_test.values(), collections.Counter())
    print(f"# {int(total['programs'])} compiles: backend {total['compile']:.0f} s, trace "
          f"{total['trace']:.0f} s, lower {total['lower']:.0f} s; "
          f"{int(total['hits'])} cache hits")
    if args.programs:
        print("| compile s | test | function |\n|---:|---|---|")
        for seconds, test, fun in sorted(compiles, reverse=True)[:args.top]:
            print(f"| {seconds:.1f} | {test} | {fun} |")
        return
    print("| test | compile s | trace s | lower s | compiles |\n|---|---:|---:|---:|---:|")
    ranked = sorted(per_test.items(), key=lambda item: -item[1]["compile"])
    for test, c in ranked[:args.top]:
        print(f"| {test} | {c['compile']:.1f} | {c['trace']:.1f} | {c['lower']:.1f} | "
              f"{int(c['programs'])} |")


if __name__ == "__main__":
    main()
