"""Suite-wide set-up: one persistent XLA compilation cache for the whole run.

Many tests compile the same program (a resumed CLI run recompiles what the killed one had
compiled; several tests build the same small trainer). Every process of the run, pytest-xdist
workers and the CLI subprocesses the tests start, shares one cache directory, so each
executable is compiled once per run. The cache only stores compiled executables, keyed by the
program, the compile options and the jax/jaxlib versions, so it cannot change a number.

By default the cache is a fresh temporary directory per run (a fresh clone measures what a
user waits). Set ``JAX_COMPILATION_CACHE_DIR`` to keep it across runs.
"""

from __future__ import annotations

import os
import shutil
import tempfile

from cuer_jax import xla_flags

# Set before any test module imports jax: jax reads these when it is first imported, and the
# subprocesses the tests start inherit them through os.environ.
_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="cuer_jax_xla_cache_")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
# The commands' XLA:CPU flags, for the tests that train in this process (and the
# subprocesses, which inherit them): a test compares its numbers with a command's.
xla_flags.apply()


def pytest_unconfigure(config) -> None:
    # The controller (or the only process) made the directory; xdist workers inherit it.
    if _OWN_CACHE and not hasattr(config, "workerinput"):
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
