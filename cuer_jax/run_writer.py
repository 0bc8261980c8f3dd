"""The run directory's outputs (names and fields in docs/run-directory.md): a
:class:`RunWriter` writes the metrics files, the TensorBoard events, the progress bar and the
checkpoints as ``driver.run`` hands it each chunk, and the replay counters, the learning curve
and the summary at the end. The progress bar aside, it prints nothing: messages and the
summary are the entry point's (``cuer_jax/train.py``).

jax, tqdm, TensorBoard, W&B and matplotlib are imported inside the functions that need them,
so that the CLI can report a config error without importing them.
"""

from __future__ import annotations

import json
import math
import os
import secrets
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cuer_jax import checkpoint, sweep
from cuer_jax.config import ConfigError, TrainConfig, as_dict, check_wandb
from cuer_jax.results import confidence_interval, seed_band
from cuer_jax.run_dir import (
    checkpoints_dir,
    counters_path,
    curve_path,
    metrics_path,
    process_of,
    sampler_label,
    summary_path,
    tensorboard_dir,
    wandb_dir,
    wandb_record_path,
)

if TYPE_CHECKING:
    from cuer_jax.plan import RunPlan


class TrainingError(RuntimeError):
    """Training cannot go on (non-finite losses or priorities); the message says where."""


class Stopped(Exception):
    """SIGINT/SIGTERM arrived; the chunk in flight finished and a checkpoint was written."""

    def __init__(self, signal_name: str, steps: int, run_dir: Path):
        super().__init__(f"stopped by {signal_name} after env step {steps}; checkpoint "
                         f"written to {checkpoints_dir(run_dir) / str(steps)}. Resume with: "
                         f"python -m cuer_jax.train resume={run_dir}")


class RunWriter:
    """This process's outputs in ``run_dir`` for its lanes (``plan.where``).

    ``open`` starts the metrics files, TensorBoard writers, W&B runs and progress bar
    (continuing a restored :class:`~cuer_jax.checkpoint.Progress`), ``on_chunk`` is
    ``driver.run``'s callback, ``close`` ends them (also on leaving a ``with`` block), and
    ``finish`` writes the end-of-run files. ``stop_signal()`` names a pending SIGINT/SIGTERM,
    or is None.
    """

    def __init__(self, plan: RunPlan, run_dir: Path, ckpts: checkpoint.Checkpoints,
                 stop_signal: Callable[[], str | None], *, resuming: bool) -> None:
        config = plan.config
        self.plan, self.config, self.run_dir, self.ckpts = plan, config, run_dir, ckpts
        self.stop_signal, self.resuming = stop_signal, resuming
        # Files are named by the global lane index: the seed index, or in a swept run
        # (cuer_jax.sweep) lane i = value point i // seeds, seed i % seeds.
        self.seeds, self.first = plan.where.num_seeds, plan.where.first_seed
        self.lane_seed = [int(s) for s in plan.lane_seeds[plan.local]]
        self.lane_point = plan.lane_points[plan.local] if plan.swept else None
        self.progress = checkpoint.Progress.empty(self.seeds)
        self.title = f"{config.env.name} / {config.algo.name} / {sampler_label(config)}"
        self._files: list = []
        self._writers: list = []
        check_wandb(config)  # wandb=true: the package is there, before anything is built
        self._wandb = _WandbRuns(config, run_dir) if config.wandb else None
        self._bar: Any = None
        self._start = self._last = time.perf_counter()

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def open(self, restored: checkpoint.Progress | None = None) -> None:
        """Metrics files, TensorBoard writers, W&B runs and the progress bar, continuing
        ``restored`` (its rows are rewritten and its wall time goes on)."""
        if restored is not None:
            self.progress = restored
            self._start = self._last = time.perf_counter() - restored.wall_seconds
        progress, config = self.progress, self.config
        for i in range(self.seeds):
            path = metrics_path(self.run_dir, self.first + i)
            checkpoint.write_rows(path, progress.rows[i])
            self._files.append(open(path, "a"))  # noqa: SIM115
        if config.tensorboard:
            # purge_step hides events a killed run logged after the checkpoint.
            purge = progress.steps + 1 if self.resuming else None
            self._writers.extend(EventFile(self._tb_dir(i), purge) for i in range(self.seeds))
        if self._wandb is not None:
            for i in range(self.seeds):
                self._wandb.start(self.first + i, progress.rows[i], self.resuming)
        self._bar = progress_bar(config, progress.steps, self.title)

    def _tb_dir(self, i: int) -> Path:
        """``tb/seed3``; in a swept run ``tb/initial_quota=64/seed3``."""
        return tensorboard_dir(self.run_dir, self.lane_seed[i],
                               None if self.lane_point is None else self.lane_point[i])

    def keeps_state(self, steps: int) -> bool:
        """Whether the chunk ending at ``steps`` needs its state: a checkpoint or a stop is
        due there (``driver.run``'s ``keeps_state``)."""
        return checkpoint_due(self.config, steps) or self.stop_signal() is not None

    def on_chunk(self, state: Any, metrics: dict, returns: Any,
                 host_state: Callable[[], dict] | None = None,
                 ended_at: float | None = None) -> None:
        """Check, log and (when due) checkpoint one chunk; raises :class:`TrainingError` on
        non-finite values and :class:`Stopped` once a signal's checkpoint is written.
        ``host_state()`` (the host loop's) is the host envs' state a checkpoint keeps too;
        ``ended_at``: when the chunk ended (``time.perf_counter()``; None: now). A chunk
        reported without its ``state`` (its evaluation ran aside) is logged only: the next
        one checkpoints or stops in its place."""
        now = time.perf_counter() if ended_at is None else ended_at
        try:
            check_finite(metrics, self.seeds, self.first)
        except TrainingError as err:
            raise TrainingError(f"{err}; {self.ckpts.last_good()}") from None
        steps = int(np.asarray(metrics["env_steps"])[0])
        extra = self._timings(now, steps)
        self._write_rows(metrics, returns, extra, steps)
        self.progress = self.progress._replace(steps=steps, wall_seconds=now - self._start)
        if state is not None and self.keeps_state(steps):
            self._save_checkpoint(state, steps, None if host_state is None else host_state())
        last_eval = (float(np.mean(self.progress.eval_returns[-1]))
                     if self.progress.eval_returns else None)
        self._bar.set_postfix_str(bar_postfix(extra["env_steps_per_s"], self.seeds, last_eval,
                                              "lanes" if self.config.sweep else "seeds"),
                                  refresh=False)  # drawn once, with the new count, by update
        self._bar.update(self.config.log_every)
        signal_name = self.stop_signal()
        # at the end, just finish; without the state, the next chunk stops in this one's place
        if signal_name and state is not None and steps < self.config.total_steps:
            # the sample counts so far, for a run that stops here for good; uncompressed, as
            # the stop is timed (a resumed run rewrites them)
            self._write_counters(state, steps, compress=False)
            raise Stopped(signal_name, steps, self.run_dir)

    def _timings(self, now: float, steps: int) -> dict:
        config, seeds = self.config, self.seeds
        chunk_seconds = now - self._last
        self._last = now
        return {"wall_seconds": now - self._start,
                "env_steps_per_s": config.log_every * seeds / chunk_seconds,
                "grad_steps_per_s": (config.log_every // config.env.num_envs
                                     * config.grad_steps * seeds / chunk_seconds
                                     if steps > config.warmup_steps else 0.0)}

    def _write_rows(self, metrics: dict, returns: Any, extra: dict, steps: int) -> None:
        """One row per seed into its metrics file, its TensorBoard events, its W&B run and
        ``progress``."""
        progress = self.progress
        if returns is not None:
            returns = np.asarray(returns)
            progress.eval_steps.append(steps)
            progress.eval_returns.append(np.nanmean(returns, axis=1).tolist())
        for i in range(self.seeds):
            row = _row(metrics, i, extra)
            row["seed"] = self.lane_seed[i]
            if self.lane_point is not None:  # the lane's values, as in the config's keys
                row["lane"] = self.first + i
                row.update(self.lane_point[i])
            if returns is not None:
                row["eval_return_mean"] = float(np.nanmean(returns[i]))
                row["eval_return_std"] = float(np.nanstd(returns[i]))
            progress.rows[i].append(row)
            self._files[i].write(json.dumps(row) + "\n")
            self._files[i].flush()
            scalars = _scalars(row)
            for w in self._writers[i:i + 1]:
                w.add_scalars(scalars, steps)  # a failed write (a full disk) raises here
            if self._wandb is not None:
                self._wandb.log(self.first + i, scalars, steps)

    def _save_checkpoint(self, state: Any, steps: int, host: dict | None) -> None:
        """Save the state with ``progress``, refusing an agent with non-finite parameters."""
        import jax

        # state.agent holds every lane, lane groups' too (plan.split_groups)
        bad = checkpoint.first_nonfinite(checkpoint.named_leaves(jax.device_get(state.agent)))
        if bad is not None:
            raise TrainingError(f"agent parameter {bad[1]} became non-finite for seed "
                                f"{self.first + bad[0]} by env step {steps}: lower the "
                                "learning rates; "
                                f"{self.ckpts.last_good()}")
        self.ckpts.save(state, self.progress, self.config, host)

    def close(self) -> None:
        """Close the progress bar, the metrics files and the TensorBoard writers, and finish
        the W&B runs (marked failed when an exception is leaving the ``with`` block)."""
        failed = sys.exc_info()[0] is not None  # close() runs in __exit__
        try:
            if self._bar is not None:
                self._bar.close()
            for f in [*self._files, *self._writers]:
                try:
                    f.close()
                except OSError:  # data a full disk did not take; reported unless on its way
                    if not failed:
                        raise
        finally:
            if self._wandb is not None:
                self._wandb.finish(failed)

    def _write_counters(self, state: Any, steps: int, compress: bool = True) -> None:
        write_replay_counters(counters_path(self.run_dir, process_of(self.config)),
                              [g.sampler for g in self.plan.group_states(state)],
                              self.first, steps, compress)

    def finish(self, final_state: Any) -> str:
        """Write the replay counters, the learning curve and the summary; returns the
        summary's text."""
        wall = time.perf_counter() - self._start
        config, progress, run_dir = self.config, self.progress, self.run_dir
        returns = np.asarray(progress.eval_returns)  # [evals, seeds]
        # Each process of a multi-process run summarises its own seeds (the report merges them).
        process = process_of(config)
        self._write_counters(final_state, progress.steps)
        groups = [(sweep.label(p), lanes) for p, lanes in self.plan.point_lanes] if (
            self.plan.swept and returns.shape[1] == self.plan.lanes) else ()
        plot_curve(curve_path(run_dir, process), progress.eval_steps, returns, self.title,
                   groups)
        summary = summarise(self.plan, progress.eval_steps, returns, wall, run_dir, self.seeds,
                            progress.notes)
        summary_path(run_dir, process).write_text(summary + "\n")
        return summary


def progress_bar(config: TrainConfig, steps: int, title: str, file: Any = None) -> Any:
    """The progress bar: env steps per seed done of ``total_steps``, elapsed and remaining
    time, and one rate, labelled (:func:`bar_postfix`; tqdm's own rate, per seed and
    smoothed, is left out). It moves once per chunk (log_every env steps); the first chunk
    also compiles."""
    from tqdm import tqdm

    bar = tqdm(total=config.total_steps, initial=steps, disable=not config.progress,
               dynamic_ncols=True, desc=title, file=file,
               bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} env steps "
                          "[{elapsed}<{remaining}{postfix}]")
    bar.set_postfix_str(f"compiling; updates every {config.log_every} steps")
    return bar


def bar_postfix(env_steps_per_s: float, lanes: int, last_eval: float | None,
                what: str = "seeds") -> str:
    """``1,234 env-steps/s (4 seeds), eval -150.3``: the last chunk's env steps per second,
    summed over this process's ``lanes`` (the metrics rows' ``env_steps_per_s``; ``what``:
    "lanes" in a swept run), and the last evaluation's mean return, if any yet."""
    rate = f"{env_steps_per_s:,.0f} env-steps/s" + (f" ({lanes} {what})" if lanes > 1 else "")
    return rate + ("" if last_eval is None else f", eval {last_eval:.1f}")


class EventFile:
    """One lane's TensorBoard events (``tb/<lane>/events.out.tfevents.*``: TensorBoard's record
    format, tensorboardX's protos), written in this thread and flushed once per chunk, so that
    a failed write (a full disk) raises where the trainer turns it into its one-line error, as
    a metrics file's does. (tensorboardX's SummaryWriter writes from a thread of its own, where
    such a failure printed a traceback and the writes after it blocked.)

    ``purge_step`` (a resumed run: the checkpoint's step + 1) starts the file with
    TensorBoard's restart marker, which hides the events of earlier files from that step on:
    those a killed run logged after its checkpoint, which the resumed run logs again."""

    def __init__(self, logdir: Path, purge_step: int | None = None) -> None:
        import os
        import socket

        from tensorboardX.proto.event_pb2 import Event, SessionLog

        logdir.mkdir(parents=True, exist_ok=True)
        # TensorBoard reads a directory's event files in name order: the time comes first.
        stem = f"events.out.tfevents.{int(time.time()):010d}.{socket.gethostname()}.{os.getpid()}"
        for n in range(1000):  # a second file of this process within the same second
            self.path = logdir / (stem if n == 0 else f"{stem}.{n}")
            try:
                self._file = open(self.path, "xb")  # noqa: SIM115
                break
            except FileExistsError:
                continue
        else:
            raise FileExistsError(f"{logdir / stem}.*")
        now = time.time()
        self._write(Event(wall_time=now, file_version="brain.Event:2"))
        if purge_step is not None:  # as tensorboardX's SummaryWriter(purge_step=...) writes it
            self._write(Event(wall_time=now, step=purge_step, file_version="brain.Event:2"))
            self._write(Event(wall_time=now, step=purge_step,
                              session_log=SessionLog(status=SessionLog.START)))
        self._file.flush()

    def add_scalars(self, scalars: dict[str, float], step: int) -> None:
        """One event per scalar at ``step``, then a flush (an OSError if the disk is full)."""
        from tensorboardX.proto.event_pb2 import Event
        from tensorboardX.summary import scalar

        now = time.time()
        for key, value in scalars.items():
            self._write(Event(wall_time=now, step=int(step), summary=scalar(key, value)))
        self._file.flush()

    def _write(self, event: Any) -> None:
        """One record: length (uint64), its masked CRC-32C, the event, the event's masked
        CRC-32C (uint32s), all little-endian."""
        import struct

        from tensorboardX.record_writer import masked_crc32c

        data = event.SerializeToString()
        header = struct.pack("<Q", len(data))
        self._file.write(header + struct.pack("<I", masked_crc32c(header)) + data
                         + struct.pack("<I", masked_crc32c(data)))

    def close(self) -> None:
        self._file.close()


def checkpoint_due(config: TrainConfig, steps: int) -> bool:
    every = config.eval_every if config.checkpoint_every is None else config.checkpoint_every
    return steps >= config.total_steps or (every > 0 and steps % every == 0)


def _row(metrics: dict, seed: int, extra: dict) -> dict:
    row = {}
    for key, value in metrics.items():
        v = np.asarray(value)[seed]
        if v is None:  # a key of another lane group's sampler (host_loop.merge_metrics)
            continue
        row[key] = int(v) if np.issubdtype(v.dtype, np.integer) else float(v)
    row.update(extra)
    return row


def _scalars(row: dict) -> dict[str, float]:
    """The row's finite float fields, as TensorBoard and W&B get them (the integer counts
    and the seed index stay in the metrics files)."""
    return {k: v for k, v in row.items() if isinstance(v, float) and math.isfinite(v)}


class _WandbRuns:
    """One Weights & Biases run per seed, beside TensorBoard: the same scalars at step =
    env_steps, files in ``RUN_DIR/wandb/``.

    ``RUN_DIR/wandb/seed{i}.json`` keeps each run's id and the last step it holds, so that a
    resumed run continues the same W&B runs and logs only the steps they lack: W&B's history
    cannot be cut back to the checkpoint as TensorBoard's is (purge_step), and the rows a
    killed run logged after its checkpoint are the ones the resumed run recomputes."""

    def __init__(self, config: TrainConfig, run_dir: Path) -> None:
        self.config, self.run_dir, self.dir = config, run_dir, wandb_dir(run_dir)
        self.runs: dict[int, Any] = {}  # seed -> wandb Run
        self.kept: dict[int, dict] = {}  # seed -> {id, project, entity, logged_step}

    def start(self, seed: int, rows: list[dict], resuming: bool) -> None:
        """Start the W&B run of ``seed`` (continue it, ``resuming``) and log the ``rows`` it
        does not hold yet (a resume that turns W&B on logs the run so far)."""
        import wandb

        config, name = self.config, self.run_dir.name
        where = {"project": config.wandb_project, "entity": config.wandb_entity}
        kept = self._read(seed) if resuming else None
        if kept is None or {k: kept.get(k) for k in where} != where:
            kept = {"id": f"{secrets.token_hex(6)}-seed{seed}", **where, "logged_step": -1}
        self.dir.mkdir(exist_ok=True)
        try:
            run = wandb.init(
                project=config.wandb_project, entity=config.wandb_entity,
                group=config.wandb_group or name, name=f"{name}/seed{seed}", job_type="train",
                tags=list(config.wandb_tags), id=kept["id"], resume="allow",
                config={**as_dict(config), "run_dir": str(self.run_dir.resolve()),
                        "seed_index": seed},
                dir=str(self.run_dir), mode=config.wandb_mode, reinit="create_new",
                # the terminal shows only the progress bar; the summary is in summary.txt
                settings=wandb.Settings(console="off"))
        except wandb.errors.Error as err:
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            # A new run's directory is removed again (cuer_jax.train.train): rerun it.
            again = (f"python -m cuer_jax.train resume={self.run_dir} wandb_mode=offline"
                     if resuming else "rerun with wandb_mode=offline")
            raise ConfigError(
                f"W&B could not start the run of seed {seed} ({first}): wandb_mode=online "
                "needs `wandb login` (or WANDB_API_KEY) and the W&B server; wandb_mode=offline "
                f"logs to RUN_DIR/wandb only ({again})") from None
        self.runs[seed], self.kept[seed] = run, kept
        for row in rows:
            if row["env_steps"] > kept["logged_step"]:
                run.log(_scalars(row), step=row["env_steps"])
                kept["logged_step"] = row["env_steps"]
        self._write(seed)  # the id, before the first chunk

    def log(self, seed: int, scalars: dict[str, float], step: int) -> None:
        """Log ``scalars`` at ``step`` unless the run of ``seed`` holds that step already."""
        kept = self.kept[seed]
        if step > kept["logged_step"]:
            self.runs[seed].log(scalars, step=step)
            kept["logged_step"] = step
            self._write(seed)

    def finish(self, failed: bool) -> None:
        """Finish every run (exit code 1 when ``failed``); a failure to finish one is raised
        after the others are finished, unless an exception is already on its way."""
        errors = []
        for run in self.runs.values():
            try:
                run.finish(exit_code=1 if failed else 0)
            except Exception as err:
                errors.append(err)
        self.runs.clear()
        if errors and not failed:
            raise errors[0]

    def _path(self, seed: int) -> Path:
        return wandb_record_path(self.run_dir, seed)

    def _read(self, seed: int) -> dict | None:
        try:
            kept = json.loads(self._path(seed).read_text())
        except (OSError, ValueError):
            return None  # never logged to W&B (or unreadable): a new W&B run
        ok = isinstance(kept, dict) and isinstance(kept.get("id"), str) and isinstance(
            kept.get("logged_step"), int)
        return kept if ok else None

    def _write(self, seed: int) -> None:
        checkpoint.write_text_atomic(self._path(seed), json.dumps(self.kept[seed]))


def _present(values: Any) -> np.ndarray:
    """A metric's lanes as numbers, 0 where a lane's sampler has no such key (None:
    ``host_loop.merge_metrics``)."""
    values = np.asarray(values)
    if values.dtype != object:
        return values
    return np.asarray([0 if v is None else v for v in values], np.float64)


def check_finite(metrics: dict, seeds: int, first: int = 0) -> None:
    """Stop at the first NaN/inf loss, Q value or priority, naming seed, step and quantity
    (``first``: the global index of this process's first seed)."""
    watched = [k for k in metrics if k.endswith("_loss") or k in ("q_mean", "alpha")]
    steps = np.asarray(metrics["env_steps"])
    for key in watched:
        values = _present(metrics[key])
        bad = np.nonzero(~np.isfinite(values))[0]
        if bad.size:
            s = int(bad[0])
            raise TrainingError(f"{key} became {values[s]} for seed {first + s} by env step "
                                f"{int(steps[s])}: lower the learning rates or check the env's "
                                "rewards/observations")
    bad_priorities = _present(metrics.get("replay/nonfinite_priorities", np.zeros(seeds)))
    if (bad_priorities > 0).any():
        s = int(np.nonzero(bad_priorities > 0)[0][0])
        raise TrainingError(f"PER received NaN/inf TD errors for seed {first + s} by env step "
                            f"{int(steps[s])}: the critic diverged; lower the learning rates")


def write_replay_counters(path: Path, sampler_state: Any, first_seed: int, env_steps: int,
                          compress: bool = True) -> None:
    """The sampler's per-slot counters at env step ``env_steps`` (for the thesis's
    sample-count figures 3.1/3.14), written to a temporary file and renamed into ``path``.

    ``sampler_state.stats`` is a :class:`~cuer_jax.replay.stats.SlotStats` with a leading seed
    axis S (a list of sampler states: lane groups, their lanes in order). Writes
    ``use_count`` int32 [S, M], ``insert_step`` int32 [S, M] (-1: never written),
    ``num_added`` int32 [S], ``size`` int32 [S] (filled slots of each lane's own buffer),
    ``lifetime_hist`` int32 [S, H], ``seed`` int32 [S] (global seed indices) and
    ``env_steps`` int32 [S].
    """
    import jax

    groups = sampler_state if isinstance(sampler_state, list) else [sampler_state]
    stats = jax.tree_util.tree_map(lambda *x: np.concatenate(x),
                                   *[jax.device_get(g.stats) for g in groups])
    use_count = np.asarray(stats.use_count, np.int32)
    num_added = np.asarray(stats.num_added, np.int32)
    # A lane's own ring length: in a buffer_capacity sweep, M is only the largest lane's.
    size = np.minimum(num_added, np.asarray(stats.capacity, np.int32))
    lanes = use_count.shape[0]
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:  # a kill mid-write leaves the previous file whole
        (np.savez_compressed if compress else np.savez)(
            f, use_count=use_count, insert_step=np.asarray(stats.insert_step, np.int32),
            num_added=num_added, size=size.astype(np.int32),
            lifetime_hist=np.asarray(stats.lifetime_hist, np.int32),
            seed=np.arange(first_seed, first_seed + lanes, dtype=np.int32),
            env_steps=np.full(lanes, env_steps, np.int32))
    os.replace(tmp, path)


def plot_curve(path: Path, steps: list[int], returns: np.ndarray, title: str,
               groups: Sequence[tuple[str, slice]] = ()) -> None:
    """``returns`` [evals, seeds]: mean over seeds, with a band, named in the legend
    (``results.seed_band``: the 95% Student-t interval from ``results.MIN_SEEDS_FOR_INTERVAL``
    seeds on, the seeds' min..max below that). ``groups`` (a swept run's value points: label,
    lanes): one line per group instead. The legend sits below the axes, off the curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4), dpi=120, layout="constrained")
    what = ""
    for name, lanes in groups or [("", slice(None))]:
        part = returns[:, lanes]
        seeds = part.shape[1]
        mean, low, high, band = seed_band(part, axis=1)
        # a swept run's points have the same seeds: the legend's title says it once
        what = (f"mean over {seeds} seed{'s' * (seeds > 1)}{' each' if groups else ''}"
                + (f", band: {band}" if band else ""))
        line, = ax.plot(steps, mean, lw=2, label=name or what)
        if band:
            ax.fill_between(steps, low, high, alpha=0.2, color=line.get_color())
    ax.set_xlabel("env steps")
    ax.set_ylabel("evaluation return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.legend(loc="outside lower center", ncols=min(3, max(1, len(groups))), fontsize=8,
               title=what if groups else None, title_fontsize=8)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def summarise(plan: RunPlan, steps: list[int], returns: np.ndarray, wall: float,
              run_dir: Path, seeds: int, notes: Sequence[str] = ()) -> str:
    config = plan.config
    mean, half = confidence_interval(returns[-1:], axis=1)
    first_mean = float(np.mean(returns[0]))
    best = int(np.argmax(returns.mean(axis=1)))
    per_seed = ", ".join(f"{r:.1f}" for r in returns[-1])
    points = len(plan.point_lanes)
    # A swept run's lanes: value points x seeds (its sweep lines give each point's result).
    runs = (f"{seeds} seed(s)" if points == 1 else
            f"{points} value points x {config.seeds} seed(s) = {seeds} lanes")
    over = "seeds" if points == 1 else "lanes, all points together"
    lines = [
        f"run      {run_dir}",
        f"task     {config.env.name} | {config.algo.name} | {sampler_label(config)} | "
        f"{runs} | {config.total_steps} env steps each",
        f"eval     first ({steps[0]} steps): {first_mean:.1f}   "
        f"final ({steps[-1]} steps): {float(mean[0]):.1f}"
        + (f" +- {float(half[0]):.1f} (95% t-interval over {seeds} {over})" if seeds > 1
           else " (one seed: no interval)"),
        f"best     {float(returns[best].mean()):.1f} at {steps[best]} steps",
        f"{'seeds' if points == 1 else 'lanes'}    final returns: {per_seed}",
        f"time     {wall:.0f} s, {config.total_steps * seeds / wall:.0f} env-steps/s "
        "(compilation included)",
        f"files    config.yaml, summary.txt, metrics_seed*.jsonl, replay_counters.npz, "
        f"learning_curve.png{', tb/' if config.tensorboard else ''}, checkpoints/ in {run_dir}",
        *_sweep_lines(plan, returns),
        *(f"note     {note}" for note in notes),
    ]
    return "\n".join(lines)


def _sweep_lines(plan: RunPlan, returns: np.ndarray) -> list[str]:
    """A swept run's final evaluation per value point (its lanes: ``config.seeds`` each)."""
    config = plan.config
    if not plan.swept or returns.shape[1] != plan.lanes:
        return []  # one process of several holds only its lanes
    lines = []
    for point, lanes in plan.point_lanes:
        mean, half = confidence_interval(returns[-1:, lanes], axis=1)
        lines.append(f"sweep    {sweep.label(point)}: final {float(mean[0]):.1f}"
                     + (f" +- {float(half[0]):.1f}" if config.seeds > 1 else "")
                     + f" (lanes {lanes.start}-{lanes.stop - 1})")
    return lines
