"""Seeds over devices: the vmapped seed axis of the train state, sharded with ``jax.sharding``.

Seeds are independent, so each device runs the single-device program on its block of
``seeds / devices`` of them (``loop.compile_trainer``), and the state stays one jax.Array per
leaf, sharded over a 1-D mesh of the local devices. Multi-host runs (``jax.distributed``)
give each process a contiguous block of the global seeds on its own local devices (see
``process_seeds``); keys are always derived from the global seed index, so a seed's numbers
do not depend on where it runs.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

SEED_AXIS = "seeds"


class SeedPlacement(NamedTuple):
    """Which global seeds this process runs, and how they lie on its devices."""

    first_seed: int  # global index of this process's first seed
    num_seeds: int  # seeds run by this process
    sharding: NamedSharding | None  # None: one device, nothing to shard


def resolve_devices(requested: int | None, seeds: int, available: int) -> int:
    """How many local devices to spread ``seeds`` over; a ValueError names the fix.

    ``requested=None`` uses every local device when they divide the seeds, else one device
    per seed up to ``available`` if that divides them; an explicit number must divide them.
    """
    if requested is not None:
        if requested < 1:
            raise ValueError(f"devices must be >= 1, got {requested}")
        if requested > available:
            raise ValueError(f"devices={requested} but only {available} "
                             f"{jax.default_backend()} device(s) are visible: lower devices "
                             "or leave it unset to use all of them")
        if seeds % requested:
            raise ValueError(f"seeds ({seeds}) do not divide over devices={requested}: set "
                             f"seeds to a multiple of {requested} or change devices")
        return requested
    usable = min(available, seeds)
    if seeds % usable:
        divisors = [d for d in range(usable, 0, -1) if seeds % d == 0]
        raise ValueError(f"seeds ({seeds}) do not divide over the {available} visible devices: "
                         f"set seeds to a multiple of {available}, or devices to one of "
                         f"{divisors}")
    return usable


def seed_sharding(num_devices: int) -> NamedSharding | None:
    """Leading-axis sharding of every state leaf over the first ``num_devices`` local devices."""
    if num_devices == 1:
        return None
    mesh = Mesh(np.array(jax.local_devices()[:num_devices]), (SEED_AXIS,))
    return NamedSharding(mesh, PartitionSpec(SEED_AXIS))


def process_seeds(seeds: int, process_id: int, num_processes: int) -> tuple[int, int]:
    """(first global seed, count) of ``process_id``'s contiguous block; must divide evenly."""
    if not 0 <= process_id < num_processes:
        raise ValueError(f"process id {process_id} is outside [0, {num_processes})")
    if seeds % num_processes:
        raise ValueError(f"seeds ({seeds}) do not divide over {num_processes} processes: set "
                         f"seeds to a multiple of {num_processes}")
    per = seeds // num_processes
    return process_id * per, per


def placement(seeds: int, devices: int | None, process_id: int = 0,
              num_processes: int = 1) -> SeedPlacement:
    """This process's seeds and their sharding over its local devices."""
    first, count = process_seeds(seeds, process_id, num_processes)
    num_devices = resolve_devices(devices, count, jax.local_device_count())
    return SeedPlacement(first, count, seed_sharding(num_devices))
