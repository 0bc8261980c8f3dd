"""Seeds sharded over devices (faked CPU devices) and split over processes: same numbers."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cuer_jax import config as C
from cuer_jax import plan, results, sharding

ROOT = Path(__file__).resolve().parent.parent


# The three tests that train run on one pytest-xdist worker, in file order: the programs the
# sharding worker compiles for 4 seeds and for 2 seeds on one device are those of the CLI runs
# below, which then load them from the suite's compilation cache instead of compiling them
# again beside it.
trains_the_shared_config = pytest.mark.xdist_group("sharding_runs")


@trains_the_shared_config
def test_sharded_and_split_runs_equal_the_single_device_run(tmp_path: Path) -> None:
    """Where a seed runs does not change its numbers.

    Bit for bit: 4 seeds on one device == 2 devices x 2 seeds (cuer_jax.xla_flags turns off
    the XLA:CPU fusions whose summation order depends on the number of seeds), and two
    processes x 2 devices == one process x 4 devices. One seed per device is a batch of one,
    which XLA compiles differently: rounding-level agreement only. (2 + 2 seeds on one device
    == 4 seeds: the test of independent processes below.)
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
    for a, b in (("d2", "d1"), ("halves", "d4")):
        for k in keys:
            np.testing.assert_array_equal(runs[f"{a}/{k}"], runs[f"{b}/{k}"],
                                          err_msg=f"{a} vs {b}: {k}")
    for k in keys:
        np.testing.assert_allclose(runs[f"d4/{k}"], runs[f"d1/{k}"], rtol=1e-2, atol=1e-3,
                                   err_msg=f"d4 vs d1: {k}")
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
        plan.make(cfg)


@trains_the_shared_config
def test_two_coordinated_processes_write_one_run_equal_to_a_single_process(
        tmp_path: Path) -> None:
    """jax.distributed on CPU: 2 processes x 2 seeds into one run dir == 1 process x 4 seeds."""
    common = ["total_steps=1000", "warmup_steps=500", "log_every=250", "eval_every=500",
              "algo.hidden_sizes=[16,16]", "buffer_capacity=3000", "batch_size=32",
              "eval_episodes=2", "seeds=4", "progress=false", "tensorboard=false",
              f"run_root={tmp_path}"]
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)}
    env.pop("XLA_FLAGS", None)
    with socket.socket() as s:  # a free port for the coordinator
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    cmd = [sys.executable, "-m", "cuer_jax.train", *common]
    procs = [subprocess.Popen([*cmd, "run_name=multi", "distributed.num_processes=2",
                               f"distributed.process_id={p}",
                               f"distributed.coordinator_address=localhost:{port}"],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for p in (0, 1)]
    single = subprocess.run([*cmd, "run_name=single"], env=env, capture_output=True, text=True,
                            timeout=900)
    for proc in procs:
        _, err = proc.communicate(timeout=900)
        assert proc.returncode == 0, err[-2000:]
    assert single.returncode == 0, single.stderr[-2000:]
    multi, alone = results.load_metrics(tmp_path / "multi"), results.load_metrics(
        tmp_path / "single")
    assert sorted(multi) == sorted(alone) == [0, 1, 2, 3]
    for seed in alone:
        assert results.without_timings(multi[seed]) == results.without_timings(alone[seed])
        assert [row["seed"] for row in multi[seed]] == [seed] * len(multi[seed])
    run = tmp_path / "multi"
    assert (run / "config.yaml").exists()
    for p in (0, 1):  # each process keeps its own checkpoints and summary
        assert (run / "checkpoints" / f"process{p}" / "1000").is_dir()
        assert (run / f"summary_process{p}.txt").exists()


@trains_the_shared_config
def test_independent_processes_resume_into_the_run_of_one_process(tmp_path: Path) -> None:
    """Two independent processes (no coordinator) run 2 seeds each to 500 steps, then each is
    resumed to 1000 with its own process id: the metrics equal one process x 4 seeds run
    straight to 1000, bit for bit (timings aside)."""
    common = ["warmup_steps=250", "log_every=250", "eval_every=500",
              "algo.hidden_sizes=[16,16]", "buffer_capacity=3000", "batch_size=32",
              "eval_episodes=2", "seeds=4", "progress=false", "tensorboard=false",
              f"run_root={tmp_path}"]
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)}
    env.pop("XLA_FLAGS", None)
    train = [sys.executable, "-m", "cuer_jax.train"]

    def run_all(commands: list[list[str]]) -> list[str]:
        procs = [subprocess.Popen(c, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True) for c in commands]
        errs = []
        for proc in procs:
            _, err = proc.communicate(timeout=900)
            assert proc.returncode == 0, err[-2000:]
            errs.append(err)
        return errs

    run = tmp_path / "split"
    run_all([[*train, *common, "total_steps=500", "run_name=split",
              "distributed.num_processes=2", f"distributed.process_id={p}"] for p in (0, 1)]
            + [[*train, *common, "total_steps=1000", "run_name=single"]])
    for p in (0, 1):
        assert (run / "checkpoints" / f"process{p}" / "500").is_dir()
    errs = run_all([[*train, f"resume={run}", "total_steps=1000",
                     f"distributed.process_id={p}"] for p in (0, 1)])
    for err in errs:  # each continued its own checkpoint, not a fresh start
        assert "from env step 500" in err, err[-2000:]
    split, alone = results.load_metrics(run), results.load_metrics(tmp_path / "single")
    assert sorted(split) == sorted(alone) == [0, 1, 2, 3]
    for seed in alone:
        assert [r["env_steps"] for r in split[seed]] == [250, 500, 750, 1000]
        assert results.without_timings(split[seed]) == results.without_timings(alone[seed])


def test_multi_process_config_errors() -> None:
    with pytest.raises(C.ConfigError, match="set run_name"):
        C.load(["seeds=4", "distributed.num_processes=2"])
    with pytest.raises(C.ConfigError, match=r"seeds \(3\) do not divide over "
                                            r"distributed.num_processes \(2\)"):
        C.load(["seeds=3", "distributed.num_processes=2", "run_name=x"])
    with pytest.raises(C.ConfigError, match=r"distributed.process_id \(2\) must be in"):
        C.load(["seeds=4", "distributed.num_processes=2", "distributed.process_id=2",
                "run_name=x"])
