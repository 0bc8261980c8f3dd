# @package _global_
# The thesis's protocol (section 3.2.2) for td3 on humanoid: 2x256 MLPs, Adam 3e-4, batch 256,
# 25k random warm-up steps, evaluation every 5k steps, one env and one update per step.
# The thesis does not state its step budget; 1M is the TD3/SAC papers' budget.
# Use: python -m cuer_jax.train paper=td3_humanoid sampler=cuer seeds=6
defaults:
  - override /env: humanoid
  - override /algo: td3
paper:
  source: "thesis section 3.2.2 (brax version of the task; the thesis's exact Gymnasium task is paper=td3_humanoid_v4)"
  seeds_in_thesis: 6
env:
  num_envs: 1
total_steps: 1000000
warmup_steps: 25000
batch_size: 256
grad_steps: 1
buffer_capacity: 1000000
eval_every: 5000
eval_episodes: 10
log_every: 5000
# a checkpoint holds every lane's 1M-slot buffers (seconds to write: BENCHMARKS "Checkpoints")
checkpoint_every: 100000
