defaults: [env_schema]
# Gymnasium HalfCheetah-v4 (MuJoCo C), stepped on the host by the host loop (cuer_jax/host_loop.py)
name: HalfCheetah-v4
num_envs: 1
backend: gymnasium
