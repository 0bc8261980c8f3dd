# The grid as one SLURM job array through submitit, one cell per job. Copy this file, fill in
# your cluster's names, and pass its path:
#   python -m cuer_jax.experiment experiment=paper_td3 launcher=path/to/my_cluster.yaml
# or override single keys: launcher=slurm launcher.partition=gpu launcher.timeout_min=720
# Run the command on a machine that can submit jobs (a login node), inside tmux/screen: it
# waits for the jobs and prints the summary. Job files and logs go to
# {run_root}/.jobs/{experiment}/{time}-slurm/; run_root must be on a file system the nodes share.
kind: slurm
partition: null         # sbatch --partition; null = the cluster's default partition
account: null           # sbatch --account (the project to charge), if your cluster wants one
qos: null               # sbatch --qos
constraint: null        # sbatch --constraint, e.g. a GPU model: "a100"
gpus_per_job: 1         # sbatch --gpus-per-node: one GPU per cell (a cell vmaps its seeds)
cpus_per_job: 8         # sbatch --cpus-per-task (Gymnasium cells step their envs on the CPU)
mem_gb: 64              # sbatch --mem in GB; null = the partition's default
timeout_min: 1440       # sbatch --time in minutes; a longer cell is checkpointed and requeued
array_parallelism: 64   # cells running at once (sbatch --array=0-N%64)
# SLURM sends USR2 this many seconds before the time limit: the cell finishes its chunk,
# writes a checkpoint and submitit requeues the job. Give it more than one chunk
# (log_every env steps) plus one checkpoint write of the full replay buffer.
signal_delay_s: 180
max_num_timeout: 20     # how many times a job may be requeued after its time limit
job_name: cuer_jax      # sbatch --job-name
# Shell lines run on the node before the job, e.g. modules; the job's Python is the one
# running this command (or `python:`), so the virtualenv must sit on a shared file system.
setup: []
#  - module load cuda/12.4
python: null            # the interpreter on the nodes; null = this command's own
# Any other sbatch option, written without the leading dashes:
additional_parameters: {}
#  mail-type: END
#  mail-user: you@example.org
#  exclude: node017
