"""Pack what is small of runs into one tar file (for bringing GPU runs back).

    python benchmarks/pack_runs.py RUNS OUT.tar.gz [--counter-seeds 1]

RUNS is a run directory or a folder of them (an experiment). Every file under it is packed
but checkpoints, TensorBoard events and half-written files; of each run's
``replay_counters*.npz`` only the first ``--counter-seeds`` seeds of each value point (a swept
run's lane group, e.g. a sampler of ``sweep.sampler.name``) are kept: a full one is ~8 bytes
per slot and seed, 150 MB for 18 lanes of a 2^20 buffer. Names in the tar start at RUNS' own
name, as ``tar -C "$(dirname RUNS)" "$(basename RUNS)"`` gives them.
"""

from __future__ import annotations

import argparse
import io
import sys
import tarfile
from pathlib import Path

import numpy as np

LEFT_BEHIND = ("checkpoints", "tb")  # directories of a run not packed


def kept_lanes(run: Path, seeds: int) -> np.ndarray:
    """Global lane indices of the first ``seeds`` seeds of each of ``run``'s value points."""
    from cuer_jax import sweep
    from cuer_jax.run_dir import stored_config

    config = stored_config(run)
    points = sweep.point_lanes(config) if config.sweep else [({}, slice(0, config.seeds))]
    return np.concatenate([np.arange(lanes.start, min(lanes.start + seeds, lanes.stop))
                           for _, lanes in points])


def small_counters(path: Path, lanes: np.ndarray) -> io.BytesIO:
    """``path``'s counters of ``lanes`` only (rows picked by their ``seed``: the lane index),
    compressed."""
    with np.load(path) as data:
        rows = np.isin(data["seed"], lanes)
        small = {k: data[k][rows] for k in data.files}
    buf = io.BytesIO()
    np.savez_compressed(buf, **small)
    buf.seek(0)
    return buf


def pack(runs: Path, out: Path, counter_seeds: int = 1) -> int:
    """Write the tar; returns the number of runs (directories with ``config.yaml``) packed."""
    run_dirs = sorted(p.parent for p in runs.rglob("config.yaml")) if runs.is_dir() else []
    with tarfile.open(out, "w:gz") as tar:
        for path in sorted(runs.rglob("*")):
            parts = path.relative_to(runs).parts
            if (not path.is_file() or any(p in LEFT_BEHIND for p in parts[:-1])
                    or path.name.endswith(".tmp")):
                continue
            name = str(path.relative_to(runs.parent))
            if path.name.startswith("replay_counters") and path.suffix == ".npz":
                buf = small_counters(path, kept_lanes(path.parent, counter_seeds))
                info = tarfile.TarInfo(name)
                info.size, info.mtime = len(buf.getbuffer()), int(path.stat().st_mtime)
                tar.addfile(info, buf)
            else:
                tar.add(path, arcname=name)
    return len(run_dirs)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--counter-seeds", type=int, default=1)
    args = parser.parse_args(argv)
    count = pack(args.runs, args.out, args.counter_seeds)
    print(f"packed {count} run(s) from {args.runs} into {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
