# @package _global_
# The thesis's protocol (section 3.2.2) for td3 on Gymnasium LunarLanderContinuous-v3
# (the thesis ran v2, which Gymnasium 1.x replaced by v3; Box2D on the host,
# cuer_jax/host_loop.py): 2x256 MLPs, Adam 3e-4, batch 256, 25k random warm-up steps,
# evaluation every 5k steps, one env and one update per step.
# The thesis does not state its step budget; 1M is the TD3/SAC papers' budget.
# Use: python -m cuer_jax.train paper=td3_lunarlander_v3 sampler=cuer seeds=6
defaults:
  - override /env: lunarlander_continuous_v3
  - override /algo: td3
paper:
  source: "thesis section 3.2.2, Gymnasium LunarLanderContinuous-v3 (v2 in the thesis)"
  seeds_in_thesis: 6
  thesis_says: "figure 3.6: CUER significantly outperforms vanilla replay and PER: higher returns reached much faster, with less variance. Buffer ablation, figure 3.19: vanilla replay with a 100k or 250k buffer does not match CUER."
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
