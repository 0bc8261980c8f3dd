# The thesis's buffer-size ablation (section 3.2.5, figures 3.15-3.20): TD3 with vanilla
# (uniform) replay at 100k and 250k transitions against CUER at the protocol's 1M, on the
# six Gymnasium tasks. The thesis's claim: a smaller vanilla buffer does not give CUER's
# benefit.
# Run: python -m cuer_jax.experiment experiment=paper_buffer_ablation
name: paper_buffer_ablation
description: "TD3: vanilla replay with 100k and 250k buffers vs CUER (thesis figures 3.15-3.20)"
overrides: [seeds=6]
axes:
  task:
    ant_v4: [paper=td3_ant_v4]
    halfcheetah_v4: [paper=td3_halfcheetah_v4]
    hopper_v4: [paper=td3_hopper_v4]
    humanoid_v4: [paper=td3_humanoid_v4]
    lunarlander_v3: [paper=td3_lunarlander_v3]
    walker2d_v4: [paper=td3_walker2d_v4]
  sampler:
    uniform_100k: [sampler=uniform, buffer_capacity=100000]
    uniform_250k: [sampler=uniform, buffer_capacity=250000]
    cuer: [sampler=cuer]
