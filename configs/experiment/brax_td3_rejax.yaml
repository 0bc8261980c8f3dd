# TD3 x {uniform, PER, CUER} on three brax tasks at the sizes of rejax 0.1.3's tuned brax
# TD3 (benchmarks/train_step.py's rejax_hopper preset): 128 envs, 128 gradient steps per
# iteration, batch 256, a 2^20 buffer, 64x64 networks, policy delay 3; 16 vmapped seeds,
# 2^20 env steps, 10 evaluation episodes every 65,536 steps. For GPUs (a cell is minutes on
# an H100, hours on a CPU).
# Run: python -m cuer_jax.experiment experiment=brax_td3_rejax only='hopper__*'
name: brax_td3_rejax
description: "TD3 x {uniform, PER, CUER} x brax {hopper, walker2d, halfcheetah}, rejax's sizes, 16 seeds, 1M steps"
overrides: [env.backend=positional, env.num_envs=128, grad_steps=128, batch_size=256,
            buffer_capacity=1048576, "algo.hidden_sizes=[64,64]", algo.policy_delay=3,
            algo.actor_lr=1.8789e-4, algo.critic_lr=1.8789e-4, algo.gamma=0.995,
            algo.exploration_noise=0.5, algo.policy_noise=0.8, warmup_steps=8192,
            log_every=8192, eval_every=65536, eval_episodes=10, total_steps=1048576,
            checkpoint_every=0, seeds=16, progress=false]
axes:
  task:
    hopper: [env=hopper]
    walker2d: [env=walker2d]
    halfcheetah: [env=halfcheetah]
  sampler:
    uniform: [sampler=uniform]
    per: [sampler=per]
    cuer: [sampler=cuer]
