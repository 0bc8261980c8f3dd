"""``python -m cuer_jax.train [key=value ...]``: the entry point; it and the run's writer
(``cuer_jax/run_writer.py``) are the only modules that touch files and the terminal.

    python -m cuer_jax.train                                  # TD3 + CUER on Pendulum
    python -m cuer_jax.train algo=sac sampler=per seeds=4
    python -m cuer_jax.train paper=td3_hopper sampler=cuer seeds=6

    python -m cuer_jax.train resume=runs/NAME [total_steps=N]   # continue a run

Writes ``runs/{env}__{algo}__{sampler}__{time}/``: ``config.yaml`` (resolved),
``metrics_seed{i}.jsonl`` (one row per chunk, fields in docs/run-directory.md),
``replay_counters.npz`` (the sampler's final per-slot use counts and insertion steps),
``tb/seed{i}/`` TensorBoard events, ``checkpoints/<env_step>/`` (the whole training state,
see ``cuer_jax/checkpoint.py``), ``learning_curve.png`` and ``summary.txt``.

Exit codes: 0 done; 2 config, resume or checkpoint error; 3 training stopped (NaN/inf or a
failed write); 4 stopped by SIGINT/SIGTERM after writing a checkpoint (resume it); 130 forced
stop by a second signal.
"""

from __future__ import annotations

import os
import shutil
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cuer_jax import xla_flags
from cuer_jax.cli import exit_with, print_stdout
from cuer_jax.config import ConfigError, TrainConfig, load, to_yaml
from cuer_jax.run_dir import config_path, create, has_training, process_of
from cuer_jax.run_writer import RunWriter, Stopped, TrainingError
from cuer_jax.stop_signals import RequestTally

if TYPE_CHECKING:
    from cuer_jax.build import Restored
    from cuer_jax.checkpoint import Checkpoints
    from cuer_jax.plan import RunPlan


def make_run_dir(config: TrainConfig) -> Path:
    """A new run directory for ``config`` (:func:`cuer_jax.run_dir.create`)."""
    return create(config)


class ForcedStop(Exception):
    """A second SIGINT/SIGTERM stopped the run at once; the message says how to resume."""


class StopRequest:
    """SIGINT/SIGTERM handler: the first request asks the loop to stop after the current
    chunk, a second one stops at once (KeyboardInterrupt; the last complete checkpoint is
    kept). One request delivered twice (directly and to the process group, as ``timeout``
    does) counts once (``cuer_jax.stop_signals``)."""

    def __init__(self, tally: RequestTally | None = None) -> None:
        self.signal_name: str | None = None
        self.forced_by: str | None = None  # what stopped the run at once, for its message
        self._tally = tally or RequestTally()
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> StopRequest:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *_: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def _handle(self, signum: int, _frame: object) -> None:
        if not self._tally.arrive():
            return
        if self.signal_name is not None:
            self.forced_by = (f"a second {signal.Signals(signum).name}, "
                              f"{self._tally.since_first():.1f} s after the first")
            raise KeyboardInterrupt
        self.signal_name = signal.Signals(signum).name
        print(f"\n{self.signal_name} received: finishing the current chunk, then writing a "
              "checkpoint (send it again to stop at once)", file=sys.stderr, flush=True)


def train(config: TrainConfig) -> Path:
    """Run ``config`` in a new run directory with logging, progress, outputs and checkpoints.
    Returns the run directory."""
    start_distributed(config)
    run_plan = plan_run(config)
    run_dir = make_run_dir(config)
    try:
        if config.distributed.process_id == 0:
            config_path(run_dir).write_text(to_yaml(config))
        return _train(run_plan, run_dir, resuming=False)
    except ConfigError:
        # Refused before training began (W&B would not start, say): the directory this call
        # made holds nothing of value, so none is left behind. A shared one is left alone.
        if config.distributed.num_processes == 1 and not has_training(run_dir):
            shutil.rmtree(run_dir, ignore_errors=True)
        raise


def resume_target(argv: list[str]) -> str | None:
    """The run directory ``resume=DIR`` names, or None for a new run. A ConfigError for what
    a resume would otherwise ignore: a second ``resume=``, an empty one, and ``run_name=`` or
    ``run_root=`` (the run directory is ``DIR`` itself)."""
    given = [a.partition("=")[2] for a in argv if a.startswith("resume=")]
    if not given:
        return None
    if len(given) > 1:
        raise ConfigError(f"resume= is given {len(given)} times ({', '.join(given)}): name one "
                          "run directory")
    if not given[0].strip():
        raise ConfigError("resume= needs a run directory: resume=runs/NAME (a directory "
                          "written by python -m cuer_jax.train)")
    for key in ("run_name", "run_root"):
        if any(a.startswith(f"{key}=") for a in argv):
            raise ConfigError(f"{key}= has no effect with resume=: the run continues in "
                              f"{given[0]}; drop {key}=")
    return given[0]


def plan_run(config: TrainConfig) -> RunPlan:
    """This process's plan of ``config`` (``cuer_jax.plan``), made before a run directory
    exists, with what needs the devices to check: the lanes fit the devices and processes
    (a ConfigError naming seeds, devices), and the Pallas tree kernels have a GPU to run on."""
    import jax

    from cuer_jax import plan

    run_plan = plan.for_process(config)
    if getattr(config.sampler, "tree_kernel", None) == "pallas" and jax.default_backend() != "gpu":
        raise ConfigError(f"sampler.tree_kernel=pallas needs a GPU, and JAX runs on "
                          f"{jax.default_backend()} here (Pallas would only interpret the "
                          "kernels, slowly): use sampler.tree_kernel=auto")
    return run_plan


def start_distributed(config: TrainConfig) -> None:
    """``jax.distributed.initialize`` for a coordinated multi-process run (before any JAX
    computation). Independent processes (no coordinator) need nothing."""
    d = config.distributed
    if d.coordinator_address is None:
        return
    import jax

    try:
        if d.coordinator_address == "auto":
            jax.distributed.initialize()
        else:
            jax.distributed.initialize(d.coordinator_address, d.num_processes, d.process_id)
    except Exception as err:  # JAX raises RuntimeError/ValueError with long texts
        raise ConfigError(f"jax.distributed.initialize failed ({str(err).splitlines()[0]}): "
                          "check distributed.coordinator_address (host:port of process 0), "
                          "distributed.num_processes and distributed.process_id") from None
    if jax.process_count() != d.num_processes:
        raise ConfigError(f"JAX sees {jax.process_count()} processes but "
                          f"distributed.num_processes is {d.num_processes}: make them agree")


def resume(run_dir: Path, overrides: list[str]) -> Path:
    """Continue the run in ``run_dir`` from its latest checkpoint (see docs/checkpoints.md)."""
    from cuer_jax import checkpoint

    _, config = checkpoint.read_run_config(run_dir, overrides)
    start_distributed(config)
    return _train(plan_run(config), run_dir, resuming=True)


def _train(run_plan: RunPlan, run_dir: Path, resuming: bool) -> Path:
    """Train ``run_plan`` into ``run_dir`` (continuing its latest checkpoint when
    ``resuming``), turning interrupts and failed writes into the CLI's errors."""
    from cuer_jax import checkpoint, driver

    checkpoint.quiet_orbax_logging()
    config = run_plan.config
    ckpts = checkpoint.Checkpoints(run_dir, config.keep_checkpoints, process=process_of(config))
    with StopRequest() as stop, RunWriter(run_plan, run_dir, ckpts,
                                          lambda: stop.signal_name, resuming=resuming) as writer:
        try:
            if not resuming:
                writer.open()
            restore = _restorer(config, run_dir, ckpts, writer) if resuming else None
            final_state, _ = driver.run(run_plan, writer.on_chunk, restore,
                                          writer.keeps_state)
        except KeyboardInterrupt:
            kept = ckpts.last_good()
            ckpts.close(raise_errors=False)
            why = stop.forced_by or "a KeyboardInterrupt, not from a second stop signal"
            raise ForcedStop(f"interrupted ({why}): the metrics so far are kept and {kept}; "
                             f"continue with python -m cuer_jax.train resume={run_dir}") from None
        except OSError as err:  # a metrics or TensorBoard write (checkpoints raise their own)
            kept = ckpts.last_good()
            ckpts.close(raise_errors=False)
            raise TrainingError(f"cannot write to {run_dir} ({err.strerror or err}): free disk "
                                f"space or make it writable; {kept}") from None
        except BaseException:
            ckpts.close(raise_errors=False)
            raise
        else:
            ckpts.close()
    print(writer.finish(final_state))
    return run_dir


def _restorer(config: TrainConfig, run_dir: Path, ckpts: Checkpoints, writer: RunWriter
              ) -> Callable[[Any], Restored | None]:
    """The trainer's ``resume_from``: the latest checkpoint's state, or None to start from the
    beginning; either way it opens ``writer`` where the run left off."""
    from cuer_jax.build import Restored
    from cuer_jax.checkpoint import write_text_atomic

    def restore(template: Any) -> Restored | None:
        step = ckpts.latest()
        if step is None:
            print(f"resuming {run_dir}: no checkpoint yet, starting from the beginning",
                  file=sys.stderr)
            writer.open()
            return None
        state, progress = ckpts.restore(step, template, config)
        if progress.steps > config.total_steps:
            raise ConfigError(f"total_steps ({config.total_steps}) is below the "
                              f"{progress.steps} env steps this run has done: raise total_steps")
        if config.distributed.process_id == 0:
            write_text_atomic(config_path(run_dir), to_yaml(config))
        print(f"resuming {run_dir} from env step {progress.steps} (checkpoint "
              f"{ckpts.path(step)})", file=sys.stderr)
        host = ckpts.restore_host(step)
        if host is not None and not host["envs"]["exact"]:
            note = (f"resumed at env step {progress.steps}: {config.env.name}'s simulator "
                    "state cannot be saved, so the episodes in progress restarted from fresh "
                    "resets")
            print(note, file=sys.stderr)
            progress = progress._replace(notes=(*progress.notes, note))
        writer.open(progress)
        return Restored(state, progress.steps, host)

    return restore


def options_help() -> str:
    """The config groups with their choices and every key with its default and meaning (read
    from the schema in cuer_jax/config.py)."""
    from cuer_jax.config import CONFIG_DIR, schema_lines

    groups = ["Config groups (GROUP=CHOICE):"]
    for group in ("env", "algo", "sampler", "paper"):
        choices = sorted(p.stem for p in (CONFIG_DIR / group).glob("*.yaml"))
        groups.append(f"  {group}: {', '.join(choices)}")
    return "\n".join([*groups, "", "Keys (KEY=VALUE; default, meaning):", *schema_lines(), "",
                      "--cfg job prints the composed config without running anything."])


def main(argv: list[str] | None = None) -> int:
    """The CLI. Exit codes: 0 done; 2 config, resume or checkpoint error (nothing ran);
    3 training stopped (NaN/inf, or a checkpoint/metrics write failed); 4 stopped by
    SIGINT/SIGTERM with a checkpoint written (resumable); 130 forced stop by a second signal
    (the last complete checkpoint is kept)."""
    from cuer_jax.checkpoint import CheckpointError, CheckpointWriteError

    argv = sys.argv[1:] if argv is None else argv
    xla_flags.apply()  # before the first JAX computation
    if any(a in ("-h", "--help") for a in argv):
        print_stdout(__doc__ + "\n" + options_help())
        return 0
    if "--cfg" in argv:  # Hydra's flag: print the composed config, run nothing
        i = argv.index("--cfg")
        if argv[i + 1:i + 2] != ["job"]:
            print("config error: only --cfg job is supported (prints the composed config)",
                  file=sys.stderr)
            return 2
        try:
            print(to_yaml(load(argv[:i] + argv[i + 2:])), end="")
        except ConfigError as err:
            print(f"config error: {err}", file=sys.stderr)
            return 2
        return 0
    resume_dir = None
    try:
        resume_dir = resume_target(argv)
        if resume_dir is not None:
            resume(Path(resume_dir), argv)
        else:
            train(load(argv))
    except ConfigError as err:
        print(f"config error: {err}", file=sys.stderr)
        return 2
    except CheckpointWriteError as err:
        print(f"training stopped: {err}", file=sys.stderr)
        return 3
    except CheckpointError as err:
        print(f"checkpoint error: {err}", file=sys.stderr)
        return 2
    except TrainingError as err:
        print(f"training stopped: {err}", file=sys.stderr)
        return 3
    except Stopped as err:
        print(str(err), file=sys.stderr)
        return 4
    except ForcedStop as err:
        print(str(err), file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        where = f"python -m cuer_jax.train resume={resume_dir}" if resume_dir else (
            "python -m cuer_jax.train resume=<the run directory>")
        print("interrupted: the metrics written so far and the last complete checkpoint are "
              f"kept; continue with {where}", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    exit_with(main)
