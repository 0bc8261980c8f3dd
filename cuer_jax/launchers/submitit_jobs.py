"""``launcher=submitit_local`` and ``launcher=slurm``: the cells as submitit jobs."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

from cuer_jax.config import (
    ConfigError,
)
from cuer_jax.launchers.config import SlurmLauncher, SubmititLocalLauncher, _cpu_shares, _first_line
from cuer_jax.launchers.job import CellJob, _NoResult


@contextlib.contextmanager
def _sigint_blocked() -> Iterator[None]:
    """Processes started in here begin with SIGINT blocked: submitit's local executor starts
    its jobs in this terminal's process group, where a Ctrl-C would reach them besides the stop
    this process forwards (two signals: an immediate stop instead of a checkpoint)."""
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _import_submitit(kind: str) -> Any:
    """``import submitit`` without its logging set-up in this process: on import it applies
    ``logging.config.dictConfig``, which closes every logging handler the process has (the
    jobs, where submitit's own log lines belong, configure it as usual)."""
    if "submitit" not in sys.modules:
        previous = os.environ.get("SUBMITIT_LOG_LEVEL")
        os.environ["SUBMITIT_LOG_LEVEL"] = "NOCONFIG"
        try:
            import submitit  # noqa: F401
        except ImportError:
            raise ConfigError(f"launcher kind {kind} needs submitit: pip install "
                              "'cuer_jax[cluster]'") from None
        finally:
            if previous is None:
                del os.environ["SUBMITIT_LOG_LEVEL"]
            else:
                os.environ["SUBMITIT_LOG_LEVEL"] = previous
    return sys.modules["submitit"]


class _Submitit:
    """launcher=submitit_local and launcher=slurm: the cells as submitit jobs."""

    def __init__(self, config: SubmititLocalLauncher | SlurmLauncher, folder: Path) -> None:
        submitit = _import_submitit(config.kind)
        self.config, self.folder = config, folder
        self.local = isinstance(config, SubmititLocalLauncher)
        self.cancels = not self.local
        self.poll_s = 0.5 if self.local else 5.0
        common = {"name": "cuer_jax", "timeout_min": config.timeout_min, "nodes": 1,
                  "tasks_per_node": 1, "gpus_per_node": config.gpus_per_job}
        if self.local:
            cluster, ctor = "local", {"local_max_num_timeout": config.max_num_timeout}
            params = common
            self.slots = config.workers
            self.cpus = _cpu_shares(config.workers, config.cpus_per_job)
        else:
            cluster = "slurm"
            ctor = {"slurm_max_num_timeout": config.max_num_timeout}
            if config.python:
                ctor["slurm_python"] = config.python
            params = {**common, "name": config.job_name, "cpus_per_task": config.cpus_per_job,
                      "mem_gb": config.mem_gb, "slurm_array_parallelism":
                      config.array_parallelism, "slurm_signal_delay_s": config.signal_delay_s,
                      "slurm_setup": list(config.setup) or None,
                      "slurm_additional_parameters": dict(config.additional_parameters) or None}
            for key in ("partition", "account", "qos", "constraint"):
                params[f"slurm_{key}"] = getattr(config, key)
            self.slots = 0  # every cell is submitted at once; SLURM runs array_parallelism
            self.cpus = []
        try:
            self.executor = submitit.AutoExecutor(folder=folder, cluster=cluster, **ctor)
        except RuntimeError as err:  # SlurmExecutor: no srun on this machine
            raise ConfigError(f"launcher kind slurm: {_first_line(err)} (run the command on a "
                              "machine that submits SLURM jobs, e.g. a login node)") from None
        try:
            self.executor.update_parameters(**{k: v for k, v in params.items()
                                               if v is not None})
        except (ValueError, NameError, AssertionError) as err:
            raise ConfigError(f"launcher kind {config.kind}: submitit refused the parameters: "
                              f"{_first_line(err)}") from None

    def describe(self) -> str:
        c = self.config
        if self.local:
            return f"submitit's local executor, {c.workers} job(s) at once"
        return (f"SLURM via submitit, partition {c.partition or '(default)'}, "
                f"{c.gpus_per_job} GPU(s), {c.cpus_per_job} CPUs, {c.timeout_min} min per job, "
                f"{c.array_parallelism} at once")

    def start(self, batch: list[tuple[CellJob, int]]) -> list[Any]:
        jobs = [replace(job, cpus=self.cpus[slot]) if self.local else job
                for job, slot in batch]
        with _sigint_blocked():
            return list(self.executor.submit_array(jobs))

    def where(self, job: Any) -> str:
        return f"job {job.job_id}, log {job.paths.stderr}"

    def result(self, job: Any) -> str | None:
        from submitit.core.utils import FailedJobError, UncompletedJobError

        if not job.done():
            return None
        if self.local and not job.paths.result_pickle.exists():
            raise _NoResult(f"job {job.job_id} ended before returning an outcome (log: "
                            f"{job.paths.stderr})")
        try:
            return str(job.result())
        except FailedJobError as err:  # the job raised; the trace sits between dashed lines
            parts = re.split(r"^-{10,}$", str(err), flags=re.M)
            trace = [ln for ln in (parts[1] if len(parts) > 2 else str(err)).splitlines()
                     if ln.strip()]
            last = trace[-1].strip() if trace else "an error"
            return f"failed: job {job.job_id} raised {last} (log: {job.paths.stderr})"
        except UncompletedJobError:  # (FailedJobError's base class)
            raise _NoResult(f"job {job.job_id} ended before returning an outcome (state "
                            f"{job.state}; log: {job.paths.stderr})") from None

    def stop(self, job: Any, force: bool) -> None:
        if self.local:  # the job's controller forwards SIGTERM to the job
            with contextlib.suppress(ProcessLookupError, ValueError):
                os.kill(int(job.job_id), signal.SIGTERM)
            return
        commands = ([["scancel", job.job_id]] if force else
                    [["scancel", "--signal=TERM", "--state=RUNNING", job.job_id],
                     ["scancel", "--state=PENDING", job.job_id]])
        for command in commands:
            subprocess.run(command, capture_output=True, check=False)
