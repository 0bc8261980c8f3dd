"""``python -m cuer_jax.train [key=value ...]``: the entry point, the only module that touches
files and the terminal.

    python -m cuer_jax.train                                  # TD3 + CUER on Pendulum
    python -m cuer_jax.train algo=sac sampler=per seeds=4
    python -m cuer_jax.train paper=td3_hopper sampler=cuer seeds=6

    python -m cuer_jax.train resume=runs/NAME [total_steps=N]   # continue a run

Writes ``runs/{env}__{algo}__{sampler}__{time}/``: ``config.yaml`` (resolved),
``metrics_seed{i}.jsonl`` (one row per chunk, fields in docs/run-directory.md),
``replay_counters.npz`` (the sampler's final per-slot use counts and insertion steps),
``tb/seed{i}/`` TensorBoard events, ``checkpoints/<env_step>/`` (the whole training state,
see ``cuer_jax/checkpoint.py``), ``learning_curve.png`` and ``summary.txt``.

Exit codes: 0 done; 2 config, resume or checkpoint error; 3 training stopped (NaN/inf or a
failed write); 4 stopped by SIGINT/SIGTERM after writing a checkpoint (resume it); 130 forced
stop by a second signal.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from cuer_jax.config import ConfigError, TrainConfig, load, to_yaml


class TrainingError(RuntimeError):
    """Training cannot go on (non-finite losses or priorities); the message says where."""


def sampler_label(config: TrainConfig) -> str:
    """``cuer``, ``cuer+cer``, ``per@iteration`` (``sampler.update_every=iteration``): runs
    of different rules never share a label in run names and reports."""
    s = config.sampler
    return s.name + ("+cer" if s.cer else "") + ("" if s.update_every == "batch"
                                                  else f"@{s.update_every}")


def make_run_dir(config: TrainConfig) -> Path:
    name = config.run_name or (f"{config.env.name}__{config.algo.name}__"
                               f"{sampler_label(config)}__{time.strftime('%Y%m%d-%H%M%S')}")
    run_dir = Path(config.run_root) / name
    shared = config.distributed.num_processes > 1  # every process writes into the same dir
    try:
        run_dir.mkdir(parents=True, exist_ok=shared)
        probe = run_dir / f".write_test_{os.getpid()}"  # per process: runs may share the dir
        probe.write_text("ok")
        probe.unlink()
    except FileExistsError:
        raise ConfigError(f"run directory {run_dir} already exists: choose another run_name "
                          "or remove it") from None
    except OSError as err:
        raise ConfigError(f"cannot write the run directory {run_dir} ({err.strerror}): set "
                          "run_root to a writable directory") from None
    return run_dir


def confidence_interval(values: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Mean and half-width of the 95% Student-t interval over ``axis`` (0 for one seed)."""
    from scipy import stats as sps

    n = values.shape[axis]
    mean = np.nanmean(values, axis=axis)
    if n < 2:
        return mean, np.zeros_like(mean)
    sem = np.nanstd(values, axis=axis, ddof=1) / math.sqrt(n)
    return mean, sem * sps.t.ppf(0.975, n - 1)


def _row(metrics: dict, seed: int, extra: dict) -> dict:
    row = {}
    for key, value in metrics.items():
        v = np.asarray(value)[seed]
        row[key] = int(v) if np.issubdtype(v.dtype, np.integer) else float(v)
    row.update(extra)
    return row


def check_finite(metrics: dict, seeds: int, first: int = 0) -> None:
    """Stop at the first NaN/inf loss, Q value or priority, naming seed, step and quantity
    (``first``: the global index of this process's first seed)."""
    watched = [k for k in metrics if k.endswith("_loss") or k in ("q_mean", "alpha")]
    steps = np.asarray(metrics["env_steps"])
    for key in watched:
        values = np.asarray(metrics[key])
        bad = np.nonzero(~np.isfinite(values))[0]
        if bad.size:
            s = int(bad[0])
            raise TrainingError(f"{key} became {values[s]} for seed {first + s} by env step "
                                f"{int(steps[s])}: lower the learning rates or check the env's "
                                "rewards/observations")
    bad_priorities = np.asarray(metrics.get("replay/nonfinite_priorities", np.zeros(seeds)))
    if (bad_priorities > 0).any():
        s = int(np.nonzero(bad_priorities > 0)[0][0])
        raise TrainingError(f"PER received NaN/inf TD errors for seed {first + s} by env step "
                            f"{int(steps[s])}: the critic diverged; lower the learning rates")


# Below this many seeds the learning curve's band is the seeds' min..max: a Student-t
# interval over 2-4 seeds is wider than the data (t = 12.7 for 2 seeds) and leaves the
# range a return can take.
MIN_SEEDS_FOR_INTERVAL = 5


def plot_curve(path: Path, steps: list[int], returns: np.ndarray, title: str) -> None:
    """``returns`` [evals, seeds]: mean over seeds, with a band: the 95% Student-t interval
    from ``MIN_SEEDS_FOR_INTERVAL`` seeds on, the seeds' min..max below that."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seeds = returns.shape[1]
    mean, half = confidence_interval(returns, axis=1)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    ax.plot(steps, mean, lw=2, label=f"mean over {seeds} seed(s)")
    if seeds >= MIN_SEEDS_FOR_INTERVAL:
        ax.fill_between(steps, mean - half, mean + half, alpha=0.25, label="95% t-interval")
    elif seeds > 1:
        ax.fill_between(steps, returns.min(axis=1), returns.max(axis=1), alpha=0.25,
                        label=f"min..max of {seeds} seeds")
    ax.set_xlabel("env steps")
    ax.set_ylabel("evaluation return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


class Stopped(Exception):
    """SIGINT/SIGTERM arrived; the chunk in flight finished and a checkpoint was written."""

    def __init__(self, signal_name: str, steps: int, run_dir: Path):
        super().__init__(f"stopped by {signal_name} after env step {steps}; checkpoint "
                         f"written to {run_dir / 'checkpoints' / str(steps)}. Resume with: "
                         f"python -m cuer_jax.train resume={run_dir}")


class ForcedStop(Exception):
    """A second SIGINT/SIGTERM stopped the run at once; the message says how to resume."""


class StopRequest:
    """SIGINT/SIGTERM handler: the first signal asks the loop to stop after the current chunk,
    a second one stops at once (KeyboardInterrupt; the last complete checkpoint is kept)."""

    def __init__(self) -> None:
        self.signal_name: str | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> StopRequest:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *_: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def _handle(self, signum: int, _frame: object) -> None:
        if self.signal_name is not None:
            raise KeyboardInterrupt
        self.signal_name = signal.Signals(signum).name
        print(f"\n{self.signal_name} received: finishing the current chunk, then writing a "
              "checkpoint (send it again to stop at once)", file=sys.stderr, flush=True)


def checkpoint_due(config: TrainConfig, steps: int) -> bool:
    every = config.eval_every if config.checkpoint_every is None else config.checkpoint_every
    return steps >= config.total_steps or (every > 0 and steps % every == 0)


def train(config: TrainConfig) -> Path:
    """Run ``config`` in a new run directory with logging, progress, outputs and checkpoints.
    Returns the run directory."""
    start_distributed(config)
    check_placement(config)
    run_dir = make_run_dir(config)
    if config.distributed.process_id == 0:
        (run_dir / "config.yaml").write_text(to_yaml(config))
    return _train(config, run_dir, resuming=False)


def check_placement(config: TrainConfig) -> None:
    """What needs the devices to check, checked before a run directory exists: the seeds fit
    the devices, and the Pallas tree kernels have a GPU to run on."""
    import jax

    from cuer_jax import loop

    d = config.distributed
    loop.placement(config, d.process_id, d.num_processes)  # ConfigError naming seeds, devices
    if config.sampler.tree_kernel == "pallas" and jax.default_backend() != "gpu":
        raise ConfigError(f"sampler.tree_kernel=pallas needs a GPU, and JAX runs on "
                          f"{jax.default_backend()} here (Pallas would only interpret the "
                          "kernels, slowly): use sampler.tree_kernel=auto")


def start_distributed(config: TrainConfig) -> None:
    """``jax.distributed.initialize`` for a coordinated multi-process run (before any JAX
    computation). Independent processes (no coordinator) need nothing."""
    d = config.distributed
    if d.coordinator_address is None:
        return
    import jax

    try:
        if d.coordinator_address == "auto":
            jax.distributed.initialize()
        else:
            jax.distributed.initialize(d.coordinator_address, d.num_processes, d.process_id)
    except Exception as err:  # JAX raises RuntimeError/ValueError with long texts
        raise ConfigError(f"jax.distributed.initialize failed ({str(err).splitlines()[0]}): "
                          "check distributed.coordinator_address (host:port of process 0), "
                          "distributed.num_processes and distributed.process_id") from None
    if jax.process_count() != d.num_processes:
        raise ConfigError(f"JAX sees {jax.process_count()} processes but "
                          f"distributed.num_processes is {d.num_processes}: make them agree")


def resume(run_dir: Path, overrides: list[str]) -> Path:
    """Continue the run in ``run_dir`` from its latest checkpoint (see docs/checkpoints.md)."""
    from cuer_jax import checkpoint

    _, config = checkpoint.read_run_config(run_dir, overrides)
    start_distributed(config)
    check_placement(config)
    return _train(config, run_dir, resuming=True)


def _train(config: TrainConfig, run_dir: Path, resuming: bool) -> Path:
    import jax
    from tqdm import tqdm

    from cuer_jax import checkpoint, loop

    checkpoint.quiet_orbax_logging()
    dist = config.distributed
    multi = dist.num_processes > 1
    # This process's block of the global seeds; files are named by the global seed index.
    where = loop.placement(config, dist.process_id, dist.num_processes)
    seeds, first = where.num_seeds, where.first_seed
    ckpts = checkpoint.Checkpoints(run_dir, config.keep_checkpoints,
                                   process=dist.process_id if multi else None)
    progress = checkpoint.Progress.empty(seeds)
    files: list = []
    writers: list = []
    title = f"{config.env.name} / {config.algo.name} / {sampler_label(config)}"
    bar = None
    start = last = time.perf_counter()

    def open_outputs() -> None:
        """Metrics files, TensorBoard writers and the progress bar, continuing ``progress``."""
        nonlocal bar
        for i in range(seeds):
            path = run_dir / f"metrics_seed{first + i}.jsonl"
            checkpoint.write_rows(path, progress.rows[i])
            files.append(open(path, "a"))  # noqa: SIM115
        if config.tensorboard:
            from tensorboardX import SummaryWriter

            # purge_step hides events a killed run logged after the checkpoint.
            purge = progress.steps + 1 if resuming else None
            writers.extend(SummaryWriter(str(run_dir / "tb" / f"seed{first + i}"),
                                         purge_step=purge) for i in range(seeds))
        bar = tqdm(total=config.total_steps, initial=progress.steps, unit="step",
                   disable=not config.progress, dynamic_ncols=True, desc=title)
        # The bar moves once per chunk (log_every env steps); the first chunk also compiles.
        bar.set_postfix_str(f"compiling; updates every {config.log_every} steps")

    def restore(template):
        nonlocal progress, start, last
        step = ckpts.latest()
        if step is None:
            print(f"resuming {run_dir}: no checkpoint yet, starting from the beginning",
                  file=sys.stderr)
            open_outputs()
            return None
        state, progress = ckpts.restore(step, template, config)
        if progress.steps > config.total_steps:
            raise ConfigError(f"total_steps ({config.total_steps}) is below the "
                              f"{progress.steps} env steps this run has done: raise total_steps")
        if dist.process_id == 0:
            checkpoint.write_text_atomic(run_dir / "config.yaml", to_yaml(config))
        print(f"resuming {run_dir} from env step {progress.steps} (checkpoint "
              f"{ckpts.path(step)})", file=sys.stderr)
        start = last = time.perf_counter() - progress.wall_seconds
        open_outputs()
        return state, progress.steps

    def on_chunk(state, metrics, returns):
        nonlocal last, progress
        now = time.perf_counter()
        try:
            check_finite(metrics, seeds, first)
        except TrainingError as err:
            raise TrainingError(f"{err}; {ckpts.last_good()}") from None
        steps = int(np.asarray(metrics["env_steps"])[0])
        chunk_seconds = now - last
        last = now
        extra = {"wall_seconds": now - start,
                 "env_steps_per_s": config.log_every * seeds / chunk_seconds,
                 "grad_steps_per_s": (config.log_every // config.env.num_envs
                                      * config.grad_steps * seeds / chunk_seconds
                                      if steps > config.warmup_steps else 0.0)}
        if returns is not None:
            returns = np.asarray(returns)
            progress.eval_steps.append(steps)
            progress.eval_returns.append(np.nanmean(returns, axis=1).tolist())
        for i in range(seeds):
            row = _row(metrics, i, extra)
            row["seed"] = first + i
            if returns is not None:
                row["eval_return_mean"] = float(np.nanmean(returns[i]))
                row["eval_return_std"] = float(np.nanstd(returns[i]))
            progress.rows[i].append(row)
            files[i].write(json.dumps(row) + "\n")
            files[i].flush()
            for w in writers[i:i + 1]:
                for key, value in row.items():
                    if isinstance(value, float) and math.isfinite(value):
                        w.add_scalar(key, value, steps)
        progress = progress._replace(steps=steps, wall_seconds=now - start)
        if checkpoint_due(config, steps) or stop.signal_name:
            bad = checkpoint.first_nonfinite(checkpoint.named_leaves(
                jax.device_get(state.agent)))
            if bad is not None:
                raise TrainingError(f"agent parameter {bad[1]} became non-finite for seed "
                                    f"{first + bad[0]} by env step {steps}: lower the "
                                    "learning rates; "
                                    f"{ckpts.last_good()}")
            ckpts.save(state, progress, config)
        postfix = {"sps": f"{extra['env_steps_per_s']:.0f}"}
        if progress.eval_returns:
            postfix["eval"] = f"{float(np.mean(progress.eval_returns[-1])):.1f}"
        bar.set_postfix(postfix)
        bar.update(config.log_every)
        if stop.signal_name and steps < config.total_steps:  # at the end: just finish
            raise Stopped(stop.signal_name, steps, run_dir)

    with StopRequest() as stop:
        try:
            if not resuming:
                open_outputs()
            final_state, _ = loop.run(config, on_chunk, restore if resuming else None, where)
        except KeyboardInterrupt:
            where = ckpts.last_good()
            ckpts.close(raise_errors=False)
            raise ForcedStop(f"interrupted: the metrics so far are kept and {where}; continue "
                             f"with python -m cuer_jax.train resume={run_dir}") from None
        except OSError as err:  # a metrics or TensorBoard write (checkpoints raise their own)
            where = ckpts.last_good()
            ckpts.close(raise_errors=False)
            raise TrainingError(f"cannot write to {run_dir} ({err.strerror or err}): free disk "
                                f"space or make it writable; {where}") from None
        except BaseException:
            ckpts.close(raise_errors=False)
            raise
        else:
            ckpts.close()
        finally:
            if bar is not None:
                bar.close()
            for f in files:
                f.close()
            for w in writers:
                w.close()
    wall = time.perf_counter() - start
    returns = np.asarray(progress.eval_returns)  # [evals, seeds]
    # Each process of a multi-process run summarises its own seeds (the report merges them).
    suffix = f"_process{dist.process_id}" if multi else ""
    write_replay_counters(run_dir / f"replay_counters{suffix}.npz", final_state.sampler, first)
    plot_curve(run_dir / f"learning_curve{suffix}.png", progress.eval_steps, returns, title)
    summary = summarise(config, progress.eval_steps, returns, wall, run_dir, seeds)
    (run_dir / f"summary{suffix}.txt").write_text(summary + "\n")
    print(summary)
    return run_dir


def write_replay_counters(path: Path, sampler_state: Any, first_seed: int) -> None:
    """The sampler's final per-slot counters (for the thesis's sample-count figures 3.1/3.14).

    ``sampler_state.stats`` is a :class:`~cuer_jax.replay.stats.SlotStats` with a leading seed
    axis S. Writes ``use_count`` int32 [S, M], ``insert_step`` int32 [S, M] (-1: never
    written), ``num_added`` int32 [S], ``size`` int32 [S] (filled slots), ``lifetime_hist``
    int32 [S, H] and ``seed`` int32 [S] (global seed indices).
    """
    import jax

    stats = jax.device_get(sampler_state.stats)
    use_count = np.asarray(stats.use_count, np.int32)
    num_added = np.asarray(stats.num_added, np.int32)
    np.savez_compressed(
        path, use_count=use_count, insert_step=np.asarray(stats.insert_step, np.int32),
        num_added=num_added, size=np.minimum(num_added, use_count.shape[1]).astype(np.int32),
        lifetime_hist=np.asarray(stats.lifetime_hist, np.int32),
        seed=np.arange(first_seed, first_seed + use_count.shape[0], dtype=np.int32))


def summarise(config: TrainConfig, steps: list[int], returns: np.ndarray, wall: float,
              run_dir: Path, seeds: int) -> str:
    mean, half = confidence_interval(returns[-1:], axis=1)
    first_mean = float(np.mean(returns[0]))
    best = int(np.argmax(returns.mean(axis=1)))
    per_seed = ", ".join(f"{r:.1f}" for r in returns[-1])
    lines = [
        f"run      {run_dir}",
        f"task     {config.env.name} | {config.algo.name} | {sampler_label(config)} | "
        f"{seeds} seed(s) | {config.total_steps} env steps each",
        f"eval     first ({steps[0]} steps): {first_mean:.1f}   "
        f"final ({steps[-1]} steps): {float(mean[0]):.1f}"
        + (f" +- {float(half[0]):.1f} (95% t-interval over {seeds} seeds)" if seeds > 1
           else " (one seed: no interval)"),
        f"best     {float(returns[best].mean()):.1f} at {steps[best]} steps",
        f"seeds    final returns: {per_seed}",
        f"time     {wall:.0f} s, {config.total_steps * seeds / wall:.0f} env-steps/s "
        "(compilation included)",
        f"files    config.yaml, summary.txt, metrics_seed*.jsonl, replay_counters.npz, "
        f"learning_curve.png{', tb/' if config.tensorboard else ''}, checkpoints/ in {run_dir}",
    ]
    return "\n".join(lines)


def options_help() -> str:
    """The config groups with their choices and every key with its default and meaning (read
    from the schema in cuer_jax/config.py)."""
    from cuer_jax.config import CONFIG_DIR, schema_lines

    groups = ["Config groups (GROUP=CHOICE):"]
    for group in ("env", "algo", "sampler", "paper"):
        choices = sorted(p.stem for p in (CONFIG_DIR / group).glob("*.yaml"))
        groups.append(f"  {group}: {', '.join(choices)}")
    return "\n".join([*groups, "", "Keys (KEY=VALUE; default, meaning):", *schema_lines(), "",
                      "--cfg job prints the composed config without running anything."])


def main(argv: list[str] | None = None) -> int:
    """The CLI. Exit codes: 0 done; 2 config, resume or checkpoint error (nothing ran);
    3 training stopped (NaN/inf, or a checkpoint/metrics write failed); 4 stopped by
    SIGINT/SIGTERM with a checkpoint written (resumable); 130 forced stop by a second signal
    (the last complete checkpoint is kept)."""
    from cuer_jax.checkpoint import CheckpointError, CheckpointWriteError

    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__ + "\n" + options_help())
        return 0
    if "--cfg" in argv:  # Hydra's flag: print the composed config, run nothing
        i = argv.index("--cfg")
        if argv[i + 1:i + 2] != ["job"]:
            print("config error: only --cfg job is supported (prints the composed config)",
                  file=sys.stderr)
            return 2
        try:
            print(to_yaml(load(argv[:i] + argv[i + 2:])), end="")
        except ConfigError as err:
            print(f"config error: {err}", file=sys.stderr)
            return 2
        return 0
    resume_dir = next((a.partition("=")[2] for a in argv if a.startswith("resume=")), None)
    try:
        if resume_dir:
            resume(Path(resume_dir), argv)
        else:
            train(load(argv))
    except ConfigError as err:
        print(f"config error: {err}", file=sys.stderr)
        return 2
    except CheckpointWriteError as err:
        print(f"training stopped: {err}", file=sys.stderr)
        return 3
    except CheckpointError as err:
        print(f"checkpoint error: {err}", file=sys.stderr)
        return 2
    except TrainingError as err:
        print(f"training stopped: {err}", file=sys.stderr)
        return 3
    except Stopped as err:
        print(str(err), file=sys.stderr)
        return 4
    except ForcedStop as err:
        print(str(err), file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        where = f"python -m cuer_jax.train resume={resume_dir}" if resume_dir else (
            "python -m cuer_jax.train resume=<the run directory>")
        print("interrupted: the metrics written so far and the last complete checkpoint are "
              f"kept; continue with {where}", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    sys.exit(main())
