# @package _global_
# The thesis's protocol (section 3.2.2) for sac on Gymnasium Humanoid-v4, the thesis's exact task
# (MuJoCo C on the host, cuer_jax/host_loop.py): 2x256 MLPs, Adam 3e-4, batch 256, 25k random
# warm-up steps, evaluation every 5k steps, one env and one update per step.
# The thesis does not state its step budget; 1M is the TD3/SAC papers' budget.
# Use: python -m cuer_jax.train paper=sac_humanoid_v4 sampler=cuer seeds=6
defaults:
  - override /env: humanoid_v4
  - override /algo: sac
paper:
  source: "thesis section 3.2.2, Gymnasium Humanoid-v4"
  seeds_in_thesis: 6
  thesis_says: "figure 3.11: CUER's gains are less pronounced: better returns than vanilla replay and PER, the differences minimal, the variance similar."
env:
  num_envs: 1
total_steps: 1000000
warmup_steps: 25000
batch_size: 256
grad_steps: 1
buffer_capacity: 1000000
eval_every: 5000
eval_episodes: 5  # the thesis: "five test episodes" every 5,000 steps
log_every: 5000
# a checkpoint holds every lane's 1M-slot buffers (seconds to write: BENCHMARKS "Checkpoints")
checkpoint_every: 100000
