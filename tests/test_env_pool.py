"""The host loop's env pool (worker processes) gives what the in-process envs give, bit for
bit: steps with episode ends, snapshots and restores, evaluation episodes, whole runs."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from cuer_jax import config as C
from cuer_jax import driver, host_loop
from cuer_jax.envs import env_pool, gym_env

EPISODE = 25  # short episodes: several resets inside the test's steps


def _actions(spec: gym_env.EnvSpec, num: int, steps: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [gym_env.rescale_action(rng.uniform(-1, 1, (num, spec.action_dim)).astype(
        np.float32), spec.bounds) for _ in range(steps)]


def _policy(obs: np.ndarray) -> np.ndarray:
    """A fixed deterministic policy of the observation (Hopper-v4: 11 -> 3)."""
    return np.tanh(obs[:, :3] * 3.0).astype(np.float32)


@pytest.mark.parametrize("env_id", ["Hopper-v4", "LunarLanderContinuous-v3"])
def test_pool_matches_in_process_envs(env_id: str) -> None:
    spec = gym_env.env_spec(env_id, EPISODE)
    num, seeds = 5, [11, 12, 13, 14, 15]
    actions = _actions(spec, num, 60)
    local = gym_env.TrainEnvs(spec, num, seeds, EPISODE)
    pool, pooled_eval = env_pool.make_envs(spec, num, seeds, 3, EPISODE, workers=2)
    try:
        assert isinstance(pool, env_pool.EnvPool) and pool.workers == 2
        np.testing.assert_array_equal(pool.reset(), local.reset())
        for a in actions[:30]:
            np.testing.assert_array_equal(pool.step_packed(a), local.step_packed(a))
        snapshot = json.loads(json.dumps(pool.snapshot()))  # as a checkpoint stores it
        want = local.snapshot()  # physics: MjData's pickle holds timers; compared by replay
        assert {k: v for k, v in snapshot.items() if k != "physics"} == {
            k: v for k, v in want.items() if k != "physics"}
        after = [local.step_packed(a) for a in actions[30:]]
        fresh = env_pool.EnvPool(spec, num, [1, 2, 3, 4, 5], EPISODE, 3)
        try:
            fresh.reset()
            local_fresh = gym_env.TrainEnvs(spec, num, [1, 2, 3, 4, 5], EPISODE)
            local_fresh.reset()
            obs_pool, obs_local = fresh.restore(snapshot), local_fresh.restore(snapshot)
            if obs_local is None:
                assert obs_pool is None
                for a, want in zip(actions[30:], after, strict=True):
                    np.testing.assert_array_equal(fresh.step_packed(a), want)
            else:  # Box2D: the episodes restart from the restored generators
                np.testing.assert_array_equal(obs_pool, obs_local)
                for a in actions[30:]:
                    np.testing.assert_array_equal(fresh.step_packed(a),
                                                  local_fresh.step_packed(a))
            local_fresh.close()
        finally:
            fresh.close()
        if env_id == "Hopper-v4":
            local_eval = gym_env.EvalEnvs(spec, 3, EPISODE)
            eval_seeds = gym_env.env_seeds(0, 1, 3, host_loop.EVAL_STREAM, 100)
            np.testing.assert_array_equal(pooled_eval.run(_policy, eval_seeds),
                                          local_eval.run(_policy, eval_seeds))
            local_eval.close()
    finally:
        local.close()
        pool.close()


def test_a_dead_worker_is_one_clear_error() -> None:
    spec = gym_env.env_spec("Pendulum-v1")
    pool = env_pool.EnvPool(spec, 2, [0, 1], None, 2)
    try:
        pool.reset()
        pool.procs[1].kill()
        pool.procs[1].join()
        with pytest.raises(RuntimeError, match="env pool worker 1 exited"):
            pool.step_packed(np.zeros((2, 1), np.float32))
    finally:
        pool.close()


def test_worker_count_is_chosen_from_the_cpus(monkeypatch) -> None:
    assert env_pool.pool_workers(0, 18) == 0 and env_pool.pool_workers(4, 3) == 3
    monkeypatch.setattr(env_pool.os, "sched_getaffinity", lambda _: set(range(16)),
                        raising=False)
    monkeypatch.setattr(env_pool.platform, "machine", lambda: "x86_64")
    assert env_pool.pool_workers(None, 18) == 14
    assert env_pool.pool_workers(None, 6) == 6
    assert env_pool.pool_workers(None, 1) == 0
    monkeypatch.setattr(env_pool.os, "sched_getaffinity", lambda _: {0, 1, 2}, raising=False)
    assert env_pool.pool_workers(None, 18) == 0  # 3 CPUs: in process


def test_host_loop_run_is_the_same_with_the_pool_and_pinned_transfers() -> None:
    """Worker processes (env.host_workers) and pinned host memory for the step's inputs and
    outputs (env.host_pinned, the default on a GPU) change where things run, not the numbers."""
    base = ["env=pendulum_v1", "seeds=2", "env.num_envs=2", "warmup_steps=100",
            "log_every=50", "eval_every=100", "total_steps=150", "algo.hidden_sizes=[8,8]",
            "batch_size=16", "buffer_capacity=500", "eval_episodes=2", "progress=false",
            "tensorboard=false", "env.episode_length=40"]
    runs = [driver.run(C.load([*base, f"env.host_workers={w}", f"env.host_pinned={p}"]))
            for w, p in ((0, "false"), (3, "true"))]
    (state_a, hist_a), (state_b, hist_b) = runs
    for (m_a, r_a), (m_b, r_b) in zip(hist_a, hist_b, strict=True):
        assert (r_a is None) == (r_b is None)
        if r_a is not None:
            np.testing.assert_array_equal(r_a, r_b)
        for key in m_a:
            if not key.startswith("host/"):
                np.testing.assert_array_equal(m_a[key], m_b[key], err_msg=key)
    jax.tree.map(np.testing.assert_array_equal, state_a, state_b)
