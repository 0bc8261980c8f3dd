"""``python -m cuer_jax.experiment experiment=NAME [key=value ...]``: run a grid of training runs.

    python -m cuer_jax.experiment experiment=paper_td3                 # the thesis's TD3 grid
    python -m cuer_jax.experiment experiment=paper_td3 seeds=10 total_steps=300000
    python -m cuer_jax.experiment experiment=pendulum_cpu dry_run=true   # list cells, run nothing
    python -m cuer_jax.experiment experiment=paper_sac only='hopper_v4__*'
    python -m cuer_jax.experiment experiment=smoke launcher=local launcher.workers=2
    python -m cuer_jax.experiment experiment=paper_td3 launcher=slurm launcher.partition=gpu

An experiment (``configs/experiment/NAME.yaml``, or a path to such a file) names its axes,
each a mapping ``label: [override, ...]``; the grid is their Cartesian product, in file order.
A cell is one ``cuer_jax.train`` run with every seed vmapped in one process, written to
``{run_root}/{experiment}/{label}__{label}...`` (``run_root`` defaults to ``runs``). Cells run
one after another in this process (samplers are not vmapped together: uniform, PER and CUER
states have different layouts), or as parallel jobs with ``launcher=local`` (processes on this
machine, one per GPU with ``launcher.gpus=[...]``), ``launcher=submitit_local`` or
``launcher=slurm`` (``cuer_jax/launchers/``, ``configs/launcher/``, docs/cluster.md).
Every other ``key=value`` is applied to every cell after its own overrides.

Rerunning the same command continues the grid: a cell whose run directory holds a summary and
metrics up to ``total_steps`` for every seed is skipped; an incomplete one is resumed from its
latest checkpoint (``resume=``); a run with fewer ``total_steps`` than asked is extended the
same way (Gymnasium runs too: their checkpoints hold the host envs' state). A run directory
whose config differs from the cell's in a key that changes results is an error for that cell
(remove it or pick another ``run_root``).

Exit codes: 0 every cell complete; 2 the experiment cannot be read (nothing ran); 3 some cells
failed (the others ran; the summary lists them); 4 stopped by SIGINT/SIGTERM (rerun to continue).
"""

from __future__ import annotations

import fnmatch
import itertools
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from omegaconf import MISSING, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from cuer_jax import xla_flags
from cuer_jax.cells import bring_to_complete
from cuer_jax.cli import exit_with, print_stdout, unwritable
from cuer_jax.config import CONFIG_DIR, ConfigError, TrainConfig, yaml_file
from cuer_jax.run_dir import experiment_dir

EXPERIMENT_DIR = CONFIG_DIR / "experiment"
# Keys of the experiment command itself (and launcher.KEY); every other key=value goes to
# each cell.
OWN_KEYS = ("experiment", "run_root", "dry_run", "only", "launcher")


@dataclass
class ExperimentSpec:
    """The schema of ``configs/experiment/*.yaml``."""

    name: str = MISSING
    description: str = ""
    overrides: list[str] = field(default_factory=list)  # applied to every cell first
    axes: dict[str, dict[str, list[str]]] = MISSING  # axis -> label -> overrides


class Cell(NamedTuple):
    name: str  # the axis labels joined by "__": the run directory's name
    overrides: tuple[str, ...]  # train overrides, in order (later wins)


def available() -> list[str]:
    return sorted(p.stem for p in EXPERIMENT_DIR.glob("*.yaml"))


def experiment_file(name: str) -> Path:
    """``configs/experiment/{name}.yaml``, or ``name`` itself when it is a path to a file."""
    found = yaml_file(EXPERIMENT_DIR, name)
    if found is None:
        raise ConfigError(f"unknown experiment {name!r}: valid names are "
                          f"{', '.join(available())} (files in {EXPERIMENT_DIR}), or a path "
                          "to a .yaml file")
    return found


def parse_spec(text: str, source: str) -> ExperimentSpec:
    """Type-check an experiment file's text against :class:`ExperimentSpec`."""
    try:
        merged = OmegaConf.merge(OmegaConf.structured(ExperimentSpec), OmegaConf.create(text))
        spec = OmegaConf.to_object(merged)
    except OmegaConfBaseException as err:
        first = str(err).strip().splitlines()[0]
        raise ConfigError(f"{source}: {first}") from None
    if not spec.axes or any(not labels for labels in spec.axes.values()):
        raise ConfigError(f"{source}: 'axes' must name at least one axis, each with at least "
                          "one label: [overrides]")
    return spec


def grid(spec: ExperimentSpec, extra: list[str] | tuple[str, ...] = ()) -> list[Cell]:
    """Every cell of the Cartesian product of ``spec.axes`` (file order), ``extra`` last."""
    axes = [list(labels.items()) for labels in spec.axes.values()]
    cells = []
    for combo in itertools.product(*axes):
        name = "__".join(label for label, _ in combo)
        overrides = [*spec.overrides, *(o for _, ov in combo for o in ov), *extra]
        cells.append(Cell(name, tuple(overrides)))
    return cells


def select(cells: list[Cell], only: str | None) -> list[Cell]:
    """The cells whose name matches one of the comma-separated glob patterns in ``only``."""
    if not only:
        return cells
    patterns = [p.strip() for p in only.split(",") if p.strip()]
    chosen = [c for c in cells if any(fnmatch.fnmatchcase(c.name, p) for p in patterns)]
    if not chosen:
        raise ConfigError(f"only={only!r} matches no cell; cells are: "
                          f"{', '.join(c.name for c in cells)}")
    return chosen


def cell_config(root: Path, spec: ExperimentSpec, cell: Cell) -> TrainConfig:
    from cuer_jax.config import load

    try:
        return load([*cell.overrides, f"run_root={experiment_dir(root, spec.name)}",
                     f"run_name={cell.name}"])
    except ConfigError as err:
        raise ConfigError(f"cell {cell.name}: {err}") from None


def flag(own: dict[str, str], key: str) -> bool:
    """The command's boolean key ``key`` (false when not given)."""
    value = own.get(key, "false").lower()
    if value not in ("true", "false", "1", "0", "yes", "no"):
        raise ConfigError(f"{key} must be true or false, got {own[key]!r}")
    return value in ("true", "1", "yes")


def parse_args(argv: list[str]) -> tuple[dict[str, str], list[str]]:
    """Split ``key=value`` arguments into the command's own keys and the cells' overrides."""
    own, extra = {}, []
    for item in argv:
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"arguments are key=value, got {item!r} (see --help)")
        if key in OWN_KEYS or key.startswith("launcher."):
            if key in own:  # the later one would silently win
                raise ConfigError(f"{key}= is given twice ({own[key]!r}, {value!r}): give it "
                                  "once")
            if not value.strip() and key in ("experiment", "run_root", "only", "launcher"):
                raise ConfigError(f"{key}= is empty: give it a value (see --help)")
            own[key] = value
        elif key in ("resume", "run_name"):
            raise ConfigError(f"{key}= is set by the experiment for each cell; leave it out")
        else:
            extra.append(item)
    if "experiment" not in own:
        raise ConfigError(f"experiment=NAME is required; valid names: {', '.join(available())}")
    return own, extra


def main(argv: list[str] | None = None) -> int:
    """The CLI (exit codes in the module docstring)."""
    from cuer_jax import launchers

    argv = sys.argv[1:] if argv is None else argv
    xla_flags.apply()  # cells run in this process with the sequential launcher
    if any(a in ("-h", "--help") for a in argv):
        print_stdout(__doc__)
        return 0
    try:
        own, extra = parse_args(argv)
        dry = flag(own, "dry_run")
        path = experiment_file(own["experiment"])
        spec = parse_spec(path.read_text(), str(path))
        root = Path(own.get("run_root", "runs"))
        runs = experiment_dir(root, spec.name)
        cells = select(grid(spec, extra), own.get("only"))
        configs = [cell_config(root, spec, c) for c in cells]  # every cell checked up front
        launcher = launchers.from_args(own)
        if not dry:  # a dry run writes nothing and starts nothing
            launchers.check_machine(launcher)
            problem = unwritable(runs)
            if problem:
                raise ConfigError(f"cannot write the experiment's directory {runs} "
                                  f"({problem}): set run_root to a writable directory")
    except ConfigError as err:
        print(f"config error: {err}", file=sys.stderr)
        return 2
    print(f"experiment {spec.name}: {len(cells)} cell(s) in {runs}"
          + (f" -- {spec.description}" if spec.description else ""))
    outcome: dict[str, str] = {}
    jobs = None
    if dry or launcher.kind == "sequential":  # a dry run starts nothing, whatever the launcher
        for i, (cell, config) in enumerate(zip(cells, configs, strict=True), 1):
            what = bring_to_complete(root, spec.name, cell.name, config, dry,
                                     f"[{i}/{len(cells)}] {cell.name}")
            if what.startswith("stopped"):
                print(f"experiment stopped at cell {cell.name}: rerun the same command to "
                      "continue", file=sys.stderr)
                return 4
            outcome[cell.name] = what
    else:
        try:
            outcome, jobs = launchers.dispatch(launcher, root, spec.name, cells, configs)
        except ConfigError as err:
            print(f"config error: {err}", file=sys.stderr)
            return 2
    print(f"\nexperiment {spec.name}:")
    width = max(len(n) for n in outcome)
    for name, what in outcome.items():
        print(f"  {name:<{width}}  {what}")
    if jobs is not None:
        print(f"job files and logs: {jobs}")
    if any(what.startswith("stopped") for what in outcome.values()):
        print("experiment stopped: rerun the same command to continue", file=sys.stderr)
        return 4
    failed = [n for n, what in outcome.items() if what.startswith("failed")]
    if failed:
        print(f"{len(failed)} cell(s) failed; fix them and rerun the same command (complete "
              "cells are skipped)", file=sys.stderr)
        return 3
    if not dry:
        print(f"report: python -m cuer_jax.report {runs}/* --out {runs}_report")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    exit_with(main)
