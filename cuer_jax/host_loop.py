"""The host-loop backend: Gymnasium envs stepped on the host, everything else in one jitted call.

Per iteration (``log_every / E`` of them per chunk, all seeds at once)::

    host:   env_action [S*E, A] -> TrainEnvs.step -> HostStep (SAME_STEP autoreset, true
            final obs) -> pack into one float32 array [S, E, 2*obs_dim + 3]      (transfer in)
    device: step(state, packed), vmapped over seeds, state donated:
              transition = (obs_t, a_t, r_t, true next obs, terminated)  from state + packed
              learner.store / learner.learn  (the same Learner as the jitted loop: E adds,
                                              G gradient steps, sampler updates)
              next action: uniform in [-1, 1] during warm-up, else the exploring policy,
              rescaled to the env's bounds                                  (transfer out)

So the host does the env step and one transfer each way; metrics accumulate on the device
(``HostEnvState.sums``) and are read once per chunk. The action for step t+1 is chosen after
the gradient steps of step t, which is the jitted loop's order too (``env.host_overlap``:
the action first, where that changes nothing or, ``lagged``, always; :func:`overlapped`).
Evaluation runs the deterministic policy on separate env instances (``EvalEnvs``), K episodes
per seed, on the host's CPU: the actors' parameters are copied to the host once per
evaluation and each env worker runs its episodes to the end with them (:func:`lane_policy`),
so no step of an evaluation waits for the device. On the pool's evaluation workers aside
(``env.host_eval_workers``) it runs while the next chunk trains (``driver.run``).

A checkpoint holds the train state as for the jitted loop plus :func:`host_state` (the train
envs' generators, time-limit counts and simulator states, and the pending action), so a
resumed run continues bit for bit where the simulator's state can be saved (MuJoCo,
Pendulum) and restarts the episodes in progress where it cannot (Box2D; see ``gym_env``).
"""

from __future__ import annotations

import base64
import functools
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from cuer_jax import flat_random, sweep
from cuer_jax import learner as shared
from cuer_jax import plan as run_plan
from cuer_jax.agents import Agent, Transition, deterministic_policy
from cuer_jax.build import Restored, TrainState, build_agent, build_sampler, map_seeds
from cuer_jax.collector import Collector
from cuer_jax.config import ConfigError, TrainConfig
from cuer_jax.envs import env_pool, gym_env
from cuer_jax.learner import Learner
from cuer_jax.metrics import episode_stats
from cuer_jax.plan import RunPlan

Array = jax.Array
EPISODE_KEYS = ("episode_return_sum", "episodes", "reward_mean")


class HostEnvState(NamedTuple):
    """The env side of one seed's ``TrainState`` in the host loop (leaves are arrays)."""

    obs: Array  # [E, obs_dim] float32 observation the envs are at (to act on next)
    action: Array  # [E, action_dim] float32 policy-space action sent for the current step
    episode_return: Array  # [E] float32 return of the running episodes
    sums: dict[str, Array]  # per-iteration metrics summed since the last chunk summary
    iters: Array  # int32 [] iterations since the last chunk summary


class HostTrainer(NamedTuple):
    """Single-seed device functions of the host loop plus the static pieces."""

    init: Callable[[Array], TrainState]
    begin: Callable[[TrainState, Array], tuple[TrainState, Array]]  # (state, obs [E, d])
    warmup_step: Callable[[TrainState, Array], tuple[TrainState, Array]]  # (state, packed)
    train_step: Callable[..., tuple[TrainState, Array]]  # (state, packed, grad_steps=None)
    # env.host_overlap's pair: the next action from the state before the gradient steps,
    # then train_step with that action given: (state, packed, action, grad_steps=None)
    train_act: Callable[[TrainState, Array], tuple[Array, Array]]  # -> (action, env action)
    train_step_given: Callable[..., TrainState]
    summarise_warmup: Callable[[TrainState], tuple[TrainState, dict[str, Array]]]
    summarise_train: Callable[[TrainState], tuple[TrainState, dict[str, Array]]]
    agent: Agent
    learner: Learner  # the same post-env-step code as the jitted loop (learner.py)
    spec: gym_env.EnvSpec
    iters_per_chunk: int
    # train_step's two halves around the learner (lane groups call the agent's update once
    # for all their lanes in between: learner.make_group_learner)
    prepare: Callable[[TrainState, Array], tuple[TrainState, Prepared]]
    finish: Callable[..., tuple[TrainState, Array]]  # (state, prep, infos, learn, action)
    sampler: Any  # replay.Sampler


class Prepared(NamedTuple):
    """A step's env output made ready for the learner (``HostTrainer.prepare``)."""

    transition: Transition
    host: gym_env.HostStep
    done: Array  # [E] float32: terminated or truncated
    running: Array  # [E] float32: the episodes' returns including this step
    per_iter: dict[str, Array]  # episode statistics of this step
    k_act: Array  # the next action's key
    k_update: Array  # the gradient steps' key


def make_host_train(config: TrainConfig) -> HostTrainer:
    """Build the host loop's device functions for ``config`` (its env a Gymnasium id)."""
    try:
        spec = gym_env.env_spec(config.env.name, config.env.episode_length)
    except gym_env.GymEnvError as err:
        raise ConfigError(f"env: {err} (config key env.name)") from None
    e, d, a = config.env.num_envs, spec.obs_dim, spec.action_dim
    agent = build_agent(config, d, a)
    sampler = build_sampler(config)
    learner = shared.make_learner(agent, sampler, d, a, e, config.grad_steps,
                                  config.buffer_capacity)
    bounds = gym_env.Bounds(jnp.asarray(spec.bounds.low), jnp.asarray(spec.bounds.high))

    def proto_state(key: Array) -> TrainState:
        agent_state, sampler_state, storage = learner.init(key)
        return TrainState(agent_state, sampler_state, storage, None, key,
                          jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))

    def proto_transition() -> Transition:
        z = jnp.zeros((e,), jnp.float32)
        return Transition(jnp.zeros((e, d)), jnp.zeros((e, a)), z, jnp.zeros((e, d)), z)

    info_shapes = jax.eval_shape(
        lambda k: learner.learn(proto_state(k), proto_transition(), k)[1],
        jax.random.PRNGKey(0))
    sum_keys = EPISODE_KEYS + tuple(info_shapes)

    def zero_sums() -> dict[str, Array]:
        return {k: jnp.zeros((), jnp.float32) for k in sum_keys}

    def init(key: Array) -> TrainState:
        k_agent, key = jax.random.split(key)
        state = proto_state(k_agent)
        env = HostEnvState(jnp.zeros((e, d), jnp.float32), jnp.zeros((e, a), jnp.float32),
                           jnp.zeros((e,), jnp.float32), zero_sums(), jnp.zeros((), jnp.int32))
        return state._replace(env=env, key=key)

    def choose(state: TrainState, obs: Array, key: Array, may_explore_randomly: bool) -> Array:
        """Policy-space action for ``obs`` [E, d]: uniform while still in warm-up."""
        policy = agent.act(state.agent, obs, key, False)
        if not may_explore_randomly:
            return policy
        uniform = flat_random.uniform(key, (e, a), jnp.float32, -1.0, 1.0)
        return jnp.where(state.env_steps < config.warmup_steps, uniform, policy)

    def begin(state: TrainState, obs: Array) -> tuple[TrainState, Array]:
        """After the envs' reset: the first action."""
        chex.assert_shape(obs, (e, d))
        key, k_act = jax.random.split(state.key)
        action = choose(state, obs, k_act, True)
        env = state.env._replace(obs=obs.astype(jnp.float32), action=action)
        return state._replace(env=env, key=key), gym_env.rescale_action(action, bounds)

    def train_act(state: TrainState, packed: Array) -> tuple[Array, Array]:
        """The training action for the envs' new observations, chosen from ``state`` as it
        is before :func:`step` (the same key as ``step`` would use)."""
        _, k_act, _ = jax.random.split(state.key, 3)
        action = choose(state, gym_env.unpack(packed, d).obs, k_act, False)
        return action, gym_env.rescale_action(action, bounds)

    def prepare(state: TrainState, packed: Array) -> tuple[TrainState, Prepared]:
        """The step's transitions and episode statistics from the env output (reads only
        ``state.env`` and ``state.key``)."""
        chex.assert_shape(packed, (e, 2 * d + 3))
        host = gym_env.unpack(packed, d)
        env = state.env
        transition = Transition(obs=env.obs, action=env.action, reward=host.reward,
                                next_obs=host.next_obs, terminal=host.terminated)
        done = jnp.maximum(host.terminated, host.truncated)
        running = env.episode_return + host.reward
        key, k_act, k_update = jax.random.split(state.key, 3)
        return state._replace(key=key), Prepared(transition, host, done, running,
                                                 episode_stats(host.reward, done, running),
                                                 k_act, k_update)

    def finish(state: TrainState, prep: Prepared, infos: dict[str, Array], learn: bool,
               action: Array | None = None) -> tuple[TrainState, Array]:
        """After storing or learning: the metric sums and the next action (``action``:
        already chosen, by :func:`train_act`)."""
        per_iter = {**prep.per_iter, **infos}
        env = state.env
        sums = {k: v + per_iter[k] if k in per_iter else v for k, v in env.sums.items()}
        if action is None:
            action = choose(state, prep.host.obs, prep.k_act, not learn)
        env = HostEnvState(prep.host.obs, action, jnp.where(prep.done > 0, 0.0, prep.running),
                           sums, env.iters + 1)
        return state._replace(env=env), gym_env.rescale_action(action, bounds)

    def step(state: TrainState, packed: Array, learn: bool, grad_steps: Array | None = None,
             action: Array | None = None) -> tuple[TrainState, Array]:
        """Store (warm-up) or learn from the step's transitions, then choose the next action
        (``action``: already chosen, by :func:`train_act`)."""
        state, prep = prepare(state, packed)
        infos: dict[str, Array] = {}
        if learn:
            phase = None if grad_steps is None else grad_steps % agent.update_period
            state, infos = learner.learn(state, prep.transition, prep.k_update, phase)
        else:
            state = learner.store(state, prep.transition)
        return finish(state, prep, infos, learn, action)

    def summarise(state: TrainState, with_infos: bool) -> tuple[TrainState, dict[str, Array]]:
        sums, n = state.env.sums, jnp.maximum(state.env.iters, 1).astype(jnp.float32)
        keys = sum_keys if with_infos else EPISODE_KEYS
        per_iter = {k: (sums[k] if k in ("episode_return_sum", "episodes") else sums[k] / n)[None]
                    for k in keys}
        sampler_state, metrics = learner.summarise(state, per_iter)
        env = state.env._replace(sums=zero_sums(), iters=jnp.zeros((), jnp.int32))
        return state._replace(sampler=sampler_state, env=env), metrics

    return HostTrainer(
        init=init, begin=begin,
        warmup_step=lambda s, p: step(s, p, False),
        train_step=lambda s, p, n=None: step(s, p, True, n),
        train_act=train_act,
        train_step_given=lambda s, p, a, n=None: step(s, p, True, n, a)[0],
        summarise_warmup=lambda s: summarise(s, False),
        summarise_train=lambda s: summarise(s, True),
        agent=agent, learner=learner, spec=spec,
        iters_per_chunk=config.log_every // e,
        prepare=prepare, finish=finish, sampler=sampler)


class LaneGroups(NamedTuple):
    """The host loop's programs over a run's lanes: one :class:`HostTrainer` per lane group
    (one group, or one per sampler of ``sweep.sampler.name``: ``RunPlan.groups``), each
    over its consecutive lanes. The state of several groups is one lanes-level state whose
    sampler and storage are dicts by sampler name (``plan.split_groups``); their training
    step updates the agent once for all lanes (:func:`_group_train_step`), their other steps
    are each group's own, all in one jitted call."""

    trainers: tuple[HostTrainer, ...]
    lanes: tuple[slice, ...]  # each group's lanes among the call's
    names: tuple[str, ...]  # each group's sampler

    def split(self, state: Any) -> list[Any]:
        return run_plan.split_groups(self.names, self.lanes, state)

    def join(self, states: list[Any]) -> Any:
        return run_plan.join_groups(self.names, states)

    def over_lanes(self, make: Callable[[HostTrainer], Callable], outs: str,
                   with_state: bool = True) -> Callable:
        """``(state, *lane_args) -> outputs``: each group's ``make(trainer)`` on its state and
        its lanes of each argument (leading axis); ``outs``, one letter per output: ``s`` a
        state (the groups' joined), ``l`` lane arrays (concatenated), ``m`` metrics (a tuple
        of the groups' dicts: :func:`merge_metrics`)."""
        fns = [make(t) for t in self.trainers]

        def call(*args: Any) -> Any:
            states = self.split(args[0]) if with_state else [None] * len(fns)
            lane_args = args[1:] if with_state else args
            results = []
            for fn, state, lanes in zip(fns, states, self.lanes, strict=True):
                mine = tuple(a[lanes] for a in lane_args)
                out = fn(state, *mine) if with_state else fn(*mine)
                results.append(out if len(outs) > 1 else (out,))
            joined = []
            for k, kind in enumerate(outs):
                parts = [r[k] for r in results]
                joined.append(self.join(parts) if kind == "s" else tuple(parts) if kind == "m"
                              else jax.tree_util.tree_map(
                                  lambda *x: x[0] if len(x) == 1 else jnp.concatenate(x), *parts))
            return tuple(joined) if len(outs) > 1 else joined[0]

        return call


def lane_groups(plan: RunPlan) -> LaneGroups:
    """The :class:`LaneGroups` of ``plan``'s lanes in this process."""
    return LaneGroups(tuple(make_host_train(program) for program, _ in plan.groups),
                      tuple(lanes for _, lanes in plan.groups), plan.group_names)


def merge_metrics(parts: tuple[dict[str, Any], ...]) -> dict[str, np.ndarray]:
    """The lane groups' chunk metrics (host arrays ``[lanes of the group]``) as one dict of
    ``[lanes]``: a key some groups lack (a sampler's own diagnostics), or whose dtype differs
    between them, is an object array holding None for the lanes without it."""
    if len(parts) == 1:
        return dict(parts[0])
    out: dict[str, np.ndarray] = {}
    for key in dict.fromkeys(k for part in parts for k in part):
        values = [part.get(key) for part in parts]
        if all(v is not None for v in values) and len({v.dtype for v in values}) == 1:
            out[key] = np.concatenate(values)
            continue
        lanes = []
        for part, v in zip(parts, values, strict=True):
            n = len(next(iter(part.values())))
            lanes.extend([None] * n if v is None else list(v))
        out[key] = np.array(lanes + [None], dtype=object)[:-1]  # 1-D even if all are None
    return out


class CompiledHost(NamedTuple):
    """The vmapped (over seeds), jitted functions; state arguments are donated.

    ``warmup_step`` and ``train_step`` take and return the state as :class:`PackedState`
    (``pack`` / ``unpack`` convert; :func:`iterate` does it once per call of it)."""

    init: Callable
    begin: Callable
    warmup_step: Callable
    train_step: Callable
    summarise_warmup: Callable
    summarise_train: Callable
    pack: Callable
    unpack: Callable
    train_act: Callable  # (packed state, env output) -> (action, env action), not donated
    train_step_given: Callable  # (packed state, env output, action) -> packed state
    put: Callable  # an env output onto the device (or into pinned host memory), once
    overlap: str = "off"  # env.host_overlap
    update_period: int = 1  # the agent's
    grad_steps: int = 1  # G per iteration


class PackedState(NamedTuple):
    """A train state as few device buffers: the leaves of at most ``SMALL_LEAF`` elements
    per lane concatenated into one ``[S, n]`` buffer per dtype, the others as they are. A
    call costs time per buffer passed in and out (dispatch, donation, and on a GPU events
    per buffer), and most of a train state's leaves are scalars, biases and keys."""

    small: tuple[Array, ...]
    large: tuple[Array, ...]


SMALL_LEAF = 1024  # elements per lane; larger leaves would be copied every call


class StatePacker:
    """Packs states shaped like ``template`` (leaves ``[S, ...]``) into :class:`PackedState`
    and back. ``pack`` / ``unpack`` are traceable (used inside the jitted steps);
    ``pack_on_host`` / ``unpack_on_host`` jit only the small leaves' part and pass the large
    ones through, so no large buffer is copied or donated."""

    def __init__(self, template: Any, small_leaf: int = SMALL_LEAF) -> None:
        leaves, self.treedef = jax.tree_util.tree_flatten(template)
        self.shapes = [x.shape[1:] for x in leaves]
        self.sizes = [int(np.prod(shape, dtype=np.int64)) for shape in self.shapes]
        groups: dict[str, list[int]] = {}
        self.large = []
        for i, (x, size) in enumerate(zip(leaves, self.sizes, strict=True)):
            if size <= small_leaf:  # one buffer per dtype and lane count (lane groups)
                groups.setdefault(f"{x.dtype}/{x.shape[0]}", []).append(i)
            else:
                self.large.append(i)
        self.small = list(groups.values())
        self._concat = jax.jit(self.concat)
        self._split = jax.jit(self.split)

    def concat(self, small: tuple[tuple[Array, ...], ...]) -> tuple[Array, ...]:
        """Each dtype group's leaves -> one ``[S, n]`` buffer."""
        return tuple(jnp.concatenate([x.reshape(x.shape[0], -1) for x in group], axis=1)
                     for group in small)

    def split(self, buffers: tuple[Array, ...]) -> tuple[tuple[Array, ...], ...]:
        """The inverse of :meth:`concat`."""
        out = []
        for group, buffer in zip(self.small, buffers, strict=True):
            offsets = np.cumsum([0] + [self.sizes[i] for i in group])
            out.append(tuple(buffer[:, offsets[k]:offsets[k + 1]].reshape(
                (buffer.shape[0], *self.shapes[i])) for k, i in enumerate(group)))
        return tuple(out)

    def _pack(self, state: Any, concat: Callable) -> PackedState:
        flat = jax.tree_util.tree_leaves(state)
        return PackedState(concat(tuple(tuple(flat[i] for i in g) for g in self.small)),
                           tuple(flat[i] for i in self.large))

    def _unpack(self, packed: PackedState, split: Callable) -> Any:
        flat: list[Any] = [None] * len(self.sizes)
        for group, leaves in zip(self.small, split(packed.small), strict=True):
            for i, x in zip(group, leaves, strict=True):
                flat[i] = x
        for i, x in zip(self.large, packed.large, strict=True):
            flat[i] = x
        return jax.tree_util.tree_unflatten(self.treedef, flat)

    def pack(self, state: Any) -> PackedState:
        return self._pack(state, self.concat)

    def unpack(self, packed: PackedState) -> Any:
        return self._unpack(packed, self.split)

    def pack_on_host(self, state: Any) -> PackedState:
        return self._pack(state, self._concat)

    def unpack_on_host(self, packed: PackedState) -> Any:
        return self._unpack(packed, self._split)


def compile_host(groups: LaneGroups | HostTrainer, template: Any, small_leaf: int = SMALL_LEAF,
                 pinned: bool = False, overlap: str = "off") -> CompiledHost:
    """The jitted functions of ``groups`` (a :class:`LaneGroups`, or one trainer over all
    lanes); ``template`` is the vmapped state's shape (:func:`state_template` or
    ``jax.eval_shape`` of ``init``); ``small_leaf``: see :class:`PackedState`; ``overlap``:
    ``env.host_overlap`` (:func:`overlapped`).

    ``pinned`` (``env.host_pinned``) places each step's env output and action in pinned host
    memory, and the step moves them to and from the device itself: a GPU then copies them
    without staging through pageable memory. The numbers are the same either way."""
    if isinstance(groups, HostTrainer):
        groups = LaneGroups((groups,), (slice(None),), ("",))
    packer = StatePacker(template, small_leaf)
    # This process's device (under jax.distributed, jax.devices()[0] is process 0's).
    on_device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    on_host = on_device.with_memory_kind("pinned_host")

    def donated(fn: Callable) -> Callable:
        return jax.jit(fn, donate_argnums=0)

    def host_io(fn: Callable, donate: bool = True, host_out: tuple[bool, ...] = (False, True),
                rest: int = 0) -> Callable:
        """``fn(state, host, *rest) -> outputs`` jitted (the state donated if ``donate``);
        with ``pinned``, ``host`` (NumPy) is put in pinned host memory first, and it and the
        outputs marked in ``host_out`` are moved by the program."""
        donated_args = (0,) if donate else ()
        if not pinned:
            return jax.jit(fn, donate_argnums=donated_args)

        def moved(first: Any, host: Array, *more: Any) -> Any:
            return fn(first, jax.device_put(host, on_device), *more)

        outs = tuple(on_host if h else on_device for h in host_out)
        jitted = jax.jit(moved, donate_argnums=donated_args,
                         in_shardings=(on_device, on_host, *(on_device,) * rest),
                         out_shardings=outs if len(outs) > 1 else outs[0])

        def call(first: Any, host: np.ndarray, *more: Any) -> Any:
            return jitted(first, jax.device_put(host, on_host), *more)

        call.lower = lambda first, host, *more: jitted.lower(
            first, jax.device_put(host, on_host), *more)
        return call

    def packed_step(step: Callable) -> Callable:
        def run(packed: PackedState, host: Array) -> tuple[PackedState, Array]:
            state, action = step(packer.unpack(packed), host)
            return packer.pack(state), action
        return host_io(run)

    # Seeds run in lockstep: a group's seed 0 grad-step count, unbatched, fixes the agent's
    # update schedule while tracing (see loop.vmap_train_chunk).
    act = groups.over_lanes(lambda t: jax.vmap(t.train_act), "ll")
    if len(groups.trainers) == 1:
        given = groups.over_lanes(lambda t: lambda s, p, a: jax.vmap(
            t.train_step_given, in_axes=(0, 0, 0, None))(s, p, a, s.grad_steps[0]), "s")
        train = groups.over_lanes(lambda t: lambda s, p: jax.vmap(
            t.train_step, in_axes=(0, 0, None))(s, p, s.grad_steps[0]), "sl")
    else:  # one update of the agent for every group's lanes (learner.make_group_learner)
        train = functools.partial(_group_train_step, groups)
        given = lambda s, p, a: _group_train_step(groups, s, p, a)[0]  # noqa: E731

    def train_act(packed: PackedState, host: Array) -> tuple[Array, Array]:
        return act(packer.unpack(packed), host)

    def train_step_given(packed: PackedState, host: Array, action: Array) -> PackedState:
        return packer.pack(given(packer.unpack(packed), host, action))

    trainer = groups.trainers[0]
    agent = trainer.agent
    return CompiledHost(
        init=jax.jit(groups.over_lanes(lambda t: map_seeds(t.init), "s", with_state=False)),
        begin=donated(groups.over_lanes(lambda t: jax.vmap(t.begin), "sl")),
        warmup_step=packed_step(groups.over_lanes(lambda t: jax.vmap(t.warmup_step), "sl")),
        train_step=packed_step(train),
        train_act=host_io(train_act, donate=False),
        train_step_given=host_io(train_step_given, host_out=(False,), rest=1),
        summarise_warmup=donated(groups.over_lanes(lambda t: jax.vmap(t.summarise_warmup),
                                                   "sm")),
        summarise_train=donated(groups.over_lanes(lambda t: jax.vmap(t.summarise_train),
                                                  "sm")),
        pack=packer.pack_on_host,
        unpack=packer.unpack_on_host,
        put=(lambda x: jax.device_put(x, on_host)) if pinned else jax.device_put,
        overlap=overlap, update_period=agent.update_period,
        grad_steps=trainer.learner.grad_steps,
    )


def _group_train_step(groups: LaneGroups, state: TrainState, packed: Array,
                      action: Array | None = None) -> tuple[TrainState, Array]:
    """A training step of several lane groups (the lanes-level state of
    ``plan.split_groups``): each lane's env part as its own :class:`HostTrainer` does it,
    the gradient steps through ``learner.make_group_learner`` (the agent's update vmapped
    over every lane, each group's sampler over its own)."""
    first = groups.trainers[0]
    learner = shared.make_group_learner(first.agent, tuple(t.sampler for t in groups.trainers),
                                        groups.names, groups.lanes, first.learner.num_envs,
                                        first.learner.grad_steps)
    lanes_only = state._replace(sampler=None, storage=None)
    lanes_only, prep = jax.vmap(first.prepare)(lanes_only, packed)
    phase = state.grad_steps[0] % first.agent.update_period
    state, infos = learner.learn(state._replace(key=lanes_only.key), prep.transition,
                                 prep.k_update, phase)
    lanes_only = state._replace(sampler=None, storage=None)
    if action is None:
        lanes_only, env_action = jax.vmap(lambda s, p, i: first.finish(s, p, i, True))(
            lanes_only, prep, infos)
    else:
        lanes_only, env_action = jax.vmap(lambda s, p, i, a: first.finish(s, p, i, True, a))(
            lanes_only, prep, infos, action)
    return state._replace(env=lanes_only.env), env_action


TRAIN_STREAM, EVAL_STREAM = 0, 1


def transfer_modes(config: TrainConfig) -> tuple[bool, str]:
    """``(env.host_pinned, env.host_overlap)`` as the run uses them: pinned transfers only
    where asked for (None is off), ``auto`` overlap ``exact`` where the run's device is not
    the CPU, else off; the numbers are the same either way."""
    on_cpu = jax.default_backend() == "cpu"
    env = config.env
    pinned = bool(env.host_pinned)
    overlap = ("off" if on_cpu else "exact") if env.host_overlap == "auto" else env.host_overlap
    return pinned, overlap


def lane_policy(config: TrainConfig) -> gym_env.LanePolicy:
    """One lane's evaluation policy for ``config``'s program, on the host's CPU: ``the lane's
    Agent.policy -> (obs [K, d] -> env action [K, A])`` (NumPy). Env workers build it from a
    pickled ``functools.partial(lane_policy, config)``, so it depends on nothing else."""
    spec = gym_env.env_spec(config.env.name, config.env.episode_length)
    _, act = deterministic_policy(build_agent(config, spec.obs_dim, spec.action_dim))
    bounds = gym_env.Bounds(jnp.asarray(spec.bounds.low), jnp.asarray(spec.bounds.high))
    cpu = jax.devices("cpu")[0]
    act_env = jax.jit(lambda policy, obs: gym_env.rescale_action(act(policy, obs), bounds))

    def bind(policy: Any) -> Callable[[np.ndarray], np.ndarray]:
        on_cpu = jax.device_put(policy, cpu)  # committed: the NumPy obs follows it there
        return lambda obs: np.asarray(act_env(on_cpu, obs))

    return bind


def evaluate(agent: Agent, agent_state: Any, eval_envs: Any, plan: RunPlan,
             env_steps: int) -> tuple[np.ndarray, int]:
    """K deterministic episodes per lane on the evaluation envs -> (returns float32
    ``[L, K]``, policy steps of the longest episode). ``agent_state``: every lane's (lane
    groups' too). The lanes' policies (``Agent.policy``) are copied to the host once; the
    episodes run there."""
    return start_evaluation(agent, agent_state, eval_envs, plan, env_steps)()


def start_evaluation(agent: Agent, agent_state: Any, eval_envs: Any, plan: RunPlan,
                     env_steps: int) -> Callable[[], tuple[np.ndarray, int]]:
    """:func:`evaluate` started: the policies are on the host and the episodes under way
    (beside the train steps, where ``eval_envs.aside``) when this returns the call that
    waits for the result."""
    s, k = plan.local_lanes, plan.config.eval_episodes
    policy_of, _ = deterministic_policy(agent)
    policies = jax.device_get(jax.vmap(policy_of)(agent_state))
    lanes = [jax.tree_util.tree_map(lambda x, i=i: x[i], policies) for i in range(s)]
    seeds = lane_env_seeds(plan, k, EVAL_STREAM, env_steps)
    started = eval_envs.start_lanes(lanes, seeds)

    def result() -> tuple[np.ndarray, int]:
        returns, steps = started()
        return returns.reshape(s, k).astype(np.float32), steps

    return result


def overlapped(mode: str, update_period: int, grad_steps: int, first_grad_step: int,
               iters: int) -> list[bool]:
    """For each of ``iters`` training iterations from agent step ``first_grad_step``: whether
    its ``grad_steps`` gradient steps run while the envs step (``env.host_overlap``). ``exact``
    overlaps an iteration none of whose steps is at phase 0 of the agent's ``update_period``
    (those leave the policy as it is: ``Agent.update_period``); ``lagged`` overlaps all."""
    if mode == "lagged":
        return [True] * iters
    if mode == "off" or update_period == 1:
        return [False] * iters
    return [all((first_grad_step + i * grad_steps + j) % update_period
                for j in range(grad_steps)) for i in range(iters)]


def iterate(fns: CompiledHost, learn: bool, state: TrainState, action: np.ndarray,
            envs: Any, iters: int, seeds: int, num_envs: int
            ) -> tuple[TrainState, np.ndarray, float, float]:
    """``iters`` host-loop iterations (warm-up steps, or training steps if ``learn``): env
    step + pack (host), then one jitted call, or with ``fns.overlap`` (:func:`overlapped`) two:
    the next action first, then the gradient steps, which run while the envs step.

    ``action`` [S*E, A] is in the env's bounds. Returns the state, the next action and the
    seconds spent in the env step (with packing) and in the jitted calls (with the wait for
    the action, so the device's compute is counted there unless it overlaps the envs)."""
    step_fn = fns.train_step if learn else fns.warmup_step
    env_seconds = device_seconds = 0.0
    action_dim = action.shape[-1]
    split = [False] * iters
    if learn and fns.overlap != "off":
        first = int(np.asarray(jax.device_get(state.grad_steps))[0])
        split = overlapped(fns.overlap, fns.update_period, fns.grad_steps, first, iters)
    packed_state = fns.pack(state)
    for overlap in split:
        t0 = time.perf_counter()
        packed = envs.step_packed(action).reshape(seeds, num_envs, -1)
        t1 = time.perf_counter()
        if overlap:
            packed = fns.put(packed)
            policy_action, action = fns.train_act(packed_state, packed)
            action.copy_to_host_async()  # as soon as it is ready, not after the next dispatch
            packed_state = fns.train_step_given(packed_state, packed, policy_action)
        else:
            packed_state, action = step_fn(packed_state, packed)
        action = np.asarray(action).reshape(seeds * num_envs, action_dim)
        env_seconds += t1 - t0
        device_seconds += time.perf_counter() - t1
    return fns.unpack(packed_state), action, env_seconds, device_seconds


def compile_ahead(fns: CompiledHost, state: TrainState, width: int) -> Callable[[], None]:
    """Traces the training iterations' step programs for states shaped like ``state`` (leaves
    ``[S, ...]``) and env outputs ``[S, E, width]``, and compiles them on background threads;
    returns the call that waits for them (raising what they raised). Started with the
    warm-up, whose steps need none of them, it hides their compilation behind the warm-up's
    env steps: the first training chunk finds the programs it would have compiled itself."""
    packed = jax.eval_shape(fns.pack, state)
    seeds, num_envs = state.env.obs.shape[:2]
    host = np.zeros((seeds, num_envs, width), np.float32)
    # the programs iterate calls: one step, or for its overlapped iterations two
    split = overlapped(fns.overlap, fns.update_period, fns.grad_steps, 0, fns.update_period)
    lowered = []  # traced here, before the warm-up: tracing holds the GIL
    if not all(split):
        lowered.append(fns.train_step.lower(packed, host))
    if any(split):
        put = fns.put(host)
        action = jax.eval_shape(fns.train_act, packed, put)[0]
        lowered += [fns.train_act.lower(packed, put),
                    fns.train_step_given.lower(packed, put, action)]
    pool = ThreadPoolExecutor(len(lowered), thread_name_prefix="cuer_jax-compile")
    futures = [pool.submit(program.compile) for program in lowered]
    pool.shutdown(wait=False)

    def wait() -> None:
        for future in futures:
            future.result()

    return wait


def lane_env_seeds(plan: RunPlan, per_lane: int, stream: int, step: int = 0) -> list[int]:
    """Reset seeds of this process's ``lanes x per_lane`` envs (lane-major): each lane's are
    its seed's (lane i runs seed i % seeds), as in a run without the sweep."""
    config = plan.config
    by_seed = gym_env.env_seeds(config.seed, config.seeds, per_lane, stream, step)
    return [by_seed[i * per_lane + j] for i in plan.lane_seeds[plan.local]
            for j in range(per_lane)]


def make_envs(plan: RunPlan, spec: gym_env.EnvSpec) -> tuple[Any, Any]:
    """The lanes x E training envs (lane-major, reset seeds from ``config.seed``) and the
    lanes x K evaluation envs, in this process or over ``env.host_workers`` processes."""
    config = plan.config
    e = config.env.num_envs
    return env_pool.make_envs(spec, plan.local_lanes * e, lane_env_seeds(plan, e, TRAIN_STREAM),
                              plan.local_lanes * config.eval_episodes, config.env.episode_length,
                              config.env.host_workers,
                              functools.partial(lane_policy, plan.program),
                              config.eval_episodes, config.env.host_eval_workers)


def start(plan: RunPlan, fns: CompiledHost, envs: Any, agent: Agent
          ) -> tuple[TrainState, np.ndarray]:
    """Initial state of all lanes (swept values written in, ``sweep.apply``) and the first
    env action ``[L*E, A]`` (envs reset)."""
    s, e, spec = plan.local_lanes, plan.config.env.num_envs, envs.spec
    points = plan.lane_points[plan.local]
    state = plan.join_groups([sweep.apply(group, points[lanes], agent) for group, (_, lanes)
                              in zip(plan.group_states(fns.init(plan.keys())), plan.groups,
                                     strict=True)])
    state, action = fns.begin(state, envs.reset().reshape(s, e, spec.obs_dim))
    return state, np.asarray(action).reshape(s * e, spec.action_dim)


def state_template(plan: RunPlan, groups: LaneGroups | None = None) -> Any:
    """Shapes and dtypes of the vmapped train state ``plan`` builds (nothing compiled;
    ``groups``: ``lane_groups(plan)``, if built)."""
    groups = groups or lane_groups(plan)
    return jax.eval_shape(groups.over_lanes(lambda t: map_seeds(t.init), "s", with_state=False),
                          plan.keys())


def host_state(envs: Any, action: np.ndarray) -> dict[str, Any]:
    """What a checkpoint keeps beside the train state: the train envs' snapshot and the
    action ``[S*E, A]`` they are about to be sent (JSON-able; bytes as base64)."""
    action = np.ascontiguousarray(action, np.float32)
    return {"envs": envs.snapshot(), "action_shape": list(action.shape),
            "action": base64.b64encode(action.tobytes()).decode("ascii")}


def resume(plan: RunPlan, fns: CompiledHost, envs: Any, state: TrainState,
           host: dict[str, Any]) -> tuple[TrainState, np.ndarray]:
    """The restored state and the next env action, the train envs put back as ``host`` saved
    them. Where the simulator's state could not be saved (``host["envs"]["exact"]`` false)
    the episodes in progress restart from fresh resets: their returns so far are dropped and
    the first actions are chosen anew."""
    s, e, spec = plan.local_lanes, plan.config.env.num_envs, envs.spec
    envs.reset()
    fresh = envs.restore(host["envs"])
    state = jax.device_put(state)
    if fresh is None:
        action = np.frombuffer(base64.b64decode(host["action"]), np.float32)
        return state, action.reshape(host["action_shape"]).copy()
    env = state.env._replace(episode_return=jnp.zeros_like(state.env.episode_return))
    state, action = fns.begin(state._replace(env=env), fresh.reshape(s, e, spec.obs_dim))
    return state, np.asarray(action).reshape(s * e, spec.action_dim)


class HostCarry(NamedTuple):
    """The host loop's carry between chunks: the train state and the pending env action."""

    state: TrainState
    action: np.ndarray  # float32 [L*E, A], in the env's bounds


def collector(plan: RunPlan, ahead: bool | None = None):
    """The host loop's part of a run (``driver.Collector``): Gymnasium envs stepped on the
    host (over ``env.host_workers`` processes), everything else one jitted call per step.
    ``ahead``: the training programs compiled during the warm-up (:func:`compile_ahead`);
    None: where the device is not the CPU (there it would take the cores the warm-up steps
    on, and XLA:CPU compiles these programs in seconds).

    Each chunk's metrics also carry the host's wall time split, per lane:
    ``host/env_seconds`` (env steps + packing), ``host/device_seconds`` (the jitted calls,
    including the wait for the action) and ``host/eval_seconds`` (what the loop spent on the
    chunk's evaluation: with evaluation workers aside, the copy of the policies and the wait
    for the result after the next chunk)."""
    config = plan.config
    s, e = plan.local_lanes, config.env.num_envs
    groups = lane_groups(plan)  # swept keys: see cuer_jax.sweep
    trainer = groups.trainers[0]
    template = state_template(plan, groups)
    pinned, overlap = transfer_modes(config)
    fns = compile_host(groups, template, pinned=pinned, overlap=overlap)
    opened: dict[str, Any] = {}  # the envs, once start made them
    if ahead is None:
        ahead = jax.default_backend() != "cpu"
    compiling: list[Callable[[], None]] = []  # compile_ahead's wait, during the warm-up
    _, aside = env_pool.layout(s * e, s * config.eval_episodes, config.env.host_workers,
                               config.env.host_eval_workers)

    def open_run(restored: Restored | None) -> HostCarry:
        if restored is not None and restored.host is None:
            raise ConfigError("the checkpoint holds no Gymnasium env state (a cuer_jax that "
                              "could not resume host-loop runs wrote it): start a new run")
        opened["envs"], opened["eval"] = make_envs(plan, trainer.spec)
        if restored is None:
            carry = HostCarry(*start(plan, fns, opened["envs"], trainer.agent))
        else:
            carry = HostCarry(*resume(plan, fns, opened["envs"], restored.state, restored.host))
        if ahead and (0 if restored is None else restored.steps) < config.warmup_steps:
            compiling.append(compile_ahead(fns, carry.state, 2 * trainer.spec.obs_dim + 3))
        return carry

    def chunk(carry: HostCarry, learn: bool) -> tuple[HostCarry, dict]:
        if learn and compiling:
            compiling.pop()()
        state, action, env_seconds, device_seconds = iterate(
            fns, learn, carry.state, carry.action, opened["envs"], trainer.iters_per_chunk, s, e)
        state, metrics = (fns.summarise_train if learn else fns.summarise_warmup)(state)
        metrics = merge_metrics(jax.device_get(metrics))
        for key, value in (("host/env_seconds", env_seconds),
                           ("host/device_seconds", device_seconds), ("host/eval_seconds", 0.0)):
            metrics[key] = np.full((s,), value, np.float32)
        return HostCarry(state, action), metrics

    def run_eval(carry: HostCarry, env_steps: int) -> Callable[[], tuple[np.ndarray, dict]]:
        t0 = time.perf_counter()
        started = start_evaluation(trainer.agent, carry.state.agent, opened["eval"], plan,
                                   env_steps)
        start_seconds = time.perf_counter() - t0

        def result() -> tuple[np.ndarray, dict]:
            t1 = time.perf_counter()
            returns, _ = started()
            seconds = start_seconds + time.perf_counter() - t1  # what the loop waited for
            return returns, {"host/eval_seconds": np.full((s,), seconds, np.float32)}

        return result

    def close() -> None:
        for key in ("envs", "eval"):
            if key in opened:
                opened.pop(key).close()

    return Collector(template, open_run, chunk, run_eval, lambda carry: carry.state,
                     lambda carry: functools.partial(host_state, opened["envs"], carry.action),
                     close, aside > 0)

