# PER as in the LAP/PAL TD3 code: alpha 0.6, beta 0.4 -> 1 over training, new items at max.
defaults: [per_schema]
name: per
alpha: 0.6
eps: 1.0e-6
beta_start: 0.4
