# SAC (Haarnoja et al. 2018) with automatic entropy tuning, target entropy -|A|.
defaults: [sac_schema]
name: sac
hidden_sizes: [256, 256]
actor_lr: 3.0e-4
critic_lr: 3.0e-4
alpha_lr: 3.0e-4
gamma: 0.99
tau: 0.005
init_alpha: 1.0
target_entropy: null
