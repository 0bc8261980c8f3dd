# The SAC grid of paper_sac.yaml on brax's versions of the tasks (jitted end to end;
# for GPUs). Brax's models and rewards differ from the MuJoCo tasks the thesis ran, and
# LunarLander has no brax version, so this grid has five tasks.
# Run: python -m cuer_jax.experiment experiment=paper_sac_brax
name: paper_sac_brax
description: "SAC x {uniform, PER, CUER, CUER+CER} x five brax tasks"
overrides: [seeds=6]
axes:
  task:
    ant: [paper=sac_ant]
    halfcheetah: [paper=sac_halfcheetah]
    hopper: [paper=sac_hopper]
    humanoid: [paper=sac_humanoid]
    walker2d: [paper=sac_walker2d]
  sampler:
    uniform: [sampler=uniform]
    per: [sampler=per]
    cuer: [sampler=cuer]
    cuer+cer: [sampler=cuer_cer]
