# A grid a 2-core CPU can run (RESULTS.md): TD3 and SAC x {uniform, PER, CUER} on our JAX
# Pendulum, 10 seeds vmapped per cell, 12k env steps (1k random warm-up), evaluation of 10
# deterministic episodes every 1k steps. Smaller networks and a higher learning rate than the
# paper's protocol (64x64, 1e-3, batch 128: the settings tests/test_train.py checks learn) so
# that each cell takes minutes, not an hour (RESULTS.md: 83-237 s a cell, 14 min the grid, on
# 2 cores). The 100k buffer never wraps in 12k steps.
# Run: python -m cuer_jax.experiment experiment=pendulum_cpu progress=false
name: pendulum_cpu
description: "TD3/SAC x {uniform, PER, CUER} on JAX Pendulum, 10 seeds, 12k steps, 64x64 nets"
overrides: [env=pendulum, seeds=10, total_steps=12000, warmup_steps=1000, log_every=1000,
            eval_every=1000, eval_episodes=10, "algo.hidden_sizes=[64,64]", algo.actor_lr=1e-3,
            algo.critic_lr=1e-3, batch_size=128, buffer_capacity=100000]
axes:
  algo:
    td3: [algo=td3]
    sac: [algo=sac, algo.alpha_lr=1e-3]
  sampler:
    uniform: [sampler=uniform]
    per: [sampler=per]
    cuer: [sampler=cuer]
