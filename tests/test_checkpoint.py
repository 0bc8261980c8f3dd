"""Checkpoint/resume and failure handling, end to end on real training subprocesses (CPU).

One small SAC + PER run (2 vmapped seeds, a checkpoint every 250-step chunk) is the reference;
runs killed with SIGKILL, stopped with SIGINT or interrupted mid-write are resumed and must
end bit-identical to it: every leaf of the final state and every metrics row (wall-clock
fields aside). The subprocesses share the suite's persistent XLA compilation cache
(tests/conftest.py), so a resume does not recompile what the killed run had compiled.
"""

from __future__ import annotations

import json
import logging
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from test_run_writer import row_scalars, visible_scalars  # the event files' own reader

from cuer_jax import checkpoint as ck
from cuer_jax import config as C
from cuer_jax import loop
from cuer_jax import train as T
from cuer_jax.results import TIMING_KEYS
from cuer_jax.stop_signals import REPEAT_WINDOW_S, RequestTally

ROOT = Path(__file__).resolve().parent.parent

# 3000 env steps in 12 chunks of 250, a checkpoint after each, 2 seeds; SAC (temperature and
# its optimiser) with PER (float sum-tree, running max priority, beta schedule).
ARGS = ["algo=sac", "sampler=per", "total_steps=3000", "warmup_steps=500", "log_every=250",
        "eval_every=500", "checkpoint_every=250", "algo.hidden_sizes=[16,16]",
        "buffer_capacity=5000", "batch_size=32", "seeds=2", "eval_episodes=2", "progress=false",
        "tensorboard=false"]
# Hopper-v4 through the Gymnasium host loop: 400 env steps in 8 chunks of 50, a checkpoint
# after each, 2 seeds of one env; TD3 + CUER. Hopper's episodes end early (it falls), so the
# kills land inside and across episodes.
HOST_ARGS = ["env=hopper_v4", "total_steps=400", "warmup_steps=100", "log_every=50",
             "eval_every=200", "checkpoint_every=50", "algo.hidden_sizes=[16,16]",
             "buffer_capacity=1000", "batch_size=32", "seeds=2", "env.num_envs=1",
             "eval_episodes=1", "progress=false", "tensorboard=false"]
TIMING = TIMING_KEYS
FSIZE_LIMIT_KIB = 16  # above config.yaml and a metrics file, below a checkpoint's files


# The tests that read the reference run share one pytest-xdist worker, so it runs once.
uses_reference = pytest.mark.xdist_group("checkpoint_reference")


def cli(args: list[str], cwd: Path, shell_prefix: str = "") -> subprocess.Popen:
    """``python -m cuer_jax.train ARGS`` (after ``shell_prefix`` commands in bash, if any)."""
    command = [sys.executable, "-m", "cuer_jax.train", *args]
    if shell_prefix:
        command = ["bash", "-c", f'{shell_prefix}; exec "$0" "$@"', *command]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    return subprocess.Popen(command, cwd=cwd, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def finish(proc: subprocess.Popen, timeout: float = 600) -> tuple[int, str]:
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out + err


def rows(run: Path, seed: int = 0) -> list[dict]:
    path = run / f"metrics_seed{seed}.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def untimed(run: Path) -> list[list[dict]]:
    return [[{k: v for k, v in r.items() if k not in TIMING} for r in rows(run, s)]
            for s in range(2)]


def row_count(run: Path) -> int:
    path = run / "metrics_seed0.jsonl"
    return path.read_text().count("\n") if path.exists() else -1


def assert_same_run(run: Path, reference: Path, steps: int = 3000) -> None:
    """Bit-identical final state (every leaf) and metrics rows."""
    _, state, progress = ck.load_latest(run)
    _, ref_state, ref_progress = ck.load_latest(reference)
    assert progress.steps == ref_progress.steps == steps
    named, ref_named = ck.named_leaves(state), ck.named_leaves(ref_state)
    assert list(named) == list(ref_named)
    for name in named:
        np.testing.assert_array_equal(named[name], ref_named[name], err_msg=name)
        assert named[name].dtype == ref_named[name].dtype, name
    assert untimed(run) == untimed(reference)
    assert progress.eval_returns == ref_progress.eval_returns


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("reference")
    code, out = finish(cli([*ARGS, f"run_root={root}", "run_name=ref"], root))
    assert code == 0, out[-3000:]
    return root / "ref"


def kill_and_resume_chain(args: list[str], tmp_path: Path, targets: list[int],
                          rng: random.Random) -> Path:
    """Start ``args`` as run ``chain``, SIGKILL it once ``target`` metric rows are written
    (plus a random delay) for each target, resuming after each kill. Asserts the run
    completed after all kills but perhaps the last (the run may finish before it)."""
    run = tmp_path / "chain"
    kills, outputs = 0, []
    proc = cli([*args, f"run_root={tmp_path}", "run_name=chain"], tmp_path)
    for target in targets:
        while proc.poll() is None and row_count(run) < target:
            time.sleep(0.01)
        time.sleep(rng.uniform(0.0, 0.4))
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            kills += 1
        code, out = finish(proc)
        outputs.append(out)
        if code == 0:
            break
        assert code == -signal.SIGKILL, out[-3000:]
        proc = cli([f"resume={run}"], tmp_path)
    else:
        code, out = finish(proc)
        outputs.append(out)
    assert code == 0, outputs[-1][-3000:]
    assert kills >= len(targets) - 1, (targets, [o[-300:] for o in outputs])
    # The first kill came before any checkpoint; later resumes continue from one.
    assert "no checkpoint yet, starting from the beginning" in outputs[1]
    assert any("resuming" in o and "from env step" in o for o in outputs[2:])
    return run


@uses_reference
def test_sigkill_at_random_points_then_resume_is_bit_identical(
        tmp_path: Path, reference: Path) -> None:
    """Kill one run with SIGKILL at several random points (the first before any checkpoint),
    resuming after each; the final state and metrics equal the uninterrupted run's."""
    rng = random.Random(20261214)
    targets = [0, *sorted(rng.sample(range(1, 12), 2))]  # metric rows written before the kill
    assert_same_run(kill_and_resume_chain(ARGS, tmp_path, targets, rng), reference)


def test_gymnasium_mujoco_run_killed_at_random_points_resumes_bit_identical(
        tmp_path: Path) -> None:
    """The same for a Gymnasium MuJoCo run (the host loop): its checkpoints hold the host
    envs' generators, time-limit counts and MjData, so the resumed run ends bit-identical to
    an uninterrupted one, evaluations included."""
    rng = random.Random(20261221)
    # Of 8 chunks (2 of warm-up): before any checkpoint, then while it learns, leaving
    # chunks after the kill (a kill the run outlives would leave nothing resumed).
    targets = [0, rng.randrange(3, 7)]
    run = kill_and_resume_chain(HOST_ARGS, tmp_path, targets, rng)
    # The uninterrupted run in this process: its programs come from the compilation cache.
    assert T.main([*HOST_ARGS, f"run_root={tmp_path}", "run_name=ref"]) == 0
    assert_same_run(run, tmp_path / "ref", steps=400)


@uses_reference
def test_checkpoint_interrupted_mid_write_is_ignored(
        tmp_path: Path, reference: Path) -> None:
    """Freeze the process (SIGSTOP) while orbax writes a checkpoint, SIGKILL it; the unfinished
    checkpoint is never used and the run resumes from the previous one, bit-identical."""
    run = tmp_path / "midwrite"
    proc = cli([*ARGS, f"run_root={tmp_path}", "run_name=midwrite"], tmp_path)
    caught = None
    while proc.poll() is None and caught is None:
        ckdir = run / "checkpoints"
        tmp = [p for p in ckdir.iterdir() if ".orbax-checkpoint-tmp" in p.name] if (
            ckdir.is_dir()) else []
        if tmp and int(tmp[0].name.split(".")[0]) >= 1000:
            proc.send_signal(signal.SIGSTOP)
            while Path(f"/proc/{proc.pid}/stat").read_text().split(") ")[1][0] != "T":
                time.sleep(0.001)
            if tmp[0].exists():  # still unfinished while frozen: kill it mid-write
                caught = tmp[0]
                proc.send_signal(signal.SIGKILL)
            proc.send_signal(signal.SIGCONT)
        time.sleep(0.001)
    code, out = finish(proc)
    assert caught is not None and code == -signal.SIGKILL, f"no write was caught: {out[-2000:]}"
    unfinished = int(caught.name.split(".")[0])
    complete = sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())
    assert caught.exists() and unfinished not in complete and complete
    assert complete[-1] == unfinished - 250
    code, out = finish(cli([f"resume={run}"], tmp_path))
    assert code == 0, out[-3000:]
    assert f"from env step {complete[-1]}" in out
    assert not caught.exists()  # cleaned up by the resumed run
    assert_same_run(run, reference)


@uses_reference
def test_sigint_finishes_the_chunk_checkpoints_and_resumes(
        tmp_path: Path, reference: Path) -> None:
    run = tmp_path / "sigint"
    proc = cli([*ARGS, f"run_root={tmp_path}", "run_name=sigint"], tmp_path)
    while proc.poll() is None and row_count(run) < 3:
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    code, out = finish(proc)
    assert code == 4, out[-3000:]
    assert "SIGINT received: finishing the current chunk" in out
    stopped = rows(run)[-1]["env_steps"]
    assert (f"stopped by SIGINT after env step {stopped}; checkpoint written to "
            f"{run / 'checkpoints' / str(stopped)}. Resume with: python -m cuer_jax.train "
            f"resume={run}") in out
    assert "Traceback" not in out
    assert (run / "checkpoints" / str(stopped)).is_dir() and stopped < 3000
    assert untimed(run)[0] == untimed(reference)[0][:stopped // 250]
    with np.load(run / "replay_counters.npz") as stop:  # the sample counts where it stopped
        assert stop["env_steps"].tolist() == [stopped] * len(stop["seed"])
        np.testing.assert_array_equal(stop["insert_step"].max(axis=1) + 1, stop["num_added"])
    code, out = finish(cli([f"resume={run}"], tmp_path))
    assert code == 0, out[-3000:]
    assert f"from env step {stopped}" in out
    assert_same_run(run, reference)
    with np.load(run / "replay_counters.npz") as end, \
            np.load(reference / "replay_counters.npz") as ref:  # rewritten at the end
        assert end.files == ref.files and end["env_steps"].tolist() == [3000] * len(ref["seed"])
        for key in ref.files:
            np.testing.assert_array_equal(end[key], ref[key], err_msg=key)


def test_nan_stops_naming_seed_step_and_quantity_keeping_checkpoints(
        tmp_path: Path) -> None:
    """A learning rate of 1e30 makes the first gradient steps diverge (no test hook needed)."""
    run = tmp_path / "nan"
    code, out = finish(cli([*ARGS, "algo.critic_lr=1e30", f"run_root={tmp_path}",
                            "run_name=nan"], tmp_path))
    assert code == 3, out[-3000:]
    assert "Traceback" not in out
    assert ("became nan for seed 0 by env step 750: lower the learning rates or check the "
            f"env's rewards/observations; the last good checkpoint is {run}/checkpoints/500"
            ) in out
    assert [r["env_steps"] for r in rows(run)] == [250, 500]
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["250", "500"]
    _, state, progress = ck.load_latest(run)  # the last good checkpoint restores, finite
    assert progress.steps == 500 and ck.first_nonfinite(ck.named_leaves(state)) is None


@uses_reference
@pytest.mark.parametrize("tensorboard", [False, True], ids=["tensorboard=false", "default"])
def test_full_disk_stops_with_one_message_and_keeps_the_metrics(
        tmp_path: Path, reference: Path, tensorboard: bool) -> None:
    """A file size limit (``ulimit -f``) makes every write past it fail with EFBIG, as a full
    disk fails with ENOSPC. tensorboard=false: the first checkpoint cannot be written.
    TensorBoard on (the default) and checkpoints only at the end: seed 0's event file is the
    first file past 8 KiB, at env step 2000 (its events are about 1.1 KB a chunk, a metrics row
    about 0.8 KB). (The reference run filled the XLA cache, so these runs only read it.)"""
    run = tmp_path / "full"
    if tensorboard:
        args = [*(a for a in ARGS if not a.startswith(("tensorboard=", "checkpoint_every="))),
                "checkpoint_every=3000"]
        limit_kib = 8
        message = (f"training stopped: cannot write to {run} (File too large): free disk "
                   "space or make it writable; no checkpoint was written yet")
        # seed 0's row of step 2000 went in before its events failed; seed 1's did not
        kept = [list(range(250, 2001, 250)), list(range(250, 1751, 250))]
    else:
        args, limit_kib = ARGS, FSIZE_LIMIT_KIB
        message = (f"training stopped: cannot write checkpoint step 250 to {run}/checkpoints "
                   "(File too large): free disk space or make the directory writable; no "
                   "complete checkpoint exists yet")
        # The write of step 250 failed in the background; it is reported at the next one.
        kept = [[250, 500], [250, 500]]
    code, out = finish(cli([*args, f"run_root={tmp_path}", "run_name=full"], tmp_path,
                           shell_prefix=f"trap '' XFSZ; ulimit -f {limit_kib}"))
    assert code == 3, out[-3000:]
    assert [line for line in out.splitlines() if line.strip()] == [message], out[-3000:]
    assert [[r["env_steps"] for r in rows(run, s)] for s in range(2)] == kept
    assert not [p for p in (run / "checkpoints").iterdir() if p.name.isdigit()]
    if tensorboard:
        events = [next((run / "tb" / f"seed{s}").glob("events.out.tfevents.*")) for s in (0, 1)]
        assert events[0].stat().st_size == limit_kib * 1024  # the write that hit the limit
        assert all(p.stat().st_size < limit_kib * 1024 for p in run.glob("metrics_seed*"))
        # What TensorBoard shows: every row's scalars up to the failed write (CRCs checked).
        for s in (0, 1):
            shown, want = visible_scalars(run / "tb" / f"seed{s}"), row_scalars(rows(run, s))
            assert sorted(shown) == sorted(want)
            for tag, points in want.items():
                if s == 1:
                    assert shown[tag] == points, tag
                else:  # the events of step 2000 are cut short: those written are its own
                    assert shown[tag] == points[:len(shown[tag])], tag
                    assert len(shown[tag]) >= len(points) - 1, tag


def test_orbax_leftover_futures_and_tasks_are_not_logged(
        caplog: pytest.LogCaptureFixture) -> None:
    """After a failed write, asyncio may log a leftover orbax future *or task* with its
    traceback when it is collected (the full-disk run above saw both); only those go."""
    ck.quiet_orbax_logging()
    log = logging.getLogger("asyncio")
    with caplog.at_level(logging.ERROR, logger="asyncio"):
        log.error("Future exception was never retrieved\nfuture: <Future finished>")
        log.error("Task exception was never retrieved\nfuture: <Task finished>")
        log.error("something else went wrong")
    assert [r.getMessage() for r in caplog.records] == ["something else went wrong"]


def test_unwritable_output_dir_is_one_config_error(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    assert T.main([*ARGS, f"run_root={blocker}/runs"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("config error: cannot write the run directory ")
    assert "(Not a directory): set run_root to a writable directory" in err
    assert err.count("\n") == 1


def copy_run(reference: Path, dest: Path) -> Path:
    shutil.copytree(reference, dest)
    return dest


@uses_reference
def test_resume_refuses_a_changed_config_naming_the_keys(
        tmp_path: Path, reference: Path, capsys: pytest.CaptureFixture) -> None:
    run = copy_run(reference, tmp_path / "run")
    before = untimed(run)
    assert T.main([f"resume={run}", "algo.actor_lr=0.001", "batch_size=64", "progress=true"]) == 2
    err = capsys.readouterr().err
    assert err == (f"config error: cannot resume {run}: the config differs from its "
                   "config.yaml in algo.actor_lr (0.0003 -> 0.001), batch_size (32 -> 64); "
                   "only eval_every, checkpoint_every, keep_checkpoints, progress, tensorboard, "
                   "wandb, wandb_project, wandb_entity, wandb_group, wandb_mode, wandb_tags, "
                   "env.host_eval_workers may change on resume (start a new run to change the "
                   "others)\n")
    # PER: total_steps sets beta's schedule, so it may not change either.
    assert T.main([f"resume={run}", "total_steps=4000"]) == 2
    assert "total_steps (3000 -> 4000; PER anneals beta over total_steps)" in (
        capsys.readouterr().err)
    assert T.main([f"resume={run}", "algo=td3"]) == 2
    assert "config groups cannot be switched" in capsys.readouterr().err
    assert untimed(run) == before  # nothing was touched
    assert ck.load_latest(str(run))[2].steps == 3000  # a str path reads like a Path


def test_allowed_keys_on_resume_depend_on_the_sampler() -> None:
    stored = C.load(["sampler=cuer"])
    longer = C.load_over(C.to_yaml(stored), ["total_steps=50000", "eval_every=4000",
                                            "keep_checkpoints=1"])
    ck.check_resumable(stored, longer, Path("run"))  # CUER: total_steps only moves the end
    assert ck.fingerprint(stored) == ck.fingerprint(longer)
    with pytest.raises(C.ConfigError, match=r"log_every \(1000 -> 500\)"):
        ck.check_resumable(stored, C.load_over(C.to_yaml(stored), ["log_every=500"]),
                           Path("run"))
    with pytest.raises(C.ConfigError, match="must be 0 .only at the end. or a multiple of"):
        C.load(["checkpoint_every=1500"])
    with pytest.raises(C.ConfigError, match="keep_checkpoints must be >= 1"):
        C.load(["keep_checkpoints=0"])


def newest(run: Path) -> Path:
    return max((p for p in (run / "checkpoints").iterdir() if p.name.isdigit()),
               key=lambda p: int(p.name))


@uses_reference
@pytest.mark.parametrize("damage", ["truncate", "flip", "delete_meta_file"])
def test_corrupted_checkpoint_is_one_error_naming_the_fix(
        tmp_path: Path, reference: Path, capsys: pytest.CaptureFixture, damage: str) -> None:
    run = copy_run(reference, tmp_path / "run")
    before = {p.name: p.read_bytes() for p in run.glob("*.jsonl")}
    ckpt = newest(run)
    data = max((p for p in (ckpt / "state").rglob("*") if p.is_file() and p.parent.name == "d"),
               key=lambda p: p.stat().st_size)
    if damage == "truncate":
        data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    elif damage == "flip":
        # Bytes spread over the file: where one byte falls depends on how the concurrent
        # writer laid the file out, and one flip could land where no read looks.
        raw = bytearray(data.read_bytes())
        for i in range(16):
            raw[(2 * i + 1) * len(raw) // 32] ^= 0xFF
        data.write_bytes(bytes(raw))
    else:
        (ckpt / "meta" / "metadata").unlink()
    assert T.main([f"resume={run}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"checkpoint error: checkpoint {ckpt} is corrupted (")
    assert err.endswith(f"): delete that directory to resume from step {int(ckpt.name) - 250}\n")
    assert err.count("\n") == 1
    assert {p.name: p.read_bytes() for p in run.glob("*.jsonl")} == before


@uses_reference
def test_foreign_checkpoints_are_refused(tmp_path: Path, reference: Path,
                                         capsys: pytest.CaptureFixture) -> None:
    run = copy_run(reference, tmp_path / "run")
    text = (run / "config.yaml").read_text()
    (run / "config.yaml").write_text(text.replace("\nseed: 0\n", "\nseed: 7\n"))
    assert T.main([f"resume={run}"]) == 2
    err = capsys.readouterr().err
    assert err == (f"checkpoint error: {newest(run)} was written by a different run: its "
                   f"config differs from {run / 'config.yaml'} in seed (0 -> 7); it does not "
                   "belong to this run directory: move it away\n")
    # An orbax checkpoint that some other program wrote.
    import orbax.checkpoint as ocp

    other = copy_run(reference, tmp_path / "other")
    shutil.rmtree(other / "checkpoints")
    with ocp.CheckpointManager((other / "checkpoints").resolve()) as mngr:
        mngr.save(100, args=ocp.args.Composite(
            state=ocp.args.StandardSave({"w": np.ones(3)})))
    assert T.main([f"resume={other}"]) == 2
    assert capsys.readouterr().err == (
        f"checkpoint error: {other / 'checkpoints' / '100'} is not a cuer_jax checkpoint (it "
        f"has no 'meta' item): remove it from {other / 'checkpoints'}\n")


def test_state_round_trips_exactly_through_orbax(tmp_path: Path, monkeypatch) -> None:
    """Every leaf (uint32 keys, int32 counters and trees, float32 nets) comes back with its
    dtype and bits, from the storage's filled slots and from a checkpoint of every slot (format
    version 1); the layout check rejects a state of another shape."""
    cfg = C.load(ARGS + ["sampler=cuer", "algo=td3"])
    fns = loop.compile_trainer(loop.make_train(cfg))
    rng = np.random.default_rng(0)

    def scramble(x):  # arbitrary bits in every leaf, as after training
        x = np.asarray(x)
        if x.dtype == np.float32:
            return rng.standard_normal(x.shape).astype(np.float32)
        return rng.integers(0, 1000, x.shape).astype(x.dtype)

    state = jax.tree.map(scramble, fns.init(loop.seed_keys(0, 2)))
    # The storage as training leaves it: lane l filled up to its size, zeros past it.
    size = np.int32([975, 2040])
    data = jax.tree.map(lambda x: np.where(np.arange(x.shape[1]).reshape(
        1, -1, *[1] * (x.ndim - 2)) < size.reshape(-1, *[1] * (x.ndim - 1)), x, 0).astype(
        x.dtype), state.storage.data)
    state = state._replace(storage=state.storage._replace(data=data, size=size))
    named = {n: np.asarray(x) for n, x in ck.named_leaves(state).items()}
    assert named["key"].dtype == np.uint32 and named["sampler/tree/levels/0"].dtype == np.int32
    ckpts = ck.Checkpoints(tmp_path, keep=2)
    progress = ck.Progress(250, [[{"a": 1.0}], [{"a": float("nan")}]], [250], [[1.0, 2.0]], 3.0)
    ckpts.save(state, progress, cfg)
    ckpts.wait()
    # Only the 2,040 filled slots of the 5,000 are written.
    meta = json.loads((tmp_path / "checkpoints" / "250" / "meta" / "metadata").read_text())
    assert meta["filled_slots"] == {f"storage/data/{f}": 2040 for f in
                                    ck.leaf_names(state.storage.data)}
    template = jax.eval_shape(fns.init, loop.seed_keys(0, 2))
    restored, back = ckpts.restore(250, template, cfg)
    assert jax.tree_util.tree_structure(restored) == jax.tree_util.tree_structure(state)
    for name, x in ck.named_leaves(restored).items():
        assert x.dtype == named[name].dtype, name
        np.testing.assert_array_equal(x, named[name], err_msg=name)
    assert back.steps == 250 and back.rows[0] == [{"a": 1.0}] and np.isnan(back.rows[1][0]["a"])
    with monkeypatch.context() as m:  # what cuer_jax wrote before version 2: every slot
        m.setattr(ck, "FORMAT_VERSION", 1)
        m.setattr(ck, "filled_slots", lambda state: {})
        ckpts.save(state, progress._replace(steps=500), cfg)
        ckpts.wait()
    restored, _ = ckpts.restore(500, template, cfg)
    for name, x in ck.named_leaves(restored).items():
        np.testing.assert_array_equal(x, named[name], err_msg=name)
    bigger = C.load(ARGS + ["sampler=cuer", "algo=td3", "algo.hidden_sizes=[32,32]"])
    other = jax.eval_shape(jax.vmap(loop.make_train(bigger).init), loop.seed_keys(0, 2))
    with pytest.raises(ck.CheckpointError, match="was written by a different run"):
        ckpts.restore(250, other, bigger)
    ckpts.close()


def test_first_nonfinite_names_seed_and_leaf() -> None:
    named = {"a": np.zeros((3, 2), np.float32), "b": np.zeros((3,), np.int32),
             "c": np.array([[0.0], [0.0], [np.inf]], np.float32)}
    assert ck.first_nonfinite(named) == (2, "c")
    named["c"][2] = 0.0
    assert ck.first_nonfinite(named) is None


def test_stop_request_first_signal_asks_second_forces_a_repeat_counts_once() -> None:
    """The first SIGTERM asks for a stop; the same signal again at once (one request that
    reached the process directly and through its process group, as `timeout` sends it) is
    that request, not a second; a second request (later than REPEAT_WINDOW_S) forces."""
    now = [100.0]
    before = signal.getsignal(signal.SIGTERM)
    with T.StopRequest(RequestTally(clock=lambda: now[0])) as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGTERM)  # the handler ran between the two
        time.sleep(0.05)
        assert stop.signal_name == "SIGTERM"
        now[0] += REPEAT_WINDOW_S * 0.9
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
        now[0] += REPEAT_WINDOW_S
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)
        assert stop.forced_by == f"a second SIGTERM, {REPEAT_WINDOW_S * 1.9:.1f} s after the first"
    assert signal.getsignal(signal.SIGTERM) is before


BAD_CONFIG_YAML = {  # config.yaml as a user may hand it over: what it is -> the message's end
    "empty": (b"", "is empty: put back the config.yaml the run wrote, or start a new run"),
    "blank": (b"\n  \n", "is empty: put back the config.yaml the run wrote, or start a new run"),
    "not YAML": (b"seed: 0\nalgo: {name: td3\n", "is not valid YAML at line 3: put back"),
    "not UTF-8": (b"seed: \xff\xfe\n", "is not valid YAML: put back"),
    "a list": (b"- seed\n- 0\n", "holds a list, not a mapping of config keys: put back"),
}


@pytest.mark.parametrize("what", list(BAD_CONFIG_YAML))
def test_resume_of_a_run_whose_config_yaml_is_broken_is_one_error(
        tmp_path: Path, capsys: pytest.CaptureFixture, what: str) -> None:
    text, message = BAD_CONFIG_YAML[what]
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_bytes(text)
    assert T.main([f"resume={run}", "progress=false"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"config error: {run / 'config.yaml'} {message}"), err
    assert err.count("\n") == 1
    assert [p.name for p in run.iterdir()] == ["config.yaml"]  # nothing written
    assert (run / "config.yaml").read_bytes() == text
