# A CPU-sized analogue of the thesis's buffer-size ablation (paper_buffer_ablation.yaml):
# TD3 on our JAX Pendulum with vanilla (uniform) replay in 2k and 5k buffers, which wrap
# several times in 12k steps, against CUER with the full 100k buffer; otherwise the settings
# of pendulum_cpu.yaml (10 seeds, 64x64 nets). RESULTS.md.
# Run: python -m cuer_jax.experiment experiment=pendulum_buffer_cpu progress=false
name: pendulum_buffer_cpu
description: "TD3 on JAX Pendulum: vanilla replay with 2k and 5k buffers vs CUER with 100k"
overrides: [env=pendulum, algo=td3, seeds=10, total_steps=12000, warmup_steps=1000,
            log_every=1000, eval_every=1000, eval_episodes=10, "algo.hidden_sizes=[64,64]",
            algo.actor_lr=1e-3, algo.critic_lr=1e-3, batch_size=128]
axes:
  sampler:
    uniform_2k: [sampler=uniform, buffer_capacity=2000]
    uniform_5k: [sampler=uniform, buffer_capacity=5000]
    cuer: [sampler=cuer, buffer_capacity=100000]
