"""What happens to a step's transitions after the env step, shared by both env backends.

``store`` (warm-up: register E transitions with the sampler, write them) and ``learn``
(register them, G gradient steps through the sampler's step plan whose batches already see
them, then write them) take and return one seed's ``build.TrainState``; the jitted loop and
the Gymnasium host loop differ only in how the :class:`~cuer_jax.agents.Transition` is made.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp

from cuer_jax import metrics, replay, schedule
from cuer_jax.agents import Agent, Transition
from cuer_jax.replay import storage as replay_storage

Array = jax.Array


class Learner(NamedTuple):
    """Pure single-seed functions over the trainer state (static sizes closed over)."""

    init: Callable[[Array], tuple[Any, Any, replay_storage.Storage]]
    store: Callable[[Any, Transition], Any]
    learn: Callable[..., tuple[Any, dict[str, Array]]]  # (state, transition, key, phase=None)
    summarise: Callable[[Any, dict[str, Array]], tuple[Any, dict[str, Array]]]
    num_envs: int
    grad_steps: int


def conditional_phase() -> bool:
    """Whether G steps whose start phase is known only at run time run as one loop whose
    step branches on its phase (``schedule.conditional_schedule``), read when a learner is
    built. On CPU: the gradient step is traced once instead of up to period + 3 times,
    which compiles faster, with the same numbers (BENCHMARKS.md, "Compile time"). GPUs keep
    a static phase in every step, the schedule their timings in BENCHMARKS.md were measured
    with (``benchmarks/train_step.py``'s ``@conditional`` rows measure the other)."""
    return jax.default_backend() == "cpu"


def make_learner(agent: Agent, sampler: replay.Sampler, obs_dim: int, action_dim: int,
                 num_envs: int, grad_steps: int, capacity: int) -> Learner:
    """Build the shared learner for E = ``num_envs`` transitions and G = ``grad_steps``."""
    e, g = num_envs, grad_steps
    plan = replay.step_plan(sampler)
    # XLA:CPU needs the read token (storage.read_token); on a GPU it costs a kernel a step.
    ordered_write = jax.default_backend() == "cpu"
    conditional = conditional_phase()

    def init(key: Array) -> tuple[Any, Any, replay_storage.Storage]:
        """``key -> (agent_state, sampler_state, storage)``; the storage holds transitions
        with float32 ``obs [obs_dim]`` and ``action [action_dim]``."""
        obs = jnp.zeros((obs_dim,), jnp.float32)
        example = Transition(obs=obs, action=jnp.zeros((action_dim,), jnp.float32),
                             reward=jnp.zeros((), jnp.float32), next_obs=obs,
                             terminal=jnp.zeros((), jnp.float32))
        return agent.init(key), sampler.init(), replay_storage.init(example, capacity)

    def register(state: Any) -> Any:
        """Tell the sampler which slots this step's E transitions will occupy."""
        with jax.named_scope("replay_add"):
            slots = replay_storage.next_slots(state.storage, e)
            sampler_state = sampler.on_add(state.sampler, slots)
        return state._replace(sampler=sampler_state, env_steps=state.env_steps + e)

    def run_grad_steps(agent_state, sampler_state, storage, pending, key, phase):
        """G gradient steps through the sampler's plan, reading the buffer as if ``pending``
        were stored: (agent state, sampler state, scalar infos [G], read token)."""
        sample_keys, update_keys = jnp.moveaxis(
            jax.vmap(jax.random.split)(jax.random.split(key, g)), 1, 0)
        with jax.named_scope("replay_sample"):
            held, plan_carry, plan_inputs = plan.begin(sampler_state, sample_keys)
        layout = []  # the rows' layout, learnt when the step is traced

        def step(carry, step_input, phase):
            (agent_state, plan_carry), (k_update, plan_input) = carry, step_input
            # Named scopes only label the compiled ops (benchmarks/profile_step.py).
            with jax.named_scope("replay_sample"):
                batch = plan.draw(plan_carry, plan_input)
            with jax.named_scope("replay_gather"):
                data = replay_storage.gather_pending(storage, batch.indices, pending)
            with jax.named_scope("agent_update"):
                agent_state, info = agent.update(agent_state, data, batch.weights, k_update,
                                                 phase)
            with jax.named_scope("replay_update"):
                plan_carry, record = plan.feed(plan_carry, plan_input, batch, info["td_error"])
            scalars = {k: v for k, v in info.items() if jnp.ndim(v) == 0}
            scalars["read_token"] = (replay_storage.read_token(data) if ordered_write
                                     else jnp.zeros((), jnp.int32))
            row, row_layout = schedule.pack_row(scalars, record)
            layout[:] = [row_layout]
            return (agent_state, plan_carry), row

        (agent_state, plan_carry), rows = schedule.run(
            step, (agent_state, plan_carry), (update_keys, plan_inputs), g,
            agent.update_period, phase, conditional)
        infos, records = schedule.unpack_rows(rows, layout[0])
        with jax.named_scope("replay_update"):
            sampler_state = plan.end(held, plan_carry, records)
        token = infos.pop("read_token").sum().astype(jnp.int32)
        return agent_state, sampler_state, infos, token

    def check(transition: Transition) -> None:
        chex.assert_shape([transition.obs, transition.next_obs], (e, obs_dim))
        chex.assert_shape(transition.action, (e, action_dim))
        chex.assert_shape([transition.reward, transition.terminal], (e,))

    def store(state: Any, transition: Transition) -> Any:
        """Warm-up: register and write E transitions, no learning."""
        check(transition)
        state = register(state)
        storage, _ = replay_storage.add(state.storage, transition)
        return state._replace(storage=storage)

    def learn(state: Any, transition: Transition, key: Array, phase: Array | None = None
              ) -> tuple[Any, dict[str, Array]]:
        """Register E transitions, take G gradient steps, then write them; returns the state
        and the G steps' mean scalar infos. ``phase``: int32 ``[]``, every seed's agent step
        modulo ``agent.update_period`` (unbatched under the seed vmap; ``schedule.run``), or
        None. Learn first, write after: reading the buffer after writing it in one step made
        XLA:CPU copy the whole buffer every iteration."""
        check(transition)
        state = register(state)  # gather_pending finds the new slots from the cursor
        agent_state, sampler_state, infos, token = run_grad_steps(
            state.agent, state.sampler, state.storage, transition, key, phase)
        with jax.named_scope("replay_add"):  # after every batch read (storage.read_token)
            storage, _ = replay_storage.add_after(state.storage, transition, token)
        state = state._replace(agent=agent_state, sampler=sampler_state, storage=storage,
                               grad_steps=state.grad_steps + g)
        return state, jax.tree.map(metrics.ordered_mean, infos)

    return Learner(init, store, learn, functools.partial(metrics.summarise, sampler), e, g)


class GroupLearner(NamedTuple):
    """:func:`make_group_learner`'s lanes-level ``learn`` (the caller does not vmap it)."""

    learn: Callable[..., tuple[Any, dict[str, Array]]]  # (state, transition, key, phase)
    grad_steps: int


def make_group_learner(agent: Agent, samplers: tuple[replay.Sampler, ...],
                       names: tuple[str, ...], lanes: tuple[slice, ...], num_envs: int,
                       grad_steps: int) -> GroupLearner:
    """``learn`` over all lanes of several lane groups, one sampler each: a lanes-level
    ``state`` (``TrainState`` whose ``agent``, ``key``, ``env_steps`` and ``grad_steps`` have
    a leading lanes axis, ``sampler`` and ``storage`` dicts by group name, each over its
    ``lanes``) and ``transition``, ``key`` ``[L, ...]``. Per gradient step each group draws
    its batches from its own sampler and storage, and one update of the agent, vmapped over
    every lane, learns from them all; each lane computes what :func:`make_learner`'s ``learn``
    computes for it. Returns the state and each lane's mean scalar infos ``[L]``."""
    e, g = num_envs, grad_steps
    plans = tuple(replay.step_plan(s) for s in samplers)
    ordered_write = jax.default_backend() == "cpu"  # as make_learner: storage.read_token
    conditional = conditional_phase()

    def run_grad_steps(agent_state, sampler_states, storages, pending, key, phase):
        """:func:`make_learner`'s G steps, the agent's update over all lanes at once."""
        sample_keys, update_keys = jnp.moveaxis(jax.vmap(lambda k: jax.vmap(jax.random.split)(
            jax.random.split(k, g)))(key), 2, 0)  # [L, G, 2] each
        with jax.named_scope("replay_sample"):
            begun = [jax.vmap(plan.begin)(s, sample_keys[sl])
                     for plan, s, sl in zip(plans, sampler_states, lanes, strict=True)]
        held = [b[0] for b in begun]
        carries = tuple(b[1] for b in begun)
        inputs = (jnp.moveaxis(update_keys, 1, 0),  # [G, L, 2]
                  tuple(jax.tree.map(lambda x: jnp.moveaxis(x, 1, 0), b[2]) for b in begun))
        layouts: list = [None] * len(plans)

        def step(carry, step_input, phase):
            (agent_state, carries), (k_update, plan_inputs) = carry, step_input
            with jax.named_scope("replay_sample"):
                batches = [jax.vmap(plan.draw)(c, x)
                           for plan, c, x in zip(plans, carries, plan_inputs, strict=True)]
            with jax.named_scope("replay_gather"):
                data = [jax.vmap(replay_storage.gather_pending)(
                    storage, b.indices, jax.tree.map(lambda x, sl=sl: x[sl], pending))
                    for storage, b, sl in zip(storages, batches, lanes, strict=True)]
                data = jax.tree.map(lambda *x: jnp.concatenate(x), *data)
                weights = jnp.concatenate([b.weights for b in batches])
            with jax.named_scope("agent_update"):
                agent_state, info = jax.vmap(lambda s, d, w, k: agent.update(s, d, w, k, phase))(
                    agent_state, data, weights, k_update)
            scalars = {k: v for k, v in info.items() if jnp.ndim(v) == 1}
            scalars["read_token"] = (jax.vmap(replay_storage.read_token)(data) if ordered_write
                                     else jnp.zeros(weights.shape[:1], jnp.int32))
            new_carries, rows = [], []
            for i, (plan, c, x, b, sl) in enumerate(zip(plans, carries, plan_inputs, batches,
                                                        lanes, strict=True)):
                with jax.named_scope("replay_update"):
                    c, record = jax.vmap(plan.feed)(c, x, b, info["td_error"][sl])
                new_carries.append(c)

                def packed(s, r, i=i):
                    row, layouts[i] = schedule.pack_row(s, r)
                    return row

                rows.append(jax.vmap(packed)({k: v[sl] for k, v in scalars.items()},
                                             record).reshape(-1))
            return (agent_state, tuple(new_carries)), jnp.concatenate(rows)

        (agent_state, carries), rows = schedule.run(
            step, (agent_state, carries), inputs, g, agent.update_period, phase, conditional)
        infos, states, offset = [], [], 0
        for plan, h, c, sl, layout in zip(plans, held, carries, lanes, layouts, strict=True):
            n = sl.stop - sl.start
            part = rows[:, offset:offset + n * _row_width(layout)]
            offset += part.shape[1]
            scalars, records = jax.vmap(lambda r, lay=layout: schedule.unpack_rows(r, lay),
                                        in_axes=1)(
                part.reshape(g, n, -1))
            with jax.named_scope("replay_update"):
                states.append(jax.vmap(plan.end)(h, c, records))
            infos.append(scalars)
        infos = jax.tree.map(lambda *x: jnp.concatenate(x), *infos)  # [L, G]
        token = infos.pop("read_token").sum(axis=1).astype(jnp.int32)
        return agent_state, tuple(states), infos, token

    def learn(state: Any, transition: Transition, key: Array, phase: Array | None = None
              ) -> tuple[Any, dict[str, Array]]:
        with jax.named_scope("replay_add"):
            samplers_in, storages_in = [], []
            for name, sampler in zip(names, samplers, strict=True):
                storage = state.storage[name]
                slots = jax.vmap(lambda s: replay_storage.next_slots(s, e))(storage)
                samplers_in.append(jax.vmap(sampler.on_add)(state.sampler[name], slots))
                storages_in.append(storage)
        agent_state, sampler_states, infos, token = run_grad_steps(
            state.agent, tuple(samplers_in), tuple(storages_in), transition, key, phase)
        storages = {}
        with jax.named_scope("replay_add"):  # after every batch read (storage.read_token)
            for name, storage, sl in zip(names, storages_in, lanes, strict=True):
                storages[name] = jax.vmap(lambda s, t, k: replay_storage.add_after(s, t, k)[0])(
                    storage, jax.tree.map(lambda x, sl=sl: x[sl], transition), token[sl])
        state = state._replace(agent=agent_state, sampler=dict(zip(names, sampler_states,
                                                                   strict=True)),
                               storage=storages, env_steps=state.env_steps + e,
                               grad_steps=state.grad_steps + g)
        return state, jax.tree.map(jax.vmap(metrics.ordered_mean), infos)

    return GroupLearner(learn, g)


def _row_width(layout: schedule.RowLayout) -> int:
    """The length of one row of ``layout`` (:func:`schedule.pack_row`)."""
    import math

    return len(layout.names) + sum(math.prod(shape) for shape, _ in layout.leaves)
