"""Host-side Gymnasium environments for the host-loop backend (``cuer_jax/host_loop.py``).

The thesis's exact tasks (MuJoCo v4/v5, LunarLanderContinuous, Pendulum) run on the host as
one ``gymnasium.vector.SyncVectorEnv`` of seeds x E sub-envs (sub-env ``s * E + i`` is env i of
seed s). Episode handling:

* **Autoreset mode SAME_STEP.** A sub-env whose episode ends is reset inside the same
  ``step``: the returned observation is the first one of the new episode, and the real final
  observation is ``info["final_obs"][i]`` (mask ``info["_final_obs"]``). So every step is a
  transition: ``(obs_t, a_t, r_t, final-or-next obs, terminated)``, and no step is a reset
  step to skip (Gymnasium's default NEXT_STEP mode spends the step after an episode end on the
  reset, with a zero reward; that step is not a transition). :func:`split_final_obs` builds
  the pair (observation to act on next, true next observation) and checks that a final
  observation came with every episode end.
* **Terminal vs truncated** as Gymnasium reports them: ``terminated`` (no bootstrap) is
  stored as the transition's terminal flag; ``truncated`` (the ``TimeLimit`` wrapper's time
  limit) bootstraps from the true final observation. A step that is both counts as terminal.
* **Actions**: the policy acts in [-1, 1]; :func:`rescale_action` maps that affinely onto each
  env's own ``Box`` bounds (Humanoid's are [-0.4, 0.4], Pendulum's [-2, 2]). The replay stores
  the [-1, 1] action.
* Observations and rewards are cast to float32 on the host.

Seeding: the train sub-envs are reset once with seeds from ``np.random.SeedSequence`` of
(config seed, seed index, sub-env); later episodes continue each env's own generator, so a run
reproduces exactly. Evaluation uses separate env instances (:class:`EvalEnvs`), reset with
seeds derived from the evaluation's env step, stepped with the deterministic policy until
each has finished one episode.

Resuming: :meth:`TrainEnvs.snapshot` is what a checkpoint keeps of the train sub-envs (each
one's generator, time-limit counter and simulator state) and :meth:`TrainEnvs.restore` puts it
back, so a resumed run continues bit for bit. MuJoCo's state is the whole ``MjData`` (its
pickle, MuJoCo's own serialisation): the integration state alone is not enough, since some
tasks' rewards read positions MuJoCo computed during the previous step. Box2D's world cannot
be read out: there the episodes in progress restart from fresh resets (their generators
continued), and :meth:`TrainEnvs.restore` says so by returning the new observations.

gymnasium, mujoco and Box2D are imported only here, only when such an env is built.
"""

from __future__ import annotations

import base64
import contextlib
import importlib
import io
import json
import pickle
import warnings
import zlib
from collections.abc import Callable, Iterator, Sequence
from typing import Any, NamedTuple

import numpy as np

# The tasks the host loop is tested on; keys are Gymnasium ids, values the module each needs.
GYM_ENVS: dict[str, str] = {
    **{f"{task}-{v}": "mujoco" for task in ("Ant", "HalfCheetah", "Hopper", "Humanoid",
                                            "Walker2d") for v in ("v4", "v5")},
    "LunarLanderContinuous-v3": "Box2D",
    "Pendulum-v1": "gymnasium",
}
GYM_ENV_IDS: tuple[str, ...] = tuple(GYM_ENVS)
# MuJoCo warnings that loading the thesis's models is known to raise, and that change nothing:
# Gymnasium's HalfCheetah XML sets `settotalmass`, deprecated in MuJoCo 3.x but still applied.
KNOWN_MUJOCO_WARNINGS = ("compiler attribute 'settotalmass' is deprecated",)
GYM_BACKEND = "gymnasium"
INSTALL_HINT = "pip install -e '.[gym]' (gymnasium[mujoco,box2d])"


class GymEnvError(ValueError):
    """An env that cannot be built: unknown id, or its optional dependency is missing."""


def check_env_id(env_id: str) -> None:
    """Refuse an unknown id (listing the valid ones) or a missing extra (naming the install)."""
    if env_id not in GYM_ENVS:
        raise GymEnvError(f"unknown Gymnasium env {env_id!r}; valid: {', '.join(GYM_ENV_IDS)}")
    for module in dict.fromkeys(("gymnasium", GYM_ENVS[env_id])):
        try:
            importlib.import_module(module)
        except ImportError:
            raise GymEnvError(f"env {env_id!r} needs the '{module}' package, which is not "
                              f"installed: {INSTALL_HINT}") from None


@contextlib.contextmanager
def mujoco_warnings_as_python() -> Iterator[None]:
    """MuJoCo's warnings as Python ``RuntimeWarning``s while inside, the known ones
    (:data:`KNOWN_MUJOCO_WARNINGS`) dropped. MuJoCo's own handler prints each to stderr and
    appends it to ``MUJOCO_LOG.TXT`` in the working directory, once per env made."""
    import mujoco

    previous = mujoco.get_mju_user_warning()

    def forward(message: str) -> None:
        if not message.startswith(KNOWN_MUJOCO_WARNINGS):
            warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2)

    mujoco.set_mju_user_warning(forward)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)


def _make_one(env_id: str, episode_length: int | None) -> Any:
    import gymnasium as gym

    kwargs = {} if episode_length is None else {"max_episode_steps": episode_length}
    mujoco_task = GYM_ENVS.get(env_id) == "mujoco"
    with warnings.catch_warnings(), (mujoco_warnings_as_python() if mujoco_task
                                     else contextlib.nullcontext()):
        # The v4 tasks are the thesis's on purpose; Gymnasium warns on every make.
        warnings.filterwarnings("ignore", message=".*is out of date.*")
        return gym.make(env_id, **kwargs)


class Bounds(NamedTuple):
    """The env's action ``Box`` bounds, float32 ``[action_dim]`` each."""

    low: np.ndarray
    high: np.ndarray


class EnvSpec(NamedTuple):
    """Static facts of one task, read from a single instance."""

    env_id: str
    obs_dim: int
    action_dim: int
    bounds: Bounds
    episode_length: int


def env_spec(env_id: str, episode_length: int | None = None) -> EnvSpec:
    """Check ``env_id`` and read its sizes, action bounds and time limit."""
    check_env_id(env_id)
    import gymnasium as gym

    env = _make_one(env_id, episode_length)
    try:
        obs_space, act_space = env.observation_space, env.action_space
        if not (isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 1
                and isinstance(act_space, gym.spaces.Box) and len(act_space.shape) == 1):
            raise GymEnvError(f"{env_id}: the host loop needs flat Box observation and action "
                              f"spaces, got {obs_space} and {act_space}")
        low, high = act_space.low.astype(np.float32), act_space.high.astype(np.float32)
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high > low)):
            raise GymEnvError(f"{env_id}: action bounds must be finite with high > low, got "
                              f"{act_space}")
        limit = env.spec.max_episode_steps if env.spec is not None else None
        if limit is None:
            raise GymEnvError(f"{env_id} has no time limit: set env.episode_length")
        return EnvSpec(env_id, int(obs_space.shape[0]), int(act_space.shape[0]),
                       Bounds(low, high), int(limit))
    finally:
        env.close()


def rescale_action(action: Any, bounds: Bounds) -> Any:
    """Map a policy action in [-1, 1] (clipped) onto ``[low, high]`` per dimension.

    Works on NumPy and JAX arrays; exact at the ends (-1 -> low, 1 -> high)."""
    lib = np if isinstance(action, np.ndarray) else _jnp()
    a = lib.clip(action, -1.0, 1.0)
    low, high = lib.asarray(bounds.low), lib.asarray(bounds.high)
    return lib.where(a >= 1.0, high, low + (a + 1.0) * 0.5 * (high - low))


def _jnp():
    import jax.numpy as jnp

    return jnp


def env_seeds(seed: int, seeds: int, per_seed: int, stream: int, step: int = 0) -> list[int]:
    """Reset seeds for ``seeds x per_seed`` sub-envs (seed-major), distinct per stream/step.

    Seed s's envs depend only on (seed, s), not on how many seeds run together."""
    out: list[int] = []
    for s in range(seeds):
        sq = np.random.SeedSequence([seed, s, stream, step])
        out.extend(int(x) for x in sq.generate_state(per_seed))
    return out


class HostStep(NamedTuple):
    """One vectorised step as the learner needs it (leading axis: sub-envs), float32."""

    obs: np.ndarray  # [N, obs_dim] observation to act on next (a reset one after an end)
    next_obs: np.ndarray  # [N, obs_dim] true next observation (the final one after an end)
    reward: np.ndarray  # [N]
    terminated: np.ndarray  # [N] 1.0 = termination (no bootstrap)
    truncated: np.ndarray  # [N] 1.0 = time limit without termination (bootstrap)


def pack(step: HostStep) -> np.ndarray:
    """HostStep -> one float32 array ``[N, 2*obs_dim + 3]``: obs, next obs, reward,
    terminated, truncated (the host loop's one transfer per step)."""
    flat = np.concatenate([step.obs, step.next_obs, step.reward[:, None],
                           step.terminated[:, None], step.truncated[:, None]], axis=1)
    return flat.astype(np.float32, copy=False)


def unpack(packed: Any, obs_dim: int) -> HostStep:
    """Inverse of :func:`pack` (NumPy or JAX arrays, ``[..., 2*obs_dim + 3]``)."""
    d = obs_dim
    return HostStep(packed[..., :d], packed[..., d:2 * d], packed[..., 2 * d],
                    packed[..., 2 * d + 1], packed[..., 2 * d + 2])


def split_final_obs(obs: np.ndarray, terminated: np.ndarray, truncated: np.ndarray,
                    info: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """SAME_STEP autoreset output -> (obs to act on next, true next obs), both float32.

    Where an episode ended, ``obs`` is already the reset observation and the real final one
    is in ``info["final_obs"]``; raises if an ended episode came without one (i.e. the vector
    env is not in SAME_STEP mode)."""
    done = np.logical_or(terminated, truncated)
    obs = np.array(obs, np.float32)  # a copy: with copy=False the vector env reuses its buffer
    next_obs = obs.copy()
    mask = np.asarray(info.get("_final_obs", np.zeros(len(done), bool)), bool)
    if not np.array_equal(mask, done):
        raise RuntimeError("Gymnasium vector env returned episode ends without final_obs "
                           f"(ended {np.nonzero(done)[0]}, final_obs {np.nonzero(mask)[0]}): "
                           "it must use autoreset_mode=SAME_STEP")
    for i in np.nonzero(done)[0]:
        next_obs[i] = np.asarray(info["final_obs"][i], np.float32)
    return obs, next_obs


class TrainEnvs:
    """``N = seeds x E`` sub-envs in one SyncVectorEnv with SAME_STEP autoreset.

    ``reset() -> obs [N, obs_dim]``; ``step(env_action [N, action_dim]) -> HostStep``
    (actions already in the env's bounds, see :func:`rescale_action`)."""

    def __init__(self, spec: EnvSpec, num: int, reset_seeds: Sequence[int],
                 episode_length: int | None = None) -> None:
        import gymnasium as gym

        if len(reset_seeds) != num:
            raise ValueError(f"need {num} reset seeds, got {len(reset_seeds)}")
        self.spec, self.num, self.reset_seeds = spec, num, list(reset_seeds)
        fns: list[Callable[[], Any]] = [lambda: _make_one(spec.env_id, episode_length)] * num
        self.vec = gym.vector.SyncVectorEnv(
            fns, copy=False, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)

    def reset(self) -> np.ndarray:
        obs, _ = self.vec.reset(seed=self.reset_seeds)
        return np.asarray(obs, np.float32)

    def step(self, env_action: np.ndarray) -> HostStep:
        obs, reward, terminated, truncated, info = self.vec.step(env_action)
        obs, next_obs = split_final_obs(obs, terminated, truncated, info)
        term = np.asarray(terminated, np.float32)
        trunc = np.asarray(truncated & ~terminated, np.float32)
        return HostStep(obs, next_obs, np.asarray(reward, np.float32), term, trunc)

    def step_packed(self, env_action: np.ndarray) -> np.ndarray:
        """:meth:`step`, packed (:func:`pack`): ``[N, 2*obs_dim + 3]`` float32."""
        return pack(self.step(env_action))

    def snapshot(self) -> dict[str, Any]:
        """The sub-envs' state as JSON-able data: per sub-env its generator, its time-limit
        step count and (where the simulator allows, see :data:`CAPTURE`) its physics."""
        capture = CAPTURE[GYM_ENVS[self.spec.env_id]]
        return {"env_id": self.spec.env_id, "num": self.num, "exact": capture is not None,
                "rng": [json.dumps(env.unwrapped.np_random.bit_generator.state)
                        for env in self.vec.envs],
                "elapsed": [_time_limit(env)._elapsed_steps for env in self.vec.envs],
                "physics": [None if capture is None else _encode(capture[0](env.unwrapped))
                            for env in self.vec.envs]}

    def restore(self, snapshot: dict[str, Any]) -> np.ndarray | None:
        """Put the sub-envs back into ``snapshot``'s state (after :meth:`reset`).

        Returns None when every sub-env continues exactly; else (a simulator whose state
        cannot be saved) every sub-env starts a fresh episode from its restored generator and
        their observations ``[N, obs_dim]`` float32 are returned."""
        if (snapshot.get("env_id"), snapshot.get("num")) != (self.spec.env_id, self.num):
            raise ValueError(f"the checkpoint holds {snapshot.get('num')} sub-envs of "
                             f"{snapshot.get('env_id')}, this run has {self.num} of "
                             f"{self.spec.env_id}")
        capture = CAPTURE[GYM_ENVS[self.spec.env_id]]
        for env, rng in zip(self.vec.envs, snapshot["rng"], strict=True):
            env.unwrapped.np_random.bit_generator.state = json.loads(rng)
        if capture is None or not snapshot["exact"]:
            obs = [env.reset()[0] for env in self.vec.envs]  # continues each generator
            return np.asarray(np.stack(obs), np.float32)
        for env, elapsed, physics in zip(self.vec.envs, snapshot["elapsed"],
                                         snapshot["physics"], strict=True):
            _time_limit(env)._elapsed_steps = elapsed
            capture[1](env.unwrapped, _decode(physics))
        return None

    def close(self) -> None:
        self.vec.close()


def _time_limit(env: Any) -> Any:
    import gymnasium as gym

    while not isinstance(env, gym.wrappers.TimeLimit):
        env = env.env  # every env here is made by gym.make, which adds a TimeLimit
    return env


def _encode(data: bytes) -> str:
    return base64.b64encode(zlib.compress(data, 1)).decode("ascii")


def _decode(text: str) -> bytes:
    return zlib.decompress(base64.b64decode(text))


class _MujocoUnpickler(pickle.Unpickler):
    """Unpickles MuJoCo's structs and NumPy arrays only: a checkpoint file cannot make the
    loader run anything else."""

    def find_class(self, module: str, name: str) -> Any:
        if module.split(".")[0] in ("mujoco", "numpy"):
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"a checkpoint's MuJoCo state may not hold {module}.{name}")


def _get_mujoco(env: Any) -> bytes:
    return pickle.dumps(env.data)


def _set_mujoco(env: Any, data: bytes) -> None:
    import mujoco

    mujoco.mj_copyData(env.data, env.model, _MujocoUnpickler(io.BytesIO(data)).load())


def _get_array_state(env: Any) -> bytes:
    out = io.BytesIO()
    np.save(out, np.asarray(env.state), allow_pickle=False)
    return out.getvalue()


def _set_array_state(env: Any, data: bytes) -> None:
    env.state = np.load(io.BytesIO(data), allow_pickle=False)


# (get, set) of a sub-env's simulator state by the module its task needs (GYM_ENVS); None:
# the state cannot be read out (Box2D's world), so a resume restarts the episodes.
CAPTURE: dict[str, tuple[Callable[[Any], bytes], Callable[[Any, bytes], None]] | None] = {
    "mujoco": (_get_mujoco, _set_mujoco),
    "gymnasium": (_get_array_state, _set_array_state),  # Pendulum-v1: [angle, velocity]
    "Box2D": None,
}


def run_episodes(reset: Callable[[Sequence[int]], np.ndarray],
                 step: Callable[[np.ndarray, np.ndarray],
                                tuple[np.ndarray, np.ndarray, np.ndarray]],
                 policy: Callable[[np.ndarray], np.ndarray], reset_seeds: Sequence[int],
                 num: int) -> np.ndarray:
    """One episode on each of ``num`` envs -> undiscounted returns, float64 ``[num]``.

    ``reset(seeds) -> obs [num, d]``; ``step(env_action [num, A], active [num]) -> (obs,
    reward, done)``, stepping the active envs only; ``policy(obs [num, d] float32) ->
    env_action`` is called once per step for all envs (finished ones keep their last
    observation)."""
    obs = np.asarray(reset(reset_seeds), np.float32)
    returns = np.zeros(num)
    active = np.ones(num, bool)
    while active.any():
        action = np.asarray(policy(obs))
        new_obs, reward, done = step(action, active)
        obs = np.where(active[:, None], new_obs, obs)
        returns += np.where(active, reward, 0.0)
        active &= ~done
    return returns


LanePolicy = Callable[[Any], Callable[[np.ndarray], np.ndarray]]
"""``one lane's policy -> (observations float32 [K, obs_dim] -> env actions [K, A])``: the
deterministic policy of one lane (bound once per evaluation), K its evaluation episodes; it
must give each row's action from that row alone (a matmul's rows do), so that any slice of a
lane's envs gets the actions the whole lane would."""


def lane_slice_policy(bind: LanePolicy, policies: Sequence[Any], per_lane: int, first: int,
                      num: int) -> Callable[[np.ndarray], np.ndarray]:
    """``policy(obs [num, d]) -> env actions`` for envs ``first .. first + num - 1`` of
    lane-major evaluation envs (``per_lane`` per lane); ``policies`` are the lanes those envs
    belong to, in order. Each lane's call gets its full ``[per_lane, d]`` block (rows of
    other slices zero), so the result does not depend on where the slice starts."""
    lanes = range(first // per_lane, (first + num - 1) // per_lane + 1)
    if len(policies) != len(lanes):
        raise ValueError(f"envs {first}..{first + num - 1} are of {len(lanes)} lanes, "
                         f"got {len(policies)} policies")
    acts = [bind(params) for params in policies]

    def policy(obs: np.ndarray) -> np.ndarray:
        out = None
        for lane, act in zip(lanes, acts, strict=True):
            lo, hi = max(first, lane * per_lane), min(first + num, (lane + 1) * per_lane)
            if hi - lo == per_lane:  # the whole lane
                block = obs[lo - first:hi - first]
            else:
                block = np.zeros((per_lane, obs.shape[1]), np.float32)
                block[lo - lane * per_lane:hi - lane * per_lane] = obs[lo - first:hi - first]
            action = np.asarray(act(block))
            if out is None:
                out = np.zeros((num, action.shape[1]), action.dtype)
            out[lo - first:hi - first] = action[lo - lane * per_lane:hi - lane * per_lane]
        return out

    return policy


class EvalEnvs:
    """Separate env instances for evaluation: one episode on each of ``num`` envs.

    With ``lane_policy`` (a picklable ``() -> LanePolicy``, built on first use) these are envs
    ``first ..`` of lane-major evaluation envs, ``per_lane`` per lane, and :meth:`run_lanes`
    runs each lane's deterministic policy on them (:meth:`start_lanes`: the same, as a call
    that gives the result; in this process it runs at once, so ``aside`` is False)."""

    aside = False

    def __init__(self, spec: EnvSpec, num: int, episode_length: int | None = None,
                 lane_policy: Callable[[], LanePolicy] | None = None, per_lane: int = 1,
                 first: int = 0) -> None:
        self.spec, self.num = spec, num
        self.envs = [_make_one(spec.env_id, episode_length) for _ in range(num)]
        self.lane_policy, self.per_lane, self.first = lane_policy, per_lane, first
        self._act: LanePolicy | None = None

    def reset(self, reset_seeds: Sequence[int]) -> np.ndarray:
        """Reset env i with seed ``reset_seeds[i]`` -> observations ``[num, obs_dim]`` float32."""
        return np.stack([np.asarray(env.reset(seed=int(s))[0], np.float32)
                         for env, s in zip(self.envs, reset_seeds, strict=True)])

    def step(self, env_action: np.ndarray, active: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Step the active envs -> (obs float32 ``[num, d]``, reward float64 ``[num]``,
        episode ended ``[num]``); inactive rows are zero."""
        obs = np.zeros((self.num, self.spec.obs_dim), np.float32)
        reward, done = np.zeros(self.num), np.zeros(self.num, bool)
        for i in np.nonzero(active)[0]:
            o, r, term, trunc, _ = self.envs[i].step(env_action[i])
            obs[i], reward[i], done[i] = o, float(r), term or trunc
        return obs, reward, done

    def run(self, policy: Callable[[np.ndarray], np.ndarray], reset_seeds: Sequence[int]
            ) -> np.ndarray:
        """Undiscounted return of one episode per env, float64 ``[num]`` (see
        :func:`run_episodes`)."""
        return run_episodes(self.reset, self.step, policy, reset_seeds, self.num)

    def run_lanes(self, policies: Sequence[Any], reset_seeds: Sequence[int]
                  ) -> tuple[np.ndarray, int]:
        """:meth:`run` with each lane's policy (``policies``: the lanes of these envs, in
        order) -> (returns float64 ``[num]``, policy steps taken: the longest episode)."""
        if self.lane_policy is None:
            raise ValueError("these evaluation envs were made without a lane policy")
        if self._act is None:
            self._act = self.lane_policy()
        policy = lane_slice_policy(self._act, policies, self.per_lane, self.first, self.num)
        calls = []

        def counted(obs: np.ndarray) -> np.ndarray:
            calls.append(1)
            return policy(obs)

        return self.run(counted, reset_seeds), len(calls)

    def start_lanes(self, policies: Sequence[Any], reset_seeds: Sequence[int]
                    ) -> Callable[[], tuple[np.ndarray, int]]:
        """:meth:`run_lanes`, run now; returns the call that gives its result."""
        result = self.run_lanes(policies, reset_seeds)
        return lambda: result

    def close(self) -> None:
        for env in self.envs:
            env.close()

