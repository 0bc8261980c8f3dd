"""``python -m cuer_jax.report RUN_DIRS... [--out DIR]``: turn finished runs into a report.

    python -m cuer_jax.report runs/pendulum_cpu --out reports/pendulum_cpu   # an experiment dir
    python -m cuer_jax.report runs/a runs/b runs/c                            # or run dirs
    python -m cuer_jax.report runs/* --until Ant-v4=254000 --until 517000     # cut the runs

A directory without ``config.yaml`` stands for the run directories inside it (an experiment's
``{run_root}/{experiment}/``). Runs are grouped by algorithm (a section each), task (a panel
each) and sampler (a line each); a sampler label gets the buffer size appended where one
algorithm and task hold runs of that sampler with different sizes (the buffer ablation).

The report directory holds ``report.md`` (readable without the code: what every number and
figure is), ``final_scores.csv`` (one row per run and seed) and PNGs: learning curves (mean over
seeds; band: the 95% Student-t interval from ``MIN_SEEDS_FOR_INTERVAL`` seeds on, the seeds'
min..max below that), IQM / mean with 95% stratified-bootstrap intervals and the
probability of improvement of CUER over each other sampler (rliable), sample efficiency
(area under the curve, env steps to a threshold) per task, performance profiles,
the thesis's sample-count figures (use count per slot vs insertion time, from
``replay_counters.npz``) and the replay diagnostics logged over training.

Exit codes: 0 written; 2 bad input (no or unreadable run dirs, runs that cannot be compared).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import itertools
import math
import re
import shutil
import sys
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from omegaconf import OmegaConf

from cuer_jax.cli import exit_with, print_stdout, unwritable
from cuer_jax.config import ConfigError
from cuer_jax.results import MIN_SEEDS_FOR_INTERVAL, seed_band
from cuer_jax.run_dir import (
    counters_files,
    is_finished,
    is_run,
    load_metrics,
    runs_in,
    sampler_label,
    stored_config,
)

REFERENCE = "cuer"  # the sampler whose probability of improvement over the others is reported
KNOWN_COLOURS = {"uniform": "#4c72b0", "per": "#dd8452", "cuer": "#55a868", "cuer+cer": "#c44e52"}
# seaborn's "deep" palette's other six, for the lines no sampler colour is left for.
OTHER_COLOURS = ("#8172b3", "#937860", "#da8bc3", "#8c8c8c", "#ccb974", "#64b5cd")
DIAGNOSTICS = {  # metrics-row key -> (axis label, needs completed lifetimes)
    "replay/mean_sample_age": ("mean sample age (transitions)", False),
    "replay/lifetime_cv": ("lifetime use-count CV", True),
    "replay/lifetime_gini": ("lifetime use-count Gini", True),
}


# Config keys the report states (shared by all runs, or per run where they differ).
SETTINGS = ("total_steps", "warmup_steps", "batch_size", "grad_steps", "env.num_envs",
            "algo.hidden_sizes", "algo.actor_lr", "algo.critic_lr", "eval_every",
            "eval_episodes", "sampler.initial_quota", "seed")


class ReportError(ConfigError):
    """Run directories that cannot be reported on; the message says which and why."""


class Run(NamedTuple):
    """One run directory's numbers (all seeds)."""

    path: str
    algo: str
    task: str  # env.name
    sampler: str  # sampler name, "+cer" appended for CER
    capacity: int
    total_steps: int
    finished: bool
    eval_steps: np.ndarray  # int [T]
    returns: np.ndarray  # float [S, T] evaluation return per seed (NaN where missing)
    chunk_steps: np.ndarray  # int [C]
    diagnostics: dict[str, np.ndarray]  # key -> float [S, C] (NaN where not logged)
    random_return: float  # mean training-episode return during the random warm-up (NaN: none)
    counters: dict[str, np.ndarray] | None  # replay_counters.npz: use_count [S, M], ...
    settings: dict[str, Any] = {}  # SETTINGS keys of its config.yaml (key -> value)
    thesis_says: str = ""  # paper.thesis_says of its config: the thesis's claim on this cell


# ----------------------------------------------------------------------------- statistics

def mean_ci(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and half-width of the 95% Student-t interval over axis 0 (``values`` [S, ...])."""
    from cuer_jax.results import confidence_interval

    return confidence_interval(values, axis=0)


def final_scores(returns: np.ndarray, last: int = 1) -> np.ndarray:
    """Per-seed final score [S]: mean of the last ``last`` evaluations of ``returns`` [S, T]."""
    return np.nanmean(returns[:, -last:], axis=1)


def area_under_curve(returns: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Per-seed area under the learning curve [S], as a mean return: the trapezoidal area of
    ``returns`` [S, T] over ``steps`` [T] divided by the steps it spans (the plain mean at one
    evaluation). An evaluation a seed lacks (NaN) is left out of its curve."""
    steps = np.asarray(steps, np.float64)
    out = np.full(returns.shape[0], np.nan)
    for i, row in enumerate(np.asarray(returns, np.float64)):
        ok = ~np.isnan(row)
        x, y = steps[ok], row[ok]
        if x.size == 1:
            out[i] = y[0]
        elif x.size > 1:
            out[i] = float(np.sum((y[1:] + y[:-1]) * np.diff(x)) / 2 / (x[-1] - x[0]))
    return out


def steps_to_threshold(returns: np.ndarray, steps: np.ndarray, threshold: float,
                       after: int = 0) -> np.ndarray:
    """Per seed [S]: the first evaluation step past ``after`` (the warm-up: until it ends no
    sampler has drawn, and every sampler's policy is the same untrained one) at which its
    return reaches ``threshold`` (NaN: never)."""
    hit = (np.asarray(returns) >= threshold) & (np.asarray(steps) > after)  # NaN: False
    first = np.argmax(hit, axis=1)
    return np.where(hit.any(axis=1), np.asarray(steps, np.float64)[first], np.nan)


def normalise(scores: dict[str, np.ndarray], low: np.ndarray, high: np.ndarray
              ) -> dict[str, np.ndarray]:
    """``(x - low) / (high - low)`` per task; ``scores`` label -> [S, K], ``low``/``high`` [K]."""
    span = np.where(np.abs(high - low) > 1e-12, high - low, 1.0)
    return {k: (v - low) / span for k, v in scores.items()}


def interval_estimates(scores: dict[str, np.ndarray], reps: int, seed: int
                       ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """IQM and mean with 95% stratified-bootstrap intervals (rliable), ``scores`` label ->
    [S, K]. Returns (label -> [2] point estimates, label -> [2, 2] (lower/upper x IQM/mean))."""
    from rliable import library as rly
    from rliable import metrics

    def iqm_and_mean(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])

    with seeded(seed):
        return rly.get_interval_estimates(scores, iqm_and_mean, reps=reps)


def improvement(scores: dict[str, np.ndarray], reference: str, reps: int, seed: int
                ) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    """P(reference > other) averaged over tasks, with 95% stratified-bootstrap intervals, for
    every other label of ``scores`` (label -> [S, K]). Keys ``"reference,other"``."""
    from rliable import library as rly
    from rliable import metrics

    pairs = {f"{reference},{other}": (scores[reference], scores[other])
             for other in scores if other != reference}
    if not pairs:
        return {}, {}
    with seeded(seed):
        point, ci = rly.get_interval_estimates(pairs, metrics.probability_of_improvement,
                                               reps=reps)
    return ({k: float(v) for k, v in point.items()},
            {k: np.asarray(v, np.float64).reshape(2) for k, v in ci.items()})


def performance_profiles(scores: dict[str, np.ndarray], taus: np.ndarray, reps: int, seed: int
                         ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Fraction of runs with score > tau, per label, with bootstrap bands (rliable)."""
    from rliable import library as rly

    with seeded(seed):
        return rly.create_performance_profile(scores, taus, reps=reps)


@contextlib.contextmanager
def seeded(seed: int) -> Iterator[None]:
    """Run with NumPy's global random state seeded, then restore it: rliable 1.2 draws its
    bootstrap resamples with ``np.random.choice`` whatever ``random_state`` it is given."""
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(saved)


def warmup_episode_ended(random_returns: Sequence[float]) -> bool:
    """Whether any run of a task saw a warm-up episode end (else its return is NaN)."""
    return any(map(math.isfinite, random_returns))


def random_level(random_returns: Sequence[float], finals: np.ndarray) -> float:
    """The normalisation's low end for one task: the mean warm-up (random-policy) return of
    its runs, or the lowest final score where no warm-up episode ended."""
    if not warmup_episode_ended(random_returns):
        return float(np.min(finals))
    return float(np.mean([v for v in random_returns if math.isfinite(v)]))


def gini(x: np.ndarray) -> float:
    """Gini coefficient of non-negative ``x`` [N] (0: all equal; (N-1)/N: one holds all)."""
    x = np.sort(np.asarray(x, np.float64))
    n, total = x.size, x.sum()
    if n == 0 or total <= 0:
        return 0.0
    ranks = np.arange(1, n + 1)
    return float(((2 * ranks - n - 1) * x).sum() / (n * total))


def oldest_half(use_count: np.ndarray, insert_step: np.ndarray, size: int) -> np.ndarray:
    """Use counts of the older half of the ``size`` filled slots (by insertion step)."""
    filled = insert_step >= 0
    order = np.argsort(insert_step[filled], kind="stable")
    counts = use_count[filled][order]
    return counts[: max(1, int(size) // 2)]


def count_fairness(use_count: np.ndarray, insert_step: np.ndarray, size: np.ndarray
                   ) -> tuple[float, float, float]:
    """(mean, CV, Gini) of the use counts of each seed's older half of the buffer, averaged
    over seeds; ``use_count``/``insert_step`` [S, M], ``size`` [S]."""
    out = []
    for s in range(use_count.shape[0]):
        c = oldest_half(use_count[s], insert_step[s], size[s]).astype(np.float64)
        mean = c.mean()
        out.append((mean, c.std() / mean if mean > 0 else 0.0, gini(c)))
    return tuple(float(v) for v in np.mean(out, axis=0))


def count_profile(use_count: np.ndarray, insert_step: np.ndarray, bins: int = 100
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Use count vs insertion time: (bin centres [bins], mean [bins], 95% half-width [bins])
    over seeds of the per-seed bin means (:func:`binned_counts`)."""
    x, per_seed = binned_counts(use_count, insert_step, bins)
    with warnings.catch_warnings():  # bins no seed filled (a small, wrapped buffer) stay NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        mean, half = mean_ci(per_seed)
    return x, mean, half


def binned_counts(use_count: np.ndarray, insert_step: np.ndarray, bins: int = 100
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(bin centres [bins], each seed's mean use count per bin of insertion time [S, bins]);
    ``use_count``/``insert_step`` [S, M], slots with ``insert_step < 0`` (never written) left
    out, bins a seed did not fill NaN."""
    top = max(int(insert_step.max()) + 1, 1)
    edges = np.linspace(0, top, bins + 1)
    per_seed = np.full((use_count.shape[0], bins), np.nan)
    for s in range(use_count.shape[0]):
        filled = insert_step[s] >= 0
        which = np.clip(np.digitize(insert_step[s][filled], edges) - 1, 0, bins - 1)
        sums = np.bincount(which, use_count[s][filled], minlength=bins)
        hits = np.bincount(which, minlength=bins)
        per_seed[s] = np.where(hits > 0, sums / np.maximum(hits, 1), np.nan)
    return (edges[:-1] + edges[1:]) / 2, per_seed


# ----------------------------------------------------------------------------- grouping

def labels(runs: Sequence[Run]) -> list[str]:
    """A line label per run: its sampler, plus the buffer size where one algorithm and task
    hold runs of that sampler with several sizes. Raises ReportError on duplicates."""
    sizes: dict[tuple, set] = {}
    for r in runs:
        sizes.setdefault((r.algo, r.task, r.sampler), set()).add(r.capacity)
    out = [r.sampler + (f" {human(r.capacity)}" if len(sizes[(r.algo, r.task, r.sampler)]) > 1
                        else "") for r in runs]
    seen: dict[tuple, str] = {}
    for r, label in zip(runs, out, strict=True):
        key = (r.algo, r.task, label)
        if key in seen:
            raise ReportError(f"two run directories hold {r.algo} / {r.task} / {label} with the "
                              f"same buffer size: {seen[key]} and {r.path}; pass only one")
        seen[key] = r.path
    return out


def human(n: int) -> str:
    return f"{n // 1_000_000}M" if n % 1_000_000 == 0 else f"{n // 1000}k" if n % 1000 == 0 \
        else str(n)


def score_table(runs: Sequence[Run], names: Sequence[str], last: int
                ) -> tuple[list[str], list[str], dict[str, np.ndarray]]:
    """One algorithm's runs as (tasks, labels, label -> final scores [S, K]).

    Raises ReportError when the labels do not all cover the same tasks, when one label has
    different seed counts across tasks, or when one task's runs end at different env steps.
    """
    tasks = sorted({r.task for r in runs})
    order = list(dict.fromkeys(sorted(names, key=sort_key)))
    cells = {(r.task, n): r for r, n in zip(runs, names, strict=True)}
    missing = [f"{n} on {t}" for n in order for t in tasks if (t, n) not in cells]
    if missing:
        raise ReportError(f"{runs[0].algo}: the runs do not cover the same tasks for every "
                          f"sampler (missing: {', '.join(missing)}): add those runs or leave "
                          "out the extra ones")
    for t in tasks:
        ends = {n: int(cells[(t, n)].eval_steps[-1]) for n in order}
        if len(set(ends.values())) > 1:
            raise ReportError(f"{runs[0].algo} / {t}: runs end at different env steps ("
                              + ", ".join(f"{n}: {s}" for n, s in ends.items())
                              + "): final scores would not be comparable")
    scores = {}
    for n in order:
        seeds = {t: cells[(t, n)].returns.shape[0] for t in tasks}
        if len(set(seeds.values())) > 1:
            raise ReportError(f"{runs[0].algo} / {n}: different seed counts across tasks "
                              f"({seeds}): the stratified bootstrap needs one per sampler")
        scores[n] = np.stack([final_scores(cells[(t, n)].returns, last) for t in tasks], axis=1)
    return tasks, order, scores


def sort_key(label: str) -> tuple:
    base = label.split(" ")[0]
    rank = list(KNOWN_COLOURS).index(base) if base in KNOWN_COLOURS else len(KNOWN_COLOURS)
    # Numbers in order (a swept run's "cuer initial_quota=8" before "... =16").
    parts = re.split(r"(\d+(?:\.\d+)?(?:e-?\d+)?)", label)
    return rank, [(0, float(p), "") if i % 2 else (1, 0.0, p) for i, p in enumerate(parts)]


def colour(label: str, order: Sequence[str]) -> str:
    """``label``'s line colour among the labels ``order``: a sampler's own colour, else the
    first variant of a sampler ("uniform 1M" beside "uniform 50k") takes it, else the next of
    ``OTHER_COLOURS``, so that no two lines of a figure share one."""
    taken = {KNOWN_COLOURS[name] for name in order if name in KNOWN_COLOURS}
    others = itertools.cycle(OTHER_COLOURS)
    for name in order:
        base = name.split(" ")[0]
        if name in KNOWN_COLOURS:
            c = KNOWN_COLOURS[name]
        elif base in KNOWN_COLOURS and KNOWN_COLOURS[base] not in taken:
            c = KNOWN_COLOURS[base]
            taken.add(c)
        else:
            c = next(others)
        if name == label:
            return c
    raise ValueError(f"{label!r} is not one of {list(order)}")


# ----------------------------------------------------------------------------- reading

def run_dirs(paths: Sequence[str]) -> list[Path]:
    """``paths`` with every directory lacking ``config.yaml`` replaced by the run directories
    in it (skipping ``*.incomplete-*`` and ``*.empty-*`` left by the experiment runner)."""
    if not paths:
        raise ReportError("no run directories given: python -m cuer_jax.report RUN_DIR...")
    out = []
    for p in map(Path, paths):
        if not p.is_dir():
            raise ReportError(f"{p}: no such directory")
        if is_run(p):
            out.append(p)
            continue
        inner = runs_in(p)
        if not inner:
            raise ReportError(f"{p} is not a run directory (no config.yaml) and holds none: "
                              "pass directories written by python -m cuer_jax.train")
        out.extend(inner)
    return out


def load_run(run_dir: Path) -> Run:
    """Read one run directory's config, metrics rows and replay counters."""
    config = stored_config(run_dir)
    try:
        metrics = load_metrics(run_dir)
    except ValueError as err:  # json's error: a line cut short by a killed run, say
        raise ReportError(f"{run_dir}: a metrics_seed*.jsonl line is not JSON ({err}): resume "
                          f"the run (python -m cuer_jax.train resume={run_dir}), which "
                          "rewrites its metrics files, or leave it out") from None
    if not metrics:
        raise ReportError(f"{run_dir}: no metrics_seed*.jsonl rows yet")
    seeds = sorted(metrics)
    steps = sorted({r["env_steps"] for s in seeds for r in metrics[s] if "eval_return_mean" in r})
    if not steps:
        raise ReportError(f"{run_dir}: no evaluation rows yet")
    chunks = sorted({r["env_steps"] for s in seeds for r in metrics[s]})
    returns = np.full((len(seeds), len(steps)), np.nan)
    diags = {k: np.full((len(seeds), len(chunks)), np.nan) for k in DIAGNOSTICS}
    warm = []
    for i, s in enumerate(seeds):
        for row in metrics[s]:
            if "eval_return_mean" in row:
                returns[i, steps.index(row["env_steps"])] = row["eval_return_mean"]
            c = chunks.index(row["env_steps"])
            for k, (_, lifetimes) in DIAGNOSTICS.items():
                if k in row and (not lifetimes or row.get("replay/lifetime_count", 0) > 0):
                    diags[k][i, c] = row[k]
            if (row["env_steps"] <= config.warmup_steps and row.get("episodes", 0) > 0
                    and math.isfinite(row.get("train_episode_return", math.nan))):
                warm.append(row["train_episode_return"])
    return Run(str(run_dir), config.algo.name, config.env.name, sampler_label(config),
               config.buffer_capacity, config.total_steps, is_finished(run_dir),
               np.asarray(steps), returns, np.asarray(chunks), diags,
               float(np.mean(warm)) if warm else math.nan, load_counters(run_dir),
               {k: OmegaConf.select(OmegaConf.structured(config), k) for k in SETTINGS},
               str((config.paper or {}).get("thesis_says", "")))


def load_runs(run_dir: Path) -> list[Run]:
    """``load_run``, with a swept run (``cuer_jax.sweep``) split into one Run per value
    point: its seeds are the point's lanes, its label names the point's values (the buffer
    size through ``capacity``, as for separate runs of several sizes)."""
    from cuer_jax import sweep

    run = load_run(run_dir)
    config = stored_config(run_dir)
    if not config.sweep:
        return [run]
    out = []
    for point, lanes in sweep.point_lanes(config):
        shown = {k: v for k, v in point.items() if k not in ("buffer_capacity",
                                                             sweep.SAMPLER_NAME)}
        # A lane group of sweep.sampler.name is labelled as a run of its sampler would be.
        own = sampler_label(sweep.point_config(config, point)) if (
            sweep.SAMPLER_NAME in point) else run.sampler
        name = own + (f" {sweep.label(shown)}" if shown else "")
        counters = None
        if run.counters is not None:  # by lane index: a packed file keeps some lanes only
            rows = np.isin(run.counters["seed"], np.arange(lanes.start, lanes.stop))
            counters = ({k: v[rows] for k, v in run.counters.items()} if rows.any()
                        else None)
        out.append(run._replace(
            path=f"{run.path} [{sweep.label(point)}]", sampler=name,
            capacity=int(point.get("buffer_capacity", run.capacity)),
            returns=run.returns[lanes], counters=counters,
            diagnostics={k: v[lanes] for k, v in run.diagnostics.items()}))
    return out


def cut_at(run: Run, steps: int) -> Run:
    """``run`` as it stood at env step ``steps`` (``--until``): its evaluations and metrics rows
    up to it; its replay counters dropped where they were taken after ``steps``."""
    keep, rows = run.eval_steps <= steps, run.chunk_steps <= steps
    if not keep.any():
        raise ReportError(f"{run.path}: no evaluation at or before env step {steps} (its first "
                          f"is at {int(run.eval_steps[0])}): pass a larger --until")
    if keep.all() and rows.all():
        return run
    counters = run.counters
    if counters is not None and counters_step(run) > steps:
        counters = None
    return run._replace(eval_steps=run.eval_steps[keep], returns=run.returns[:, keep],
                        chunk_steps=run.chunk_steps[rows], counters=counters,
                        diagnostics={k: v[:, rows] for k, v in run.diagnostics.items()})


def parse_until(values: Sequence[str]) -> dict[str | None, int]:
    """``--until`` values: ``STEPS`` (every run) or ``TASK=STEPS`` (that task's runs, taking
    precedence over a plain ``STEPS``), as {task or None: steps}."""
    cuts: dict[str | None, int] = {}
    for value in values:
        task, _, steps = value.rpartition("=")
        key = task or None
        if not steps.isdigit() or int(steps) < 1:
            raise ReportError(f"--until {value}: STEPS must be a whole number >= 1 (--until "
                              "250000, or per task --until Ant-v4=250000)")
        if key in cuts:
            raise ReportError(f"--until {value}: {'task ' + task if task else 'every run'} "
                              "is cut twice: pass one --until per task")
        cuts[key] = int(steps)
    return cuts


def cut_runs(runs: list[Run], until: Mapping[str | None, int]) -> list[Run]:
    """Every run cut at its task's step in ``until`` ({task or None: steps},
    :func:`parse_until`; None: every task not named), or left whole."""
    unknown = sorted({t for t in until if t is not None} - {r.task for r in runs})
    if unknown:
        raise ReportError(f"--until names task(s) {', '.join(unknown)} that no run holds "
                          f"(tasks: {', '.join(sorted({r.task for r in runs}))})")
    out = []
    for run in runs:
        steps = until.get(run.task, until.get(None))
        out.append(run if steps is None else cut_at(run, steps))
    return out


def counters_step(run: Run) -> int:
    """The env step at which ``run``'s replay counters were taken (its end, or where it was
    stopped; files without ``env_steps`` were written at the run's last chunk)."""
    if "env_steps" in run.counters:
        return int(np.max(run.counters["env_steps"]))
    return int(run.chunk_steps[-1])


def load_counters(run_dir: Path) -> dict[str, np.ndarray] | None:
    """``replay_counters*.npz`` of every process, stacked in seed order; None if absent."""
    parts = [dict(np.load(p)) for p in counters_files(run_dir)]
    if not parts:
        return None
    merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    order = np.argsort(merged["seed"])
    return {k: v[order] for k, v in merged.items()}


# ----------------------------------------------------------------------------- figures

def grid_axes(n: int, width: float = 4.2, height: float = 3.2):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(3, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, height * rows + 0.4), dpi=110,
                             squeeze=False, layout="constrained")
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return fig, list(axes.flat[:n])


def band(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """Mean over seeds (axis 0 of ``values`` [S, ...]) and the band drawn around it:
    ``results.seed_band`` (the 95% Student-t interval from ``MIN_SEEDS_FOR_INTERVAL`` seeds
    on, the seeds' min..max below that, none for one seed) and its name."""
    return seed_band(values, axis=0)


def line_label(label: str, seeds: int, band_name: str) -> str:
    """``uniform (3 seeds; band: min..max)``: the line, its seeds and what its band is."""
    return (f"{label} ({seeds} seed{'s' * (seeds > 1)}"
            + (f"; band: {band_name}" if band_name else "") + ")")


def legend_below(fig, axes: Sequence) -> None:
    """One legend for all of ``fig``'s panels (the same samplers in each), below them, where it
    covers no curve (``fig`` laid out with layout="constrained")."""
    entries: dict[str, Any] = {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            entries.setdefault(label, handle)
    if entries:
        fig.legend(list(entries.values()), list(entries), loc="outside lower center",
                   ncols=min(len(entries), 4), fontsize=8)


def steps_label(x: float, _pos: Any = None) -> str:
    """An axis tick of env steps, short enough not to run into its neighbours: 250k, 1.5M."""
    for scale, suffix in ((1e6, "M"), (1e3, "k")):
        if abs(x) >= scale:
            return f"{x / scale:g}{suffix}"
    return f"{x:g}"


def steps_axis(ax: Any) -> None:
    """Label ``ax``'s x axis (env steps or insertion times) with :func:`steps_label`."""
    from matplotlib.ticker import FuncFormatter

    ax.xaxis.set_major_formatter(FuncFormatter(steps_label))


def save(fig, path: Path) -> None:
    """Write ``fig`` (laid out already: constrained layout, or rliable's own) and close it."""
    import matplotlib.pyplot as plt

    fig.savefig(path, bbox_inches="tight", dpi=110)
    plt.close(fig)


def plot_curves(path: Path, algo: str, tasks: Sequence[str], order: Sequence[str],
                cells: dict[tuple[str, str], Run]) -> None:
    """Panel per task, line per sampler: mean evaluation return over seeds and its band
    (:func:`band`, named in the legend)."""
    fig, axes = grid_axes(len(tasks))
    for ax, task in zip(axes, tasks, strict=True):
        for label in order:
            run = cells[(task, label)]
            mean, low, high, name = band(run.returns)
            c = colour(label, order)
            ax.plot(run.eval_steps, mean, color=c, lw=1.8,
                    label=line_label(label, run.returns.shape[0], name))
            if name:
                ax.fill_between(run.eval_steps, low, high, color=c, alpha=0.2)
        ax.set_title(f"{algo.upper()} / {task}")
        ax.set_xlabel("env steps")
        steps_axis(ax)
        ax.set_ylabel("evaluation return")
        ax.grid(alpha=0.3)
    legend_below(fig, axes)
    save(fig, path)


def plot_intervals(path: Path, point: dict, ci: dict, order: Sequence[str], title: str) -> None:
    """IQM and mean of normalised scores with their bootstrap intervals (rliable's plot)."""
    from rliable import plot_utils

    fig, _ = plot_utils.plot_interval_estimates(
        point, ci, metric_names=["IQM", "Mean"], algorithms=list(order),
        colors={k: colour(k, order) for k in order}, xlabel="normalised score",
        subfigure_width=4.0, row_height=0.5, xlabel_y_coordinate=-0.1 - 0.5 / len(order))
    fig.text(0.0, 1.0 + 0.3 / len(order), title, fontsize=12)
    save(fig, path)


def plot_improvement(path: Path, point: dict, ci: dict, order: Sequence[str]) -> None:
    from rliable import plot_utils

    ax = plot_utils.plot_probability_of_improvement(
        point, ci, figsize=(5, 0.6 + 0.5 * len(point)),
        colors=[colour(k.split(",")[1], order) for k in point])
    ax.axvline(0.5, ls="--", color="gray", lw=1)  # no difference
    save(ax.figure, path)


def plot_profiles(path: Path, profiles: dict, cis: dict, taus: np.ndarray,
                  order: Sequence[str], title: str) -> None:
    import matplotlib.pyplot as plt
    from rliable import plot_utils

    fig, ax = plt.subplots(figsize=(6, 4.4), dpi=110, layout="constrained")
    plot_utils.plot_performance_profiles(profiles, taus, performance_profile_cis=cis, ax=ax,
                                         colors={k: colour(k, order) for k in order},
                                         xlabel=r"normalised score $\tau$")
    fig.legend([plt.Line2D([], [], color=colour(k, order)) for k in order], order, fontsize=8,
               loc="outside lower center", ncols=min(len(order), 4))
    ax.set_title(title)
    save(fig, path)


def plot_counts(path: Path, algo: str, tasks: Sequence[str], order: Sequence[str],
                cells: dict[tuple[str, str], Run]) -> list[str]:
    """The thesis's figures 3.1/3.14: use count per slot vs insertion time, line per sampler
    (binned mean over seeds). Returns the tasks drawn."""
    drawn = [t for t in tasks if any(cells[(t, n)].counters is not None for n in order)]
    if not drawn:
        return []
    fig, axes = grid_axes(len(drawn))
    for ax, task in zip(axes, drawn, strict=True):
        for label in order:
            counters = cells[(task, label)].counters
            if counters is None:
                continue
            x, per_seed = binned_counts(counters["use_count"], counters["insert_step"])
            mean, low, high, name = band(per_seed)
            c = colour(label, order)
            ax.plot(x, mean, color=c, lw=1.6, label=line_label(label, per_seed.shape[0], name))
            if name:
                ax.fill_between(x, low, high, color=c, alpha=0.2)
        ax.set_title(f"{algo.upper()} / {task}: draws per transition")
        ax.set_xlabel("insertion time (transitions added before it)")
        steps_axis(ax)
        ax.set_ylabel("use count when the counters were taken")
        ax.grid(alpha=0.3)
    legend_below(fig, axes)
    save(fig, path)
    return drawn


def plot_diagnostics(path: Path, algo: str, tasks: Sequence[str], order: Sequence[str],
                     cells: dict[tuple[str, str], Run]) -> list[str]:
    """Rows: the diagnostics with data; columns: tasks; line per sampler. Returns the rows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in DIAGNOSTICS
            if any(np.isfinite(cells[(t, n)].diagnostics[k]).any() for t in tasks for n in order)]
    if not keys:
        return []
    fig, axes = plt.subplots(len(keys), len(tasks),
                             figsize=(4.2 * len(tasks), 3 * len(keys) + 0.4), dpi=110,
                             squeeze=False, layout="constrained")
    for r, key in enumerate(keys):
        for c, task in enumerate(tasks):
            ax = axes[r][c]
            for label in order:
                run = cells[(task, label)]
                values = run.diagnostics[key]
                keep = np.isfinite(values).any(axis=0)
                if not keep.any():
                    continue
                mean, low, high, name = band(values[:, keep])
                col = colour(label, order)
                ax.plot(run.chunk_steps[keep], mean, color=col, lw=1.6,
                        label=line_label(label, values.shape[0], name))
                if name:
                    ax.fill_between(run.chunk_steps[keep], low, high, color=col, alpha=0.2)
            ax.set_title(f"{algo.upper()} / {task}", fontsize=9)
            ax.set_xlabel("env steps")
            steps_axis(ax)
            ax.set_ylabel(DIAGNOSTICS[key][0])
            ax.grid(alpha=0.3)
    legend_below(fig, list(axes.flat))
    save(fig, path)
    return keys


# ----------------------------------------------------------------------------- the report

def few_seeds_note(scores: dict[str, np.ndarray]) -> str:
    """What the bootstrap intervals are when a sampler has fewer than
    ``MIN_SEEDS_FOR_INTERVAL`` seeds ("" otherwise)."""
    fewest = min(v.shape[0] for v in scores.values())
    if fewest >= MIN_SEEDS_FOR_INTERVAL:
        return ""
    return (f" With as few as {fewest} seeds for a sampler (below {MIN_SEEDS_FOR_INTERVAL}), this "
            "section's bootstrap intervals are narrow by construction: a resample draws only "
            "among those seeds, so the interval of a task's IQM or mean lies within the "
            "seeds' min..max (with 2 seeds it is that range), and it covers the true value "
            "far less often than 95% (the mean of normal scores: about 50% with 2 seeds, 75% "
            "with 3, 80% with 4). Read such an interval as the spread of the seeds.")


def fmt(point: float, low: float, high: float, digits: int = 2) -> str:
    return f"{point:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def algo_section(out: Path, algo: str, runs: list[Run], names: list[str], reps: int, seed: int,
                 last: int, csv_rows: list[list]) -> list[str]:
    """Figures for one algorithm and the Markdown lines that describe them."""
    tasks, order, scores = score_table(runs, names, last)
    cells = {(r.task, n): r for r, n in zip(runs, names, strict=True)}
    md = [f"## {algo.upper()}", ""]
    for t in tasks:
        for n in order:
            for s, v in enumerate(scores[n][:, tasks.index(t)]):
                csv_rows.append([algo, t, n, s, f"{v:.6g}", cells[(t, n)].path])

    plot_curves(out / f"{algo}_learning_curves.png", algo, tasks, order, cells)
    md += ["### Learning curves", "",
           f"![{algo} learning curves]({algo}_learning_curves.png)", "",
           "Evaluation return (mean over each evaluation's deterministic episodes) against env "
           "steps; line: mean over seeds; band: the 95% Student-t interval over seeds for a "
           f"sampler with {MIN_SEEDS_FOR_INTERVAL} or more seeds, the seeds' min..max for fewer "
           "(a t-interval over 2-4 seeds is wider than the data: t = 12.7 for 2); the legend "
           "gives each sampler's seeds and band.", ""]

    # Per-task IQM (raw returns) and the aggregate over tasks (normalised).
    per_task = {t: interval_estimates({n: scores[n][:, [k]] for n in order}, reps, seed)
                for k, t in enumerate(tasks)}
    ends = ", ".join(f"{t}: {int(cells[(t, order[0])].eval_steps[-1])}" for t in tasks)
    md += ["### Final performance", "",
           f"Final score of a seed: its evaluation return averaged over the last {last} "
           f"evaluation(s) (final env step {ends}). "
           f"IQM: interquartile mean over seeds; brackets: 95% stratified-bootstrap interval "
           f"({reps} resamples, rliable).{few_seeds_note(scores)}", "",
           "| sampler | seeds | " + " | ".join(f"{t} IQM" for t in tasks) + " |",
           "|---|---|" + "---|" * len(tasks)]
    for n in order:
        row = [n, str(scores[n].shape[0])]
        for t in tasks:
            p, ci = per_task[t]
            row.append(fmt(p[n][0], ci[n][0, 0], ci[n][1, 0], 1))
        md.append("| " + " | ".join(row) + " |")
    md += ["", "Spread of the final scores over seeds (sample standard deviation; "
           "none for one seed):", "",
           "| sampler | " + " | ".join(f"{t} s.d." for t in tasks) + " |",
           "|---|" + "---|" * len(tasks)]
    for n in order:
        one_seed = scores[n].shape[0] < 2
        spread = ["-" if one_seed else f"{np.std(scores[n][:, k], ddof=1):.1f}"
                  for k in range(len(tasks))]
        md.append(f"| {n} | " + " | ".join(spread) + " |")
    md.append("")

    aucs = {n: np.stack([area_under_curve(cells[(t, n)].returns, cells[(t, n)].eval_steps)
                         for t in tasks], axis=1) for n in order}
    md += efficiency_lines(tasks, order, cells, scores, aucs, reps, seed)
    md += per_task_lines(tasks, order, cells, scores, aucs, reps, seed)

    finals = np.concatenate([scores[n] for n in order])
    warmup_returns = [[cells[(t, n)].random_return for n in order] for t in tasks]
    low = np.array([random_level(r, finals[:, k]) for k, r in enumerate(warmup_returns)])
    no_random = [not warmup_episode_ended(r) for r in warmup_returns]
    high = np.max([scores[n].mean(axis=0) for n in order], axis=0)
    normed = normalise(scores, low, high)
    point, ci = interval_estimates(normed, reps, seed)
    plot_intervals(out / f"{algo}_aggregate.png", point, ci, order,
                   f"{algo.upper()}: {len(tasks)} task(s)")
    md += [f"Aggregate over {len(tasks)} task(s) of normalised scores, (score − random) / "
           "(best − random) per task, with random = the mean training-episode return during the "
           "uniformly random warm-up (a task where no warm-up episode ended uses its lowest "
           "final score instead) and best = the highest sampler mean on that task (so 1 is "
           "the best sampler's mean; values are only comparable within this report):", "",
           "| sampler | IQM | mean |", "|---|---|---|"]
    for n in order:
        md.append(f"| {n} | {fmt(point[n][0], ci[n][0, 0], ci[n][1, 0])} | "
                  f"{fmt(point[n][1], ci[n][0, 1], ci[n][1, 1])} |")
    md += ["", f"![{algo} aggregate]({algo}_aggregate.png)", "",
           "Normalisation per task: " + ", ".join(
               f"{t}: " + (f"lowest final score {lo:.1f} (no warm-up episode ended)"
                           if fallback else f"random {lo:.1f}") + f", best {hi:.1f}"
               for t, lo, hi, fallback in zip(tasks, low, high, no_random, strict=True)), ""]

    if REFERENCE in scores and len(order) > 1:
        p_point, p_ci = improvement(scores, REFERENCE, reps, seed)
        plot_improvement(out / f"{algo}_improvement.png", p_point, p_ci, order)
        md += ["### Probability of improvement", "",
               f"P({REFERENCE} > X): the probability that a random seed of {REFERENCE} scores "
               "higher than a random seed of X on the same task (ties count half), averaged "
               "over tasks; 95% stratified-bootstrap interval. 0.5 = no difference; an "
               "interval above 0.5 = a reliable improvement.", "",
               "| X | P(cuer > X) |", "|---|---|"]
        for k, v in p_point.items():
            other = k.split(",")[1]
            one = min(scores[REFERENCE].shape[0], scores[other].shape[0]) < 2
            md.append(f"| {other} | {improvement_cell(v, p_ci[k], one)} |")
        md += ["", f"![{algo} probability of improvement]({algo}_improvement.png)", ""]
    else:
        md += [f"(No probability of improvement: no `{REFERENCE}` runs for {algo}.)", ""]

    values = np.concatenate([v.ravel() for v in normed.values()])
    taus = np.linspace(min(values.min(), 0.0), max(values.max(), 1.0), 101)
    profiles, pcis = performance_profiles(normed, taus, reps, seed)
    plot_profiles(out / f"{algo}_profiles.png", profiles, pcis, taus, order,
                  f"{algo.upper()}: performance profiles")
    md += ["### Performance profiles", "",
           f"![{algo} performance profiles]({algo}_profiles.png)", "",
           "Fraction of (seed, task) runs whose normalised final score exceeds τ; bands: 95% "
           "bootstrap intervals. A curve above another is better at every threshold.", ""]

    drawn = plot_counts(out / f"{algo}_sample_counts.png", algo, tasks, order, cells)
    md += ["### Sample counts (thesis figures 3.1 and 3.14)", ""]
    if drawn:
        md += [f"![{algo} sample counts]({algo}_sample_counts.png)", "",
               "How often each transition in the buffer when the counters were taken (the "
               "run's end, or where it was stopped: the table's step) was drawn, against "
               "when it was inserted (binned mean over seeds, band as in the learning "
               "curves). Uniform "
               "replay draws old transitions more (figure 3.1); CUER gives every transition "
               "the same quota, so old ones level off at it (figure 3.14) and the newest have "
               "used only part of theirs.", "",
               "Use counts of the older half of each buffer (mean over seeds):", "",
               "| task | sampler | at env step | seeds | mean uses | CV | Gini |",
               "|---|---|---|---|---|---|---|"]
        for t in drawn:
            for n in order:
                ctr = cells[(t, n)].counters
                if ctr is not None:
                    m, cv, g = count_fairness(ctr["use_count"], ctr["insert_step"], ctr["size"])
                    md.append(f"| {t} | {n} | {counters_step(cells[(t, n)])} | "
                              f"{len(ctr['use_count'])} | {m:.1f} | {cv:.3f} | {g:.3f} |")
        md.append("")
    else:
        md += ["(No `replay_counters.npz` in these runs: a run writes it when it finishes "
               "or is stopped (`--until` leaves it out where it was taken later).)", ""]

    keys = plot_diagnostics(out / f"{algo}_replay_diagnostics.png", algo, tasks, order, cells)
    md += ["### Replay diagnostics over training", ""]
    if keys:
        md += [f"![{algo} replay diagnostics]({algo}_replay_diagnostics.png)", "",
               "Logged in every metrics row: mean age (transitions since insertion) of the "
               "transitions sampled in that chunk"
               + ("; the coefficient of variation and Gini of the use counts of transitions "
                  "already overwritten (their completed lifetimes)"
                  if any(DIAGNOSTICS[k][1] for k in keys) else "") + ".", ""]
    if not any(DIAGNOSTICS[k][1] for k in keys):
        md += ["No lifetime fairness (CV/Gini) over training: no transition was overwritten "
               "in these runs (the buffer never filled); the sample-count table above gives "
               "the fairness of the final counts instead.", ""]
    return md


def efficiency_lines(tasks: Sequence[str], order: Sequence[str], cells: dict,
                     scores: dict[str, np.ndarray], aucs: dict[str, np.ndarray], reps: int,
                     seed: int) -> list[str]:
    """The sample-efficiency table: area under the curve (``aucs`` label -> [S, tasks]; IQM
    over seeds with its bootstrap interval) and env steps to a threshold per task and
    sampler."""
    per_task = {t: interval_estimates({n: aucs[n][:, [k]] for n in order}, reps, seed)
                for k, t in enumerate(tasks)}
    # A level every sampler reaches on average by the end: the lowest sampler mean final score.
    thresholds = {t: float(min(scores[n][:, k].mean() for n in order))
                  for k, t in enumerate(tasks)}
    md = ["### Sample efficiency", "",
          "Area under the curve: a seed's evaluation returns averaged over the training span "
          "(trapezoids between evaluations), IQM over seeds with its 95% stratified-bootstrap "
          "interval. Steps to threshold: the first evaluation after the warm-up (before it every "
          "sampler's policy is the same untrained one) at which a seed's return reaches "
          "the task's threshold, the lowest sampler mean final score ("
          + ", ".join(f"{t}: {thresholds[t]:.1f}" for t in tasks)
          + "); median over the seeds that reach it, and how many do.", "",
          "| sampler | " + " | ".join(f"{t} AUC IQM | {t} steps to threshold" for t in tasks)
          + " |", "|---|" + "---|---|" * len(tasks)]
    for n in order:
        row = [n]
        for t in tasks:
            p, ci = per_task[t]
            row.append(fmt(p[n][0], ci[n][0, 0], ci[n][1, 0], 1))
            run = cells[(t, n)]
            hit = steps_to_threshold(run.returns, run.eval_steps, thresholds[t],
                                     int(run.settings.get("warmup_steps") or 0))
            reached = hit[~np.isnan(hit)]
            row.append((f"{round(float(np.median(reached)) / 1000, 1):g}k " if reached.size
                        else "never ")
                       + f"({reached.size}/{hit.size})")
        md.append("| " + " | ".join(row) + " |")
    return [*md, ""]


def improvement_cell(point: float, ci: np.ndarray, one_seed: bool) -> str:
    """A P(cuer > X) table cell: the point and its interval, or where a side has one seed
    the point alone (that seed's comparison; a bootstrap over one seed gives no interval)."""
    return f"{point:.2f} (one seed)" if one_seed else fmt(point, ci[0], ci[1])


def verdict(other: str, low: float, high: float, one_seed: bool = False) -> str:
    """What a 95% interval of P(cuer > ``other``) says: ahead of, behind or level with;
    nothing where a side has one seed (its bootstrap interval is a point, not a spread)."""
    if one_seed:
        return f"one seed: no verdict on {other}"
    if low > 0.5:
        return f"ahead of {other}"
    if high < 0.5:
        return f"behind {other}"
    return f"level with {other}"


def per_task_lines(tasks: Sequence[str], order: Sequence[str], cells: dict,
                   scores: dict[str, np.ndarray], aucs: dict[str, np.ndarray], reps: int,
                   seed: int) -> list[str]:
    """Per task: the thesis's claim (``paper.thesis_says`` of the runs' configs, where they
    carry one) beside P(cuer > X) of the final scores and of the areas under the curve, with
    95% stratified-bootstrap intervals, and what those intervals say."""
    others = [n for n in order if n != REFERENCE]
    if REFERENCE not in order or not others:
        return []
    claims = {t: next((cells[(t, n)].thesis_says for n in order if cells[(t, n)].thesis_says),
                      "") for t in tasks}
    with_claims = any(claims.values())
    head = ["task", *(["the thesis says"] if with_claims else []),
            *(f"P({REFERENCE} > {x}), final" for x in others),
            *(f"P({REFERENCE} > {x}), AUC" for x in others), "we measured"]
    md = ["### Per task: " + ("the thesis says / we measured" if with_claims
                              else f"{REFERENCE} against each other sampler"), "",
          f"P({REFERENCE} > X) on one task: the probability that a random seed of "
          f"{REFERENCE} scores higher than a random seed of X (ties count half), of the final "
          "scores and of the areas under the curve (sample efficiency), with 95% "
          "stratified-bootstrap intervals; 'ahead' / 'behind' where the interval lies above "
          "/ below 0.5, 'level' where it holds 0.5.", "",
          "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for k, t in enumerate(tasks):
        row, said = [t, *([claims[t] or "-"] if with_claims else [])], []
        for what, values in (("final", scores), ("AUC", aucs)):
            point, ci = improvement({n: values[n][:, [k]] for n in order}, REFERENCE, reps,
                                    seed)
            parts = []
            for x in others:
                key = f"{REFERENCE},{x}"
                one = min(values[REFERENCE].shape[0], values[x].shape[0]) < 2
                row.append(improvement_cell(point[key], ci[key], one))
                parts.append(verdict(x, ci[key][0], ci[key][1], one))
            said.append(f"{what}: {', '.join(parts)}")
        md.append("| " + " | ".join([*row, "; ".join(said)]) + " |")
    return [*md, ""]


def settings_line(runs: Sequence[Run]) -> str:
    """The SETTINGS values every run shares, then those that differ (with their values)."""
    def show(v: Any) -> str:
        return "default" if v is None else str(list(v)) if isinstance(v, (list, tuple)) else str(v)

    same, differ = [], []
    for key in SETTINGS:
        values = list(dict.fromkeys(show(r.settings.get(key)) for r in runs))
        (same if len(values) == 1 else differ).append(f"`{key}` {' / '.join(values)}")
    line = "Settings of every run: " + (", ".join(same) or "none in common") + "."
    return line + (f" Differing between runs: {'; '.join(differ)}." if differ else "")


def build_report(runs: list[Run], out: Path, reps: int = 2000, seed: int = 0, last: int = 1,
                 until: int | Mapping[str | None, int] | None = None) -> Path:
    """Write ``out/report.md``, ``out/final_scores.csv`` and the PNGs; returns report.md.
    ``until``: every run cut at that env step, or {task or None: steps} (:func:`cut_runs`)."""
    if isinstance(until, int):
        until = {None: until}
    if until:
        runs = cut_runs(runs, until)
    names = labels(runs)
    out.mkdir(parents=True, exist_ok=True)
    md = ["# cuer_jax report", "",
          "Produced by `python -m cuer_jax.report` from the run directories below.", "",
          "| algo | task | sampler | buffer | seeds | env steps | finished | run directory |",
          "|---|---|---|---|---|---|---|---|"]
    for r, n in sorted(zip(runs, names, strict=True), key=lambda x: (x[0].algo, x[0].task,
                                                                      sort_key(x[1]))):
        md.append(f"| {r.algo} | {r.task} | {n} | {human(r.capacity)} | {r.returns.shape[0]} "
                  f"| {int(r.eval_steps[-1])} / {r.total_steps} | {'yes' if r.finished else 'no'}"
                  f" | `{r.path}` |")
    md += [settings_line(runs), ""]
    if until:
        where = [f"{task}'s at {steps}" for task, steps in sorted(
            ((t, v) for t, v in until.items() if t is not None))]
        if None in until:
            where.append(f"{'every other' if where else 'every'} run at {until[None]}")
        md += [f"Runs cut (`--until`): {', '.join(where)} (env steps); a cut run keeps its "
               "evaluations and metrics rows up to that step, and replay counters taken after "
               "it are left out.", ""]
    csv_rows: list[list] = []
    for algo in sorted({r.algo for r in runs}):
        picked = [(r, n) for r, n in zip(runs, names, strict=True) if r.algo == algo]
        md += algo_section(out, algo, [r for r, _ in picked], [n for _, n in picked], reps,
                           seed, last, csv_rows)
    with open(out / "final_scores.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["algo", "task", "sampler", "seed", "final_score", "run_dir"])
        writer.writerows(csv_rows)
    path = out / "report.md"
    path.write_text("\n".join(md) + "\n")
    return path


def main(argv: list[str] | None = None,
         load: Callable[[Path], list[Run]] = load_runs) -> int:
    """The CLI (exit codes in the module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m cuer_jax.report", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dirs", nargs="*", help="run directories or experiment directories")
    parser.add_argument("--out", default="report", help="report directory (default: report)")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap resamples")
    parser.add_argument("--seed", type=int, default=0, help="bootstrap random seed")
    parser.add_argument("--last", type=int, default=1,
                        help="evaluations averaged into a seed's final score (default 1)")
    parser.add_argument("--until", action="append", default=[], metavar="[TASK=]STEPS",
                        help="cut every run (or TASK's runs: Ant-v4=250000; repeatable) at "
                             "this env step, e.g. to compare runs of different lengths at a "
                             "common budget")
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in argv):
        print_stdout(parser.format_help())
        return 0
    args = parser.parse_args(argv)
    if args.reps < 1 or args.last < 1:
        bad = "--reps" if args.reps < 1 else "--last"
        print(f"report error: {bad} must be >= 1, got {getattr(args, bad[2:])}",
              file=sys.stderr)
        return 2
    try:
        until = parse_until(args.until)
    except ReportError as err:
        print(f"report error: {err}", file=sys.stderr)
        return 2
    if not 0 <= args.seed < 2**32:  # NumPy's legacy seeding, which rliable draws from
        print(f"report error: --seed must be in [0, {2**32 - 1}], got {args.seed}",
              file=sys.stderr)
        return 2
    try:
        from rliable import library  # noqa: F401
    except (ImportError, TypeError) as err:  # TypeError: arch 7 under pandas 3
        print(f"report error: rliable cannot be imported ({type(err).__name__}: {err}): "
              "pip install -e '.[report]' (rliable 1.2, arch<8, pandas<3)", file=sys.stderr)
        return 2
    out = Path(args.out)
    # Before any run is read: a report that cannot be written is refused at once.
    problem = unwritable(out)
    if problem:
        print(f"report error: cannot write the report directory {out} ({problem}): pass --out "
              "a writable directory", file=sys.stderr)
        return 2
    created = not out.exists()
    try:
        runs = [run for d in run_dirs(args.run_dirs) for run in load(d)]
        path = build_report(runs, out, args.reps, args.seed, args.last, until)
    except ConfigError as err:
        print(f"report error: {err}", file=sys.stderr)
        if created:  # leave no report directory behind (build_report may have made it)
            shutil.rmtree(out, ignore_errors=True)
        return 2
    print(f"report written to {path}")
    return 0


if __name__ == "__main__":
    exit_with(main)
