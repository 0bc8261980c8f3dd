# The default run: TD3 + CUER on our JAX Pendulum, fully jitted, about 5 minutes on 2 CPU cores.
# Every key is typed by cuer_jax/config.py; override any of them as key=value.
defaults:
  - train_schema
  - env: pendulum
  - algo: td3
  - sampler: cuer
  - paper: null
  - _self_
