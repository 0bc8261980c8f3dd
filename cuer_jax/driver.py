"""The training driver: one chunk loop for both env backends.

``run(config_or_plan, on_chunk, resume_from)`` plans the run (``cuer_jax.plan``), asks the
backend for its :class:`Collector` (``loop.collector`` for JAX envs, ``host_loop.collector``
for Gymnasium envs) and drives it: warm-up chunks until ``warmup_steps``, then training
chunks, an evaluation every ``eval_every`` env steps and at the end, and ``on_chunk`` after
every chunk, where the entry point writes rows, checkpoints and answers stop signals. The
collector is all a backend supplies: how its lanes step their envs and learn for one chunk,
how they are evaluated, and what a checkpoint keeps beside the train state.

Where the collector evaluates aside (the host loop's evaluation workers), an evaluation runs
while the next chunk trains, and its chunk's ``on_chunk`` comes after that chunk, with no
state (nothing to checkpoint there): unless ``keeps_state(env_steps)`` asks for the state
at that chunk (a checkpoint or a stop is due) or it is the last, which wait for it instead.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from cuer_jax import memory
from cuer_jax import plan as run_plan
from cuer_jax.build import Restored
from cuer_jax.collector import Collector
from cuer_jax.config import TrainConfig

OnChunk = Callable[[Any, dict, "np.ndarray | None", "Callable[[], dict] | None", float], None]


def collector(plan: run_plan.RunPlan) -> Collector:
    """The collector of ``plan``'s backend."""
    if plan.backend == run_plan.HOST:
        from cuer_jax import host_loop

        return host_loop.collector(plan)
    from cuer_jax import loop

    return loop.collector(plan)


def run(run: TrainConfig | run_plan.RunPlan, on_chunk: OnChunk | None = None,
        resume_from: Callable[[Any], Restored | None] | None = None,
        keeps_state: Callable[[int], bool] | None = None):
    """Train all of this process's lanes to ``total_steps``, with no file or terminal output.

    ``run``: a validated config (planned for process 0 of 1) or a plan. ``on_chunk(state,
    metrics, returns_or_None, host_state, ended_at)`` is called for every chunk, in order;
    ``host_state`` is None for JAX envs, else a function giving the host envs' state a
    checkpoint keeps; ``ended_at``: the chunk's end (``time.perf_counter()``). ``state`` and
    ``host_state`` are None for a chunk reported after the next one trained (an evaluation
    aside, see above; ``keeps_state(env_steps)`` True: never at that chunk).
    ``resume_from(abstract_state) -> Restored | None`` replaces the fresh start (a checkpoint
    restore; None: start fresh). Returns the final state and the per-chunk ``(metrics,
    returns)`` of this call. A train state larger than its device's memory is a ConfigError
    before anything is allocated (``cuer_jax.memory``).
    """
    plan = run if isinstance(run, run_plan.RunPlan) else run_plan.make(run)
    config = plan.config
    col = collector(plan)

    def report(state: Any, host_state: Any, metrics: dict, evaluation: Any, ended: float
               ) -> None:
        returns = None
        if evaluation is not None:
            returns, extra = evaluation()
            metrics.update(extra)
        history.append((metrics, returns))
        if on_chunk is not None:
            on_chunk(state, metrics, returns, host_state, ended)

    try:
        where = plan.where.sharding
        memory.check_fits(col.template, jax.local_devices()[:1] if where is None else
                          list(where.mesh.devices.flat), plan.local_lanes,
                          plan.program.buffer_capacity)
        restored = None if resume_from is None else resume_from(col.template)
        carry = col.start(restored)
        steps = 0 if restored is None else restored.steps
        history: list = []
        waiting = None  # a chunk whose evaluation runs while this one trains
        while steps < config.total_steps:
            carry, metrics = col.chunk(carry, steps >= config.warmup_steps)
            ended = time.perf_counter()
            steps += config.log_every
            if waiting is not None:
                report(None, None, *waiting)
                waiting = None
            evaluation = None
            if steps % config.eval_every == 0 or steps >= config.total_steps:
                evaluation = col.evaluate(carry, steps)
                if (col.evaluates_aside and steps < config.total_steps
                        and not (keeps_state is not None and keeps_state(steps))):
                    waiting = (metrics, evaluation, ended)
                    continue
            report(col.state(carry), col.host_state(carry), metrics, evaluation, ended)
        return col.state(carry), history
    finally:
        col.close()


def state_template(plan: run_plan.RunPlan) -> Any:
    """Shapes and dtypes of the vmapped train state of ``plan``'s lanes in this process
    (nothing compiled, no env started)."""
    if plan.backend == run_plan.HOST:
        from cuer_jax import host_loop

        return host_loop.state_template(plan)
    from cuer_jax import loop

    return loop.state_template(plan)
