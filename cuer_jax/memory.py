"""Whether a run's train state fits its devices, asked before anything is allocated.

A state larger than a device's memory would otherwise fail in the middle of start-up with an
allocator's traceback (on a GPU), or be killed by the kernel's OOM killer part-way into the
run (on a CPU, where the buffers are touched a slot at a time). The replay buffers are nearly
all of it: capacity x lanes x the bytes of one stored transition.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np

from cuer_jax.config import ConfigError

GB = 1e9


def tree_bytes(tree: Any) -> int:
    """Bytes of every array leaf of ``tree`` (arrays or ``jax.ShapeDtypeStruct``s)."""
    return int(sum(np.prod(x.shape, dtype=np.int64) * np.dtype(x.dtype).itemsize
                   for x in jax.tree.leaves(tree)))


def device_bytes(device: jax.Device) -> int | None:
    """Memory ``device`` may allocate: the allocator's limit on an accelerator, the host's
    physical memory on a CPU; None where neither is known."""
    try:
        stats = device.memory_stats()
    except Exception:  # a device of another process, or a backend without the query
        stats = None
    if stats and stats.get("bytes_limit"):
        return int(stats["bytes_limit"])
    if device.platform == "cpu" and hasattr(os, "sysconf"):
        try:
            return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        except (ValueError, OSError):
            return None
    return None


def check_fits(template: Any, devices: list[jax.Device], lanes: int, capacity: int) -> None:
    """A ConfigError naming the sizes and the keys to change if the train state shaped like
    ``template`` (``lanes`` lanes spread evenly over ``devices``) exceeds one device's memory.

    ``template``: the vmapped train state's shapes (its ``storage`` the replay buffers);
    ``capacity``: the slots of each lane's buffer."""
    per_device = tree_bytes(template) / len(devices)
    have = device_bytes(devices[0])
    if have is None or per_device <= have:
        return
    storage = tree_bytes(template.storage)
    slot = storage / (lanes * capacity)
    first = devices[0]
    where = (f"each of {len(devices)} devices" if len(devices) > 1
             else f"{first.platform}:{first.id}")
    raise ConfigError(
        f"the train state needs {per_device / GB:.1f} GB per device but {where} has "
        f"{have / GB:.1f} GB: its replay buffers are {storage / GB:.1f} GB ({lanes} lanes x "
        f"{capacity:,} slots x {slot:,.0f} bytes). Lower buffer_capacity or the lanes (seeds, "
        "the sweep's points), or split the lanes over processes (distributed.num_processes) "
        "or devices (devices)" + ("" if first.platform == "cpu" else
                                  "; XLA_PYTHON_CLIENT_MEM_FRACTION sets how much of a GPU's "
                                  "memory JAX may take"))
