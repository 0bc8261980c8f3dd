"""One cell of an experiment: its lock, and bringing it to complete (the unit every launcher
runs, in the experiment's process or in a job). What its run directory holds and what that
makes of it (:class:`RunRecord`, :func:`read_run`, :func:`status`) are
:mod:`cuer_jax.run_dir`'s.

A cell is one ``cuer_jax.train`` run at ``{run_root}/{experiment}/{cell}``. While a process
works on it, it holds ``{run_root}/.jobs/{experiment}/locks/{cell}.lock``, so a second job for
the same cell stops at once, naming the first.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from cuer_jax.config import ConfigError, TrainConfig
from cuer_jax.run_dir import (
    RunRecord,
    cell_dir,
    lock_path,
    move_aside,
    read_run,
    status,
)

# --- the cell's lock --------------------------------------------------------------------------

class CellBusy(Exception):
    """Another process holds the cell's lock; the message names it."""


def _holder(text: str) -> str:
    try:
        info = json.loads(text)
        job = f", job {info['job']}" if info.get("job") else ""
        return (f"another process is running this cell (pid {info['pid']} on {info['host']}"
                f"{job}, since {info['since']}): wait for it to end, or stop it")
    except (ValueError, KeyError, TypeError):
        return "another process is running this cell: wait for it to end, or stop it"


@contextlib.contextmanager
def cell_lock(path: Path) -> Iterator[None]:
    """Hold the cell's lock (``flock``) while the cell runs; raises :class:`CellBusy` naming the
    holder. Where the file system has no locks, a warning, and the cell runs unguarded."""
    try:
        import fcntl
    except ImportError:  # not a POSIX system: nothing to lock with
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a+") as file:
        try:
            fcntl.flock(file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            file.seek(0)
            raise CellBusy(_holder(file.read())) from None
        except OSError as err:
            print(f"warning: cannot lock {path} ({err.strerror}): nothing stops a second job "
                  "from running this cell at the same time", file=sys.stderr)
            yield
            return
        job = os.environ.get("SLURM_JOB_ID") or os.environ.get("SUBMITIT_LOCAL_JOB_ID")
        if os.environ.get("SLURM_ARRAY_JOB_ID"):
            job = f"{os.environ['SLURM_ARRAY_JOB_ID']}_{os.environ.get('SLURM_ARRAY_TASK_ID')}"
        file.seek(0)
        file.truncate()
        file.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "job": job,
                               "since": time.strftime("%Y-%m-%d %H:%M:%S")}) + "\n")
        file.flush()
        try:
            yield
        finally:
            fcntl.flock(file, fcntl.LOCK_UN)


def lock_holder(path: Path) -> str | None:
    """Who holds the cell's lock now (see :func:`cell_lock`), or None."""
    try:
        import fcntl
    except ImportError:
        return None
    if not path.is_file():
        return None
    with path.open("r") as file:
        try:  # a shared lock: it needs only read access (NFS emulates flock by fcntl locks)
            fcntl.flock(file, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _holder(file.read())
        except OSError:
            return None
        fcntl.flock(file, fcntl.LOCK_UN)
    return None



# --- bringing it to complete ----------------------------------------------------------------

def resume_overrides(stored: TrainConfig, config: TrainConfig) -> list[str]:
    """The ``key=value`` list that brings a stored run to ``config`` on resume (allowed keys)."""
    from cuer_jax.checkpoint import RESUME_ALLOWED

    def value_of(c: TrainConfig, key: str) -> object:  # a dotted key: env.host_eval_workers
        return functools.reduce(getattr, key.split("."), c)

    out = []
    for key in RESUME_ALLOWED:
        new = value_of(config, key)
        if value_of(stored, key) != new:
            value = "null" if new is None else str(new).lower() if isinstance(new, bool) else new
            out.append(f"{key}={value}")
    return out


def check_same_run(record: RunRecord | None, config: TrainConfig, run_dir: Path) -> None:
    """Refuse a run directory whose config differs from the cell's in a result-changing key."""
    from cuer_jax import checkpoint

    if record is None or record.config is None:
        return
    try:
        checkpoint.check_resumable(record.config, config, run_dir)
    except ConfigError as err:
        why = str(err).partition(": the config differs from its config.yaml in ")[2]
        why = why.partition("; only ")[0] or str(err)
        raise ConfigError(f"{run_dir} holds a run with another config ({why}): remove it or "
                          "choose another run_root") from None


def assess(run_dir: Path, config: TrainConfig) -> tuple[RunRecord | None, str]:
    """What ``run_dir`` holds and the cell's :func:`status`; ConfigError if it holds a run
    with another config (:func:`check_same_run`)."""
    record = read_run(run_dir)
    check_same_run(record, config, run_dir)
    return record, status(record, config)


def bring_to_complete(root: Path, experiment: str, cell: str, config: TrainConfig,
                      dry: bool = False, tag: str = "") -> str:
    """Bring one cell to complete: the unit every launcher runs, in this process or in a job.

    Holds the cell's lock (:func:`cell_lock`) while it reads the run directory
    and trains. Returns the outcome for the summary: ``complete (skipped)``, what
    :func:`run_cell` did, ``{state} (dry run)``, ``failed: {why}``, or ``stopped ...`` (a stop
    signal; the run can be continued by rerunning the command).
    """
    import contextlib

    from cuer_jax.checkpoint import CheckpointError
    from cuer_jax.train import ForcedStop, Stopped, TrainingError

    run_dir, tag = cell_dir(root, experiment, cell), tag or cell
    with contextlib.ExitStack() as stack:
        try:
            if not dry:
                stack.enter_context(cell_lock(lock_path(root, experiment, cell)))
            record, state = assess(run_dir, config)
        except (ConfigError, CellBusy) as err:
            print(f"{tag} failed: {err}", file=sys.stderr)
            return f"failed: {err}"
        print(f"{tag}: {state}", flush=True)
        if state == "complete":
            return "complete (skipped)"
        if dry:
            return f"{state} (dry run)"
        try:
            return run_cell(config, run_dir, record, state)
        except (ConfigError, CheckpointError, TrainingError) as err:
            print(f"  {cell} failed: {err}", file=sys.stderr)
            return f"failed: {err}"
        except (Stopped, ForcedStop, KeyboardInterrupt) as err:
            if str(err):
                print(err, file=sys.stderr)
            if isinstance(err, Stopped):  # "stopped by SIGINT after env step N; ..."
                return str(err).split(";")[0]
            return ("stopped at once (the last complete checkpoint is kept)"
                    if isinstance(err, ForcedStop) else "stopped (interrupted)")


def run_cell(config: TrainConfig, run_dir: Path, record: RunRecord | None, state: str) -> str:
    """Bring one cell to complete; returns what was done. Raises the trainer's errors."""
    from cuer_jax import train

    if state == "missing":
        if record is not None:  # a directory without config.yaml: moved aside, not deleted
            move_aside(run_dir, "empty")
        train.train(config)
        return "ran"
    train.resume(run_dir, resume_overrides(record.config, config))
    return "resumed" if state == "incomplete" else "extended"


