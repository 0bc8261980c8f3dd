defaults: [env_schema]
name: ant
num_envs: 1
backend: null   # brax's default pipeline for this task; e.g. env.backend=mjx or positional
