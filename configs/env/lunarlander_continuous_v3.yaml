defaults: [env_schema]
# Gymnasium LunarLanderContinuous-v3 (Box2D; the thesis ran v2), stepped on the host by the host loop
name: LunarLanderContinuous-v3
num_envs: 1
backend: gymnasium
