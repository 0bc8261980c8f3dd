"""cuer_jax: replay-centred off-policy RL in JAX (TD3/SAC; uniform, PER, CUER, CER replay)."""

import os as _os

# XLA:CPU hands large reductions to YNNPACK fusions whose summation order depends on the whole
# (vmapped) shape, so a seed's numbers would change with the number of seeds run beside it or
# the devices they are sharded over (tests/test_sharding.py). Plain XLA reductions do not.
# XLA reads the flag when its CPU backend starts: import cuer_jax before running JAX code.
# The flag exists in jaxlib 0.10-0.12 (pyproject pins jax<0.13; XLA aborts on unknown flags).
_YNN_FLAG = "xla_cpu_experimental_ynn_fusion_type"
if _YNN_FLAG not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = f"{_os.environ.get('XLA_FLAGS', '')} --{_YNN_FLAG}=".strip()
