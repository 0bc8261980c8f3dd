"""The loop over an iteration's G gradient steps, shaped by the agent's update schedule.

``run(step, carry, inputs, g, period, phase)`` calls ``step(carry, inputs[t], phase_t) ->
(carry, row)`` for t = 0 .. G-1 and returns the carry and the rows ``[G, k]`` (float32).
``phase_t`` is the update's phase (``Agent.update``: ``step % update_period``) as a Python
int whenever it can be known while tracing, so TD3's delayed actor update is compiled only
into the steps that take it; None where each update must branch at run time. With
``conditional`` (chosen when the learner is built, by backend) a phase that is known only at
run time but is every seed's reaches the step as a traced int32 ``[]``, unbatched under the
seed vmap, so the step's branch on it stays a conditional.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

Array = jax.Array
Step = Callable[[Any, Any, "int | Array | None"], tuple[Any, Array]]

# Up to this many gradient steps per iteration are unrolled; beyond, a scan keeps compile
# time bounded and amortises its buffer copy over the steps.
UNROLL_GRAD_STEPS = 8


def run(step: Step, carry: Any, inputs: Any, g: int, period: int, phase: Array | None,
        conditional: bool = False) -> tuple[Any, Array]:
    """G steps from ``phase`` (int32 ``[]``, unbatched: every seed's phase; None: unknown).

    ``conditional``: when the start phase is known only at run time, one loop whose step is
    traced once and branches on its traced phase, instead of loops that give every step a
    static phase (``run_time_schedule``: the step traced up to period + 3 times)."""
    if period == 1 or (phase is not None and g % period == 0):
        # Every iteration starts at phase 0: the agent's step advances by G from 0.
        return static_schedule(step, carry, inputs, g, period, 0)
    if phase is None:
        return static_schedule(step, carry, inputs, g, period, None)
    with jax.named_scope("update_schedule"):
        if conditional:
            return conditional_schedule(step, carry, inputs, g, period, phase)
        return run_time_schedule(step, carry, inputs, g, period, phase)


def static_schedule(step: Step, carry: Any, inputs: Any, g: int, period: int,
                    start_phase: int | None) -> tuple[Any, Array]:
    """G steps whose phases are known while tracing (``start_phase`` an int: step i has
    phase ``(start_phase + i) % period``; None: each update branches at run time)."""
    def phase_of(i: int) -> int | None:
        return None if start_phase is None else (start_phase + i) % period

    def unrolled(carry, step_inputs, first: int):
        rows = []
        for j in range(_length(step_inputs)):
            carry, row = step(carry, _row(step_inputs, j), phase_of(first + j))
            rows.append(row)
        return carry, rows

    if g <= UNROLL_GRAD_STEPS:
        # Unrolled: a nested while loop that reads the storage made XLA copy the whole
        # buffer into it every iteration.
        carry, rows = unrolled(carry, inputs, 0)
        return carry, jnp.stack(rows)
    # A scan whose body is one period of steps, so every step's phase is static; the steps
    # before the first phase-0 step and after the last whole period unrolled.
    lead = 0 if start_phase is None else min(g, (period - start_phase) % period)
    cycle = 1 if start_phase is None else period
    trips = (g - lead) // cycle
    tail = lead + trips * cycle
    carry, rows = unrolled(carry, _rows(inputs, 0, lead), 0)
    parts = [jnp.stack(rows)] if rows else []
    if trips:
        def scan_body(carry, cycle_inputs):
            carry, cycle_rows = unrolled(carry, cycle_inputs, lead)
            return carry, jnp.stack(cycle_rows)

        carry, cycles = jax.lax.scan(scan_body, carry, jax.tree.map(
            lambda x: x.reshape(trips, cycle, *x.shape[1:]), _rows(inputs, lead, tail)))
        parts.append(cycles.reshape(trips * cycle, -1))
    carry, rows = unrolled(carry, _rows(inputs, tail, g), tail)
    parts.extend([jnp.stack(rows)] if rows else [])
    return carry, parts[0] if len(parts) == 1 else jnp.concatenate(parts)


def run_time_schedule(step: Step, carry: Any, inputs: Any, g: int, period: int,
                      start_phase: Array) -> tuple[Any, Array]:
    """G steps from ``start_phase`` (int32 ``[]``, unbatched), every update compiled with a
    static phase: while loops whose trip counts the phase sets run, in order, the steps
    before the first phase-0 step, whole periods, and the steps after the last whole period
    (its phase-0 step, then the others). (A ``lax.switch`` over the start phases made XLA
    copy the sampler's capacity-sized arrays into its branches every iteration.)"""
    width = jax.eval_shape(lambda c, x: step(c, x, 0)[1], carry, _row(inputs, 0)).shape[0]

    def loop(state, first, count, phases):
        """``count`` repetitions of steps with static ``phases``, from step ``first``."""
        def body(t, state):
            carry, rows = state
            for j, phase in enumerate(phases):
                i = first + t * len(phases) + j
                carry, row = step(carry, _row(inputs, i), phase)
                rows = rows.at[i].set(row)
            return carry, rows

        return jax.lax.fori_loop(0, count.astype(jnp.int32), body, state)

    # Phases 1 .. period - 1 are one update (Agent.update_period's contract), so every step
    # off phase 0 outside whole periods runs in one loop per place, traced with phase 1: the
    # gradient step is traced at most period + 3 times.
    lead = jnp.minimum((period - start_phase) % period, g)
    trips, rest = (g - lead) // period, (g - lead) % period
    tail = lead + trips * period
    state = (carry, jnp.zeros((g, width), jnp.float32))
    state = loop(state, 0, lead, (1,))  # the steps before the first phase-0 step
    # A loop that can never run is left out of the program (with G < period no iteration
    # holds a whole period; with G = 1 nothing follows the rest's phase-0 step): every loop
    # traced adds its copies of the gradient step to what XLA compiles.
    if g >= period:
        state = loop(state, lead, trips, tuple(range(period)))
    state = loop(state, tail, rest > 0, (0,))  # the rest: a phase-0 step, then phases >= 1
    if period > 2 and g > 1:
        state = loop(state, tail + 1, jnp.maximum(rest - 1, 0), (1,))
    return state


def conditional_schedule(step: Step, carry: Any, inputs: Any, g: int, period: int,
                         start_phase: Array) -> tuple[Any, Array]:
    """G steps from ``start_phase`` (int32 ``[]``, unbatched) as one loop; step ``i`` gets
    its phase ``(start_phase + i) % period`` as a traced int32 ``[]``, unbatched, and
    branches on it (TD3: ``lax.cond``, which stays a conditional under the seed vmap)."""
    phases = (start_phase + jnp.arange(g, dtype=jnp.int32)) % period
    return jax.lax.scan(lambda carry, x: step(carry, x[0], x[1]), carry, (inputs, phases))


class RowLayout(NamedTuple):
    """What a step's row holds: its scalars' names, then a record's leaves (see pack_row)."""

    names: list[str]
    record: Any  # the record's treedef
    leaves: list[tuple[tuple[int, ...], Any]]  # (shape, dtype) per record leaf


def pack_row(scalars: dict[str, Array], record: Any) -> tuple[Array, RowLayout]:
    """One float32 row per step: ``scalars`` (float32 ``[]`` each), then every leaf of
    ``record`` flattened (int32 bit-cast, exact). A scan writes each output once per step,
    and on a GPU every write is a kernel launch, so one row beats many outputs."""
    leaves = jax.tree.leaves(record)
    row = jnp.concatenate([jnp.stack([v.astype(jnp.float32) for v in scalars.values()]),
                           *(_to_float32(x).reshape(-1) for x in leaves)])
    return row, RowLayout(list(scalars), jax.tree.structure(record),
                          [(x.shape, x.dtype) for x in leaves])


def unpack_rows(rows: Array, layout: RowLayout) -> tuple[dict[str, Array], Any]:
    """Rows ``[G, k]`` of :func:`pack_row` -> (scalars ``[G]`` by name, records ``[G, ...]``)."""
    g, n = rows.shape[0], len(layout.names)
    scalars = {k: rows[:, i] for i, k in enumerate(layout.names)}
    records, offset = [], n
    for shape, dtype in layout.leaves:
        size = math.prod(shape)
        records.append(_from_float32(rows[:, offset:offset + size].reshape(g, *shape), dtype))
        offset += size
    return scalars, jax.tree.unflatten(layout.record, records)


def _to_float32(x: Array) -> Array:
    return jax.lax.bitcast_convert_type(x, jnp.float32) if x.dtype == jnp.int32 \
        else x.astype(jnp.float32)


def _from_float32(x: Array, dtype: Any) -> Array:
    return jax.lax.bitcast_convert_type(x, jnp.int32) if dtype == jnp.int32 else x.astype(dtype)


def _length(inputs: Any) -> int:
    return jax.tree.leaves(inputs)[0].shape[0]


def _row(inputs: Any, i: int | Array) -> Any:
    """Step ``i``'s input (each leaf's row ``i``)."""
    return jax.tree.map(lambda x: x[i], inputs)


def _rows(inputs: Any, start: int, stop: int) -> Any:
    return jax.tree.map(lambda x: x[start:stop], inputs)
