"""cuer_jax: replay-centred off-policy RL in JAX (TD3/SAC; uniform, PER, CUER, CER replay).

Importing it changes no global setting; the command-line entry points set the XLA:CPU flags
of :mod:`cuer_jax.xla_flags`.
"""
