# pendulum_cpu's grid on Gymnasium's Pendulum-v1 through the host loop (cuer_jax/host_loop.py):
# TD3 and SAC x {uniform, PER, CUER}, 10 seeds, 12k env steps, 64x64 nets (RESULTS.md).
# Needs the gym extra (pip install -e ".[gym]").
# Run: python -m cuer_jax.experiment experiment=pendulum_v1_cpu progress=false
name: pendulum_v1_cpu
description: "TD3/SAC x {uniform, PER, CUER} on Gymnasium Pendulum-v1, 10 seeds, 12k steps, 64x64 nets"
overrides: [env=pendulum_v1, seeds=10, total_steps=12000, warmup_steps=1000, log_every=1000,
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
