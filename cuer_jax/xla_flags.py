"""The XLA:CPU flags the command-line entry points set: ``python -m cuer_jax.train``, the
experiment runner, its worker processes. Importing ``cuer_jax`` sets none.

A library user who wants the numbers those commands give calls :func:`apply` before the
first JAX computation (XLA reads ``XLA_FLAGS`` when its backend starts)::

    import cuer_jax.xla_flags
    cuer_jax.xla_flags.apply()

- ``xla_cpu_experimental_ynn_fusion_type=`` (empty: off): YNNPACK's reduction fusions sum in
  an order that depends on the whole vmapped shape, so a seed's numbers would change with the
  seeds or devices beside it (docs/sweeps.md, "What is bit-identical").
- ``xla_cpu_use_fusion_emitters=false`` (jaxlib 0.10 only; later jaxlibs lack the flag and
  abort on it): the MLIR emitters round a fusion by the program around it.
- ``xla_backend_extra_options=xla_cpu_disable_loop_unrolling``: shorter compiles; XLA:CPU
  only. What the two cost a long run: BENCHMARKS.md, "CPU, 16 seeds of JAX Pendulum".

A flag already in ``XLA_FLAGS`` is left as it is (``--xla_backend_extra_options=xla_none``
compiles with unrolling). GPU programs are unaffected.
"""

from __future__ import annotations

import os
from importlib import metadata


def flags() -> dict[str, str]:
    """The flags for the installed jaxlib: name -> value."""
    out = {"xla_cpu_experimental_ynn_fusion_type": "",
           "xla_backend_extra_options": "xla_cpu_disable_loop_unrolling"}
    try:
        if metadata.version("jaxlib").startswith("0.10."):
            out["xla_cpu_use_fusion_emitters"] = "false"
    except metadata.PackageNotFoundError:  # no jaxlib metadata: leave XLA's default
        pass
    return out


def apply() -> None:
    """Add to ``XLA_FLAGS`` each of :func:`flags` that it does not set yet."""
    for name, value in flags().items():
        current = os.environ.get("XLA_FLAGS", "")
        if name not in current:
            os.environ["XLA_FLAGS"] = f"{current} --{name}={value}".strip()
