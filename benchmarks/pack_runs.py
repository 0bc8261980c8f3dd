"""Pack what is small of finished runs into one tar file (for bringing GPU runs back).

    python benchmarks/pack_runs.py RUNS_DIR OUT.tar.gz [--counter-seeds 1]

Every run directory under RUNS_DIR (one holding ``config.yaml``) contributes its config,
metrics, summaries and learning curve; of ``replay_counters.npz`` only the first
``--counter-seeds`` seeds are kept (a full one is ~8 bytes per slot and seed: 128 MB for 16
seeds of a 2^20 buffer). Checkpoints and TensorBoard events stay behind.
"""

from __future__ import annotations

import argparse
import io
import sys
import tarfile
from pathlib import Path

import numpy as np

KEEP = ("config.yaml", "summary*.txt", "metrics_seed*.jsonl", "learning_curve.png")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--counter-seeds", type=int, default=1)
    args = parser.parse_args(argv)
    runs = sorted(p.parent for p in args.runs.rglob("config.yaml")) if args.runs.is_dir() else []
    with tarfile.open(args.out, "w:gz") as tar:
        for run in runs:
            name = run.relative_to(args.runs.parent)
            for pattern in KEEP:
                for path in sorted(run.glob(pattern)):
                    tar.add(path, arcname=str(name / path.name))
            counters = run / "replay_counters.npz"
            if counters.is_file():
                with np.load(counters) as data:
                    small = {k: (data[k][: args.counter_seeds] if data[k].ndim else data[k])
                             for k in data.files}
                buf = io.BytesIO()
                np.savez_compressed(buf, **small)
                info = tarfile.TarInfo(str(name / "replay_counters.npz"))
                info.size = buf.tell()
                buf.seek(0)
                tar.addfile(info, buf)
    print(f"packed {len(runs)} run(s) from {args.runs} into {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
