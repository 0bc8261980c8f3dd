defaults: [env_schema]
name: pointmass
num_envs: 1
