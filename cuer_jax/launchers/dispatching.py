"""Dispatching a grid's cells to a launcher's backend, with the stop signals of the
experiment command."""

from __future__ import annotations

import os
import shutil
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from cuer_jax.cells import (
    CellBusy,
    assess,
    lock_holder,
)
from cuer_jax.config import (
    ConfigError,
    TrainConfig,
    to_yaml,
)
from cuer_jax.launchers.config import (
    LauncherConfig,
    LocalLauncher,
    SlurmLauncher,
    SubmititLocalLauncher,
    _first_line,
)
from cuer_jax.launchers.job import CellJob, _NoResult
from cuer_jax.launchers.local import _LocalProcesses
from cuer_jax.launchers.submitit_jobs import _Submitit
from cuer_jax.run_dir import cell_dir, experiment_dir, jobs_root, lock_path
from cuer_jax.stop_signals import RequestTally


class _StopSignals:
    """SIGINT/SIGTERM while cells run in jobs: counted here, acted on by :func:`_schedule`."""

    def __init__(self) -> None:
        self._tally = RequestTally()  # one request delivered twice counts once
        self._previous: dict[int, Any] = {}
        self._mask: set[int] | None = None

    @property
    def count(self) -> int:
        return self._tally.count

    def __enter__(self) -> _StopSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
            if hasattr(signal, "pthread_sigmask"):
                # A process started with the signals blocked (by a parent that blocked them,
                # as some job shells and test runners do) would never see a stop, and the
                # local workers it starts would inherit the block.
                self._mask = signal.pthread_sigmask(signal.SIG_UNBLOCK,
                                                    {signal.SIGINT, signal.SIGTERM})
        return self

    def __exit__(self, *_: object) -> None:
        if self._mask is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, self._mask)
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def _handle(self, signum: int, _frame: object) -> None:
        if not self._tally.arrive():
            return
        name = signal.Signals(signum).name
        if self.count == 1:
            print(f"\n{name} received: the running cells finish their chunk and write a "
                  "checkpoint, no new cell starts (send it again to stop them at once)",
                  file=sys.stderr, flush=True)
        else:
            print(f"\n{name} received again: stopping the running cells at once (each keeps "
                  "its last complete checkpoint)", file=sys.stderr, flush=True)


def _schedule(backend: Any, jobs: list[CellJob]) -> dict[str, str]:
    """Run ``jobs`` on ``backend`` (at most ``backend.slots`` at once; 0 = all) until each has
    an outcome, forwarding stop signals (see the module docstring)."""
    pending, outcome = deque(jobs), {}
    running: dict[int, tuple[CellJob, Any]] = {}
    slots = backend.slots or len(jobs)
    acted = 0
    with _StopSignals() as signals:
        while pending or running:
            if signals.count > acted:
                acted = signals.count
                for job in pending:
                    outcome[job.cell] = "stopped (not started)"
                pending.clear()
                for _, handle in running.values():
                    backend.stop(handle, force=acted > 1)
                if acted > 1 and backend.cancels:
                    for job, _ in running.values():
                        outcome[job.cell] = "stopped (cancelled)"
                    break
            free = [s for s in range(slots) if s not in running][:len(pending)]
            batch = [(pending.popleft(), slot) for slot in free]
            if batch:
                try:
                    handles = backend.start(batch)
                except Exception as err:  # a failed submission (sbatch refused it, ...)
                    for job, _ in batch:
                        outcome[job.cell] = f"failed: could not start its job: {_first_line(err)}"
                        print(f"  {job.cell} failed: could not start its job: {err}",
                              file=sys.stderr)
                    handles = []
                for (job, slot), handle in zip(batch, handles, strict=False):
                    running[slot] = (job, handle)
                    print(f"  {job.cell}: started ({backend.where(handle)})", flush=True)
            for slot, (job, handle) in list(running.items()):
                try:
                    what = backend.result(handle)
                except _NoResult as err:
                    what = (f"stopped ({err})" if signals.count else
                            f"failed: {err}; rerun the command to resume it")
                if what is not None:
                    del running[slot]
                    outcome[job.cell] = what
                    print(f"  {job.cell}: {what}", flush=True)
            if pending or running:
                time.sleep(backend.poll_s)
    return outcome


def _backend(config: LauncherConfig, folder: Path) -> Any:
    if isinstance(config, LocalLauncher):
        return _LocalProcesses(config, folder)
    if isinstance(config, (SubmititLocalLauncher, SlurmLauncher)):
        return _Submitit(config, folder)
    raise ValueError(f"launcher kind {config.kind} does not dispatch jobs")


def _new_folder(root: Path, experiment: str, kind: str) -> Path:
    base = jobs_root(root, experiment) / f"{time.strftime('%Y%m%d-%H%M%S')}-{kind}"
    folder, n = base, 1
    while True:
        try:
            folder.mkdir(parents=True)
            return folder
        except FileExistsError:
            n += 1
            folder = base.with_name(f"{base.name}-{n}")


def dispatch(launcher: LauncherConfig, root: Path, experiment: str, cells: Sequence[Any],
             configs: Sequence[TrainConfig]) -> tuple[dict[str, str], Path | None]:
    """Bring ``cells`` (``experiment.Cell``, with their configs) to complete as jobs of
    ``launcher``: complete, clashing and busy cells are settled here; every other cell becomes
    a :class:`CellJob`. Returns each cell's outcome (grid order) and the job folder (None when
    no job was needed). Raises ConfigError when the launcher cannot start (nothing ran)."""
    outcome: dict[str, str] = {}
    jobs: list[CellJob] = []
    absolute = Path(os.path.abspath(root))
    for i, (cell, config) in enumerate(zip(cells, configs, strict=True), 1):
        tag = f"[{i}/{len(cells)}] {cell.name}"
        try:
            busy = lock_holder(lock_path(root, experiment, cell.name))
            if busy:
                raise CellBusy(busy)
            _, state = assess(cell_dir(root, experiment, cell.name), config)
        except (ConfigError, CellBusy) as err:
            outcome[cell.name] = f"failed: {err}"
            print(f"{tag} failed: {err}", file=sys.stderr)
            continue
        print(f"{tag}: {state}", flush=True)
        if state == "complete":
            outcome[cell.name] = "complete (skipped)"
            continue
        outcome[cell.name] = ""  # keeps the grid's order; filled in by the job
        config = replace(config, run_root=str(experiment_dir(absolute, experiment)))
        jobs.append(CellJob(str(absolute), experiment, cell.name, to_yaml(config)))
    if not jobs:
        return outcome, None
    folder = _new_folder(root, experiment, launcher.kind)
    try:
        backend = _backend(launcher, folder)
    except ConfigError:
        shutil.rmtree(folder, ignore_errors=True)  # nothing was submitted
        raise
    print(f"launcher {launcher.kind}: {backend.describe()}; job files in {folder}", flush=True)
    outcome.update(_schedule(backend, jobs))
    return outcome, folder
