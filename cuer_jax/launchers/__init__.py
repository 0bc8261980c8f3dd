"""How ``python -m cuer_jax.experiment`` dispatches a grid's cells: ``launcher=NAME``.

    launcher=sequential      every cell in this process, one after another (the default)
    launcher=local           each cell a local process, ``workers`` at a time; ``gpus`` spreads
                             them over GPUs (worker i sees its own CUDA_VISIBLE_DEVICES)
    launcher=submitit_local  each cell a submitit job on this machine: submitit's job files,
                             logs and requeue protocol without a cluster
    launcher=slurm           the cells as one SLURM job array, through submitit

``NAME`` is a file in ``configs/launcher/`` or a path to such a file (a copied
``slurm.yaml``); ``launcher.KEY=VALUE`` overrides one of its keys. The file's ``kind`` picks
the schema below, so a mistyped key or a wrong type is one error naming it.

Whatever the launcher, one function brings a cell to complete:
:func:`cuer_jax.cells.bring_to_complete` (skip a complete cell, resume an incomplete one,
extend a shorter one, refuse a run directory with another config), in this process or in a
job (:class:`CellJob`), which returns its outcome to this process for the summary. While it
works, a cell holds a lock (``{run_root}/.jobs/{experiment}/locks/{cell}.lock``), so a second
job for the same cell stops at once, naming the first. Job files (a local process's log;
submitit's pickles and logs) go to ``{run_root}/.jobs/{experiment}/{time}-{kind}/``.

Signals: the first SIGINT/SIGTERM to the dispatching process asks every running cell to finish
its chunk and write a checkpoint, and starts no new cell; a second one stops them at once (each
keeps its last complete checkpoint; on SLURM the jobs are cancelled). The command then exits
with 4: rerun it to continue. Inside a submitit job, submitit's preemption signal (USR2, sent
``signal_delay_s`` before the time limit, and on preemption where the cluster sends it) makes
the cell checkpoint at the end of its chunk, then submitit requeues the job, which resumes it.
"""

from cuer_jax.launchers.config import (
    LAUNCHER_DIR,
    LauncherConfig,
    LocalLauncher,
    SequentialLauncher,
    SlurmLauncher,
    SubmititLocalLauncher,
    available,
    check_machine,
    from_args,
    launcher_file,
    load,
    machine_gpus,
    usable_cpus,
    validate,
)
from cuer_jax.launchers.dispatching import dispatch
from cuer_jax.launchers.job import CellJob

__all__ = ["LAUNCHER_DIR", "CellJob", "LauncherConfig", "LocalLauncher", "SequentialLauncher",
           "SlurmLauncher", "SubmititLocalLauncher", "available", "check_machine", "dispatch",
           "from_args", "launcher_file", "load", "machine_gpus", "usable_cpus", "validate"]
