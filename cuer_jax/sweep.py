"""Sweeps in one program: numeric settings vmapped beside the seeds.

``sweep.KEY=[v1,v2,...]`` (several keys: every combination) runs each value point with each
of the ``seeds`` seeds as the lanes of one compiled program. Lane ``i`` has point
``i // seeds`` and seed ``i % seeds``: the seed's key, env resets and evaluation keys are
those of seed ``i % seeds`` in a run without the sweep.

A swept setting is a traced value of the train state, never a constant of the program: a
field of the agent's or the sampler's ``hyper`` (the keys their configs list in
``sweepable``; the agent's ``with_hyper`` sets what a value initialises) or, for
``buffer_capacity``, the ring length of the storage and of the slot counters (the arrays are
allocated once, at the largest value; each lane's ring wraps at its own). A run without a
sweep carries the same values, so on CPU lane (point p, seed s) computes, bit for bit, what
the separate run with p's values and seed s computes.

``sweep.sampler.name=[uniform,per,cuer]`` (Gymnasium envs, the host loop) runs samplers side
by side: each sampler draws for its own lanes from their own buffers, the agent's update runs
over all lanes at once, in one jitted call (``cuer_jax.host_loop``, ``learner``). The run's
``sampler`` section configures its own sampler; every other one takes its defaults, with the
keys all samplers (or all tree samplers) share
(:data:`SHARED_SAMPLER_KEYS`: ``cer``, ``update_every``, ``arity``, ...) as the run sets
them. ``sampler.name`` varies slowest, so each sampler's lanes are consecutive.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from cuer_jax.errors import ConfigError

if TYPE_CHECKING:  # type only: cuer_jax.config imports this module
    from cuer_jax.config import TrainConfig

# Keys that change array shapes or the program itself: refused in sweep., with the reason.
_NOT_TRACED = {
    "batch_size": "it sets the shape of every batch",
    "grad_steps": "it sets how many gradient steps the program unrolls per iteration",
    "env.num_envs": "it sets the shape of the env state and of every add",
    "env.name": "it picks another env (another program)",
    "algo.name": "it picks another agent (another program)",
    "algo.hidden_sizes": "it sets the shapes of the networks",
    "sampler.arity": "it sets the shape of the sum-tree",
    "seeds": "the seeds are the other axis of the lanes",
}
_HOW = ("make it an axis of an experiment instead (configs/experiment/, "
        "python -m cuer_jax.experiment)")
SAMPLER_NAME = "sampler.name"  # swept as lane groups, one program each (host loop only)
# The sampler keys a sampler other than the run's own takes from the run's sampler section.
SHARED_SAMPLER_KEYS = ("cer", "cer_num_recent", "update_every", "arity", "tree_kernel")


def flat(sweep: dict | None) -> dict[str, list]:
    """``{"sampler": {"initial_quota": [64, 128]}}`` -> ``{"sampler.initial_quota": [64,
    128]}`` (the order of the keys as given)."""
    out: dict[str, list] = {}

    def walk(prefix: str, node: Any) -> None:
        if isinstance(node, dict):
            for key, value in node.items():
                walk(f"{prefix}.{key}" if prefix else str(key), value)
        else:
            out[prefix] = node

    walk("", dict(sweep or {}))
    return out


def sweepable_keys(config: TrainConfig) -> list[str]:
    """The keys this config's agent, sampler and storage can sweep."""
    return ["buffer_capacity",
            *(f"sampler.{name}" for name in getattr(type(config.sampler), "sweepable", ())),
            *(f"algo.{name}" for name in getattr(type(config.algo), "sweepable", ()))]


def swept(config: TrainConfig) -> dict[str, list]:
    """The swept keys and their values; a ConfigError names a key that cannot be swept or
    a value list that is not one."""
    keys = flat(config.sweep)
    if SAMPLER_NAME in keys:  # slowest: each sampler's lanes consecutive
        keys = {SAMPLER_NAME: keys.pop(SAMPLER_NAME), **keys}
        _check_sampler_names(config, keys)
    allowed = sweepable_keys(config)
    for key, values in keys.items():
        if key == SAMPLER_NAME:
            continue
        if key in _NOT_TRACED:
            raise ConfigError(f"sweep.{key} cannot be swept in one program: "
                              f"{_NOT_TRACED[key]}; {_HOW}")
        if key not in allowed:
            raise ConfigError(f"sweep.{key} cannot be swept: {key} is not a traced value of "
                              f"this run's program; sweepable with algo={config.algo.name} "
                              f"and sampler={config.sampler.name}: {', '.join(allowed)}")
        if not isinstance(values, list) or not values:
            raise ConfigError(f"sweep.{key} must be a non-empty list of values, e.g. "
                              f"sweep.{key}=[1,2], got {values!r}")
        if len(set(map(repr, values))) != len(values):
            raise ConfigError(f"sweep.{key} lists a value twice: {values}")
        for v in values:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ConfigError(f"sweep.{key} values must be numbers, got {v!r}")
    return keys


def _check_sampler_names(config: TrainConfig, keys: dict[str, Any]) -> None:
    """Refuse a ``sweep.sampler.name`` that cannot run, naming the fix."""
    from cuer_jax import registry
    from cuer_jax.envs import uses_host_loop

    names = keys[SAMPLER_NAME]
    if not uses_host_loop(config.env.name, config.env.backend):
        raise ConfigError(f"sweep.sampler.name runs samplers side by side in the Gymnasium "
                          f"host loop only; {config.env.name} runs in the jitted loop: {_HOW}")
    if not isinstance(names, list) or not names:
        raise ConfigError("sweep.sampler.name must be a non-empty list of sampler names, e.g. "
                          f"sweep.sampler.name=[uniform,per,cuer], got {names!r}")
    known = registry.samplers()
    for name in names:
        if name not in known:
            raise ConfigError(f"sweep.sampler.name: {name!r} is not a sampler; samplers: "
                              f"{', '.join(sorted(known))}")
    if len(set(names)) != len(names):
        raise ConfigError(f"sweep.sampler.name lists a sampler twice: {names}")
    own = [k for k in keys if k.startswith("sampler.") and k != SAMPLER_NAME]
    if own:
        raise ConfigError(f"sweep.{own[0]} with sweep.sampler.name: not every sampler has "
                          f"{own[0]}; sweep it in a run of one sampler, or {_HOW}")


def sampler_names(config: TrainConfig) -> list[str]:
    """The samplers of the run's lane groups: ``sweep.sampler.name``'s, else the run's own."""
    names = flat(config.sweep).get(SAMPLER_NAME)
    return list(names) if names else [config.sampler.name]


def with_sampler(config: TrainConfig, name: str) -> TrainConfig:
    """``config`` with sampler ``name``: the run's own sampler section if it names it, else
    that sampler's defaults with the shared keys (:data:`SHARED_SAMPLER_KEYS`) of the run's."""
    from cuer_jax import registry

    if name == config.sampler.name:
        return config
    schema = registry.sampler(name).config
    fields = {f.name for f in dataclasses.fields(schema)}
    shared = {k: getattr(config.sampler, k) for k in SHARED_SAMPLER_KEYS
              if k in fields and hasattr(config.sampler, k)}
    return dataclasses.replace(config, sampler=schema(**shared))


def points(config: TrainConfig) -> list[dict[str, Any]]:
    """Every combination of the swept values (the first key varies slowest); ``[{}]``
    without a sweep."""
    keys = swept(config)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*keys.values())]


def num_lanes(config: TrainConfig) -> int:
    """Lanes of the vmapped program: value points x seeds (``seeds`` without a sweep)."""
    return len(points(config)) * config.seeds


def lane_seeds(config: TrainConfig) -> np.ndarray:
    """int ``[lanes]``: the seed index of each lane (``i % seeds``)."""
    return np.tile(np.arange(config.seeds), len(points(config)))


def lane_points(config: TrainConfig) -> list[dict[str, Any]]:
    """The value point of each lane (``i // seeds``)."""
    return [p for p in points(config) for _ in range(config.seeds)]


def point_lanes(config: TrainConfig) -> list[tuple[dict[str, Any], slice]]:
    """Each value point with its lanes (``seeds`` consecutive ones)."""
    s = config.seeds
    return [(p, slice(i * s, (i + 1) * s)) for i, p in enumerate(points(config))]


def label(point: dict[str, Any]) -> str:
    """``initial_quota=64,alpha=0.4``: a point as a name (the last part of each key;
    ``sampler=per`` for ``sampler.name``)."""
    return ",".join(f"{'sampler' if key == SAMPLER_NAME else key.rpartition('.')[2]}={value}"
                    for key, value in point.items())


def _with(config: TrainConfig, values: dict[str, Any]) -> TrainConfig:
    """``config`` with dotted ``values`` set and no sweep."""
    out = dataclasses.replace(config, sweep={})
    if SAMPLER_NAME in values:
        out = with_sampler(out, values[SAMPLER_NAME])
    for key, value in values.items():
        if key == SAMPLER_NAME:
            continue
        section, _, name = key.rpartition(".")
        if section:
            part = getattr(out, section)
            value = type(getattr(part, name) if getattr(part, name) is not None else value)(value)
            out = dataclasses.replace(out, **{section: dataclasses.replace(part, **{name: value})})
        else:
            out = dataclasses.replace(out, **{name: type(getattr(out, name))(value)})
    return out


def point_config(config: TrainConfig, point: dict[str, Any]) -> TrainConfig:
    """The config of the separate run a point's lanes equal."""
    return _with(config, point)


def program_config(config: TrainConfig) -> TrainConfig:
    """The config the swept program is built from: each swept key at its largest value (the
    allocation for ``buffer_capacity``, the size checks for the rest); the lanes' own values
    go into the state (:func:`apply`). With ``sweep.sampler.name``: the first sampler's
    (:func:`group_programs` gives each sampler's)."""
    return group_programs(config)[0][0]


def group_programs(config: TrainConfig) -> list[tuple[TrainConfig, slice]]:
    """Each lane group's program config (:func:`program_config` of one sampler) and its
    lanes: one group unless ``sweep.sampler.name`` is swept."""
    keys = swept(config)
    top = {key: max(values) for key, values in keys.items() if key != SAMPLER_NAME}
    names = sampler_names(config)
    per_group = num_lanes(config) // len(names)
    return [(_with(config, {SAMPLER_NAME: name, **top}), slice(g * per_group,
                                                              (g + 1) * per_group))
            for g, name in enumerate(names)]


def check(config: TrainConfig, validate: Callable[[TrainConfig], None]) -> None:
    """Refuse a sweep that cannot run, naming the key: every point must be a valid run
    (``validate``, ``cuer_jax.config.validate``: it refuses what a sampler's builder would)."""
    keys = swept(config)
    if not keys:
        return
    if config.distributed.num_processes > 1:
        raise ConfigError("sweep with distributed.num_processes > 1 is not built: run the "
                          "sweep in one process (devices= spreads its lanes over local GPUs)")
    for point in points(config):
        try:
            one = point_config(config, point)
            validate(one)
        except ConfigError as err:
            raise ConfigError(f"sweep point {label(point)}: {err}") from None


def set_hyper(state: Any, values: dict[str, Any]) -> Any:
    """``state.hyper`` fields set from config values (cast to each field's dtype)."""
    import jax.numpy as jnp

    hyper = state.hyper
    return state._replace(hyper=hyper._replace(**{
        k: jnp.asarray(np.asarray(v), getattr(hyper, k).dtype) for k, v in values.items()}))


def apply(state: Any, lane_points: Sequence[dict[str, Any]], agent: Any) -> Any:
    """The vmapped train state ``[lanes, ...]`` of a fresh run with each lane's swept
    values (``lane_points``, one per lane: ``RunPlan.lane_points``) written in (``agent``:
    the run's Agent, whose ``with_hyper`` sets its own)."""
    import jax.numpy as jnp

    keys = [k for k in (lane_points[0] if lane_points else ()) if k != SAMPLER_NAME]
    if not keys:
        return state
    # The config's values as given (float64 / int): each component casts them as its init does.
    values = {key: np.array([p[key] for p in lane_points]) for key in keys}
    by_section: dict[str, dict[str, Any]] = {"algo": {}, "sampler": {}}
    for key, v in values.items():
        section, _, name = key.rpartition(".")
        if section:
            by_section[section][name] = v
    sampler, storage, agent_state = state.sampler, state.storage, state.agent
    if "buffer_capacity" in values:
        # Two arrays, not one shared: the chunks donate every leaf of the state.
        limit = values["buffer_capacity"]
        storage = storage._replace(limit=jnp.asarray(limit, jnp.int32))
        sampler = sampler._replace(stats=sampler.stats._replace(
            capacity=jnp.asarray(limit, jnp.int32)))
    if by_section["sampler"]:
        sampler = set_hyper(sampler, by_section["sampler"])
    if by_section["algo"]:
        agent_state = (agent.with_hyper or set_hyper)(agent_state, by_section["algo"])
    return state._replace(sampler=sampler, storage=storage, agent=agent_state)
