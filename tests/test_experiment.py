"""The experiment runner (cuer_jax/experiment.py): grids, cell status, skip/resume logic."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from cuer_jax import cells, train
from cuer_jax import config as C
from cuer_jax import experiment as X

# The smoke experiment's settings (configs/experiment/smoke.yaml; the notebook runs it) with a
# shorter budget: the same programs, so the runner test and the notebook, on one pytest-xdist
# worker, compile them once.
TINY = ["env=pointmass", "seeds=2", "total_steps=1000", "warmup_steps=500", "log_every=500",
        "eval_every=500", "eval_episodes=2", "algo.hidden_sizes=[16,16]", "batch_size=32",
        "buffer_capacity=4000", "progress=false", "tensorboard=false"]


def write_spec(path: Path, samplers: dict[str, list[str]], overrides: list[str] = TINY) -> Path:
    axes = {"task": {"pointmass": []}, "sampler": samplers}
    path.write_text(json.dumps({"name": "tiny", "overrides": overrides, "axes": axes}))
    return path


def test_every_shipped_experiment_parses_and_composes() -> None:
    names = X.available()
    assert {"paper_td3", "paper_sac", "paper_buffer_ablation", "pendulum_cpu"} <= set(names)
    sizes = {}
    for name in names:
        path = X.experiment_file(name)
        spec = X.parse_spec(path.read_text(), str(path))
        cells = X.grid(spec)
        sizes[name] = len(cells)
        by_name = {c.name: c for c in cells}
        labels = [list(axis) for axis in spec.axes.values()]
        for i in range(max(map(len, labels))):  # every label of every axis, in some cell
            cell = by_name["__".join(axis[i % len(axis)] for axis in labels)]
            X.cell_config(Path("/tmp/unused"), spec, cell)  # a valid train config
    assert sizes["paper_td3"] == sizes["paper_sac"] == 6 * 4  # six tasks x four samplers
    assert sizes["paper_buffer_ablation"] == 6 * 3
    spec = X.parse_spec(X.experiment_file("paper_buffer_ablation").read_text(), "x")
    cfg = X.cell_config(Path("r"), spec, X.grid(spec)[1])
    assert (cfg.env.name, cfg.sampler.name, cfg.buffer_capacity) == ("Ant-v4", "uniform", 250_000)
    assert cfg.run_root == "r/paper_buffer_ablation" and cfg.run_name == "ant_v4__uniform_250k"


def test_grid_is_the_product_in_file_order_with_extra_overrides_last() -> None:
    spec = X.ExperimentSpec(name="g", overrides=["seeds=3"],
                            axes={"a": {"x": ["algo=td3"], "y": ["algo=sac"]},
                                  "b": {"u": ["sampler=uniform"], "c": ["sampler=cuer"]}})
    cells = X.grid(spec, ["seeds=5"])
    assert [c.name for c in cells] == ["x__u", "x__c", "y__u", "y__c"]
    assert cells[1].overrides == ("seeds=3", "algo=td3", "sampler=cuer", "seeds=5")
    assert [c.name for c in X.select(cells, "y__*,x__c")] == ["x__c", "y__u", "y__c"]
    with pytest.raises(C.ConfigError, match="matches no cell"):
        X.select(cells, "z*")


def test_bad_experiments_give_one_clear_message(tmp_path: Path, capsys) -> None:
    with pytest.raises(C.ConfigError, match="unknown experiment 'nope'.*paper_td3"):
        X.experiment_file("nope")
    with pytest.raises(C.ConfigError, match="axes"):
        X.parse_spec("name: x\naxes: {}\n", "x.yaml")
    with pytest.raises(C.ConfigError, match="x.yaml"):
        X.parse_spec("name: x\naxes: {a: {b: [1]}}\nbogus: 1\n", "x.yaml")
    assert X.main(["experiment=nope"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("config error: unknown experiment") and "Traceback" not in err
    assert X.main(["seeds=2"]) == 2
    assert "experiment=NAME is required" in capsys.readouterr().err
    spec = write_spec(tmp_path / "bad.yaml", {"u": ["sampler=nonsense"]})
    assert X.main([f"experiment={spec}"]) == 2
    assert "cell pointmass__u" in capsys.readouterr().err


def test_status_of_a_cell() -> None:
    cfg = C.load([*TINY])  # seeds=2, total_steps=1000
    longer = C.load([*TINY, "total_steps=1500"])
    done = cells.RunRecord(cfg, True, {0: 1000, 1: 1000}, True)
    assert cells.status(None, cfg) == "missing"
    assert cells.status(cells.RunRecord(None, False, {}, False), cfg) == "missing"
    assert cells.status(done, cfg) == "complete"
    assert cells.status(done, longer) == "extend"
    assert cells.status(done._replace(finished=False), cfg) == "incomplete"  # no summary
    assert cells.status(done._replace(last_steps={0: 1000, 1: 500}), cfg) == "incomplete"
    assert cells.status(done._replace(last_steps={0: 1000}), cfg) == "incomplete"  # a seed missing
    assert cells.resume_overrides(cfg, longer) == ["total_steps=1500"]
    assert cells.resume_overrides(cfg, C.load([*TINY, "progress=true"])) == ["progress=true"]


@pytest.mark.xdist_group("smoke_programs")
def test_runner_skips_complete_cells_resumes_and_extends(tmp_path: Path, monkeypatch,
                                                         capsys) -> None:
    spec = write_spec(tmp_path / "tiny.yaml", {"uniform": ["sampler=uniform"],
                                               "cuer": ["sampler=cuer"]})
    root = tmp_path / "runs"
    args = [f"experiment={spec}", f"run_root={root}"]
    assert X.main([*args, "only=*cuer"]) == 0  # trains one cell for real
    uniform, cuer = root / "tiny" / "pointmass__uniform", root / "tiny" / "pointmass__cuer"
    assert (cuer / "summary.txt").is_file() and (cuer / "replay_counters.npz").is_file()
    assert not uniform.exists()
    # The final per-slot counters (run_writer.write_replay_counters): 500 learning steps x B = 32
    # draws per seed, 1000 transitions written in order into a 4000-slot buffer.
    counters = np.load(cuer / "replay_counters.npz")
    assert counters["use_count"].shape == counters["insert_step"].shape == (2, 4000)
    np.testing.assert_array_equal(counters["use_count"].sum(axis=1), [500 * 32, 500 * 32])
    np.testing.assert_array_equal(counters["insert_step"][:, :1000], np.tile(np.arange(1000),
                                                                             (2, 1)))
    assert (counters["insert_step"][:, 1000:] == -1).all()
    np.testing.assert_array_equal(counters["size"], [1000, 1000])
    np.testing.assert_array_equal(counters["seed"], [0, 1])

    # The next call trains only the missing cell and skips the complete one.
    calls: list[str] = []
    real_resume = train.resume
    monkeypatch.setattr(train, "train", lambda cfg: calls.append(f"train {cfg.run_name}"))
    monkeypatch.setattr(train, "resume", lambda d, o: calls.append(f"resume {d.name} {o}"))
    capsys.readouterr()
    assert X.main(args) == 0
    assert calls == ["train pointmass__uniform"]
    assert re.search(r"pointmass__cuer +complete \(skipped\)", capsys.readouterr().out)

    # A cell without its summary is resumed; asking for more steps extends (non-PER) runs.
    calls.clear()
    (cuer / "summary.txt").unlink()
    assert X.main([*args, "only=*cuer"]) == 0
    assert calls == ["resume pointmass__cuer []"]
    calls.clear()
    (cuer / "summary.txt").write_text("done\n")
    assert X.main([*args, "total_steps=1500", "only=*cuer"]) == 0
    assert calls == ["resume pointmass__cuer ['total_steps=1500']"]

    # For real: the resumed cell continues from its checkpoint to the new budget.
    monkeypatch.setattr(train, "resume", real_resume)
    assert X.main([*args, "total_steps=1500", "only=*cuer"]) == 0
    text = (cuer / "metrics_seed1.jsonl").read_text()
    rows = [json.loads(line) for line in text.splitlines()]
    assert [r["env_steps"] for r in rows] == [500, 1000, 1500]
    assert cells.status(cells.read_run(cuer), C.load([*TINY, "total_steps=1500"])) == "complete"

    # A run directory with another config is not reused or overwritten: that cell fails.
    assert X.main([*args, "total_steps=1500", "batch_size=8", "only=*cuer"]) == 3
    err = capsys.readouterr().err
    assert "holds a run with another config (batch_size (32 -> 8))" in err
    assert (cuer / "summary.txt").is_file()


def test_runner_moves_aside_what_it_cannot_resume(tmp_path: Path, monkeypatch) -> None:
    """A directory without config.yaml is renamed, never deleted, and the cell starts again;
    an incomplete Gymnasium run is resumed like a jitted one (its checkpoints hold the host
    envs' state)."""
    spec = write_spec(tmp_path / "tiny.yaml", {"gym": ["env=pendulum_v1"], "jax": []})
    root = tmp_path / "runs"
    gym_dir, jax_dir = root / "tiny" / "pointmass__gym", root / "tiny" / "pointmass__jax"
    gym_dir.mkdir(parents=True)
    gym_cfg = C.load([*TINY, "env=pendulum_v1"])
    (gym_dir / "config.yaml").write_text(C.to_yaml(gym_cfg))
    (gym_dir / "metrics_seed0.jsonl").write_text('{"env_steps": 500}\n')
    jax_dir.mkdir()
    (jax_dir / "stray.txt").write_text("x")
    started: list[str] = []
    resumed: list[tuple[Path, list[str]]] = []
    monkeypatch.setattr(train, "train", lambda cfg: started.append(cfg.run_name))
    monkeypatch.setattr(train, "resume", lambda run, over: resumed.append((run, over)))
    assert X.main([f"experiment={spec}", f"run_root={root}"]) == 0
    assert started == ["pointmass__jax"] and resumed == [(gym_dir, [])]
    names = sorted(p.name for p in (root / "tiny").iterdir())
    assert names[0] == "pointmass__gym" and names[1].startswith("pointmass__jax.empty-")
    assert (root / "tiny" / names[1] / "stray.txt").is_file()


@pytest.mark.parametrize("args,message", [
    (["run_root={blocker}/runs"], "cannot write the experiment's directory {blocker}/runs/tiny "
                                  "(Not a directory): set run_root to a writable directory"),
    (["run_root={blocker}"], "cannot write the experiment's directory {blocker}/tiny (Not a "
                             "directory)"),
    (["run_root="], "run_root= is empty: give it a value"),
    (["only="], "only= is empty: give it a value"),
    (["dry_run=maybe"], "dry_run must be true or false, got 'maybe'"),
    (["only=*uniform", "only=*cuer"], "only= is given twice ('*uniform', '*cuer'): give it once"),
])
def test_the_runner_refuses_bad_own_keys_before_writing(tmp_path: Path, capsys, monkeypatch,
                                                       args: list[str], message: str) -> None:
    """An unwritable or impossible run_root, and own keys that would be ignored (empty,
    given twice, a flag that is not one): one line, exit 2, nothing made."""
    monkeypatch.chdir(tmp_path)
    spec = write_spec(tmp_path / "tiny.yaml", {"uniform": ["sampler=uniform"]})
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    before = sorted(tmp_path.rglob("*"))
    args = [a.format(blocker=blocker) for a in args]
    assert X.main([f"experiment={spec}", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"config error: {message.format(blocker=blocker)}")
    assert err.count("\n") == 1 and sorted(tmp_path.rglob("*")) == before


def test_help_survives_a_reader_that_stops_early(monkeypatch, capsys) -> None:
    """``--help | head``: each command's help into a pipe whose reader is gone is no
    BrokenPipeError (exit 0), and the command's exit flushes nothing into it again."""
    import os
    import sys

    from cuer_jax import cli
    from cuer_jax import report as R

    for main in (train.main, X.main, R.main):
        read, write = os.pipe()
        os.close(read)  # the reader stopped (head exited)
        pipe = open(write, "w")  # noqa: SIM115
        monkeypatch.setattr(sys, "stdout", pipe)
        with pytest.raises(SystemExit) as stop:
            cli.exit_with(lambda main=main: main(["--help"]))
        assert stop.value.code == 0
        pipe.close()  # what is left goes to /dev/null, not into the closed pipe
    assert "Traceback" not in capsys.readouterr().err
