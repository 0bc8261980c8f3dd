defaults: [env_schema]
name: pendulum
num_envs: 1
