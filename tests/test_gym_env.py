"""The Gymnasium host-loop backend: autoreset handling, true final observations, truncation vs
termination, action rescaling, evaluation, errors, reproducibility, shared learner code and
short learning runs on Gymnasium's Pendulum-v1."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cuer_jax import config as C
from cuer_jax import driver, host_loop, loop, plan
from cuer_jax import learner as shared
from cuer_jax.envs import gym_env

ROOT = Path(__file__).resolve().parent.parent
COUNT_ID = "CuerCount-v0"
COUNT_LIMIT = 6


class CountEnv(gym.Env):
    """obs = [episode id, t]; reward = t + 1 on the step from t; terminates on reaching
    ``t == term_at`` where ``term_at`` cycles over 3, 6 (= the time limit: terminated AND
    truncated on the same step) and never (truncated at the limit). Episode ids are distinct
    across envs (drawn from the seeded generator at the first reset) and count up."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = gym.spaces.Box(-3.0, 3.0, (1,), np.float32)

    def __init__(self) -> None:
        self.episode = -1
        self.base = None
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if self.base is None:
            self.base = int(self.np_random.integers(1, 10_000)) * 100
        self.episode += 1
        self.t = 0
        return self._obs(), {}

    def _obs(self):
        return np.array([self.base + self.episode, self.t], np.float32)

    def term_at(self) -> int | None:
        return (3, COUNT_LIMIT, None)[self.episode % 3]

    def step(self, action):
        self.t += 1
        return self._obs(), float(self.t), self.t == self.term_at(), False, {}


gym.register(COUNT_ID, entry_point=CountEnv, max_episode_steps=COUNT_LIMIT)

TINY = ["warmup_steps=120", "log_every=60", "eval_every=120", "total_steps=180",
        "algo.hidden_sizes=[8,8]", "batch_size=16", "buffer_capacity=1000", "eval_episodes=2",
        "progress=false", "tensorboard=false"]


COUNT_CONFIG = [f"env.name={COUNT_ID}", "env.backend=gymnasium", "env.num_envs=3", "seeds=2",
                *TINY]


@pytest.fixture(scope="module")
def count_runs():
    """The same CountEnv run twice (2 seeds x 3 envs): ((state, history), (state, history))."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(gym_env.GYM_ENVS, COUNT_ID, "gymnasium")
        cfg = C.load(COUNT_CONFIG)
        yield cfg, driver.run(cfg), driver.run(cfg)


def test_split_final_obs_takes_the_real_final_observation() -> None:
    obs = np.arange(8, dtype=np.float64).reshape(4, 2)  # row 1 and 3 are reset observations
    final = np.full(4, None, object)
    final[1], final[3] = np.array([-1.0, -1.0]), np.array([-3.0, -3.0])
    info = {"final_obs": final, "_final_obs": np.array([False, True, False, True])}
    act_on, next_obs = gym_env.split_final_obs(
        obs, np.array([False, True, False, False]), np.array([False, False, False, True]), info)
    np.testing.assert_array_equal(act_on, obs)
    np.testing.assert_array_equal(next_obs, [[0, 1], [-1, -1], [4, 5], [-3, -3]])
    assert act_on.dtype == next_obs.dtype == np.float32
    with pytest.raises(RuntimeError, match="SAME_STEP"):  # e.g. a NEXT_STEP vector env
        gym_env.split_final_obs(obs, np.array([True, False, False, False]), np.zeros(4, bool),
                                {})


def test_rescale_action_maps_onto_each_envs_bounds() -> None:
    bounds = gym_env.Bounds(np.array([-0.4, 0.0], np.float32), np.array([0.4, 2.0], np.float32))
    a = np.array([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.5], [3.0, -7.0]], np.float32)
    expect = [[-0.4, 0.0], [0.4, 2.0], [0.0, 1.5], [0.4, 0.0]]
    np.testing.assert_allclose(gym_env.rescale_action(a, bounds), expect, atol=1e-7)
    np.testing.assert_allclose(gym_env.rescale_action(jnp.asarray(a), bounds), expect, atol=1e-7)


def test_pack_roundtrip() -> None:
    rng = np.random.default_rng(0)
    step = gym_env.HostStep(*(rng.normal(size=s).astype(np.float32)
                              for s in ((6, 3), (6, 3), (6,), (6,), (6,))))
    packed = gym_env.pack(step).reshape(2, 3, 9)
    for s in range(2):
        back = gym_env.unpack(jnp.asarray(packed[s]), 3)
        for got, want in zip(back, step, strict=True):
            np.testing.assert_array_equal(got, want[s * 3:(s + 1) * 3])


@pytest.mark.xdist_group("gym_count_runs")  # one worker runs the module fixture
def test_stored_transitions_never_cross_an_episode_boundary(count_runs) -> None:
    """Every env step is one stored transition; next_obs is the same episode's next state
    (the real final one at an end); terminal iff terminated; truncation stores terminal 0."""
    cfg, (state, history), _ = count_runs
    data = jax.device_get(state.storage.data)
    n = cfg.total_steps  # env steps per seed: every one of them is stored
    assert (np.asarray(state.storage.size) == n).all()
    obs, next_obs = data.obs[:, :n], data.next_obs[:, :n]
    np.testing.assert_array_equal(next_obs[..., 0], obs[..., 0])  # same episode id
    np.testing.assert_array_equal(next_obs[..., 1], obs[..., 1] + 1)  # the next step of it
    np.testing.assert_array_equal(data.reward[:, :n], obs[..., 1] + 1)
    t_next = next_obs[..., 1]
    cycle = (obs[..., 0] % 100) % 3  # episode index mod 3 -> 0: ends at 3, 1: at 6, 2: never
    terminated = ((cycle == 0) & (t_next == 3)) | ((cycle == 1) & (t_next == COUNT_LIMIT))
    np.testing.assert_array_equal(data.terminal[:, :n], terminated.astype(np.float32))
    truncated = (cycle == 2) & (t_next == COUNT_LIMIT)
    assert truncated.sum() > 0 and terminated.sum() > 0
    assert (data.terminal[:, :n][truncated] == 0).all()  # bootstrap through the time limit
    # Every step of every episode is there exactly once: no reset step is stored or lost.
    for s in range(cfg.seeds):
        pairs = {(int(e), int(t)) for e, t in obs[s]}
        assert len(pairs) == n
        episodes = {}
        for e, t in pairs:
            episodes.setdefault(e, set()).add(t)
        lengths = [max(ts) + 1 for ts in episodes.values()]
        assert all(ts == set(range(max(ts) + 1)) for ts in episodes.values())
        assert sum(lengths) == n
    # The stored actions are the policy's [-1, 1] ones (the env's bounds are [-3, 3]).
    assert np.abs(data.action[:, :n]).max() <= 1.0 and np.abs(data.action[:, :n]).max() > 0.5
    # Episode statistics: returns 1+2+3 = 6 or 1+..+6 = 21 per finished episode.
    rets = [m["train_episode_return"] for m, _ in history]
    assert all(((r >= 6) & (r <= 21)).all() for r in rets)


def test_real_final_observations_on_hopper() -> None:
    """Replay the stored actions through single Hopper-v4 envs reset with the same seeds:
    stored obs/next_obs/reward/terminal match, including the real final observation of
    episodes that terminated (random actions make Hopper fall within ~20-60 steps)."""
    cfg = C.load(["env=hopper_v4", "env.num_envs=2", "seeds=1", *TINY])
    state, _ = driver.run(cfg)
    data = jax.device_get(state.storage.data)
    n = int(state.storage.size[0])
    seeds = gym_env.env_seeds(cfg.seed, 1, 2, host_loop.TRAIN_STREAM)
    bounds = gym_env.env_spec("Hopper-v4").bounds
    ends = 0
    for i in range(2):
        env = gym.make("Hopper-v4")
        obs, _ = env.reset(seed=seeds[i])
        for t in range(i, n, 2):  # env i's transitions sit at slots i, i+2, ...
            np.testing.assert_allclose(data.obs[0, t], obs, rtol=1e-6, atol=1e-6)
            nxt, r, term, trunc, _ = env.step(gym_env.rescale_action(data.action[0, t], bounds))
            np.testing.assert_allclose(data.next_obs[0, t], nxt, rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(data.reward[0, t], r, rtol=1e-5, atol=1e-5)
            assert data.terminal[0, t] == float(term)
            obs = nxt
            if term or trunc:
                ends += 1
                obs, _ = env.reset()
                assert not np.allclose(data.next_obs[0, t], data.obs[0, t + 2] if t + 2 < n
                                       else obs)
        env.close()
    assert ends > 0


def test_evaluation_is_deterministic_on_separate_envs() -> None:
    spec = gym_env.env_spec("Pendulum-v1")
    evals = gym_env.EvalEnvs(spec, 3)
    policy = lambda obs: np.clip(-2.0 * obs[:, 2:3], -2.0, 2.0)  # damping torque
    first = evals.run(policy, [1, 2, 3])
    np.testing.assert_array_equal(first, evals.run(policy, [1, 2, 3]))
    manual = []
    for seed in (1, 2, 3):  # the same episodes by hand
        env, ret, done = gym.make("Pendulum-v1"), 0.0, False
        obs, _ = env.reset(seed=seed)
        while not done:
            obs, r, term, trunc, _ = env.step(policy(obs[None].astype(np.float32))[0])
            ret, done = ret + r, term or trunc
        manual.append(ret)
    np.testing.assert_allclose(first, manual, rtol=1e-6)


def test_every_listed_env_builds_steps_and_rescales(tmp_path, monkeypatch, capfd) -> None:
    """Every task builds and steps, quietly: MuJoCo's known load warnings (HalfCheetah's
    deprecated `settotalmass`) reach neither stderr nor a MUJOCO_LOG.TXT in the working dir."""
    monkeypatch.chdir(tmp_path)
    for env_id in gym_env.GYM_ENV_IDS:
        spec = gym_env.env_spec(env_id)
        envs = gym_env.TrainEnvs(spec, 2, [0, 1])
        obs = envs.reset()
        assert obs.shape == (2, spec.obs_dim) and obs.dtype == np.float32
        for _ in range(3):
            step = envs.step(gym_env.rescale_action(np.ones((2, spec.action_dim), np.float32),
                                                    spec.bounds))
            assert step.next_obs.shape == (2, spec.obs_dim) and step.reward.shape == (2,)
        envs.close()
    assert gym_env.env_spec("Humanoid-v4").bounds.high.max() == pytest.approx(0.4)
    assert gym_env.env_spec("Pendulum-v1").bounds.low.min() == pytest.approx(-2.0)
    assert "WARNING" not in capfd.readouterr().err
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_other_mujoco_warnings_become_python_warnings() -> None:
    import mujoco

    before = mujoco.get_mju_user_warning()
    with gym_env.mujoco_warnings_as_python():
        handler = mujoco.get_mju_user_warning()
        with pytest.warns(RuntimeWarning, match="MuJoCo: something else"):
            handler("something else")
        handler(gym_env.KNOWN_MUJOCO_WARNINGS[0] + " and will be removed")  # dropped
    assert mujoco.get_mju_user_warning() is before


@pytest.mark.parametrize("env_id", ["Ant-v4", "Humanoid-v5", "Pendulum-v1",
                                    "LunarLanderContinuous-v3"])
def test_train_envs_snapshot_restores_into_fresh_envs(env_id: str) -> None:
    """A snapshot restored into freshly made envs continues bit for bit (Ant and Humanoid
    read positions MuJoCo computed in the previous step, so the integration state alone
    would not do), through episode ends; Box2D restarts its episodes instead, from the
    restored generators (the same fresh observations every time)."""
    spec = gym_env.env_spec(env_id, episode_length=25)  # short episodes: resets in the run
    rng = np.random.default_rng(0)
    actions = [gym_env.rescale_action(rng.uniform(-1, 1, (2, spec.action_dim)).astype(
        np.float32), spec.bounds) for _ in range(40)]
    envs = gym_env.TrainEnvs(spec, 2, [3, 4], 25)
    envs.reset()
    for a in actions[:20]:
        envs.step(a)
    snapshot = json.loads(json.dumps(envs.snapshot()))  # as a checkpoint stores it
    after = [envs.step(a) for a in actions[20:]]
    replays = []
    for _ in range(2):
        fresh = gym_env.TrainEnvs(spec, 2, [5, 6], 25)
        fresh.reset()
        replays.append((fresh.restore(snapshot), [fresh.step(a) for a in actions[20:]]))
        fresh.close()
    (obs_a, steps_a), (obs_b, steps_b) = replays
    if env_id.startswith("LunarLander"):
        assert not snapshot["exact"] and obs_a.shape == (2, spec.obs_dim)
        np.testing.assert_array_equal(obs_a, obs_b)
        for x, y in zip(steps_a, steps_b, strict=True):
            for u, v in zip(x, y, strict=True):
                np.testing.assert_array_equal(u, v)
    else:
        assert snapshot["exact"] and obs_a is None
        assert any(s.truncated.any() for s in after)  # the replay crossed an episode end
        for x, y in zip(after, steps_a, strict=True):
            for u, v in zip(x, y, strict=True):
                np.testing.assert_array_equal(u, v)
    envs.close()
    with pytest.raises(ValueError, match="holds 2 sub-envs of"):
        gym_env.TrainEnvs(spec, 3, [0, 1, 2]).restore(snapshot)


def test_box2d_resume_restarts_the_episodes_and_keeps_everything_else(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """LunarLander's world cannot be saved: a resumed run says so once (stderr and summary),
    restarts the episodes in progress and keeps the rows, the replay and the counters."""
    from cuer_jax import checkpoint as ck
    from cuer_jax import train

    run = tmp_path / "ll"
    args = ["env=lunarlander_continuous_v3", "env.episode_length=100", "total_steps=200",
            "warmup_steps=100", "log_every=100", "eval_every=200", "algo.hidden_sizes=[16,16]",
            "buffer_capacity=1000", "batch_size=32", "seeds=1", "env.num_envs=2",
            "eval_episodes=1", "progress=false", "tensorboard=false", f"run_root={tmp_path}",
            "run_name=ll"]
    assert train.main(args) == 0
    before = (run / "metrics_seed0.jsonl").read_text()
    capsys.readouterr()
    assert train.main([f"resume={run}", "total_steps=300"]) == 0
    err = capsys.readouterr().err
    assert err.count("LunarLanderContinuous-v3's simulator state cannot be saved, so the "
                     "episodes in progress restarted from fresh resets") == 1, err
    assert "note     resumed at env step 200: " in (run / "summary.txt").read_text()
    assert (run / "metrics_seed0.jsonl").read_text().startswith(before)
    config, final, progress = ck.load_latest(run)
    assert progress.steps == 300 and [r["env_steps"] for r in progress.rows[0]] == [
        100, 200, 300]
    ckpts = ck.Checkpoints(run, config.keep_checkpoints, read_only=True)
    at_resume, _ = ckpts.restore(200, host_loop.state_template(plan.make(config)), config)
    ckpts.close()
    for old, new in zip(at_resume.storage.data, final.storage.data, strict=True):
        np.testing.assert_array_equal(old[:, :200], new[:, :200])  # the 200 env steps before
    assert int(final.env_steps[0]) == 300 and int(final.storage.size[0]) == 300


def test_mujoco_state_loader_refuses_other_objects() -> None:
    import pickle

    with pytest.raises(pickle.UnpicklingError, match="may not hold builtins.eval"):
        gym_env._MujocoUnpickler(io.BytesIO(pickle.dumps(eval))).load()


@pytest.mark.parametrize("overrides,message", [
    (["env.name=Hopper-v9", "env.backend=gymnasium"],
     "unknown Gymnasium env 'Hopper-v9'; valid: Ant-v4, "),
    (["env.name=Hopper-v9"], "unknown env 'Hopper-v9'; valid: pendulum"),
])
def test_unknown_env_id_lists_the_valid_ones(overrides, message) -> None:
    with pytest.raises(C.ConfigError) as err:
        driver.run(C.load([*overrides, *TINY]))
    assert message in str(err.value)
    assert "LunarLanderContinuous-v3" in str(err.value)


def test_reset_modes_are_refused_for_gymnasium_envs() -> None:
    with pytest.raises(C.ConfigError, match="env.resets=lazy is a setting of the JAX envs; "
                                            "Gymnasium envs reset in the host loop"):
        C.load(["env=pendulum_v1", "env.resets=lazy", *TINY])


def test_host_overlap_is_a_host_loop_setting_with_three_modes(monkeypatch) -> None:
    with pytest.raises(C.ConfigError, match="env.host_overlap must be one of auto, off, "
                                            "exact, lagged, got 'always'"):
        C.load(["env=pendulum_v1", "env.host_overlap=always", *TINY])
    # Unset: no pinned transfers; exact overlap where the device is not the CPU.
    assert host_loop.transfer_modes(C.load(["env=pendulum_v1", *TINY])) == (False, "off")
    with monkeypatch.context() as m:
        m.setattr(host_loop.jax, "default_backend", lambda: "gpu")
        assert host_loop.transfer_modes(C.load(["env=pendulum_v1", *TINY])) == (False, "exact")
    assert host_loop.transfer_modes(C.load(["env=pendulum_v1", "env.host_pinned=true",
                                            "env.host_overlap=lagged", *TINY])) == (True, "lagged")
    with pytest.raises(C.ConfigError, match="env.host_overlap=exact is a setting of the "
                                            "Gymnasium host loop; pendulum runs in the jitted"):
        C.load(["env=pendulum", "env.host_overlap=exact"])
    with pytest.raises(C.ConfigError, match="env.host_pinned=true is a setting of the "
                                            "Gymnasium host loop; pendulum runs in the jitted"):
        C.load(["env=pendulum", "env.host_pinned=true"])
    with pytest.raises(C.ConfigError, match="env.host_eval_workers=2 is a setting of the "
                                            "Gymnasium host loop; pendulum runs in the jitted"):
        C.load(["env=pendulum", "env.host_eval_workers=2"])
    # exact: iterations with no step at phase 0 of TD3's policy delay (2), G steps each
    assert host_loop.overlapped("exact", 2, 1, 0, 4) == [False, True, False, True]
    assert host_loop.overlapped("exact", 2, 1, 7, 2) == [True, False]  # from step 7
    assert host_loop.overlapped("exact", 3, 2, 0, 4) == [False, False, True, False]
    assert host_loop.overlapped("exact", 2, 2, 0, 3) == [False] * 3  # G = 2: every one acts
    assert host_loop.overlapped("exact", 1, 1, 0, 2) == [False] * 2  # SAC: every step acts
    assert host_loop.overlapped("lagged", 1, 1, 0, 2) == [True] * 2
    assert host_loop.overlapped("off", 2, 1, 0, 2) == [False] * 2


def test_missing_extra_names_the_install(monkeypatch) -> None:
    real = gym_env.importlib.import_module

    def no_mujoco(name, *args):
        if name == "mujoco":
            raise ImportError("No module named 'mujoco'")
        return real(name, *args)

    monkeypatch.setattr(gym_env.importlib, "import_module", no_mujoco)
    with pytest.raises(C.ConfigError, match=r"needs the 'mujoco' package.*pip install -e "):
        C.load(["env=halfcheetah_v4", *TINY])


def test_cli_error_is_one_line(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    result = subprocess.run([sys.executable, "-m", "cuer_jax.train", "env.name=Foo-v0",
                             "env.backend=gymnasium", f"run_root={tmp_path}"], env=env,
                            capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("config error: ") and "Foo-v0" in lines[0]
    assert not any(tmp_path.iterdir())  # refused before a run directory was made


def test_backends_share_the_learner_code(monkeypatch) -> None:
    """Both backends build their iteration from learner.make_learner, and the compiled steps
    go through its store/learn (counted while tracing)."""
    calls = {"store": 0, "learn": 0}
    real = shared.make_learner

    def spying(*args, **kwargs):
        built = real(*args, **kwargs)

        def store(*a):
            calls["store"] += 1
            return built.store(*a)

        def learn(*a):
            calls["learn"] += 1
            return built.learn(*a)

        return built._replace(store=store, learn=learn)

    monkeypatch.setattr(shared, "make_learner", spying)
    jitted = loop.make_train(C.load(["env=pendulum", *TINY]))
    state = jitted.init(jax.random.PRNGKey(0))
    jax.eval_shape(jitted.warmup_chunk, state)
    jax.eval_shape(jitted.train_chunk, state)
    assert calls == {"store": 1, "learn": 1}
    host = host_loop.make_host_train(C.load(["env=pendulum_v1", *TINY]))
    state = host.init(jax.random.PRNGKey(0))
    packed = jnp.zeros((1, 2 * host.spec.obs_dim + 3))
    jax.eval_shape(host.warmup_step, state, packed)
    n_learn = calls["learn"]
    jax.eval_shape(host.train_step, state, packed)
    assert calls["store"] == 2 and calls["learn"] == n_learn + 1
    # The very same functions (code objects), closed over each backend's sizes.
    def code(fn):
        return getattr(fn, "func", fn).__code__  # summarise: metrics.summarise, partial

    for name in ("init", "summarise"):
        assert code(getattr(jitted.learner, name)) is code(getattr(host.learner, name))


@pytest.mark.xdist_group("gym_count_runs")  # one worker runs the module fixture
def test_same_seed_reproduces_and_seeds_differ(count_runs) -> None:
    _, (state_a, hist_a), (state_b, hist_b) = count_runs
    for (ma, ra), (mb, rb) in zip(hist_a, hist_b, strict=True):
        for key in ma:
            if not key.startswith("host/"):  # wall times
                np.testing.assert_array_equal(ma[key], mb[key], err_msg=key)
        if ra is not None:
            np.testing.assert_array_equal(ra, rb)
    for a, b in zip(jax.tree.leaves(state_a), jax.tree.leaves(state_b), strict=True):
        np.testing.assert_array_equal(a, b)
    data = jax.device_get(state_a.storage.data)
    assert not np.allclose(data.obs[0], data.obs[1])  # the two seeds' envs differ
    assert not np.allclose(data.action[0], data.action[1])  # and so do their actions
    kernel = max(jax.tree.leaves(state_a.agent.actor_params), key=np.size)
    assert not np.allclose(kernel[0], kernel[1])


@pytest.mark.xdist_group("gym_count_runs")  # one worker runs the module fixture
def test_lanes_split_over_processes_are_the_single_process_lanes(count_runs) -> None:
    """distributed.num_processes=2: each process runs its block of the lanes (its envs, keys
    and reset seeds are those lanes'), bit for bit the single-process run's lanes."""
    cfg, (state, history), _ = count_runs
    for p in (0, 1):
        part_state, part_history = driver.run(plan.make(cfg, p, 2))
        lane = slice(p, p + 1)
        for (m, r), (mp, rp) in zip(history, part_history, strict=True):
            for key in m:
                if not key.startswith("host/"):
                    np.testing.assert_array_equal(np.asarray(m[key])[lane], mp[key], err_msg=key)
            if r is not None:
                np.testing.assert_array_equal(r[lane], rp)
        for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(part_state), strict=True):
            np.testing.assert_array_equal(np.asarray(a)[lane], b)


# Same fast settings as tests/test_train.py's JAX-Pendulum learning tests, and the same
# threshold: a random policy scores about -1200..-1500, one that never swings up stays below
# about -900, a learned one -150..-250.
FAST = ["total_steps=9000", "warmup_steps=1000", "log_every=1000", "eval_every=1000",
        "algo.hidden_sizes=[64,64]", "algo.actor_lr=1e-3", "algo.critic_lr=1e-3",
        "eval_episodes=5", "buffer_capacity=20000", "batch_size=128", "seeds=2",
        "progress=false", "tensorboard=false"]
# SAC's temperature learns at the networks' rate (a key only SAC's config has).
SAC = ["algo=sac", "algo.alpha_lr=1e-3"]
PENDULUM_THRESHOLD = -600.0


@pytest.mark.slow
def test_host_loop_learns_gymnasium_pendulum() -> None:
    """SAC through the host loop: its acting samples the policy with each lane's key. (The
    loop shares the learner with the jitted one, test_backends_share_the_learner_code; TD3
    learning with each sampler, and SAC with CUER, on JAX Pendulum: tests/test_train.py.)"""
    _, history = driver.run(C.load(["env=pendulum_v1", *SAC, "sampler=cuer", *FAST]))
    evals = np.stack([np.nanmean(r, axis=1) for _, r in history if r is not None])
    assert np.isfinite(evals).all()
    assert evals[0].mean() < -900  # starts like a random policy
    assert evals[-3:].mean() > PENDULUM_THRESHOLD, evals


def test_packed_state_holds_every_leaf_and_few_buffers() -> None:
    """``host_loop.PackedState``: unpack(pack(state)) is the state, leaf for leaf and dtype
    for dtype (traced and on the host), in far fewer buffers than the state has leaves."""
    cfg = C.load(["env=pendulum_v1", "sampler=cuer", "seeds=2", *TINY])
    template = host_loop.state_template(plan.make(cfg))
    packer = host_loop.StatePacker(template)
    rng = np.random.default_rng(0)

    def filled(x: jax.ShapeDtypeStruct) -> jax.Array:
        if jnp.issubdtype(x.dtype, jnp.floating):
            return jnp.asarray(rng.normal(size=x.shape), x.dtype)
        if x.dtype == jnp.bool_:
            return jnp.asarray(rng.random(x.shape) < 0.5)
        return jnp.asarray(rng.integers(0, 1000, size=x.shape), x.dtype)

    state = jax.tree.map(filled, template)
    packed = packer.pack_on_host(state)
    leaves = jax.tree_util.tree_leaves(state)
    assert len(jax.tree_util.tree_leaves(packed)) < len(leaves) / 3
    for back in (packer.unpack_on_host(packed), jax.jit(packer.unpack)(packer.pack(state))):
        assert jax.tree_util.tree_structure(back) == jax.tree_util.tree_structure(state)
        for a, b in zip(leaves, jax.tree_util.tree_leaves(back), strict=True):
            assert a.dtype == b.dtype and a.shape == b.shape
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
