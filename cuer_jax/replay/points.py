"""Uniform integers below a run-time bound, from 32-bit random words, in plain jnp ops.

CUER's draw points lie in ``[0, total)`` where the quota total changes after every batch, so
when a whole iteration's batches are drawn in one GPU kernel (``gpu_tree.draw_and_consume``)
the bound is known only inside the kernel. The random words are drawn up front
(``draw_words``) and mapped by ``below``, which uses only uint32 multiplies, shifts and adds:
it runs the same in XLA and inside a Pallas kernel, without 64-bit types.

``below`` is ``floor(x * span / 2**64)`` for the 64-bit number ``x = hi * 2**32 + lo``: each
value in ``[0, span)`` has ``floor`` or ``ceil`` of ``2**64 / span`` preimages, a relative
bias of at most ``span / 2**64`` (< 1.2e-10 for any int32 span).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from cuer_jax import flat_random

Array = jax.Array

_LOW16 = 0xFFFF


def draw_words(key: Array, shape: tuple[int, ...]) -> Array:
    """uint32 ``[2, *shape]``: the (high, low) words of one 64-bit random number each."""
    return flat_random.bits(key, (2, *shape), jnp.uint32)


def below(hi: Array, lo: Array, span: Array) -> Array:
    """int32 in ``[0, span)`` from uint32 words ``hi``, ``lo`` (broadcast together) and int32
    ``span >= 1`` (``span < 2**31``)."""
    low16 = jnp.asarray(_LOW16, jnp.uint32)
    s = jnp.asarray(span).astype(jnp.uint32)
    x_limbs = (lo & low16, lo >> 16, hi & low16, hi >> 16)  # little-endian 16-bit limbs
    s_limbs = (s & low16, s >> 16)
    zero = jnp.zeros(jnp.broadcast_shapes(jnp.shape(hi), jnp.shape(lo), jnp.shape(span)),
                     jnp.uint32)
    # Column sums of the 16x16-bit partial products, split into 16-bit halves so no column
    # overflows (each holds at most four 16-bit parts plus the carry).
    columns = [zero] * 6
    for i, x in enumerate(x_limbs):
        for j, y in enumerate(s_limbs):
            product = x * y  # < 2**32: exact in uint32
            columns[i + j] = columns[i + j] + (product & low16)
            columns[i + j + 1] = columns[i + j + 1] + (product >> 16)
    carry, limbs = zero, []
    for column in columns:
        column = column + carry
        limbs.append(column & low16)
        carry = column >> 16
    # Bits 64..95 of the 96-bit product: limbs 4 and 5 (< span < 2**31, so int32 is exact).
    return ((limbs[5] << 16) | limbs[4]).astype(jnp.int32)
