"""``jax.random`` draws of any shape, drawn as a flat vector and reshaped.

XLA:CPU compiles a threefry draw of a multi-dimensional shape slowly: a ``[16, 16]`` kernel
vmapped over two seeds took 2.6 s against 0.3 s for the same bits drawn flat (jax 0.10,
2-core CPU), and a trainer's init draws one per layer of every network. jax's threefry
numbers the bits of a draw by their flat index, so a flat draw reshaped gives exactly the
numbers of the shaped draw (tests/test_flat_random.py checks it, vmapped too).

There is no ``normal``: its inverse error function is float arithmetic that XLA fuses with
the ops around it, and inside a trainer a flat normal came out an ulp away from the shaped
one. ``uniform``'s arithmetic is exact for the bounds used here (a power-of-two span).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp

Array = jax.Array


def uniform(key: Array, shape: Sequence[int], dtype: Any = jnp.float32, minval: Any = 0.0,
            maxval: Any = 1.0) -> Array:
    """``jax.random.uniform(key, shape, dtype, minval, maxval)``, drawn flat."""
    shape = tuple(shape)
    return jax.random.uniform(key, (math.prod(shape),), dtype, minval, maxval).reshape(shape)


def bits(key: Array, shape: Sequence[int], dtype: Any = jnp.uint32) -> Array:
    """``jax.random.bits(key, shape, dtype)``, drawn flat."""
    shape = tuple(shape)
    return jax.random.bits(key, (math.prod(shape),), dtype).reshape(shape)
