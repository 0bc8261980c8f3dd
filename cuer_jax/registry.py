"""Agents and samplers by name.

Each component registers itself where it is defined: a sampler module under
``cuer_jax/replay/samplers/`` calls :func:`register_sampler` with its name, its config
dataclass (the schema of the ``sampler`` section, registered with Hydra as
``sampler/<name>_schema``; also as the option ``sampler=<name>`` when no
``configs/sampler/<name>.yaml`` exists) and its builder; agents likewise with
:func:`register_agent`. Every module of those folders is imported on the first lookup, so
adding a sampler is one file (plus, optionally, a YAML with its defaults).
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable
from typing import Any, NamedTuple


class Component(NamedTuple):
    name: str
    config: type  # a dataclass: the schema of the component's config section
    build: Callable[..., Any]  # sampler: (config, ReplaySizes); agent: (config, obs_dim, act_dim)


class UnknownComponent(ValueError):
    """A name no component registered; the message lists the valid ones."""


_SAMPLERS: dict[str, Component] = {}
_AGENTS: dict[str, Component] = {}
# Where the components live: every module there is imported before a lookup.
_PACKAGES = ("cuer_jax.replay.samplers", "cuer_jax.agents")
_discovered = False


def register_sampler(name: str, config: type, build: Callable[..., Any]) -> None:
    """``build(config, sizes: replay.ReplaySizes) -> replay.Sampler``."""
    _SAMPLERS[name] = Component(name, config, build)


def register_agent(name: str, config: type, build: Callable[..., Any]) -> None:
    """``build(config, obs_dim, action_dim) -> agents.Agent``."""
    _AGENTS[name] = Component(name, config, build)


def discover() -> None:
    """Import every module of the component packages (each registers what it defines)."""
    global _discovered
    if _discovered:
        return
    for package_name in _PACKAGES:
        package = importlib.import_module(package_name)
        for info in pkgutil.iter_modules(package.__path__):
            importlib.import_module(f"{package_name}.{info.name}")
    _discovered = True


def samplers() -> dict[str, Component]:
    discover()
    return dict(_SAMPLERS)


def agents() -> dict[str, Component]:
    discover()
    return dict(_AGENTS)


def sampler(name: str) -> Component:
    return _lookup(samplers(), name, "sampler")


def agent(name: str) -> Component:
    return _lookup(agents(), name, "algo")


def _lookup(table: dict[str, Component], name: str, section: str) -> Component:
    if name not in table:
        raise UnknownComponent(f"{section}.name must be one of {', '.join(sorted(table))}, "
                               f"got {name!r}")
    return table[name]
