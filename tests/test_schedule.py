"""The loop over an iteration's G gradient steps (``cuer_jax.schedule``) on a toy step.

For every G, update period and start phase the loop must take the steps in order, hand each
the phase a step counter gives it, and return the carry and rows of a plain Python loop,
exactly. The toy step is integer arithmetic held in float32 (exact), with an "actor" update
on phase 0 only, like TD3's delayed actor. The trainer's use of the loop (TD3 inside the
replay plan, vmapped over seeds) is tested end to end in ``test_train.py``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cuer_jax import schedule

MOD = 1009.0  # keeps every value an exact small integer in float32


def toy_step(period: int, traced_phases: list):
    """``step(carry, x, phase)`` over carry (step count, critic, actor); a None phase is
    found at run time from the count, as the agent does when the schedule cannot know it."""
    def step(carry, x, phase):
        count, critic, actor = carry
        critic = jnp.mod(critic * 3.0 + x, MOD)
        if phase is None:
            is_actor = count % period == 0
        elif isinstance(phase, jax.Array):  # conditional: traced, every seed's
            traced_phases.append("traced")
            is_actor = phase == 0
        else:
            assert 0 <= phase < period, phase
            traced_phases.append(phase)
            is_actor = jnp.asarray(phase == 0)
        actor = jnp.where(is_actor, jnp.mod(actor + critic, MOD), actor)
        row = jnp.stack([is_actor.astype(jnp.float32), critic, actor])
        return (count + 1, critic, actor), row

    return step


def python_loop(period: int, carry, xs, start_phase: int):
    step = toy_step(period, [])
    rows = []
    for i, x in enumerate(xs):
        carry, row = step(carry, x, (start_phase + i) % period)
        rows.append(np.asarray(row))
    return jax.device_get(carry), np.stack(rows)


CASES = [(period, g) for period in (1, 2, 3) for g in (1, 2, 3, 4, 5, 9, 10, 12)]


@pytest.mark.parametrize("period,g", CASES)
def test_every_start_phase_runs_the_steps_of_a_python_loop(period: int, g: int) -> None:
    """With the start phase traced (the trainer's case) and with no phase at all (each step
    branches at run time), G = 1..12 covering the unrolled loop (G <= 8), the scan (G > 8),
    the run-time while loops, which compile the gradient step at most period + 3 times, and
    the conditional loop (CPU's choice), which compiles it once."""
    xs = jnp.arange(g, dtype=jnp.float32) * 7.0 % 10.0
    traced: list = []
    step = toy_step(period, traced)
    traced_phase = jax.jit(lambda c, x, p: schedule.run(step, c, x, g, period, p))
    run_time = jax.jit(lambda c, x: schedule.run(step, c, x, g, period, None))
    cond_traced: list = []
    cond_step = toy_step(period, cond_traced)
    conditional = jax.jit(lambda c, x, p: schedule.run(cond_step, c, x, g, period, p,
                                                       conditional=True))
    # A start phase other than 0 only happens when period does not divide G.
    starts = range(period) if g % period else [0]
    for start in starts:
        carry = (jnp.int32(start), jnp.float32(5.0), jnp.float32(2.0))
        want_carry, want_rows = python_loop(period, carry, list(xs), start)
        assert want_rows[:, 0].tolist() == [(start + i) % period == 0 for i in range(g)]
        for got_carry, got_rows in (traced_phase(carry, xs, jnp.int32(start)),
                                    run_time(carry, xs),
                                    conditional(carry, xs, jnp.int32(start))):
            np.testing.assert_array_equal(got_rows, want_rows)
            for got, want in zip(jax.device_get(got_carry), want_carry, strict=True):
                np.testing.assert_array_equal(got, want)
        if g % period:  # the run-time while loops: period + 3 compiled copies of the step,
            assert len(traced) <= period + 4, traced  # and one trace that finds the row width
            # the conditional loop: the step traced once
            assert cond_traced.count("traced") == 1 and len(cond_traced) <= 2, cond_traced
