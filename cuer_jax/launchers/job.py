"""One cell's job: what a job runs (:class:`CellJob`), its signal handling, and the local
worker's entry point (``python -m cuer_jax.launchers JOB.json RESULT.json``)."""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from cuer_jax import xla_flags
from cuer_jax.cells import (
    bring_to_complete,
)
from cuer_jax.config import (
    from_dict,
)

# --- the job: one cell -------------------------------------------------------------------------

@dataclass(frozen=True)
class CellJob:
    """One cell to bring to complete in a job: what submitit pickles, or what a local worker
    reads as JSON. Calling it runs :func:`cuer_jax.cells.bring_to_complete` and returns
    the outcome."""

    run_root: str  # absolute
    experiment: str  # the experiment's name: the cell's run directory is run_root/experiment/cell
    cell: str
    config: str  # the cell's resolved config, as YAML
    cpus: tuple[int, ...] = ()  # cores to pin this process to; () = as it is
    requeues: int = 0  # times submitit requeued this job

    def __call__(self) -> str:
        _pin(self.cpus)
        xla_flags.apply()  # before this process's first JAX computation
        with _JobSignals() as signals:
            outcome = self.run()
        if signals.preempted and outcome.startswith("stopped"):
            print(f"{self.cell}: checkpoint written; requeueing the job", file=sys.stderr,
                  flush=True)
            signals.requeue()  # submitit: calls checkpoint() below, requeues, exits
        if self.requeues:
            outcome += f" (after {self.requeues} requeue{'s' if self.requeues > 1 else ''})"
        print(f"{self.cell}: {outcome}", flush=True)
        return outcome

    def run(self) -> str:
        """The cell's outcome (see :func:`cuer_jax.cells.bring_to_complete`)."""
        try:
            config = from_dict(OmegaConf.create(self.config))
            return bring_to_complete(Path(self.run_root), self.experiment, self.cell, config)
        except KeyboardInterrupt:  # a stop before training started
            return "stopped (interrupted)"

    def checkpoint(self) -> Any:
        """submitit's requeue hook: the same cell again, which resumes from its checkpoint."""
        from submitit.helpers import DelayedSubmission

        return DelayedSubmission(replace(self, requeues=self.requeues + 1))


def _pin(cpus: Sequence[int]) -> None:
    """Pin this process to ``cpus`` before JAX starts (XLA:CPU sizes its threads by them)."""
    if cpus and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, cpus)
        except OSError as err:
            print(f"warning: cannot pin to CPUs {list(cpus)} ({err.strerror})", file=sys.stderr)


def _trainer_stop() -> Any:
    """The trainer's SIGTERM handler (``train.StopRequest``) while a cell trains, else None."""
    from cuer_jax.train import StopRequest

    handler = signal.getsignal(signal.SIGTERM)
    return handler if isinstance(getattr(handler, "__self__", None), StopRequest) else None


class _JobSignals:
    """A job's signal handling. SIGTERM outside training stops the cell (as Ctrl-C does; while
    it trains, the trainer's own handler finishes the chunk and writes a checkpoint). Under
    submitit, its preemption signal first asks the trainer for that checkpoint, then (see
    :meth:`requeue`) hands over to submitit, which requeues the job."""

    def __init__(self) -> None:
        self.preempted = False
        self._previous: dict[int, Any] = {}
        self._submitit: Any = None
        self._signal = signal.SIGTERM

    def __enter__(self) -> _JobSignals:
        if threading.current_thread() is not threading.main_thread():
            return self
        self._previous[signal.SIGTERM] = signal.signal(signal.SIGTERM, self._on_term)
        if os.environ.get("SUBMITIT_EXECUTOR"):
            name = os.environ.get("SUBMITIT_PREEMPT_SIGNAL", "USR2")
            self._signal = getattr(signal, f"SIG{name}", signal.SIGUSR2)
            self._submitit = signal.getsignal(self._signal)
            if callable(self._submitit):
                self._previous[self._signal] = signal.signal(self._signal, self._on_preempt)
        return self

    def __exit__(self, *_: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}

    def _on_term(self, signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    def _on_preempt(self, signum: int, frame: object) -> None:
        if self.preempted:
            return
        self.preempted = True
        stop = _trainer_stop()
        if stop is None:  # not training: nothing to checkpoint, requeue now
            self.__exit__()  # submitit's handlers back (it ignores the SIGTERM of a requeue)
            self.requeue()
        elif stop.__self__.signal_name is None:  # not stopping already
            stop(signum, frame)

    def requeue(self) -> None:
        """submitit's own handler: ``CellJob.checkpoint``, requeue, exit this process."""
        if callable(self._submitit):
            self._submitit(self._signal, None)


def _worker_main(argv: list[str]) -> int:
    """``python -m cuer_jax.launchers JOB.json RESULT.json``: a local worker runs one cell and
    writes its outcome (launcher=local)."""
    if len(argv) != 2:
        print("usage: python -m cuer_jax.launchers JOB.json RESULT.json (started by "
              "python -m cuer_jax.experiment ... launcher=local)", file=sys.stderr)
        return 2
    data = json.loads(Path(argv[0]).read_text())
    outcome = CellJob(**{**data, "cpus": tuple(data.get("cpus", ()))})()
    result = Path(argv[1])
    tmp = result.with_name(result.name + ".tmp")
    tmp.write_text(json.dumps({"outcome": outcome}) + "\n")
    os.replace(tmp, result)
    return 0



class _NoResult(Exception):
    """A job ended without returning an outcome (killed, out of memory, over its time)."""
