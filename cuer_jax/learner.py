"""What happens to a step's transitions after the env step, shared by both env backends.

The jitted loop (``loop.py``: env stepped inside ``lax.scan``) and the host loop
(``host_loop.py``: Gymnasium stepped on the host, one jitted call per iteration) build their
iteration from the same :class:`Learner`: ``store`` (warm-up: register the E new transitions
with the sampler and write them) and ``learn`` (register them, G gradient steps whose batches
already see them through ``storage.gather_pending``, then write them). Neither touches the
env state, so the backends differ only in how a :class:`~cuer_jax.agents.Transition` is made.

The functions take and return the trainer's ``TrainState`` (fields ``agent``, ``sampler``,
``storage``, ``env_steps``, ``grad_steps``; see ``loop.TrainState``) for one seed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp

from cuer_jax import replay
from cuer_jax.agents import Agent, Transition
from cuer_jax.replay import storage as replay_storage

Array = jax.Array

# Up to this many gradient steps per iteration are unrolled (see grad_steps below); beyond,
# a scan keeps compile time bounded and amortises its buffer copy over the steps.
UNROLL_GRAD_STEPS = 8


class Learner(NamedTuple):
    """Pure single-seed functions over the trainer state (static sizes closed over)."""

    init: Callable[[Array], tuple[Any, Any, replay_storage.Storage]]
    store: Callable[[Any, Transition], Any]
    learn: Callable[..., tuple[Any, dict[str, Array]]]  # (state, transition, key, phase=None)
    summarise: Callable[[Any, dict[str, Array]], tuple[Any, dict[str, Array]]]
    num_envs: int
    grad_steps: int


def make_learner(agent: Agent, sampler: replay.Sampler, obs_dim: int, action_dim: int,
                 num_envs: int, grad_steps: int, capacity: int) -> Learner:
    """Build the shared learner for E = ``num_envs`` transitions and G = ``grad_steps``."""
    e, g = num_envs, grad_steps

    def init(key: Array) -> tuple[Any, Any, replay_storage.Storage]:
        """``key -> (agent_state, sampler_state, storage)``; the storage holds transitions
        with float32 ``obs [obs_dim]`` and ``action [action_dim]``."""
        obs = jnp.zeros((obs_dim,), jnp.float32)
        example = Transition(obs=obs, action=jnp.zeros((action_dim,), jnp.float32),
                             reward=jnp.zeros((), jnp.float32), next_obs=obs,
                             terminal=jnp.zeros((), jnp.float32))
        return agent.init(key), sampler.init(), replay_storage.init(example, capacity)

    def register(state: Any) -> tuple[Any, Array]:
        """Tell the sampler which slots this step's E transitions will occupy."""
        with jax.named_scope("replay_add"):
            slots = replay_storage.next_slots(state.storage, e)
            sampler_state = sampler.on_add(state.sampler, slots)
        return state._replace(sampler=sampler_state, env_steps=state.env_steps + e), slots

    period = agent.update_period
    ahead = sampler.sample_ahead is not None
    # Each step's batch drawn at the end of the step before, by the sampler's own
    # update_then_sample (PER on a GPU: its priority write and the next draw in one kernel).
    rotated = not ahead and sampler.update_then_sample is not None
    # The G batches and their TD errors go back to the sampler once after the loop: the rest
    # of a rotated loop's on_sampled, or all of it when the batches were drawn ahead (PER's
    # update_every=iteration). Interleaved, on_sampled does all of it.
    if rotated and sampler.record_sampled is None:
        raise ValueError(f"sampler {sampler.name!r} has update_then_sample but no "
                         "record_sampled: a sampler must define both or neither")
    records = sampler.record_sampled is not None and (ahead or rotated)

    def grad_step(carry, step_input, storage, pending, phase):
        """One gradient step reading the buffer as if ``pending`` were already stored;
        ``step_input``: the step's key, or (update key, batch) when the batches were drawn
        ahead (``Sampler.sample_ahead``: the carry then holds no sampler state), or (next
        step's sample key, update key) when rotated (the carry then holds this step's batch);
        ``phase``: the update's static phase (``Agent.update``) or None."""
        agent_state, sampler_state, *drawn = carry
        # Named scopes only label the compiled ops (benchmarks/profile_step.py groups device
        # time by them); they change no computation.
        if ahead:
            k_update, batch = step_input
        elif rotated:
            k_next, k_update = step_input
            batch = drawn[0]
        else:
            k_sample, k_update = jax.random.split(step_input)
            with jax.named_scope("replay_sample"):
                batch = sampler.sample(sampler_state, k_sample)
        with jax.named_scope("replay_gather"):
            data = replay_storage.gather_pending(storage, batch.indices, pending)
        with jax.named_scope("agent_update"):
            agent_state, info = agent.update(agent_state, data, batch.weights, k_update, phase)
        if rotated:
            with jax.named_scope("replay_update"):
                sampler_state, next_batch = sampler.update_then_sample(
                    sampler_state, batch.indices, info["td_error"], k_next)
            drawn = [next_batch]
        elif not ahead:
            with jax.named_scope("replay_update"):
                sampler_state = sampler.on_sampled(sampler_state, batch.indices,
                                                   info["td_error"])
        # One float32 vector per step (scalars, then the token): a scan writes each output
        # once per step, and on GPU every write is a kernel launch. The token is for XLA:CPU
        # (see read_token); the H100 program has no buffer copy without it, and one kernel
        # fewer per step.
        names = [k for k, v in info.items() if jnp.ndim(v) == 0]
        token = read_token(data) if jax.default_backend() == "cpu" else jnp.zeros((), jnp.int32)
        packed = jnp.stack([*(info[k].astype(jnp.float32) for k in names),
                            token.astype(jnp.float32)])
        if records:  # the batch and its TD errors, for record_sampled after the loop
            packed = jnp.concatenate([
                packed, jax.lax.bitcast_convert_type(batch.indices, jnp.float32),
                info["td_error"].astype(jnp.float32)])
        return (agent_state, sampler_state, *drawn), packed, names

    def static_schedule(carry, inputs, step, start_phase):
        """G steps whose phases are known while tracing (``start_phase`` an int: step i has
        phase ``(start_phase + i) % period``; None: each update branches at run time).
        ``inputs``: the steps' inputs, leading axis G. Returns the carry, rows ``[G, k]`` and
        the row names."""
        def phase_of(i: int) -> int | None:
            return None if start_phase is None else (start_phase + i) % period

        def unrolled(carry, step_inputs, first: int):
            rows, names = [], []
            for j in range(_length(step_inputs)):
                carry, packed, names = step(carry, _row(step_inputs, j), phase_of(first + j))
                rows.append(packed)
            return carry, rows, names

        if g <= UNROLL_GRAD_STEPS:
            # Unrolled: a nested while loop that reads the storage made XLA copy the whole
            # buffer into it every iteration.
            carry, rows, names = unrolled(carry, inputs, 0)
            return carry, jnp.stack(rows), names
        # A scan whose body is one period of steps, so every step's phase is static; the
        # steps before the first phase-0 step and after the last whole period unrolled.
        lead = 0 if start_phase is None else min(g, (period - start_phase) % period)
        cycle = 1 if start_phase is None else period
        trips = (g - lead) // cycle
        tail = lead + trips * cycle
        carry, rows, names = unrolled(carry, _rows(inputs, 0, lead), 0)
        parts = [jnp.stack(rows)] if rows else []
        if trips:
            learnt = []  # the row names, learnt when the scan traces its body

            def scan_body(carry, cycle_inputs):
                carry, cycle_rows, step_names = unrolled(carry, cycle_inputs, lead)
                learnt[:] = step_names
                return carry, jnp.stack(cycle_rows)

            carry, cycles = jax.lax.scan(scan_body, carry, jax.tree.map(
                lambda x: x.reshape(trips, cycle, *x.shape[1:]), _rows(inputs, lead, tail)))
            names = learnt
            parts.append(cycles.reshape(trips * cycle, -1))
        carry, rows, tail_names = unrolled(carry, _rows(inputs, tail, g), tail)
        parts.extend([jnp.stack(rows)] if rows else [])
        return carry, parts[0] if len(parts) == 1 else jnp.concatenate(parts), \
            tail_names or names

    def run_time_schedule(carry, inputs, step, start_phase):
        """G steps from ``start_phase`` (int32 ``[]``, unbatched), every update compiled with a
        static phase: while loops whose trip counts the phase sets run, in order, the steps
        before the first phase-0 step, whole periods, and the steps after the last whole
        period (its phase-0 step, then the others). (A ``lax.switch`` over the start phases made
        XLA copy the sampler's capacity-sized arrays into its branches every iteration.)"""
        learnt = []

        def probe(carry, step_input):
            _, packed, names = step(carry, step_input, 0)
            learnt[:] = names
            return packed

        width = jax.eval_shape(probe, carry, _row(inputs, 0)).shape[0]

        def run(state, first, count, phases):
            """``count`` repetitions of steps with static ``phases``, from step ``first``."""
            def body(t, state):
                carry, rows = state
                for j, phase in enumerate(phases):
                    i = first + t * len(phases) + j
                    carry, packed, _ = step(carry, _row(inputs, i), phase)
                    rows = rows.at[i].set(packed)
                return carry, rows

            return jax.lax.fori_loop(0, count.astype(jnp.int32), body, state)

        # Phases 1 .. period - 1 are one update (Agent.update_period's contract), so every
        # step off phase 0 outside whole periods runs in one loop per place, traced with
        # phase 1: the gradient step is traced period + 3 times (6 for TD3's d = 3, was 7).
        lead = jnp.minimum((period - start_phase) % period, g)
        trips, rest = (g - lead) // period, (g - lead) % period
        tail = lead + trips * period
        state = (carry, jnp.zeros((g, width), jnp.float32))
        state = run(state, 0, lead, (1,))  # the steps before the first phase-0 step
        state = run(state, lead, trips, tuple(range(period)))
        state = run(state, tail, rest > 0, (0,))  # the rest: a phase-0 step, then phases >= 1
        if period > 2:
            state = run(state, tail + 1, jnp.maximum(rest - 1, 0), (1,))
        carry, rows = state
        return carry, rows, learnt

    def run_grad_steps(agent_state, sampler_state, storage, pending, key, phase):
        """G gradient steps; ``phase`` (``learn``) picks the schedule. Returns the agent and
        sampler states, the per-step scalar infos ``[G]`` and the read token (``read_token``)."""
        def step(carry, step_input, step_phase):
            return grad_step(carry, step_input, storage, pending, step_phase)

        keys = jax.random.split(key, g)
        if ahead or rotated:
            # The keys each interleaved step would split for itself (sample, update).
            sample_keys, update_keys = jnp.moveaxis(jax.vmap(jax.random.split)(keys), 1, 0)
        if ahead:
            # All G batches first, so the update loop carries no sampler state (on a GPU,
            # CUER's G draws are one kernel).
            with jax.named_scope("replay_sample"):
                sampler_state, batches = sampler.sample_ahead(sampler_state, sample_keys)
            chex.assert_shape([batches.indices, batches.weights], (g, sampler.batch_size))
            inputs, carry = (update_keys, batches), (agent_state, None)
        elif rotated:
            # Step t draws step t + 1's batch with its key; the last step's draw (with a key
            # of its own) is discarded, so every step runs the same fused call.
            with jax.named_scope("replay_sample"):
                first = sampler.sample(sampler_state, sample_keys[0])
            next_keys = jnp.concatenate([sample_keys[1:], jax.random.fold_in(key, g)[None]])
            inputs, carry = (next_keys, update_keys), (agent_state, sampler_state, first)
        else:
            inputs, carry = keys, (agent_state, sampler_state)
        if period == 1 or (phase is not None and g % period == 0):
            # Every iteration starts at phase 0: the agent's step advances by G from 0.
            carry, packed, names = static_schedule(carry, inputs, step, 0)
        elif phase is None:
            carry, packed, names = static_schedule(carry, inputs, step, None)
        else:
            with jax.named_scope("update_schedule"):
                carry, packed, names = run_time_schedule(carry, inputs, step, phase)
        agent_state = carry[0]
        sampler_state = sampler_state if ahead else carry[1]
        infos = {k: packed[:, i] for i, k in enumerate(names)}
        n, b = len(names), sampler.batch_size
        if records:
            with jax.named_scope("replay_update"):
                sampler_state = sampler.record_sampled(
                    sampler_state, jax.lax.bitcast_convert_type(packed[:, n + 1:n + 1 + b],
                                                                jnp.int32),
                    packed[:, n + 1 + b:])
        return agent_state, sampler_state, infos, packed[:, n].sum().astype(jnp.int32)

    def check(transition: Transition) -> None:
        chex.assert_shape([transition.obs, transition.next_obs], (e, obs_dim))
        chex.assert_shape(transition.action, (e, action_dim))
        chex.assert_shape([transition.reward, transition.terminal], (e,))

    def store(state: Any, transition: Transition) -> Any:
        """Warm-up: register and write E transitions, no learning."""
        check(transition)
        state, _ = register(state)
        storage, _ = replay_storage.add(state.storage, transition)
        return state._replace(storage=storage)

    def learn(state: Any, transition: Transition, key: Array, phase: Array | None = None
              ) -> tuple[Any, dict[str, Array]]:
        """Register E transitions, take G gradient steps, then write them.

        ``phase``: int32 ``[]``, the agent's step count modulo ``agent.update_period`` before
        these steps, when every seed shares it (seeds run in lockstep): passed unbatched under
        the vmap over seeds, it sets the trip counts of loops whose updates all have static
        phases, so TD3's actor update runs only on its steps (if G is a multiple of the
        period, every iteration starts at phase 0 and it is not even read). None: each update
        branches on its own step counter (under the seed vmap a select that computes the
        actor update at every step).

        Learn first (the batch sees this step's transitions through gather_pending), write
        after: reading the buffer after writing it in the same step made XLA:CPU copy the
        whole buffer every iteration (6.6 vs 1.4 ms per step at 1M vs 10k capacity).
        Returns the state and the mean over the G steps of the agent's scalar infos.
        """
        check(transition)
        # The new slots are next_slots(state.storage): gather_pending finds them from the cursor.
        state, _ = register(state)
        agent_state, sampler_state, infos, token = run_grad_steps(
            state.agent, state.sampler, state.storage, transition, key, phase)
        # cursor + token == cursor: the write now depends on every batch read (see read_token).
        storage = state.storage._replace(cursor=state.storage.cursor + token)
        with jax.named_scope("replay_add"):
            storage, _ = replay_storage.add(storage, transition)
        state = state._replace(agent=agent_state, sampler=sampler_state, storage=storage,
                               grad_steps=state.grad_steps + g)
        return state, jax.tree.map(jnp.mean, infos)

    def summarise(state: Any, per_iter: dict[str, Array]) -> tuple[Any, dict[str, Array]]:
        """Chunk metrics from per-iteration values (leading axis: iterations), plus the
        sampler's diagnostics; returns the sampler state with its window reset."""
        metrics = {k: v.mean() for k, v in per_iter.items()
                   if k not in ("episode_return_sum", "episodes")}
        metrics["episodes"] = per_iter["episodes"].sum()
        metrics["train_episode_return"] = (per_iter["episode_return_sum"].sum()
                                           / jnp.maximum(metrics["episodes"], 1.0))
        metrics.update({f"replay/{k}": v for k, v in sampler.diagnostics(state.sampler).items()})
        metrics["env_steps"] = state.env_steps
        metrics["grad_steps"] = state.grad_steps
        return replay.reset_window(state.sampler), metrics

    return Learner(init, store, learn, summarise, e, g)


def _length(inputs: Any) -> int:
    return jax.tree.leaves(inputs)[0].shape[0]


def _row(inputs: Any, i: int | Array) -> Any:
    """Step ``i``'s input (each leaf's row ``i``)."""
    return jax.tree.map(lambda x: x[i], inputs)


def _rows(inputs: Any, start: int, stop: int) -> Any:
    return jax.tree.map(lambda x: x[start:stop], inputs)


def read_token(data: Any) -> Array:
    """An int32 zero computed from every leaf of a gathered batch (``|x|`` summed is never
    below -1, NaN included), which XLA cannot fold to a constant.

    Adding it to the storage cursor makes the buffer write depend on the batch reads. Without
    that dependency XLA:CPU cannot order "gather, then update in place" and copies each
    storage array every iteration (five [capacity, ...] copies per step: HalfCheetah-v4 at 1M
    capacity spent ~160 ms per step in them; an ``optimization_barrier`` did not help)."""
    return sum((jnp.abs(x).sum() < -1.0).astype(jnp.int32) for x in jax.tree.leaves(data))


def episode_stats(reward: Array, done: Array, episode_return: Array) -> dict[str, Array]:
    """Per-iteration episode metrics: ``episode_return`` [E] holds the return of the episodes
    that ended in this step (``done`` [E], 1.0 where one did)."""
    return {"episode_return_sum": jnp.sum(episode_return * done), "episodes": jnp.sum(done),
            "reward_mean": reward.mean()}
