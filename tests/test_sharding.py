"""Seeds sharded over devices (faked CPU devices) and split over processes: same numbers."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cuer_jax import config as C
from cuer_jax import loop, sharding

ROOT = Path(__file__).resolve().parent.parent


def test_sharded_and_split_runs_equal_the_single_device_run(tmp_path: Path) -> None:
    """Where a seed runs does not change its numbers beyond float rounding, and not at all
    between programs that XLA compiles alike.

    Bit for bit: 4 seeds on one device == 2 + 2 seeds on one device (cuer_jax/__init__.py
    turns off the XLA:CPU fusions whose summation order depends on the number of seeds), and
    two processes x 2 devices == one process x 4 devices. Sharded (SPMD-partitioned) programs
    against the unpartitioned one: XLA's partitioned pipeline rewrites float expressions
    differently (e.g. Adam's (m / c1) / d as m / (c1 * d)), so those agree to rounding only.
    """
    out = tmp_path / "runs.npz"
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4",
           "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, str(ROOT / "tests" / "sharding_worker.py"), str(out)],
                          env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = np.load(out)
    keys = [k.removeprefix("d1/") for k in runs.files if k.startswith("d1/")]
    assert any(k.startswith("param") for k in keys) and any(k.endswith("/eval") for k in keys)
    for a, b in (("pairs", "d1"), ("halves", "d4")):
        for k in keys:
            np.testing.assert_array_equal(runs[f"{a}/{k}"], runs[f"{b}/{k}"],
                                          err_msg=f"{a} vs {b}: {k}")
    for variant in ("d2", "d4"):
        for k in keys:
            np.testing.assert_allclose(runs[f"{variant}/{k}"], runs[f"d1/{k}"], rtol=1e-2,
                                       atol=1e-3, err_msg=f"{variant} vs d1: {k}")
    # The seeds really are different runs (the comparisons above are not vacuous).
    assert not np.array_equal(runs["d1/param0"][0], runs["d1/param0"][1])


def test_devices_that_cannot_hold_the_seeds_are_refused() -> None:
    with pytest.raises(ValueError, match=r"seeds \(6\) do not divide over devices=4"):
        sharding.resolve_devices(4, 6, 8)
    with pytest.raises(ValueError, match="devices=8 but only 2 cpu device"):
        sharding.resolve_devices(8, 8, 2)
    with pytest.raises(ValueError, match=r"set seeds to a multiple of 4, or devices to one "
                                         r"of \[3, 2, 1\]"):
        sharding.resolve_devices(None, 6, 4)
    assert sharding.resolve_devices(None, 1, 8) == 1
    assert sharding.resolve_devices(None, 16, 8) == 8
    with pytest.raises(ValueError, match=r"seeds \(5\) do not divide over 2 processes"):
        sharding.process_seeds(5, 0, 2)
    assert sharding.process_seeds(8, 1, 2) == (4, 4)


def test_config_error_names_the_keys() -> None:
    cfg = C.load(["seeds=3", "devices=2"])
    with pytest.raises(C.ConfigError, match=r"devices=2 but only 1 cpu device\(s\) are visible.*"
                                            r"config keys seeds, devices"):
        loop.placement(cfg)
