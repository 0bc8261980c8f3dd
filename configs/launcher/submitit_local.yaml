# Each cell a job of submitit's local executor: the SLURM path (job files, pickled results,
# checkpoint-and-requeue on submitit's signal) on one machine, without a cluster. For real
# work on one machine launcher=local is the better choice (it spreads cells over GPUs).
kind: submitit_local
workers: 2              # jobs running at once
timeout_min: 10080      # a job's time limit; near it the cell checkpoints and is requeued
gpus_per_job: 0         # submitit gives every local job GPUs 0..n-1; 0 = none (CPU only)
cpus_per_job: null      # cores each job is pinned to; null = an even share, 0 = no pinning
max_num_timeout: 3      # requeues after reaching timeout_min
