"""Flat draws (``cuer_jax.flat_random``) are jax.random's numbers, bit for bit."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cuer_jax import flat_random
from cuer_jax.agents import networks

SHAPES = [(5,), (3, 4), (2, 3, 2), (4, 1)]
DRAWS = {
    "uniform": (lambda k, s: flat_random.uniform(k, s, jnp.float32, -1.0, 2.0),
                lambda k, s: jax.random.uniform(k, s, jnp.float32, -1.0, 2.0)),
    "bits": (flat_random.bits, jax.random.bits),
}


@pytest.mark.parametrize("name", sorted(DRAWS))
def test_flat_draws_equal_the_shaped_draws(name: str) -> None:
    """Eagerly and vmapped over keys (a seed axis, as in the trainer)."""
    flat, shaped = DRAWS[name]
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    for shape in SHAPES:
        a, b = flat(keys[0], shape), shaped(keys[0], shape)
        assert a.shape == b.shape == shape and a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
        if len(shape) < 3:  # (the shaped draw of a 4-d vmapped shape takes seconds to compile)
            np.testing.assert_array_equal(jax.vmap(lambda k, s=shape: flat(k, s))(keys),
                                          jax.vmap(lambda k, s=shape: shaped(k, s))(keys))


def test_kernel_init_is_flax_fan_in_uniform() -> None:
    """The networks' kernels: flax's U(+-1/sqrt(fan_in)) initialiser's numbers exactly."""
    reference = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")
    key = jax.random.PRNGKey(0)
    for shape in [(3, 16), (16, 1), (7, 5)]:
        kernel = networks.default_kernel_init(key, shape)
        np.testing.assert_array_equal(kernel, reference(key, shape))
        assert np.abs(kernel).max() <= 1 / np.sqrt(shape[0])
    with pytest.raises(ValueError, match=r"for Dense kernels \[in, out\], got \(2, 3, 4\)"):
        networks.default_kernel_init(key, (2, 3, 4))
