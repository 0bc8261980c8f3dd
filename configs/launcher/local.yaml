# Each cell a process on this machine, `workers` at a time:
#   python -m cuer_jax.experiment experiment=pendulum_cpu launcher=local launcher.workers=2
#   python -m cuer_jax.experiment experiment=paper_td3_brax launcher=local \
#       launcher.workers=4 launcher.gpus=[0,1,2,3]          # one cell per GPU
kind: local
workers: 2              # cells running at once
# GPU ids shared out to the workers, gpus_per_worker each: worker i sees
# gpus[i*gpus_per_worker:(i+1)*gpus_per_worker] as CUDA_VISIBLE_DEVICES.
# [] leaves CUDA_VISIBLE_DEVICES as it is: on a GPU host every worker would then see (and
# preallocate memory on) every GPU, so name them. A repeated id shares a GPU: gpus=[0,0,0]
# runs three workers on GPU 0, each allocating up to 0.9/3 of its memory.
gpus: []
gpus_per_worker: 1
# CPU cores each worker is pinned to (XLA:CPU sizes its thread pool by them):
# null = an even share of the cores this command may use, 0 = no pinning.
cpus_per_worker: null
