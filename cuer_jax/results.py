"""The statistics and labels that a run's own summary and the reports share, and reading a
run's metrics back (``load_metrics``, every ``metrics_seed{i}.jsonl`` whichever process of a
multi-process run wrote it; it and ``sampler_label`` live in :mod:`cuer_jax.run_dir`)."""

from __future__ import annotations

import math
import warnings

import numpy as np

from cuer_jax.run_dir import load_metrics as load_metrics
from cuer_jax.run_dir import sampler_label as sampler_label

# Host-side timings: they differ between any two runs, so comparisons skip them.
TIMING_KEYS = ("wall_seconds", "env_steps_per_s", "grad_steps_per_s", "host/env_seconds",
               "host/device_seconds", "host/eval_seconds")


def without_timings(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k not in TIMING_KEYS} for row in rows]


# Below this many seeds a figure's band is the seeds' min..max: a Student-t interval over 2-4
# seeds is wider than the data (t = 12.7 for 2 seeds, 4.3 for 3) and leaves the range a return
# can take.
MIN_SEEDS_FOR_INTERVAL = 5


def seed_band(values: np.ndarray, axis: int = 0
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """The mean over ``axis`` (the seeds) and the band a figure draws around it, with its
    name: the 95% Student-t interval (``"95% t-interval"``) from ``MIN_SEEDS_FOR_INTERVAL``
    seeds on, the seeds' min..max (``"min..max"``) below that, none for one seed (``""``,
    low = high = mean). NaNs (a missing evaluation) are left out."""
    n = values.shape[axis]
    with warnings.catch_warnings():  # a point no seed has stays NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        mean, half = confidence_interval(values, axis=axis)
        if n >= MIN_SEEDS_FOR_INTERVAL:
            return mean, mean - half, mean + half, "95% t-interval"
        if n > 1:
            return mean, np.nanmin(values, axis=axis), np.nanmax(values, axis=axis), "min..max"
    return mean, mean, mean, ""


def confidence_interval(values: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Mean and half-width of the 95% Student-t interval over ``axis`` (0 for one seed)."""
    # scipy.special's t quantile is scipy.stats.t.ppf's, and imports in a quarter of the time
    # (every run's summary needs it).
    from scipy import special

    n = values.shape[axis]
    mean = np.nanmean(values, axis=axis)
    if n < 2:
        return mean, np.zeros_like(mean)
    sem = np.nanstd(values, axis=axis, ddof=1) / math.sqrt(n)
    return mean, sem * special.stdtrit(n - 1, 0.975)
