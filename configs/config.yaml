# The default run: TD3 + CUER on our JAX Pendulum, fully jitted; about 20 s to 1.5 minutes on a
# 2-core CPU (README), most of it XLA compiling the trainer.
# Every key is typed by cuer_jax/config.py; override any of them as key=value.
defaults:
  - train_schema
  - env: pendulum
  - algo: td3
  - sampler: cuer
  - paper: null
  - _self_
