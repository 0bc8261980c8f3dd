"""Checkpoint size and write/restore time for 1M-capacity buffers, full or part-filled.

Builds the training state of a paper config (``--paper``, default ``td3_ant``: brax ant, obs
27, action 8; 2x256 networks; 1M transitions per lane; ``td3_hopper_v4`` etc. are the
Gymnasium host loop's) for each sampler at ``seeds=`` lanes, fills every storage and sampler
leaf with random bits (full buffers after 1M steps; random floats barely compress, so the
sizes are close to an upper bound), then writes it with :class:`cuer_jax.checkpoint.Checkpoints`
as the trainer does. ``--filled F``: the buffers filled to a fraction F (what a run has at F of
its 1M steps; a checkpoint holds the filled slots only), the rest zeros. Columns:

* state: bytes of all leaves in memory; on disk: ``du`` of the checkpoint directory;
* blocking: time the training loop waits (host copy, CRC-32s, orbax's synchronous part);
  copy+crc: the first two of those alone;
* write: until the checkpoint is finalised on disk (the rest runs in orbax's background thread);
* restore: read and verify (layout, CRC-32s) into a template.

Median of ``--repeats`` (default 3) writes per sampler.

    python benchmarks/checkpoint.py
    python benchmarks/checkpoint.py --repeats 5 algo=sac seeds=2
    python benchmarks/checkpoint.py --paper td3_hopper_v4 --samplers cuer --repeats 1 seeds=6
    python benchmarks/checkpoint.py --paper td3_hopper_v4 --samplers cuer --filled 0.3 seeds=18
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from cuer_jax import checkpoint as ck
from cuer_jax import config as C
from cuer_jax import driver, loop, memory, plan, xla_flags

xla_flags.apply()  # the training command's XLA:CPU flags


def scrambled(state: loop.TrainState, filled: float = 1.0, seed: int = 0) -> loop.TrainState:
    """``state`` with random bits in every sampler leaf and in the storage's first ``filled``
    of its slots (zeros past them, as training leaves them; ``size`` says how many)."""
    rng = np.random.default_rng(seed)

    def fill(x):
        x = np.asarray(x)
        if np.issubdtype(x.dtype, np.floating):
            return rng.standard_normal(x.shape, np.float32).astype(x.dtype)
        return rng.integers(0, 2**20, x.shape).astype(x.dtype)

    storage = state.storage
    used = int(jax.tree.leaves(storage.data)[0].shape[1] * filled)

    def fill_slots(x):
        x = fill(x)
        x[:, used:] = 0
        return x

    storage = storage._replace(data=jax.tree.map(fill_slots, storage.data),
                               size=np.full_like(np.asarray(storage.size), used))
    return state._replace(storage=storage, sampler=jax.tree.map(fill, state.sampler))


def du_bytes(path: Path) -> int:
    return int(subprocess.run(["du", "-sb", str(path)], capture_output=True, text=True,
                              check=True).stdout.split()[0])


def initial_state(cfg: C.TrainConfig) -> tuple[loop.TrainState, loop.TrainState]:
    """(the lanes' initial state on the host, its shapes): the jitted loop's real init; the
    host loop's zeros (only the storage and sampler leaves matter for the sizes)."""
    run_plan = plan.make(cfg)
    template = driver.state_template(run_plan)
    if run_plan.backend == plan.HOST:
        return jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), template), template
    trainer = loop.make_train(cfg)
    return jax.device_get(jax.jit(jax.vmap(trainer.init))(run_plan.keys())), template


def measure(paper: str, overrides: list[str], repeats: int, root: Path,
            filled: float = 1.0) -> dict[str, float]:
    cfg = C.load([f"paper={paper}", *overrides])
    state, template = initial_state(cfg)
    state = scrambled(state, filled)
    state_bytes = memory.tree_bytes(state)
    blocking, write, restore, disk, copy_crc = [], [], [], [], []
    for r in range(repeats):
        t0 = time.perf_counter()
        slots = ck.filled_slots(state)
        named = {n: ck.host_copy(x, slots.get(n)) for n, x in ck.named_leaves(state).items()}
        _ = [ck.checksum(x) for x in named.values()]
        copy_crc.append(time.perf_counter() - t0)
        del named
        run_dir = root / f"r{r}"
        ckpts = ck.Checkpoints(run_dir, keep=1)
        progress = ck.Progress(1_000_000, [[] for _ in range(cfg.seeds)], [], [], 0.0)
        t0 = time.perf_counter()
        ckpts.save(state, progress, cfg)
        t1 = time.perf_counter()
        ckpts.wait()
        t2 = time.perf_counter()
        restored, _ = ckpts.restore(1_000_000, template, cfg)
        t3 = time.perf_counter()
        ckpts.close()
        obs = ck.named_leaves(restored)["storage/data/obs"]
        assert obs.shape[-2] == cfg.buffer_capacity, obs.shape
        blocking.append(t1 - t0)
        write.append(t2 - t0)
        restore.append(t3 - t2)
        disk.append(du_bytes(ckpts.path(1_000_000)))
        del restored
        shutil.rmtree(run_dir)
    return {"state": state_bytes, "disk": statistics.median(disk),
            "copy_crc": statistics.median(copy_crc),
            "blocking": statistics.median(blocking), "write": statistics.median(write),
            "restore": statistics.median(restore)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--paper", default="td3_ant", help="a paper config, e.g. td3_hopper_v4")
    parser.add_argument("--samplers", nargs="+", default=["uniform", "per", "cuer"])
    parser.add_argument("--filled", type=float, default=1.0,
                        help="the fraction of each buffer's slots filled (1: full)")
    parser.add_argument("overrides", nargs="*", help="config overrides, e.g. algo=sac seeds=2")
    args = parser.parse_args()
    ck.quiet_orbax_logging()
    device = jax.devices()[0]
    print(f"# checkpoint of buffers {args.filled:.0%} filled, {device.platform}, jax "
          f"{jax.__version__}, {time.strftime('%Y-%m-%d')}; paper={args.paper} "
          f"{' '.join(args.overrides)}\n")
    print("| sampler | state MB | on disk MB | blocking s | copy+crc s | write s | write MB/s "
          "| restore s |")
    print("|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory(dir=".") as tmp:
        for sampler in args.samplers:
            m = measure(args.paper, [f"sampler={sampler}", *args.overrides], args.repeats,
                        Path(tmp), args.filled)
            print(f"| {sampler} | {m['state'] / 1e6:.0f} | {m['disk'] / 1e6:.0f} | "
                  f"{m['blocking']:.2f} | {m['copy_crc']:.2f} | {m['write']:.2f} | "
                  f"{m['state'] / 1e6 / m['write']:.0f} | {m['restore']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
