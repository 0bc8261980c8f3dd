# The TD3 grid of paper_td3.yaml on brax's versions of the tasks (jitted end to end;
# for GPUs). Brax's models and rewards differ from the MuJoCo tasks the thesis ran, and
# LunarLander has no brax version, so this grid has five tasks.
# Run: python -m cuer_jax.experiment experiment=paper_td3_brax
name: paper_td3_brax
description: "TD3 x {uniform, PER, CUER, CUER+CER} x five brax tasks"
overrides: [seeds=6]
axes:
  task:
    ant: [paper=td3_ant]
    halfcheetah: [paper=td3_halfcheetah]
    hopper: [paper=td3_hopper]
    humanoid: [paper=td3_humanoid]
    walker2d: [paper=td3_walker2d]
  sampler:
    uniform: [sampler=uniform]
    per: [sampler=per]
    cuer: [sampler=cuer]
    cuer+cer: [sampler=cuer_cer]
