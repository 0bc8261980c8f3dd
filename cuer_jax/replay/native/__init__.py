"""The sum-tree's XLA:CPU custom calls (``sumtree_cpu.cc``): a whole descent, a whole recompute.

XLA:CPU runs a batched descent as ~8 small ops per tree level and pays a fixed cost for each;
for B = 256 draws that overhead is most of the time. These kernels do the same work in one call
each. They follow the rules of ``cuer_jax.replay.sumtree`` exactly (the pure-JAX path is the
reference; tests compare the two).

The library is compiled from the shipped source with the system C++ compiler on first use
(a few seconds) and cached under ``$CUER_JAX_CACHE`` (default ``~/.cache/cuer_jax``), keyed by
the source, jaxlib version and compiler, so the package stays pure Python. ``available()``
says whether it could be built; ``sumtree``'s "auto" method falls back to pure JAX (with one
warning) when it cannot.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array
SOURCE = Path(__file__).with_name("sumtree_cpu.cc")
DESCEND = "cuer_sumtree_descend"
UPDATE = "cuer_sumtree_update"
SET_MAX, ADD, ADD_CLAMP = 0, 1, 2  # UpdateOp in sumtree_cpu.cc


class NativeBuildError(RuntimeError):
    """The custom-call library could not be compiled or loaded."""


def _compiler() -> str:
    cxx = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")
    if not cxx or not shutil.which(cxx):
        raise NativeBuildError(f"no C++ compiler found ({cxx or 'c++/g++ not on PATH'}): "
                               "install g++ or set CXX")
    return cxx


def _library_path(cxx: str) -> Path:
    import jaxlib

    key = hashlib.sha256(SOURCE.read_bytes() + jaxlib.__version__.encode() + cxx.encode())
    cache = Path(os.environ.get("CUER_JAX_CACHE", Path.home() / ".cache" / "cuer_jax"))
    return cache / f"sumtree_cpu_{key.hexdigest()[:16]}.so"


def _build(cxx: str, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    # Compile to a private name, then rename: concurrent processes never load a partial file.
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    cmd = [cxx, "-O2", "-std=c++17", "-fPIC", "-shared", "-w", f"-I{jax.ffi.include_dir()}",
           str(SOURCE), "-o", tmp]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        if proc.returncode != 0:
            raise NativeBuildError(f"compiling {SOURCE.name} failed: {proc.stderr[-2000:]}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


@functools.cache
def _load() -> None:
    """Build (once per cache), load and register the custom calls; raises NativeBuildError."""
    try:
        cxx = _compiler()
        path = _library_path(cxx)
        if not path.exists():
            _build(cxx, path)
        lib = ctypes.cdll.LoadLibrary(str(path))
    except (OSError, subprocess.SubprocessError) as err:
        raise NativeBuildError(str(err)) from None
    jax.ffi.register_ffi_target(DESCEND, jax.ffi.pycapsule(lib.CuerSumtreeDescend),
                                platform="cpu")
    jax.ffi.register_ffi_target(UPDATE, jax.ffi.pycapsule(lib.CuerSumtreeUpdate),
                                platform="cpu")


@functools.cache
def available() -> bool:
    """Whether the kernels are usable here (warns once with the reason when not)."""
    try:
        _load()
        return True
    except NativeBuildError as err:
        warnings.warn(f"cuer_jax: the native sum-tree kernels are unavailable ({err}); using "
                      "the pure-JAX sum-tree on CPU (slower)", RuntimeWarning, stacklevel=2)
        return False


def descend(levels: tuple[Array, ...], u: Array) -> Array:
    """Leaf index [B] int32 for each point ``u`` [B] (levels root first, same dtype as u)."""
    _load()
    call = jax.ffi.ffi_call(DESCEND, jax.ShapeDtypeStruct(u.shape, jnp.int32),
                            vmap_method="broadcast_all")
    return call(u, *levels)


def update(levels: tuple[Array, ...], index: Array, value: Array, op: int,
           floor: Array | float | int = 0) -> tuple[Array, ...]:
    """Every level after writing leaves ``index`` [B] and recomputing their ancestors.

    ``op``: SET_MAX (duplicates keep the largest value), ADD (duplicates accumulate) or
    ADD_CLAMP (ADD, then touched leaves are raised to ``floor``). The results alias the inputs
    (in place when XLA can donate them): O(B * depth * k) work, not O(capacity).
    """
    _load()
    dtype = levels[-1].dtype
    call = jax.ffi.ffi_call(
        UPDATE, [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in levels],
        vmap_method="broadcast_all",
        input_output_aliases={3 + d: d for d in range(len(levels))})
    return tuple(call(index.astype(jnp.int32), jnp.asarray(value, dtype),
                      jnp.asarray(floor, dtype), *levels, op=np.int32(op)))
