# A small grid to check the pipeline end to end (experiment -> report): TD3 on the point-mass
# env, uniform vs CUER, 2 seeds, 3k env steps with tiny networks; about a minute on 2 CPU
# cores, mostly compiling the two trainers.
# Run: python -m cuer_jax.experiment experiment=smoke && python -m cuer_jax.report runs/smoke/*
name: smoke
description: "TD3 x {uniform, CUER} on pointmass, 2 seeds, 3k steps (pipeline check)"
overrides: [env=pointmass, seeds=2, total_steps=3000, warmup_steps=1000, log_every=500,
            eval_every=500, eval_episodes=2, "algo.hidden_sizes=[16,16]", batch_size=32,
            buffer_capacity=4000, progress=false, tensorboard=false]
axes:
  task:
    pointmass: []
  sampler:
    uniform: [sampler=uniform]
    cuer: [sampler=cuer]
