"""The speed of finished (or stopped) training runs, evaluation and everything else included,
from their run directories: one table row per run.

Reads each run's ``config.yaml`` and ``metrics_seed0.jsonl`` (every lane's row of a chunk
holds the same timings). Over the training chunks (after ``warmup_steps``): the median of the
rows' ``env_steps_per_s`` (all lanes of this process), what that is per iteration (one env
step of every lane), and per chunk the median wall of the host loop's parts (``host/*``: the
env steps, the jitted calls, the wait for evaluations). Before them: the run's wall at the
warm-up's end (from its start, the warm-up's compilation included) and the first training
chunk's wall (with whatever of the training steps' compilation it waited for).

    python benchmarks/run_speed.py runs/inline runs/aside
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from cuer_jax import sweep
from cuer_jax.run_dir import stored_config


def speed(run_dir: Path) -> dict[str, float]:
    config = stored_config(run_dir)
    lanes = sweep.num_lanes(config)
    rows = [json.loads(x) for x in (run_dir / "metrics_seed0.jsonl").read_text().splitlines()]
    train = [r for r in rows if r["env_steps"] > config.warmup_steps]
    if not train:
        raise SystemExit(f"{run_dir}: no training chunk yet ({len(rows)} rows)")
    warmup = [r for r in rows if r["env_steps"] <= config.warmup_steps]
    warmup_wall = warmup[-1]["wall_seconds"] if warmup else float("nan")
    rate = statistics.median(r["env_steps_per_s"] for r in train)
    chunk = config.log_every * lanes / rate

    def median(key: str) -> float:
        return statistics.median(r.get(key, 0.0) for r in train)

    return {"lanes": lanes, "chunks": len(train), "rate": rate, "ms": 1e3 * lanes / rate,
            "warmup": warmup_wall, "first": train[0]["wall_seconds"] - warmup_wall,
            "chunk": chunk, "env": median("host/env_seconds"),
            "device": median("host/device_seconds"), "eval": median("host/eval_seconds"),
            "evals": sum("eval_return_mean" in r for r in train)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    args = parser.parse_args()
    print("| run | lanes | warm-up done at s | first training chunk s | training chunks "
          "(evaluated) | lane-steps/s | ms per iteration | chunk s | env s | jitted calls s | "
          "evaluation wait s (share) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for run in args.runs:
        m = speed(run)
        print(f"| {run.name} | {m['lanes']} | {m['warmup']:.1f} | {m['first']:.1f} | "
              f"{m['chunks']} ({m['evals']}) | {m['rate']:,.0f} | "
              f"{m['ms']:.2f} | {m['chunk']:.2f} | {m['env']:.2f} | {m['device']:.2f} | "
              f"{m['eval']:.2f} ({100 * m['eval'] / m['chunk']:.0f}%) |")


if __name__ == "__main__":
    main()
