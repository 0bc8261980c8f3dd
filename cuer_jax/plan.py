"""A run planned once, from its validated config: the lanes, this process's share of them and
their devices, the program config that compiles, and the backend that steps the envs.

The driver (``cuer_jax.driver``), both backends and the run's writer take the plan; none of
them derives lanes, placement or backend from the config again. A lane is one seed of one
swept value point (``cuer_jax.sweep``): lane ``i`` runs seed ``i % seeds`` of point
``i // seeds``; without a sweep the lanes are the seeds.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cuer_jax import sweep
from cuer_jax.build import seed_keys
from cuer_jax.config import ConfigError, TrainConfig
from cuer_jax.envs import uses_host_loop
from cuer_jax.sharding import SeedPlacement, process_seeds
from cuer_jax.sharding import placement as seed_placement

JIT, HOST = "jit", "host"  # JAX envs inside the jitted loop; Gymnasium envs on the host


class RunPlan(NamedTuple):
    """What a run trains, where, and with which backend (built by :func:`make`)."""

    config: TrainConfig  # validated, the sweep included
    program: TrainConfig  # what compiles: swept keys at their largest (sweep.program_config)
    backend: str  # JIT or HOST
    lane_seeds: np.ndarray  # int [lanes]: every lane's seed index, all processes
    lane_points: tuple[dict[str, Any], ...]  # every lane's swept values ({} without a sweep)
    point_lanes: tuple[tuple[dict[str, Any], slice], ...]  # each value point and its lanes
    where: SeedPlacement  # this process's block of lanes and its devices
    # Each lane group's program (one unless sweep.sampler.name is swept) and its lanes among
    # this process's; ``program`` is the first group's.
    groups: tuple[tuple[TrainConfig, slice], ...] = ()

    @property
    def lanes(self) -> int:
        """Lanes of the whole run (every process)."""
        return len(self.lane_seeds)

    @property
    def local_lanes(self) -> int:
        """This process's lanes."""
        return self.where.num_seeds

    @property
    def local(self) -> slice:
        """This process's lanes, as global indices."""
        return slice(self.where.first_seed, self.where.first_seed + self.where.num_seeds)

    @property
    def swept(self) -> bool:
        return bool(self.config.sweep)

    @property
    def group_lanes(self) -> tuple[slice, ...]:
        """The lanes of each lane group (``groups``)."""
        return tuple(lanes for _, lanes in self.groups)

    @property
    def group_names(self) -> tuple[str, ...]:
        """The sampler of each lane group (``groups``)."""
        return tuple(program.sampler.name for program, _ in self.groups)

    def group_states(self, state: Any) -> list[Any]:
        """The train state of each lane group, in lane order (:func:`split_groups`)."""
        return split_groups(self.group_names, self.group_lanes, state)

    def join_groups(self, states: list[Any]) -> Any:
        """The inverse of :meth:`group_states`."""
        return join_groups(self.group_names, states)

    def keys(self) -> jax.Array:
        """This process's lane keys ``[local lanes, 2]``: lane i gets the key of its seed, as
        the run without the sweep gives that seed."""
        return seed_keys(self.config.seed, self.config.seeds)[self.lane_seeds][self.local]


def split_groups(names: tuple[str, ...], lanes: tuple[slice, ...], state: Any) -> list[Any]:
    """Each lane group's train state, in lane order: ``state`` itself for one group. With
    several (``sweep.sampler.name``) the state is one ``TrainState`` whose ``sampler`` and
    ``storage`` are dicts by group name and whose other fields have every lane; a group's
    state is its lanes of those and its own sampler and storage."""
    if len(names) == 1:
        return [state]
    return [state._replace(**{k: jax.tree.map(lambda x, sl=sl: x[sl], getattr(state, k))
                              for k in _ALL_LANES},
                           sampler=state.sampler[name], storage=state.storage[name])
            for name, sl in zip(names, lanes, strict=True)]


def join_groups(names: tuple[str, ...], states: list[Any]) -> Any:
    """The inverse of :func:`split_groups`."""
    if len(names) == 1:
        return states[0]
    joined = {k: jax.tree.map(lambda *x: jnp.concatenate(x), *[getattr(s, k) for s in states])
              for k in _ALL_LANES}
    return states[0]._replace(**joined, sampler=dict(zip(names, [s.sampler for s in states],
                                                         strict=True)),
                              storage=dict(zip(names, [s.storage for s in states],
                                               strict=True)))


_ALL_LANES = ("agent", "env", "key", "env_steps", "grad_steps")  # TrainState's fields over L


def make(config: TrainConfig, process_id: int = 0, num_processes: int = 1) -> RunPlan:
    """The plan of ``config`` (validated) for process ``process_id`` of ``num_processes``; a
    ConfigError names what cannot be placed."""
    backend = HOST if uses_host_loop(config.env.name, config.env.backend) else JIT
    lanes = sweep.num_lanes(config)
    if backend == HOST:
        # Gymnasium envs step on this process's host; its lanes run as one program on one
        # device (several processes: a block of the lanes each).
        if config.devices not in (None, 1):
            raise ConfigError(f"devices={config.devices}: a Gymnasium env's lanes run on one "
                              "device per process; leave devices unset, or split the lanes "
                              "over processes (distributed.num_processes)")
        try:
            first, count = process_seeds(lanes, process_id, num_processes)
        except ValueError as err:
            raise ConfigError(f"{err} (config keys seeds, distributed.num_processes)") from None
        where = SeedPlacement(first, count, None)
    else:
        try:
            where = seed_placement(lanes, config.devices, process_id, num_processes)
        except ValueError as err:
            raise ConfigError(f"{err} (config keys seeds, devices)") from None
    groups = sweep.group_programs(config)
    if len(groups) == 1:  # a process's block of a run of one program (sweeps: one process)
        groups = [(groups[0][0], slice(0, where.num_seeds))]
    return RunPlan(config, groups[0][0], backend, sweep.lane_seeds(config),
                   tuple(sweep.lane_points(config)), tuple(sweep.point_lanes(config)), where,
                   tuple(groups))


def for_process(config: TrainConfig) -> RunPlan:
    """The plan of this process of ``config.distributed``."""
    d = config.distributed
    return make(config, d.process_id, d.num_processes)
