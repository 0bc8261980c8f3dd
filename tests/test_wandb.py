"""The Weights & Biases logger (``wandb=true``) in W&B's offline mode: no account, no network.

The run's offline files are read back (the ``.wandb`` transaction log of each W&B run) and
must hold, per seed, the metrics rows' scalars at their env steps and the resolved config,
also across a resume that recomputes chunks the W&B runs already hold.
"""

from __future__ import annotations

import json
import math
import shutil
import struct
import sys
from pathlib import Path

import pytest
from test_experiment import TINY  # the same programs: one worker compiles them once

from cuer_jax import config as C
from cuer_jax import train

BLOCK = 32 * 1024


def wandb_records(path: Path) -> list:
    """The protobuf records of a ``.wandb`` file. It is a LevelDB-style log: a 7-byte file
    header (``:W&B``, magic, version), then 32 KiB blocks of chunks, each with a 7-byte
    header (CRC-32C, length, type: 1 whole record, 2/3/4 first/middle/last part)."""
    from wandb.proto import wandb_internal_pb2

    data = path.read_bytes()
    assert data[:4] == b":W&B", path
    records, parts, pos = [], b"", 7
    while pos + 7 <= len(data):
        if BLOCK - pos % BLOCK < 7:  # a block's tail too short for a header is padding
            pos += BLOCK - pos % BLOCK
            continue
        _, length, kind = struct.unpack("<IHB", data[pos:pos + 7])
        if kind == 0:  # zero padding up to the block's end
            pos += BLOCK - pos % BLOCK
            continue
        parts += data[pos + 7:pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):
            record = wandb_internal_pb2.Record()
            record.ParseFromString(parts)
            records.append(record)
            parts = b""
    return records


def run_id(run_dir: Path, seed: int) -> str:
    """The id of the W&B run that logs ``seed`` now."""
    return json.loads((run_dir / "wandb" / f"seed{seed}.json").read_text())["id"]


def wandb_runs(run_dir: Path, seed: int, wandb_id: str | None = None
               ) -> tuple[list, dict[int, dict[str, float]]]:
    """The run records of the offline W&B run of ``seed`` (by default the one that logs it
    now), one per start or resume in order, and its history: env step -> logged scalars (a
    step logged twice fails)."""
    wandb_id = wandb_id or run_id(run_dir, seed)
    files = sorted((run_dir / "wandb").glob(f"offline-run-*-{wandb_id}*/run-{wandb_id}.wandb"))
    runs, history = [], {}
    for path in files:
        for record in wandb_records(path):
            kind = record.WhichOneof("record_type")
            if kind == "run":
                runs.append(record.run)
            elif kind == "history":
                step = record.history.step.num
                assert step not in history, f"seed {seed}: step {step} logged twice"
                items = {"/".join(i.nested_key) or i.key: json.loads(i.value_json)
                         for i in record.history.item}
                history[step] = {k: v for k, v in items.items() if not k.startswith("_")}
    return runs, history


def metrics_rows(run_dir: Path, seed: int) -> list[dict]:
    path = run_dir / f"metrics_seed{seed}.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()]


def scalars(row: dict) -> dict[str, float]:
    """What TensorBoard gets of a metrics row: its finite float fields."""
    return {k: v for k, v in row.items() if isinstance(v, float) and math.isfinite(v)}


@pytest.fixture
def offline_wandb(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """W&B offline and silent, its settings and caches in ``tmp_path``."""
    wandb = pytest.importorskip("wandb")
    home = tmp_path / "wandb_home"
    for key, value in {"WANDB_MODE": "offline", "WANDB_SILENT": "true",
                       "WANDB_ERROR_REPORTING": "false", "WANDB_CONFIG_DIR": str(home),
                       "WANDB_CACHE_DIR": str(home), "WANDB_DATA_DIR": str(home),
                       "WANDB_ARTIFACT_DIR": str(home),
                       # the run directory wins over WANDB_DIR
                       "WANDB_DIR": str(tmp_path / "not_here")}.items():
        monkeypatch.setenv(key, value)
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    yield wandb
    wandb.teardown()


@pytest.mark.xdist_group("smoke_programs")
def test_offline_runs_hold_the_metrics_and_the_config(tmp_path: Path, offline_wandb) -> None:
    config = C.load([*TINY, "wandb=true", "wandb_tags=[smoke]", f"run_root={tmp_path}",
                     "run_name=cell"])
    assert config.wandb_mode == "offline"  # the default
    run_dir = train.train(config)
    assert not (tmp_path / "not_here").exists()
    first = [metrics_rows(run_dir, seed) for seed in (0, 1)]
    expected_config = json.loads(json.dumps(C.as_dict(config)))
    for seed in (0, 1):
        runs, history = wandb_runs(run_dir, seed)
        assert len(runs) == 1
        run = runs[0]
        assert (run.display_name, run.run_group, run.job_type, list(run.tags)) == (
            f"cell/seed{seed}", "cell", "train", ["smoke"])
        logged = {i.key: json.loads(i.value_json) for i in run.config.update}
        assert {k: logged[k] for k in expected_config} == expected_config
        assert logged["seed_index"] == seed and logged["run_dir"] == str(run_dir.resolve())
        # The same names and values as the metrics rows (and TensorBoard), at env_steps.
        assert [r["env_steps"] for r in first[seed]] == [500, 1000]
        assert history == {r["env_steps"]: scalars(r) for r in first[seed]}
        assert "critic_loss" in history[1000] and "eval_return_mean" in history[1000]

    # A run killed after its last chunk's rows but before that chunk's checkpoint: the resume
    # recomputes env step 1000 from the checkpoint at 500 and goes on to 1500. The W&B runs
    # continue (same ids) and get step 1500 only: they hold 500 and 1000 already.
    shutil.rmtree(run_dir / "checkpoints" / "1000")
    (run_dir / "summary.txt").unlink()
    train.resume(run_dir, ["total_steps=1500"])
    for seed in (0, 1):
        runs, history = wandb_runs(run_dir, seed)
        assert len(runs) == 2 and runs[0].run_id == runs[1].run_id
        assert {i.key: json.loads(i.value_json) for i in runs[1].config.update}[
            "total_steps"] == 1500
        final = metrics_rows(run_dir, seed)
        assert [r["env_steps"] for r in final] == [500, 1000, 1500]
        assert history == {500: scalars(first[seed][0]), 1000: scalars(first[seed][1]),
                           1500: scalars(final[2])}


def test_wandb_without_the_package_is_one_config_error(tmp_path: Path, monkeypatch,
                                                      capsys) -> None:
    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb fails, find_spec is None
    with pytest.raises(C.ConfigError, match=r"pip install -e '\.\[wandb\]'"):
        C.load(["wandb=true"])
    C.load(["wandb=false"])  # the default needs nothing
    # The CLI: one line, exit code 2, before any run directory is made.
    assert train.main(["wandb=true", f"run_root={tmp_path / 'runs'}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("config error: wandb=true needs the wandb package") and \
        err.count("\n") == 1
    assert not (tmp_path / "runs").exists()


def test_wandb_mode_is_checked() -> None:
    with pytest.raises(C.ConfigError, match="wandb_mode must be one of offline, online"):
        C.load(["wandb_mode=disabled"])


def test_a_resume_that_turns_wandb_on_or_moves_it_logs_the_rows_so_far(tmp_path: Path,
                                                                       offline_wandb) -> None:
    from cuer_jax.run_writer import _WandbRuns

    run_dir = tmp_path / "cell"
    run_dir.mkdir()
    rows = [{"env_steps": 500, "seed": 0, "critic_loss": 1.5, "train_episode_return": math.nan},
            {"env_steps": 1000, "seed": 0, "critic_loss": 0.5}]
    # A resume with wandb=true of a run that never logged to W&B: a new W&B run, which gets
    # the restored rows first.
    runs = _WandbRuns(C.load(["wandb=true"]), run_dir)
    runs.start(0, rows, resuming=True)
    runs.log(0, {"critic_loss": 9.0}, 1000)  # held already: not logged again
    runs.log(0, {"critic_loss": 0.25}, 1500)
    runs.finish(failed=False)
    first_id = run_id(run_dir, 0)
    assert wandb_runs(run_dir, 0)[1] == {500: {"critic_loss": 1.5}, 1000: {"critic_loss": 0.5},
                                         1500: {"critic_loss": 0.25}}
    # Another project on resume: a new W&B run there, with the whole history; the first one
    # is left as it was.
    rows.append({"env_steps": 1500, "seed": 0, "critic_loss": 0.25})
    moved = _WandbRuns(C.load(["wandb=true", "wandb_project=elsewhere"]), run_dir)
    moved.start(0, rows, resuming=True)
    moved.finish(failed=True)
    assert run_id(run_dir, 0) != first_id
    (run,), history = wandb_runs(run_dir, 0)
    assert run.project == "elsewhere" and sorted(history) == [500, 1000, 1500]
    (path,) = (run_dir / "wandb").glob(f"offline-run-*-{run_id(run_dir, 0)}/*.wandb")
    exits = [r.exit.exit_code for r in wandb_records(path) if r.WhichOneof("record_type") == "exit"]
    assert exits == [1]  # finished as failed
    assert sorted(wandb_runs(run_dir, 0, first_id)[1]) == [500, 1000, 1500]


def test_wandb_that_cannot_start_is_one_config_error_and_leaves_no_run_directory(
        tmp_path: Path, offline_wandb, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture) -> None:
    """wandb.init refusing (no login, no server: W&B's CommError) stops a new run before it
    trains, with one line and no run directory; the fix it names is a rerun (a resumed run's:
    its resume= command)."""
    from cuer_jax.run_writer import _WandbRuns

    def refuse(**_: object) -> None:
        raise offline_wandb.errors.CommError("Network error (ConnectionError)\nretrying")

    monkeypatch.setattr(offline_wandb, "init", refuse)
    why = ("W&B could not start the run of seed 0 (Network error (ConnectionError)): "
           "wandb_mode=online needs `wandb login` (or WANDB_API_KEY) and the W&B server; "
           "wandb_mode=offline logs to RUN_DIR/wandb only")
    assert train.main([*TINY, "wandb=true", "wandb_mode=online", f"run_root={tmp_path}",
                       "run_name=cell"]) == 2
    assert capsys.readouterr().err == f"config error: {why} (rerun with wandb_mode=offline)\n"
    assert not (tmp_path / "cell").exists()
    run_dir = tmp_path / "resumed"
    run_dir.mkdir()
    runs = _WandbRuns(C.load(["wandb=true", "wandb_mode=online"]), run_dir)
    with pytest.raises(C.ConfigError) as err:
        runs.start(0, [], resuming=True)
    assert str(err.value) == (f"{why} (python -m cuer_jax.train resume={run_dir} "
                              "wandb_mode=offline)")
