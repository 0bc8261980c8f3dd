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
    "sampler.name": "it picks another sampler (another program)",
    "sampler.arity": "it sets the shape of the sum-tree",
    "seeds": "the seeds are the other axis of the lanes",
}
_HOW = ("make it an axis of an experiment instead (configs/experiment/, "
        "python -m cuer_jax.experiment)")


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
    allowed = sweepable_keys(config)
    for key, values in keys.items():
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
    """``initial_quota=64,alpha=0.4``: a point as a name (the last part of each key)."""
    return ",".join(f"{key.rpartition('.')[2]}={value}" for key, value in point.items())


def _with(config: TrainConfig, values: dict[str, Any]) -> TrainConfig:
    """``config`` with dotted ``values`` set and no sweep."""
    out = dataclasses.replace(config, sweep={})
    for key, value in values.items():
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
    go into the state (:func:`apply`)."""
    return _with(config, {key: max(values) for key, values in swept(config).items()})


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

    keys = list(lane_points[0]) if lane_points else []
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
