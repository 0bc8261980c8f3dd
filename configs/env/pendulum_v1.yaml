defaults: [env_schema]
# Gymnasium Pendulum-v1 stepped on the host by the host loop (env=pendulum is our JAX port)
name: Pendulum-v1
num_envs: 1
backend: gymnasium
