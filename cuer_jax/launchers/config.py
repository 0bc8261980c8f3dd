"""The launcher configs (``configs/launcher/*.yaml``): schemas, loading, validation, and
what this machine can give them."""

from __future__ import annotations

import contextlib
import difflib
import os
import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from omegaconf import OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, OmegaConfBaseException

from cuer_jax.config import CONFIG_DIR, ConfigError, check_numbers, yaml_file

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
    found = yaml_file(LAUNCHER_DIR, name)
    if found is None:
        near = difflib.get_close_matches(name, available(), n=1)
        hint = f" Did you mean launcher={near[0]}?" if near else ""
        raise ConfigError(f"unknown launcher {name!r}.{hint} Valid names: "
                          f"{', '.join(available())} (files in {LAUNCHER_DIR}), or a path to a "
                          ".yaml file")
    return found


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
