"""The run directory: the names of its files and folders, making a new one, reading one back,
and what makes a run complete or resumable (the files are described in docs/run-directory.md).

A run directory ``{run_root}/{run_name}`` holds ``config.yaml``, per lane ``i`` (a seed, or a
swept run's lane) ``metrics_seed{i}.jsonl``, TensorBoard events in ``tb/[<values>/]seed{s}/``,
``checkpoints/[process{p}/]<env_step>/`` and, with W&B, ``wandb/``; once training returns,
``summary.txt``, ``replay_counters.npz`` and ``learning_curve.png`` (``summary_process{p}.txt``
and so on for each process of a multi-process run). An experiment's cells are the run
directories ``{run_root}/{experiment}/{cell}``; its locks and job files are in
``{run_root}/.jobs/{experiment}/``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import time
from pathlib import Path
from typing import Any, NamedTuple

from cuer_jax import sweep
from cuer_jax.config import ConfigError, TrainConfig, load_over

CONFIG = "config.yaml"
CHECKPOINTS = "checkpoints"
TENSORBOARD = "tb"
WANDB = "wandb"
METRICS_GLOB = "metrics_seed*.jsonl"
_METRICS = re.compile(r"metrics_seed(\d+)\.jsonl")
# Name marks of a directory the experiment runner moved aside (never a run to report).
MOVED_ASIDE = (".incomplete-", ".empty-")


# ----------------------------------------------------------------------------- layout

def config_path(run_dir: Path) -> Path:
    """The run's resolved config, the reference for ``resume=``."""
    return run_dir / CONFIG


def metrics_path(run_dir: Path, lane: int) -> Path:
    """The metrics rows of global lane ``lane`` (the seed index in an unswept run)."""
    return run_dir / f"metrics_seed{lane}.jsonl"


def metrics_files(run_dir: Path | str) -> dict[int, Path]:
    """``{lane: metrics file}`` for every metrics file in ``run_dir``, in lane order."""
    out = {}
    for path in Path(run_dir).glob(METRICS_GLOB):
        match = _METRICS.fullmatch(path.name)
        if match:
            out[int(match.group(1))] = path
    return dict(sorted(out.items()))


def tensorboard_dir(run_dir: Path, seed: int, point: dict[str, Any] | None = None) -> Path:
    """A lane's TensorBoard folder: ``tb/seed3``; in a swept run ``tb/initial_quota=64/seed3``
    (``point``: the lane's values)."""
    name = f"seed{seed}" if point is None else f"{sweep.label(point)}/seed{seed}"
    return run_dir / TENSORBOARD / name


def wandb_dir(run_dir: Path) -> Path:
    """W&B's files, and the record of each seed's W&B run."""
    return run_dir / WANDB


def wandb_record_path(run_dir: Path, seed: int) -> Path:
    """The id of seed ``seed``'s W&B run and the last step it holds."""
    return wandb_dir(run_dir) / f"seed{seed}.json"


def checkpoints_dir(run_dir: Path, process: int | None = None) -> Path:
    """The checkpoints (``process``: one folder per process of a multi-process run)."""
    base = run_dir / CHECKPOINTS
    return base if process is None else base / f"process{process}"


def process_of(config: TrainConfig) -> int | None:
    """This process's id where a run has several processes (each writes its own end-of-run
    files and checkpoints), else None."""
    dist = config.distributed
    return dist.process_id if dist.num_processes > 1 else None


def _suffix(process: int | None) -> str:
    return "" if process is None else f"_process{process}"


def summary_path(run_dir: Path, process: int | None = None) -> Path:
    """The summary, written once training returns."""
    return run_dir / f"summary{_suffix(process)}.txt"


def counters_path(run_dir: Path, process: int | None = None) -> Path:
    """The sampler's per-slot counters at the end of the run."""
    return run_dir / f"replay_counters{_suffix(process)}.npz"


def curve_path(run_dir: Path, process: int | None = None) -> Path:
    """The learning curve figure."""
    return run_dir / f"learning_curve{_suffix(process)}.png"


def experiment_dir(root: Path, experiment: str) -> Path:
    """``{run_root}/{experiment}``: the run directories of an experiment's cells."""
    return Path(root) / experiment


def cell_dir(root: Path, experiment: str, cell: str) -> Path:
    """The run directory of one cell of an experiment."""
    return experiment_dir(root, experiment) / cell


def jobs_root(root: Path, experiment: str) -> Path:
    """``{run_root}/.jobs/{experiment}``: locks and job files (outside the cells' directory, so
    ``python -m cuer_jax.report {run_root}/{experiment}/*`` sees only runs)."""
    return Path(root) / ".jobs" / experiment


def cell_file_name(cell: str) -> str:
    """A cell's name as one file name (the stem of its lock and job files)."""
    return cell.replace(os.sep, "_")


def lock_path(root: Path, experiment: str, cell: str) -> Path:
    """The lock a process holds while it works on a cell."""
    return jobs_root(root, experiment) / "locks" / f"{cell_file_name(cell)}.lock"


# ----------------------------------------------------------------------------- a new run

def stamp() -> str:
    """The local time as run names and moved-aside directories carry it."""
    return time.strftime("%Y%m%d-%H%M%S")


def sampler_label(config: TrainConfig) -> str:
    """``cuer``, ``cuer+cer``, ``per@iteration`` (``sampler.update_every=iteration``): runs
    of different rules never share a label in run names and reports; ``uniform,per,cuer``
    for a run of several (``sweep.sampler.name``)."""
    names = sweep.flat(config.sweep).get(sweep.SAMPLER_NAME)
    if names:
        return ",".join(sampler_label(sweep.with_sampler(dataclasses.replace(config, sweep={}),
                                                         name)) for name in names)
    s = config.sampler
    return s.name + ("+cer" if s.cer else "") + ("" if s.update_every == "batch"
                                                  else f"@{s.update_every}")


def default_name(config: TrainConfig) -> str:
    """``{env}__{algo}__{sampler}__{time}``: a run's name when ``run_name`` is not given."""
    return f"{config.env.name}__{config.algo.name}__{sampler_label(config)}__{stamp()}"


def check_writable(run_dir: Path) -> None:
    """Write and remove a file in ``run_dir`` (named per process: processes may share the
    directory); raises the OSError if that fails."""
    probe = run_dir / f".write_test_{os.getpid()}"
    probe.write_text("ok")
    probe.unlink()


def create(config: TrainConfig) -> Path:
    """A new, writable run directory for ``config``; a ConfigError if it exists (unless the
    processes of a multi-process run share it) or cannot be written."""
    run_dir = Path(config.run_root) / (config.run_name or default_name(config))
    shared = config.distributed.num_processes > 1  # every process writes into the same dir
    try:
        run_dir.mkdir(parents=True, exist_ok=shared)
        check_writable(run_dir)
    except FileExistsError:
        raise ConfigError(f"run directory {run_dir} already exists: choose another run_name "
                          "or remove it") from None
    except OSError as err:
        raise ConfigError(f"cannot write the run directory {run_dir} ({err.strerror}): set "
                          "run_root to a writable directory") from None
    return run_dir


def move_aside(run_dir: Path, why: str) -> Path:
    """Rename ``run_dir`` to ``{name}.{why}-{time}`` (kept, never reported); returns the new
    path."""
    target = run_dir.with_name(f"{run_dir.name}.{why}-{stamp()}")
    run_dir.rename(target)
    return target


# ----------------------------------------------------------------------------- reading

def is_run(path: Path) -> bool:
    """Whether ``path`` is a run directory (it holds a config)."""
    return config_path(path).is_file()


def runs_in(path: Path) -> list[Path]:
    """The run directories inside ``path``, by name, leaving out those moved aside."""
    return sorted(d for d in path.iterdir()
                  if is_run(d) and not any(mark in d.name for mark in MOVED_ASIDE))


def stored_config(run_dir: Path) -> TrainConfig:
    """The config a run directory was started with (its ``config.yaml``)."""
    path = config_path(run_dir)
    if not run_dir.is_dir():
        raise ConfigError(f"resume={run_dir}: no such run directory")
    if not path.is_file():
        raise ConfigError(f"resume={run_dir}: no config.yaml there; point resume= at a run "
                          "directory written by python -m cuer_jax.train (runs/<name>/)")
    text = config_text(path)
    try:
        return load_over(text, [])
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None


def config_text(path: Path) -> str:
    """The text of a run's ``config.yaml``; a ConfigError when it is unreadable, not YAML,
    empty or not a mapping of keys (an empty one would otherwise read as the defaults)."""
    import yaml

    fix = "put back the config.yaml the run wrote, or start a new run"
    try:
        text = path.read_text()
        data = yaml.safe_load(text)
    except OSError as err:
        raise ConfigError(f"{path} cannot be read ({err.strerror}): make it readable") from None
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        where = getattr(err, "problem_mark", None)
        at = f" at line {where.line + 1}" if where is not None else ""
        raise ConfigError(f"{path} is not valid YAML{at}: {fix}") from None
    if data is None:
        raise ConfigError(f"{path} is empty: {fix}")
    if not isinstance(data, dict):
        raise ConfigError(f"{path} holds a {type(data).__name__}, not a mapping of config "
                          f"keys: {fix}")
    return text


def load_metrics(run_dir: Path | str) -> dict[int, list[dict]]:
    """``{seed: [row per chunk]}`` for every seed whose metrics file is in ``run_dir``."""
    return {lane: [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
            for lane, path in metrics_files(run_dir).items()}


def is_finished(run_dir: Path) -> bool:
    """Whether training returned (a process wrote its summary)."""
    return any(run_dir.glob("summary*.txt"))


def counters_files(run_dir: Path) -> list[Path]:
    """The replay counters of every process, by name."""
    return sorted(run_dir.glob("replay_counters*.npz"))


def has_checkpoint(run_dir: Path) -> bool:
    """Whether ``run_dir`` holds a checkpoint step (of any process)."""
    ckpts = checkpoints_dir(run_dir)
    return ckpts.is_dir() and any(p.name.isdigit() for p in ckpts.rglob("*"))


def has_training(run_dir: Path) -> bool:
    """Whether ``run_dir`` holds a metrics row or a checkpoint."""
    rows = any(p.stat().st_size for p in run_dir.glob(METRICS_GLOB))
    return rows or has_checkpoint(run_dir)


# ----------------------------------------------------------------------------- resume policy

class RunRecord(NamedTuple):
    """What a run directory holds (see :func:`read_run`)."""

    config: TrainConfig | None  # its config.yaml; None if the directory has none
    finished: bool  # a summary*.txt exists (written once training returned)
    last_steps: dict[int, int]  # seed -> env_steps of its last metrics row
    has_checkpoint: bool


def read_run(run_dir: Path) -> RunRecord | None:
    """The state of ``run_dir`` on disk; None if it does not exist."""
    if not run_dir.is_dir():
        return None
    config = stored_config(run_dir) if is_run(run_dir) else None
    metrics = load_metrics(run_dir)
    last = {seed: int(rows[-1]["env_steps"]) for seed, rows in metrics.items() if rows}
    return RunRecord(config, is_finished(run_dir), last, has_checkpoint(run_dir))


def status(record: RunRecord | None, config: TrainConfig) -> str:
    """``missing`` | ``complete`` | ``extend`` (finished, but below ``total_steps``) |
    ``incomplete`` (started, not finished)."""
    if record is None or record.config is None:
        return "missing"
    reached = (len(record.last_steps) == sweep.num_lanes(config)  # one file per lane
               and all(s >= config.total_steps for s in record.last_steps.values()))
    if record.finished and reached:
        return "complete"
    if record.finished and record.config.total_steps < config.total_steps:
        return "extend"
    return "incomplete"
