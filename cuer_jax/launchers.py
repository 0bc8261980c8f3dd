"""How ``python -m cuer_jax.experiment`` dispatches a grid's cells: ``launcher=NAME``.

    launcher=sequential      every cell in this process, one after another (the default)
    launcher=local           each cell a local process, ``workers`` at a time; ``gpus`` spreads
                             them over GPUs (worker i sees its own CUDA_VISIBLE_DEVICES)
    launcher=submitit_local  each cell a submitit job on this machine: submitit's job files,
                             logs and requeue protocol without a cluster
    launcher=slurm           the cells as one SLURM job array, through submitit

``NAME`` is a file in ``configs/launcher/`` or a path to such a file (a copied
``slurm.yaml``); ``launcher.KEY=VALUE`` overrides one of its keys. The file's ``kind`` picks
the schema below, so a mistyped key or a wrong type is one error naming it.

Whatever the launcher, one function brings a cell to complete:
:func:`cuer_jax.cells.bring_to_complete` (skip a complete cell, resume an incomplete one,
extend a shorter one, refuse a run directory with another config), in this process or in a
job (:class:`CellJob`), which returns its outcome to this process for the summary. While it
works, a cell holds a lock (``{run_root}/.jobs/{experiment}/locks/{cell}.lock``), so a second
job for the same cell stops at once, naming the first. Job files (a local process's log;
submitit's pickles and logs) go to ``{run_root}/.jobs/{experiment}/{time}-{kind}/``.

Signals: the first SIGINT/SIGTERM to the dispatching process asks every running cell to finish
its chunk and write a checkpoint, and starts no new cell; a second one stops them at once (each
keeps its last complete checkpoint; on SLURM the jobs are cancelled). The command then exits
with 4: rerun it to continue. Inside a submitit job, submitit's preemption signal (USR2, sent
``signal_delay_s`` before the time limit, and on preemption where the cluster sends it) makes
the cell checkpoint at the end of its chunk, then submitit requeues the job, which resumes it.
"""

from __future__ import annotations

import contextlib
import difflib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import yaml
from omegaconf import OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, OmegaConfBaseException

from cuer_jax import xla_flags
from cuer_jax.cells import (
    CellBusy,
    _file_name,
    assess,
    bring_to_complete,
    jobs_root,
    lock_holder,
    lock_path,
)
from cuer_jax.config import (
    CONFIG_DIR,
    ConfigError,
    TrainConfig,
    check_numbers,
    from_dict,
    to_yaml,
)

LAUNCHER_DIR = CONFIG_DIR / "launcher"


@dataclass
class SequentialLauncher:
    """Every cell in the experiment command's own process, one after another."""

    kind: str = "sequential"


@dataclass
class LocalLauncher:
    """Each cell a ``python -m cuer_jax.launchers`` process on this machine."""

    kind: str = "local"
    workers: int = 2  # cells running at once
    # GPU ids the workers share out, gpus_per_worker each: worker i gets
    # gpus[i*gpus_per_worker:(i+1)*gpus_per_worker] as CUDA_VISIBLE_DEVICES; [] = leave it as
    # is. An id listed for k workers is shared: each may allocate 1/k of its memory.
    gpus: list[int] = field(default_factory=list)
    gpus_per_worker: int = 1
    # CPU cores each worker is pinned to (XLA:CPU sizes its thread pool by them); None = an
    # even share of the cores this command may use, 0 = no pinning
    cpus_per_worker: int | None = None


@dataclass
class SubmititLocalLauncher:
    """Each cell a job of submitit's local executor (a process on this machine)."""

    kind: str = "submitit_local"
    workers: int = 2  # jobs running at once
    timeout_min: int = 7 * 24 * 60  # a job's time limit (near it: checkpoint and requeue)
    gpus_per_job: int = 0  # submitit gives every local job GPUs 0..n-1; 0 = none (CPU)
    cpus_per_job: int | None = None  # as LocalLauncher.cpus_per_worker
    max_num_timeout: int = 3  # requeues after reaching timeout_min


@dataclass
class SlurmLauncher:
    """The cells as one SLURM job array (``sbatch --array``), one cell per job."""

    kind: str = "slurm"
    partition: str | None = None  # sbatch --partition; None = the cluster's default
    account: str | None = None  # sbatch --account
    qos: str | None = None  # sbatch --qos
    constraint: str | None = None  # sbatch --constraint (node features, e.g. a GPU model)
    gpus_per_job: int = 1  # sbatch --gpus-per-node
    cpus_per_job: int = 8  # sbatch --cpus-per-task
    mem_gb: float | None = None  # sbatch --mem; None = the partition's default
    timeout_min: int = 24 * 60  # sbatch --time, minutes
    array_parallelism: int = 64  # jobs of the array running at once (--array=0-N%P)
    # USR2 this many seconds before the time limit: the cell finishes its chunk, writes a
    # checkpoint and the job is requeued; it must exceed a chunk plus a checkpoint write
    signal_delay_s: int = 180
    max_num_timeout: int = 20  # requeues after reaching the time limit (preemptions: any)
    job_name: str = "cuer_jax"  # sbatch --job-name
    setup: list[str] = field(default_factory=list)  # shell lines run before the job
    python: str | None = None  # the interpreter on the nodes; None = the one running now
    additional_parameters: dict[str, Any] = field(default_factory=dict)  # any sbatch option


LauncherConfig = SequentialLauncher | LocalLauncher | SubmititLocalLauncher | SlurmLauncher
KINDS: dict[str, type] = {"sequential": SequentialLauncher, "local": LocalLauncher,
                          "submitit_local": SubmititLocalLauncher, "slurm": SlurmLauncher}


def available() -> list[str]:
    """The launcher files shipped in ``configs/launcher/``."""
    return sorted(p.stem for p in LAUNCHER_DIR.glob("*.yaml"))


def launcher_file(name: str) -> Path:
    """``configs/launcher/{name}.yaml``, or ``name`` itself when it is a path to a file."""
    path = Path(name)
    if path.suffix in (".yaml", ".yml") and path.is_file():
        return path
    candidate = LAUNCHER_DIR / f"{name}.yaml"
    if not candidate.is_file():
        near = difflib.get_close_matches(name, available(), n=1)
        hint = f" Did you mean launcher={near[0]}?" if near else ""
        raise ConfigError(f"unknown launcher {name!r}.{hint} Valid names: "
                          f"{', '.join(available())} (files in {LAUNCHER_DIR}), or a path to a "
                          ".yaml file")
    return candidate


def load(name: str = "sequential", overrides: Sequence[str] = ()) -> LauncherConfig:
    """The launcher file ``name`` with ``key=value`` ``overrides``, typed by its kind's schema."""
    path = launcher_file(name)
    try:
        data = OmegaConf.load(path)
        extra = OmegaConf.from_dotlist(list(overrides))
        kind = OmegaConf.merge(data, extra).get("kind")
    except (OmegaConfBaseException, yaml.YAMLError) as err:
        raise ConfigError(f"launcher {path}: {' '.join(str(err).split())}") from None
    except AttributeError:  # the file is a list or a scalar, not a mapping
        raise ConfigError(f"launcher {path}: expected a mapping of keys") from None
    if kind not in KINDS:
        raise ConfigError(f"launcher {path}: 'kind' must be one of {', '.join(KINDS)}, got "
                          f"{kind!r}")
    schema = KINDS[kind]
    try:
        config = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(schema), data, extra))
    except (ConfigAttributeError, ConfigKeyError) as err:
        key = getattr(err, "full_key", None) or getattr(err, "key", "?")
        valid = list(schema.__dataclass_fields__)
        near = difflib.get_close_matches(str(key).split(".")[-1], valid, n=1)
        hint = f" Did you mean 'launcher.{near[0]}'?" if near else ""
        raise ConfigError(f"unknown launcher key 'launcher.{key}' (launcher={name}, kind "
                          f"{kind}).{hint} Valid keys: {', '.join(valid)}") from None
    except OmegaConfBaseException as err:
        key = getattr(err, "full_key", None)
        where = f"launcher.{key}" if key else f"launcher {path}"
        raise ConfigError(f"bad value for {where}: {_first_line(err)}") from None
    validate(config)
    return config


def from_args(own: dict[str, str]) -> LauncherConfig:
    """The launcher named by the experiment command's ``launcher=`` and ``launcher.KEY=``."""
    overrides = [f"{k.partition('.')[2]}={v}" for k, v in own.items()
                 if k.startswith("launcher.")]
    return load(own.get("launcher", "sequential"), overrides)


def validate(c: LauncherConfig) -> None:
    """Refuse settings that cannot work; each message names the key."""
    def need(ok: bool, message: str) -> None:
        if not ok:
            raise ConfigError(message)

    def at_least(key: str, low: float) -> None:
        value = getattr(c, key)
        need(value is None or value >= low, f"launcher.{key} must be >= {low}, got {value}")

    # Every float finite, every count >= 1 (>= 0 where 0 means none), over the schema.
    check_numbers(c, "launcher.", may_be_zero=tuple(f"launcher.{k}" for k in (
        "gpus", "cpus_per_worker", "gpus_per_job", "cpus_per_job", "max_num_timeout",
        "signal_delay_s")))

    if isinstance(c, LocalLauncher):
        for key, low in (("workers", 1), ("gpus_per_worker", 1), ("cpus_per_worker", 0)):
            at_least(key, low)
        need(all(g >= 0 for g in c.gpus), f"launcher.gpus must list GPU ids >= 0, got {c.gpus}")
        g = c.gpus_per_worker
        slices = [c.gpus[i * g:(i + 1) * g] for i in range(c.workers)]
        need(all(len(set(ids)) == len(ids) for ids in slices),
             f"launcher.gpus={c.gpus} gives one worker the same GPU twice (gpus_per_worker="
             f"{g}): a repeated id shares a GPU between workers, e.g. gpus=[0,0,0] for three "
             "workers on GPU 0")
        need(not c.gpus or len(c.gpus) >= c.workers * c.gpus_per_worker,
             f"launcher.gpus lists {len(c.gpus)} GPU(s), fewer than launcher.workers "
             f"({c.workers}) x launcher.gpus_per_worker ({c.gpus_per_worker}): name more GPUs "
             "or lower launcher.workers")
    if isinstance(c, SubmititLocalLauncher):
        for key, low in (("workers", 1), ("cpus_per_job", 0)):
            at_least(key, low)
    if isinstance(c, SlurmLauncher):
        for key, low in (("cpus_per_job", 1), ("array_parallelism", 1), ("signal_delay_s", 0)):
            at_least(key, low)
        need(c.mem_gb is None or c.mem_gb > 0, f"launcher.mem_gb must be > 0, got {c.mem_gb}")
    if isinstance(c, (SubmititLocalLauncher, SlurmLauncher)):
        for key, low in (("timeout_min", 1), ("gpus_per_job", 0), ("max_num_timeout", 0)):
            at_least(key, low)


def machine_gpus() -> int:
    """The NVIDIA GPUs this machine has, counted without starting CUDA in this process:
    ``nvidia-smi -L``, else ``/proc/driver/nvidia/gpus``; 0 where neither finds one."""
    smi = shutil.which("nvidia-smi")
    if smi:
        with contextlib.suppress(OSError, subprocess.SubprocessError):
            listed = subprocess.run([smi, "-L"], capture_output=True, text=True, timeout=30)
            if listed.returncode == 0:
                return sum(ln.startswith("GPU ") for ln in listed.stdout.splitlines())
    proc = Path("/proc/driver/nvidia/gpus")
    return len(list(proc.iterdir())) if proc.is_dir() else 0


def usable_cpus() -> int:
    """The CPU cores this command may run on."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def check_machine(c: LauncherConfig) -> None:
    """Refuse what this machine cannot give the launcher, before anything is written or
    started: GPU ids or counts beyond its GPUs, more pinned CPU cores than this command may
    use, a launcher's missing extra (submitit) or tool (SLURM's srun)."""
    if isinstance(c, LocalLauncher) and c.gpus:
        if os.environ.get("CUDA_VISIBLE_DEVICES", "").strip():
            _device_shares(c)  # the ids index into CUDA_VISIBLE_DEVICES
        elif max(c.gpus) >= (have := machine_gpus()):
            raise ConfigError(f"launcher.gpus={c.gpus} names GPU {max(c.gpus)}, but this machine "
                              f"has {have} NVIDIA GPU(s): name GPUs it has, or "
                              "launcher.gpus=[] for none")
    if isinstance(c, SubmititLocalLauncher) and c.gpus_per_job > (have := machine_gpus()):
        raise ConfigError(f"launcher.gpus_per_job={c.gpus_per_job}, but this machine has {have} "
                          "NVIDIA GPU(s): lower launcher.gpus_per_job (0: CPU only)")
    per = {LocalLauncher: "cpus_per_worker", SubmititLocalLauncher: "cpus_per_job"}
    key = per.get(type(c))
    if key and getattr(c, key):
        cpus, want = usable_cpus(), getattr(c, key) * c.workers
        if want > cpus:
            raise ConfigError(f"launcher.workers ({c.workers}) x launcher.{key} "
                              f"({getattr(c, key)}) = {want} CPU cores, but this command may "
                              f"use {cpus}: lower one of them (launcher.{key}=0: no pinning)")
    if isinstance(c, (SubmititLocalLauncher, SlurmLauncher)):
        import importlib.util

        if importlib.util.find_spec("submitit") is None:
            raise ConfigError(f"launcher kind {c.kind} needs submitit, which is not installed: "
                              "pip install -e '.[cluster]'")
    if isinstance(c, SlurmLauncher) and shutil.which("srun") is None:
        raise ConfigError('launcher kind slurm: Could not detect "srun" on this machine (run '
                          "the command on a machine that submits SLURM jobs, e.g. a login "
                          "node)")


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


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


# --- dispatching: the experiment command's side -----------------------------------------------

class _NoResult(Exception):
    """A job ended without returning an outcome (killed, out of memory, over its time)."""


def _cpu_shares(slots: int, per_slot: int | None) -> list[tuple[int, ...]]:
    """The cores each slot's process is pinned to: ``per_slot`` each, or an even share."""
    if per_slot == 0 or not hasattr(os, "sched_getaffinity"):
        return [()] * slots
    cpus = sorted(os.sched_getaffinity(0))
    share = min(per_slot or max(1, len(cpus) // slots), len(cpus))
    return [tuple(cpus[(i * share + k) % len(cpus)] for k in range(share))
            for i in range(slots)]


def _device_shares(config: LocalLauncher) -> list[str | None]:
    """Each worker's CUDA_VISIBLE_DEVICES (None: left as it is). ``launcher.gpus`` are indices
    into the GPUs this command sees: into its own CUDA_VISIBLE_DEVICES when that is set (inside
    a SLURM allocation, say), else the machine's GPU ids."""
    if not config.gpus:
        return [None] * config.workers
    visible = [d for d in os.environ.get("CUDA_VISIBLE_DEVICES", "").split(",") if d.strip()]
    if visible and max(config.gpus) >= len(visible):
        raise ConfigError(f"launcher.gpus={config.gpus} names GPU {max(config.gpus)}, but this "
                          f"command sees {len(visible)} (CUDA_VISIBLE_DEVICES="
                          f"{os.environ['CUDA_VISIBLE_DEVICES']}): the ids are indices into them")
    ids = [visible[g] if visible else str(g) for g in config.gpus]
    g = config.gpus_per_worker
    return [",".join(ids[i * g:(i + 1) * g]) for i in range(config.workers)]


def _memory_fractions(config: LocalLauncher) -> list[str | None]:
    """Each worker's ``XLA_PYTHON_CLIENT_MEM_FRACTION`` where its GPUs are shared with other
    workers (``launcher.gpus=[0,0,0]``): JAX's default preallocation takes 75% of a GPU, so
    a second process on it would fail to allocate. None where no GPU is shared."""
    g = config.gpus_per_worker
    slices = [config.gpus[i * g:(i + 1) * g] for i in range(config.workers)] if config.gpus \
        else [[] for _ in range(config.workers)]
    sharers = {gpu: sum(gpu in ids for ids in slices) for gpu in config.gpus}
    fractions: list[str | None] = []
    for ids in slices:
        most = max((sharers[gpu] for gpu in ids), default=1)
        fractions.append(None if most == 1 else f"{0.9 / most:.3f}")
    return fractions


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
        base = self.folder / _file_name(job.cell)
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


class _StopSignals:
    """SIGINT/SIGTERM while cells run in jobs: counted here, acted on by :func:`_schedule`."""

    def __init__(self) -> None:
        self.count = 0
        self._previous: dict[int, Any] = {}
        self._mask: set[int] | None = None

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
        self.count += 1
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
            _, state = assess(root / experiment / cell.name, config)
        except (ConfigError, CellBusy) as err:
            outcome[cell.name] = f"failed: {err}"
            print(f"{tag} failed: {err}", file=sys.stderr)
            continue
        print(f"{tag}: {state}", flush=True)
        if state == "complete":
            outcome[cell.name] = "complete (skipped)"
            continue
        outcome[cell.name] = ""  # keeps the grid's order; filled in by the job
        config = replace(config, run_root=str(absolute / experiment))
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


if __name__ == "__main__":
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    sys.exit(_worker_main(sys.argv[1:]))
