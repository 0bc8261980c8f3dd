# TD3 (Fujimoto et al. 2018) with the thesis's settings (section 3.2.2).
defaults: [td3_schema]
name: td3
hidden_sizes: [256, 256]
actor_lr: 3.0e-4
critic_lr: 3.0e-4
gamma: 0.99
tau: 0.005
policy_noise: 0.2
noise_clip: 0.5
policy_delay: 2
exploration_noise: 0.1
