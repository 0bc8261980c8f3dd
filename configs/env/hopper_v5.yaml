defaults: [env_schema]
# Gymnasium Hopper-v5 (MuJoCo C), stepped on the host by the host loop (cuer_jax/host_loop.py)
name: Hopper-v5
num_envs: 1
backend: gymnasium
