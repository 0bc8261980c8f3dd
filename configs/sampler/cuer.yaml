# CUER as integer quotas: K = batch_size * grad_steps / num_envs unless initial_quota is set.
defaults: [cuer_schema]
name: cuer
initial_quota: null
