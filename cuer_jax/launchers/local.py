"""``launcher=local``: each cell a worker process on this machine, with its share of the
GPUs and CPU cores."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from dataclasses import asdict, replace
from pathlib import Path

from cuer_jax.launchers.config import LocalLauncher, _cpu_shares, _device_shares, _memory_fractions
from cuer_jax.launchers.job import CellJob, _NoResult
from cuer_jax.run_dir import cell_file_name


class _LocalHandle:
    def __init__(self, process: subprocess.Popen, result: Path, log: Path,
                 gpus: str | None) -> None:
        self.process, self.result, self.log, self.gpus = process, result, log, gpus


class _LocalProcesses:
    """launcher=local: one worker process per cell, each in its own session (a Ctrl-C in the
    terminal reaches the experiment command only, which forwards one SIGINT to each)."""

    poll_s = 0.2
    cancels = False  # a second stop signal ends the cells; the dispatcher waits for them

    def __init__(self, config: LocalLauncher, folder: Path) -> None:
        self.config, self.folder, self.slots = config, folder, config.workers
        self.cpus = _cpu_shares(config.workers, config.cpus_per_worker)
        self.devices = _device_shares(config)
        self.memory = _memory_fractions(config)

    def describe(self) -> str:
        c = self.config
        gpus = (f", {c.gpus_per_worker} GPU(s) each of {c.gpus}" if c.gpus else "")
        cpus = f", pinned to CPUs {[list(s) for s in self.cpus]}" if any(self.cpus) else ""
        return f"{c.workers} local worker(s){gpus}{cpus}"

    def start(self, batch: list[tuple[CellJob, int]]) -> list[_LocalHandle]:
        return [self._start(job, slot) for job, slot in batch]

    def _start(self, job: CellJob, slot: int) -> _LocalHandle:
        job = replace(job, cpus=self.cpus[slot])
        base = self.folder / cell_file_name(job.cell)
        spec, result, log = (base.with_name(base.name + suffix)
                             for suffix in (".job.json", ".result.json", ".log"))
        spec.write_text(json.dumps(asdict(job)) + "\n")
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        env.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
        gpus = self.devices[slot]
        if gpus is not None:
            env["CUDA_VISIBLE_DEVICES"] = gpus
        if self.memory[slot] is not None:  # a GPU shared with other workers
            env.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", self.memory[slot])
        with log.open("w") as out:
            process = subprocess.Popen(
                [sys.executable, "-m", "cuer_jax.launchers", str(spec), str(result)],
                stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        return _LocalHandle(process, result, log, gpus)

    def where(self, handle: _LocalHandle) -> str:
        gpus = f", CUDA_VISIBLE_DEVICES={handle.gpus}" if handle.gpus is not None else ""
        return f"pid {handle.process.pid}{gpus}, log {handle.log}"

    def result(self, handle: _LocalHandle) -> str | None:
        code = handle.process.poll()
        if code is None:
            return None
        if handle.result.is_file():
            return json.loads(handle.result.read_text())["outcome"]
        how = (f"was killed by {signal.Signals(-code).name}" if code < 0
               else f"exited with code {code}")
        raise _NoResult(f"the job process {how} before returning an outcome (log: "
                        f"{handle.log})")

    def stop(self, handle: _LocalHandle, force: bool) -> None:
        with contextlib.suppress(ProcessLookupError):
            handle.process.send_signal(signal.SIGINT)
