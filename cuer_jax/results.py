"""Reading a run directory's outputs back: every ``metrics_seed{i}.jsonl``, whichever process
of a multi-process run wrote it."""

from __future__ import annotations

import json
import re
from pathlib import Path

# Host-side timings: they differ between any two runs, so comparisons skip them.
TIMING_KEYS = ("wall_seconds", "env_steps_per_s", "grad_steps_per_s")


def load_metrics(run_dir: Path | str) -> dict[int, list[dict]]:
    """``{seed: [row per chunk]}`` for every seed whose metrics file is in ``run_dir``."""
    out = {}
    for path in Path(run_dir).glob("metrics_seed*.jsonl"):
        match = re.fullmatch(r"metrics_seed(\d+)\.jsonl", path.name)
        if match:
            out[int(match.group(1))] = [json.loads(line) for line in path.read_text().splitlines()
                                        if line.strip()]
    return dict(sorted(out.items()))


def without_timings(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k not in TIMING_KEYS} for row in rows]
