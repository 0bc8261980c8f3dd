"""Hypothesis runs of the replay state machine (tests/replay_machine.py): storage + PER + CUER
against a float64 reference, eagerly, jitted and vmapped. ``benchmarks/fuzz_replay.py`` drives
the same machine for 10^5 operations and more."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from replay_machine import check_tree, machine

from cuer_jax.replay import sumtree


def _case(mode: str, examples: int):
    case = machine(mode).TestCase
    case.settings = settings(max_examples=examples, stateful_step_count=25, deadline=None,
                             suppress_health_check=[HealthCheck.too_slow])
    return case


TestReplayJit = _case("jit", 60)
TestReplayEager = _case("eager", 10)
TestReplayVmap = _case("vmap", 20)


def test_machine_detects_a_broken_tree() -> None:
    """The checker itself must fail on a tree whose parent does not match its children."""
    tree = sumtree.from_leaves(jnp.array([1, 2, 3], jnp.int32))
    broken = sumtree.SumTree((tree.levels[0] + 1, *tree.levels[1:]))
    check_tree(tree, np.array([1, 2, 3]), exact=True)
    with pytest.raises(AssertionError):
        check_tree(broken, np.array([1, 2, 3]), exact=True)
