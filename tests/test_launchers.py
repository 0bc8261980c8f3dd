"""The experiment grid on job launchers (cuer_jax/launchers/): local worker processes and
submitit jobs run the same "bring one cell to complete" as the sequential runner; stop signals
are forwarded; a killed job's cell and a preempted (requeued) one resume from checkpoints.

The training tests run ``configs/experiment/smoke.yaml`` (the programs of test_experiment's
``TINY`` and of the notebook, on their pytest-xdist worker: compiled once per suite run).
"""

from __future__ import annotations

import json
import os
import pickle
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from cuer_jax import cells
from cuer_jax import config as C
from cuer_jax import experiment as X
from cuer_jax import launchers as L
from cuer_jax.launchers import config as LC
from cuer_jax.launchers import dispatching as LD
from cuer_jax.launchers import job as LJ

ROOT = Path(__file__).resolve().parent.parent
CELLS = ("pointmass__uniform", "pointmass__cuer")
shares_smoke_programs = pytest.mark.xdist_group("smoke_programs")


@pytest.fixture
def job_env(monkeypatch) -> None:
    """Job processes import this checkout's package and run on the CPU."""
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(ROOT),
                                                                    os.environ.get("PYTHONPATH")])))
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")


def tiny_spec(path: Path) -> Path:
    path.write_text(json.dumps({"name": "tiny", "overrides": ["env=pointmass"],
                                "axes": {"sampler": {"uniform": ["sampler=uniform"],
                                                     "cuer": ["sampler=cuer"]}}}))
    return path


def outcomes(out: str) -> dict[str, str]:
    """The summary table's rows (cell -> outcome)."""
    table = out.rpartition("\nexperiment smoke:\n")[2]
    return dict(re.findall(r"^  (pointmass__\w+) +(.+)$", table, re.M))


def steps(run: Path) -> list[int]:
    text = (run / "metrics_seed1.jsonl").read_text()
    return [json.loads(line)["env_steps"] for line in text.splitlines()]


def first_row(run: Path) -> str:
    return (run / "metrics_seed0.jsonl").read_text().splitlines()[0]


def wait_for(condition, timeout: float = 300) -> None:
    end = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.02)


def test_launcher_configs_load_and_each_error_is_one_message(tmp_path: Path, capsys) -> None:
    for name in L.available():
        assert L.load(name).kind == name
    slurm = L.load("slurm", ["partition=gpu", "gpus_per_job=2", "mem_gb=32"])
    assert (slurm.partition, slurm.gpus_per_job, slurm.mem_gb) == ("gpu", 2, 32.0)
    copied = tmp_path / "my_cluster.yaml"  # a user's copy of slurm.yaml, passed by path
    copied.write_text((L.LAUNCHER_DIR / "slurm.yaml").read_text().replace(
        "account: null", "account: proj42"))
    assert L.load(str(copied)).account == "proj42"
    copied.write_text("kind: slurm\naccount: a\naccount: b\n")
    with pytest.raises(C.ConfigError, match="my_cluster.yaml: while constructing a mapping"):
        L.load(str(copied))

    spec = tiny_spec(tmp_path / "tiny.yaml")
    base = [f"experiment={spec}", f"run_root={tmp_path / 'runs'}"]
    cases = {
        "launcher=lcoal": "unknown launcher 'lcoal'. Did you mean launcher=local?",
        "launcher.workerz=3": "unknown launcher key 'launcher.workerz' (launcher=local, kind "
                              "local). Did you mean 'launcher.workers'?",
        "launcher.workers=two": "bad value for launcher.workers: Value 'two'",
        "launcher.gpus=[0]": "launcher.gpus lists 1 GPU(s), fewer than launcher.workers (2)",
        "launcher.partition=gpu": "unknown launcher key 'launcher.partition' (launcher=local",
    }
    for arg, message in cases.items():
        extra = [] if arg.startswith("launcher=") else ["launcher=local"]
        with pytest.raises(C.ConfigError) as err:
            L.from_args(X.parse_args([*base, *extra, arg])[0])
        assert str(err.value).startswith(message), err.value
    assert X.main([*base, "launcher=local", "launcher.workerz=3"]) == 2  # as the command says it
    err = capsys.readouterr().err
    assert err.startswith("config error: unknown launcher key 'launcher.workerz'")
    assert err.count("\n") == 1 and "Traceback" not in err
    if shutil.which("srun") is None:  # no SLURM here: refused before anything runs
        assert X.main([*base, "launcher=slurm"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("config error: launcher kind slurm: Could not detect \"srun\"")
    assert not (tmp_path / "runs" / "tiny").exists()
    assert not list((tmp_path / "runs").glob(".jobs/tiny/*-slurm"))

    # A dry run lists the cells and starts nothing, whatever the launcher.
    dry = tmp_path / "dry"
    assert X.main([f"experiment={spec}", f"run_root={dry}", "launcher=local",
                   "dry_run=true"]) == 0
    assert re.search(r"^  cuer +missing \(dry run\)$", capsys.readouterr().out, re.M)
    assert not dry.exists()


def test_slurm_launcher_submits_one_array_with_the_configured_resources(
        tmp_path: Path, monkeypatch) -> None:
    """Against stand-ins for srun and sbatch: the job file submitit writes from slurm.yaml's
    keys, and the pickled jobs."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 0\n")
    (bin_dir / "sbatch").write_text('#!/bin/sh\ncp "$1" "$SBATCH_COPY"\n'
                                    'echo "Submitted batch job 4242"\n')
    for tool in ("srun", "sbatch"):
        (bin_dir / tool).chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("SBATCH_COPY", str(tmp_path / "sbatch.sh"))
    config = L.load("slurm", ["partition=gpu", "gpus_per_job=1", "cpus_per_job=6",
                              "mem_gb=32", "timeout_min=90", "array_parallelism=1",
                              "setup=[module load cuda/12.4]",
                              "additional_parameters={mail-type: END}"])
    backend = LD._backend(config, tmp_path / "jobs")
    jobs = [L.CellJob("/runs", "tiny", cell, "seeds: 1\n") for cell in CELLS]
    handles = backend.start([(job, i) for i, job in enumerate(jobs)])
    assert [h.job_id for h in handles] == ["4242_0", "4242_1"]
    script = (tmp_path / "sbatch.sh").read_text()
    for flag in ("--array=0-1%1", "--partition=gpu", "--gpus-per-node=1", "--cpus-per-task=6",
                 "--mem=32GB", "--time=90", "--signal=USR2@180", "--mail-type=END"):
        assert f"#SBATCH {flag}\n" in script, flag
    assert "\nmodule load cuda/12.4\n" in script and "-m submitit.core._submit" in script
    submitted = pickle.loads((tmp_path / "jobs" / "4242_1_submitted.pkl").read_bytes())
    assert submitted.function == jobs[1]
    requeued = submitted.function.checkpoint()  # submitit's requeue: the same cell again
    assert requeued.function == L.CellJob("/runs", "tiny", CELLS[1], "seeds: 1\n", requeues=1)


@shares_smoke_programs
def test_local_workers_stop_on_sigint_then_resume(tmp_path: Path, job_env, capsys) -> None:
    """Two cells on two local workers: SIGINT to the command is forwarded (each cell writes a
    checkpoint, exit 4); rerunning the command resumes both to complete (exit 0); then complete
    cells are skipped and a clashing config is refused, neither starting a job."""
    runs = tmp_path / "runs"
    args = ["experiment=smoke", f"run_root={runs}", "launcher=local", "launcher.workers=2"]
    # Far more steps than the signal leaves them: the programs come from the compilation
    # cache, and one cell may be far ahead of the other (its first checkpoints already
    # rotated out) when the second writes its first; the rerun asks for a little more than
    # the furthest one reached.
    parent = subprocess.Popen([sys.executable, "-m", "cuer_jax.experiment", *args,
                               "total_steps=30000"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def checkpointed(cell: str) -> bool:
        ckpts = runs / "smoke" / cell / "checkpoints"
        return ckpts.is_dir() and any(p.name.isdigit() for p in ckpts.iterdir())

    try:
        wait_for(lambda: all(checkpointed(c) for c in CELLS) or parent.poll() is not None)
        parent.send_signal(signal.SIGINT)
        out = parent.communicate(timeout=300)[0]
    finally:
        parent.kill()
    assert parent.returncode == 4, out[-3000:]
    assert "SIGINT received: the running cells finish their chunk" in out
    assert "experiment stopped: rerun the same command to continue" in out
    first = outcomes(out)
    assert set(first) == set(CELLS) and "Traceback" not in out
    reached = []
    for cell, what in first.items():
        stopped = re.fullmatch(r"stopped by SIGINT after env step (\d+)", what)
        assert stopped and int(stopped.group(1)) < 30000, (cell, out[-3000:])
        reached.append(int(stopped.group(1)))
    # A multiple of 1000: the default log_every of the config the status check loads.
    total = max(3000, -(-(max(reached) + 500) // 1000) * 1000)
    jobs = Path(re.search(r"job files and logs: (\S+)", out).group(1))
    assert jobs.parent == runs / ".jobs" / "smoke"
    log = (jobs / "pointmass__cuer.log").read_text()
    assert "SIGINT received: finishing the current chunk" in log  # one signal, not two
    before = {c: first_row(runs / "smoke" / c) for c in CELLS}

    args = [*args, f"total_steps={total}"]
    code = X.main(args)  # the same command again, in this process
    assert code == 0
    for cell in CELLS:
        run = runs / "smoke" / cell
        assert steps(run) == list(range(500, total + 1, 500)), cell
        assert first_row(run) == before[cell]  # continued, not restarted
        assert cells.status(cells.read_run(run), C.load(["env=pointmass", "seeds=2",
                                                 f"total_steps={total}"])) == "complete"
    second = sorted((runs / ".jobs" / "smoke").glob("*-local"))[-1]
    assert "from env step" in (second / "pointmass__cuer.log").read_text()
    assert json.loads((second / "pointmass__uniform.result.json").read_text()) == {
        "outcome": "resumed"}
    assert outcomes(capsys.readouterr().out) == {c: "resumed" for c in CELLS}

    assert X.main([*args, "only=*cuer"]) == 0
    out = capsys.readouterr().out
    assert outcomes(out) == {"pointmass__cuer": "complete (skipped)"}
    assert X.main([*args, "batch_size=8"]) == 3
    captured = capsys.readouterr()
    assert "holds a run with another config (batch_size (32 -> 8))" in captured.err
    assert "job files" not in out + captured.out  # no job was needed
    assert len(list((runs / ".jobs" / "smoke").glob("*-local"))) == 2


@shares_smoke_programs
def test_submitit_jobs_killed_or_preempted_resume(tmp_path: Path, job_env, capsys) -> None:
    """submitit's local executor (real processes and job files): one cell's job is killed
    after its first checkpoint (the cell fails, exit 3; rerunning the command resumes it), the
    other gets submitit's preemption signal (it checkpoints, submitit requeues the job, which
    resumes it to complete in the same command)."""
    runs = tmp_path / "runs"
    args = ["experiment=smoke", f"run_root={runs}", "launcher=submitit_local"]
    signals = {"pointmass__uniform": signal.SIGKILL, "pointmass__cuer": signal.SIGUSR2}
    sent: dict[str, str] = {}

    def interrupt() -> None:  # the job's pid is in the cell's lock while it runs
        while len(sent) < len(signals):
            for cell, sig in signals.items():
                if cell not in sent and (runs / "smoke" / cell / "checkpoints" / "500").is_dir():
                    pid = json.loads(cells.lock_path(runs, "smoke", cell).read_text())["pid"]
                    os.kill(pid, sig)
                    sent[cell] = first_row(runs / "smoke" / cell)
            time.sleep(0.02)

    thread = threading.Thread(target=interrupt, daemon=True)
    thread.start()
    assert X.main(args) == 3
    out = capsys.readouterr().out
    thread.join(timeout=1)
    first = outcomes(out)
    assert first["pointmass__cuer"] == "resumed (after 1 requeue)", out[-3000:]
    assert re.fullmatch(r"failed: job \d+ ended before returning an outcome \(log: \S+\); "
                        r"rerun the command to resume it", first["pointmass__uniform"])
    jobs = Path(re.search(r"job files and logs: (\S+)", out).group(1))
    names = sorted(p.name for p in jobs.iterdir())
    ids = sorted({n.split("_")[0] for n in names})
    assert len(ids) == 2  # submitit's files for each job: pickles and logs
    for job_id in ids:
        expected = {f"{job_id}_submitted.pkl", f"{job_id}_0_log.out", f"{job_id}_0_log.err"}
        assert expected <= set(names), names
    results = [n for n in names if n.endswith("_result.pkl")]
    assert len(results) == 1  # the killed job returned nothing
    assert pickle.loads((jobs / results[0]).read_bytes()) == ("success",
                                                               "resumed (after 1 requeue)")
    log = (jobs / results[0].replace("result.pkl", "log.err")).read_text()
    assert "SIGUSR2 received: finishing the current chunk" in log
    assert "requeueing the job" in log and "from env step" in log
    assert steps(runs / "smoke" / "pointmass__cuer") == [500, 1000, 1500, 2000, 2500, 3000]

    assert X.main(args) == 0  # the same command again
    out = capsys.readouterr().out
    assert outcomes(out) == {"pointmass__uniform": "resumed",
                             "pointmass__cuer": "complete (skipped)"}
    killed = runs / "smoke" / "pointmass__uniform"
    assert steps(killed) == [500, 1000, 1500, 2000, 2500, 3000]
    assert first_row(killed) == sent["pointmass__uniform"]  # continued, not restarted
    second = Path(re.search(r"job files and logs: (\S+)", out).group(1))
    assert re.search(r"resuming \S+pointmass__uniform from env step [1-9]\d*",
                     "".join(p.read_text() for p in second.glob("*_log.err")))


def test_a_cell_held_by_another_process_is_busy(tmp_path: Path, capsys) -> None:
    """A second job for a cell that a live process runs stops at once, naming the holder."""
    spec = tiny_spec(tmp_path / "tiny.yaml")
    runs = tmp_path / "runs"
    lock = cells.lock_path(runs, "tiny", "cuer")
    with cells.cell_lock(lock):
        assert "another process is running this cell (pid" in cells.lock_holder(lock)
        assert X.main([f"experiment={spec}", f"run_root={runs}", "only=cuer",
                       "launcher=local"]) == 3
        err = capsys.readouterr().err
        assert f"cuer failed: another process is running this cell (pid {os.getpid()}" in err
        config = C.load(["env=pointmass"])
        what = cells.bring_to_complete(runs, "tiny", "cuer", config)
        assert what.startswith("failed: another process is running this cell")
    assert cells.lock_holder(lock) is None
    assert not (runs / "tiny").exists()


def test_local_workers_share_out_gpus_and_cpus(monkeypatch) -> None:
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    four = L.load("local", ["workers=2", "gpus=[0,1,2,3]", "gpus_per_worker=2"])
    assert LC._device_shares(four) == ["0,1", "2,3"]
    assert LC._device_shares(L.load("local")) == [None, None]  # left as it is
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "4,6")  # e.g. inside a SLURM allocation
    assert LC._device_shares(L.load("local", ["gpus=[0,1]"])) == ["4", "6"]
    with pytest.raises(C.ConfigError, match=r"names GPU 3, but this command sees 2"):
        LC._device_shares(four)
    assert LC._memory_fractions(four) == [None, None]  # no GPU shared
    # A repeated id shares a GPU: each of its workers may allocate 1/k of its memory.
    shared = L.load("local", ["workers=3", "gpus=[0,0,1]"])
    assert LC._device_shares(shared) == ["4", "4", "6"]
    assert LC._memory_fractions(shared) == ["0.450", "0.450", None]
    with pytest.raises(C.ConfigError, match=r"gives one worker the same GPU twice"):
        L.load("local", ["workers=1", "gpus=[0,0]", "gpus_per_worker=2"])
    cores = sorted(os.sched_getaffinity(0))
    shares = LC._cpu_shares(2, None)
    assert all(len(s) == max(1, len(cores) // 2) for s in shares)
    assert set().union(*shares) <= set(cores)
    assert LC._cpu_shares(2, 0) == [(), ()]  # no pinning


def test_a_job_that_raises_is_one_failed_line(tmp_path: Path, job_env) -> None:
    """submitit returns the job's exception; the summary shows its last line and the log."""
    backend = LD._backend(L.load("submitit_local"), tmp_path / "jobs")
    job = L.CellJob(str(tmp_path), "tiny", "cuer", "algo: {name: nope}\n")  # no valid config
    (handle,) = backend.start([(job, 0)])
    wait_for(lambda: handle.done(), timeout=120)
    what = backend.result(handle)
    assert re.fullmatch(r"failed: job \d+ raised cuer_jax\.errors\.ConfigError: algo\.name must "
                        r"be one of .+, got 'nope' \(log: \S+_0_log\.err\)", what), what


def test_job_signals_checkpoint_then_hand_over_to_submitit(monkeypatch) -> None:
    """In a submitit job: the preemption signal while a cell trains asks the trainer to stop at
    its chunk's end (submitit's requeue comes after the checkpoint); outside training it goes
    to submitit at once. SIGTERM outside training stops the cell."""
    from cuer_jax.train import StopRequest

    monkeypatch.setenv("SUBMITIT_EXECUTOR", "local")
    handed: list[int] = []
    before = signal.signal(signal.SIGUSR2, lambda signum, _: handed.append(signum))
    term = signal.getsignal(signal.SIGTERM)
    try:
        with LJ._JobSignals() as signals, StopRequest() as stop:
            os.kill(os.getpid(), signal.SIGUSR2)
            time.sleep(0.01)
            assert stop.signal_name == "SIGUSR2" and signals.preempted and not handed
        assert signal.getsignal(signal.SIGTERM) is term
        signals.requeue()  # what CellJob does once the stopped cell returned
        assert handed == [signal.SIGUSR2]
        handed.clear()
        with LJ._JobSignals():
            os.kill(os.getpid(), signal.SIGUSR2)  # not training: straight to submitit
            time.sleep(0.01)
            assert handed == [signal.SIGUSR2] and signal.getsignal(signal.SIGTERM) is term
        with pytest.raises(KeyboardInterrupt), LJ._JobSignals():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.01)
    finally:
        signal.signal(signal.SIGUSR2, before)
        signal.signal(signal.SIGTERM, term)


@pytest.mark.parametrize("args,message", [
    (["launcher=local", "launcher.workers=1", "launcher.gpus=[0,2]"],
     "launcher.gpus=[0, 2] names GPU 2, but this machine has 2 NVIDIA GPU(s)"),
    (["launcher=local", "launcher.cpus_per_worker={too_many}"],
     "launcher.workers (2) x launcher.cpus_per_worker ({too_many}) = {want} CPU cores, but this "
     "command may use {cpus}"),
    (["launcher=submitit_local", "launcher.gpus_per_job=3"],
     "launcher.gpus_per_job=3, but this machine has 2 NVIDIA GPU(s)"),
    (["launcher=submitit_local", "launcher.cpus_per_job={too_many}"],
     "launcher.workers (2) x launcher.cpus_per_job ({too_many}) = {want} CPU cores"),
    (["launcher=submitit_local", "no_submitit"],
     "launcher kind submitit_local needs submitit, which is not installed: pip install -e "
     "'.[cluster]'"),
])
def test_what_this_machine_lacks_is_refused_before_anything_starts(
        tmp_path: Path, capsys, monkeypatch, args: list[str], message: str) -> None:
    """GPU ids or counts this machine does not have (two GPUs, as far as the launcher knows),
    more pinned cores than this command may use, a launcher's missing extra: one line, exit
    2, no run or job directory."""
    import importlib.util

    monkeypatch.setattr(LC, "machine_gpus", lambda: 2)
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    if "no_submitit" in args:
        args.remove("no_submitit")
        find_spec = importlib.util.find_spec
        monkeypatch.setattr(importlib.util, "find_spec",
                            lambda name, *a: None if name == "submitit" else find_spec(name, *a))
    cpus = L.usable_cpus()
    fill = {"too_many": cpus, "want": 2 * cpus, "cpus": cpus}
    spec = tiny_spec(tmp_path / "tiny.yaml")
    runs = tmp_path / "runs"
    argv = [f"experiment={spec}", f"run_root={runs}", *(a.format(**fill) for a in args)]
    assert X.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"config error: {message.format(**fill)}"), err
    assert err.count("\n") == 1 and not runs.exists()
    if "launcher.gpus=[0,2]" in args:  # a dry run starts nothing: not refused
        assert X.main([*argv, "dry_run=true"]) == 0 and not runs.exists()


@pytest.mark.parametrize("name,override,message", [
    ("slurm", "mem_gb=inf", "launcher.mem_gb must be a finite number, got inf"),
    ("slurm", "timeout_min=0", "launcher.timeout_min must be >= 1, got 0"),
    ("submitit_local", "workers=0", "launcher.workers must be >= 1, got 0"),
    ("local", "gpus=[-1]", "launcher.gpus must be >= 0, got [-1]"),
])
def test_launcher_numbers_are_checked_over_the_schema(name: str, override: str,
                                                      message: str) -> None:
    with pytest.raises(C.ConfigError) as err:
        L.load(name, [override])
    assert str(err.value) == message


def test_experiment_stop_signals_count_a_request_delivered_twice_once(
        monkeypatch, capsys) -> None:
    """The experiment command's handler: one SIGINT that arrives twice at once (directly and
    through the process group, as `timeout -s INT` sends it) is one request; a second
    request, later than the repeat window, is the one that stops the cells at once."""
    from cuer_jax import stop_signals

    monkeypatch.setattr(stop_signals, "REPEAT_WINDOW_S", 0.2)
    before = signal.getsignal(signal.SIGINT)
    with LD._StopSignals() as signals:
        os.kill(os.getpid(), signal.SIGINT)
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.01)
        assert signals.count == 1
        time.sleep(0.25)
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.01)
        assert signals.count == 2
    assert signal.getsignal(signal.SIGINT) is before
    err = capsys.readouterr().err
    assert err.count("SIGINT received: the running cells finish their chunk") == 1
    assert err.count("SIGINT received again: stopping the running cells at once") == 1
