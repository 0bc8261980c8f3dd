# The thesis's SAC grid (section 3.2.3-3.2.4, figures 3.8-3.13): vanilla (uniform),
# PER, CUER and CUER+CER on its six Gymnasium tasks, with the protocol of configs/paper/
# (2x256, Adam 3e-4, batch 256, 25k random warm-up, 1M buffer, evaluation every 5k steps).
# The thesis ran 6 seeds and does not state its step budget; 1M is the TD3/SAC papers'.
# Run: python -m cuer_jax.experiment experiment=paper_sac [seeds=10] [total_steps=N]
name: paper_sac
description: "SAC x {uniform, PER, CUER, CUER+CER} x six Gymnasium tasks (thesis figures 3.8-3.13)"
overrides: [seeds=6]
axes:
  task:
    ant_v4: [paper=sac_ant_v4]
    halfcheetah_v4: [paper=sac_halfcheetah_v4]
    hopper_v4: [paper=sac_hopper_v4]
    humanoid_v4: [paper=sac_humanoid_v4]
    lunarlander_v3: [paper=sac_lunarlander_v3]
    walker2d_v4: [paper=sac_walker2d_v4]
  sampler:
    uniform: [sampler=uniform]
    per: [sampler=per]
    cuer: [sampler=cuer]
    cuer+cer: [sampler=cuer_cer]
