"""The host loop's env pool (worker processes) gives what the in-process envs give, bit for
bit: steps with episode ends, snapshots and restores, evaluation episodes, whole runs."""

from __future__ import annotations

import functools
import json
import os
import signal
import threading

import jax
import numpy as np
import pytest

from cuer_jax import checkpoint, driver, host_loop, run_writer
from cuer_jax import config as C
from cuer_jax import train as T
from cuer_jax.build import build_agent
from cuer_jax.envs import env_pool, gym_env

EPISODE = 25  # short episodes: several resets inside the test's steps
# per XLA compilation from here on: (the program's name, whether the main thread ran it)
COMPILES: list[tuple[str, bool]] = []
STEPS = ("jit(run)", "jit(moved)", "jit(train_act)", "jit(train_step_given)")  # compile_host's


def _count_compiles(event: str, seconds: float, **kwargs) -> None:
    if event == "/jax/core/compile/backend_compile_duration":
        COMPILES.append((kwargs.get("fun_name"), threading.current_thread() is
                         threading.main_thread()))


jax.monitoring.register_event_duration_secs_listener(_count_compiles)


def _steps_compiled_on_main(start: int) -> list[str]:
    """The host loop's step programs the main thread compiled since ``COMPILES[start]``."""
    return [name for name, main in COMPILES[start:] if main and name in STEPS]


def _run_compiling_ahead(config: C.TrainConfig) -> tuple:
    """``driver.run(config)``, asserting that the main thread compiled no training step
    once the warm-up's last chunk was reported: they were compiled beside the warm-up
    (host_loop.compile_ahead), and the warm-up's own step was compiled before."""
    start, marks = len(COMPILES), []
    out = driver.run(config, on_chunk=lambda *args: marks.append(len(COMPILES)))
    warmup_chunks = config.warmup_steps // config.log_every
    assert _steps_compiled_on_main(marks[warmup_chunks - 1]) == []
    assert any(name in STEPS and not main for name, main in COMPILES[start:])
    return out


def _actions(spec: gym_env.EnvSpec, num: int, steps: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [gym_env.rescale_action(rng.uniform(-1, 1, (num, spec.action_dim)).astype(
        np.float32), spec.bounds) for _ in range(steps)]


@pytest.mark.parametrize("env_id", ["Hopper-v4", "LunarLanderContinuous-v3"])
def test_pool_matches_in_process_envs(env_id: str) -> None:
    spec = gym_env.env_spec(env_id, EPISODE)
    num, seeds = 5, [11, 12, 13, 14, 15]
    actions = _actions(spec, num, 60)
    local = gym_env.TrainEnvs(spec, num, seeds, EPISODE)
    env_name = {"Hopper-v4": "hopper_v4", "LunarLanderContinuous-v3": "lunarlander_continuous_v3"}
    cfg = C.load([f"env={env_name[env_id]}", "algo.hidden_sizes=[8,8]",
                  f"env.episode_length={EPISODE}"])
    factory = functools.partial(host_loop.lane_policy, cfg)
    # 2 lanes x 3 evaluation episodes over 3 workers: slices [0, 2), [2, 4), [4, 6) cut lane 0
    pool, pooled_eval = env_pool.make_envs(spec, num, seeds, 6, EPISODE, workers=3,
                                           lane_policy=factory, per_lane=3)
    try:
        assert isinstance(pool, env_pool.EnvPool) and pool.workers == 3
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
        agent = build_agent(cfg, spec.obs_dim, spec.action_dim)
        policies = [agent.policy(agent.init(jax.random.PRNGKey(i))) for i in range(2)]
        policies = jax.device_get(policies)
        local_eval = gym_env.EvalEnvs(spec, 6, EPISODE, factory, 3)
        eval_seeds = gym_env.env_seeds(0, 2, 3, host_loop.EVAL_STREAM, 100)
        pooled, pooled_steps = pooled_eval.run_lanes(policies, eval_seeds)
        local_returns, local_steps = local_eval.run_lanes(policies, eval_seeds)
        np.testing.assert_array_equal(pooled, local_returns)
        assert pooled_steps == local_steps <= EPISODE
        local_eval.close()
    finally:
        local.close()
        pool.close()


def test_a_dead_worker_is_one_clear_error() -> None:
    """Workers leave SIGINT and SIGTERM to the training process (Ctrl-C and `timeout` signal
    the whole process group); one that dies is named."""
    spec = gym_env.env_spec("Pendulum-v1")
    pool = env_pool.EnvPool(spec, 2, [0, 1], None, 2)
    try:
        pool.reset()
        for proc in pool.procs:
            os.kill(proc.pid, signal.SIGINT)
            os.kill(proc.pid, signal.SIGTERM)
        assert pool.step_packed(np.zeros((2, 1), np.float32)).shape == (2, 2 * 3 + 3)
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


def test_host_loop_run_is_the_same_with_the_pool_pinned_transfers_and_exact_overlap(
        tmp_path, monkeypatch) -> None:
    """Worker processes (env.host_workers) with an evaluation worker aside (the one the 4
    train envs leave idle: env.host_eval_workers), pinned host memory for the step's inputs
    and outputs (env.host_pinned) and TD3's critic-only steps overlapping the env step
    (env.host_overlap=exact) change where and when things run, not the numbers: the CLI run
    writes the in-process run's rows, its evaluation at 100 steps reported after the next
    chunk (no state there); a lagged overlap acts one update behind once learning starts.
    Runs c and pool compile their training steps (one, or overlapped two) during the warm-up
    (host_loop.compile_ahead, on a GPU by default), which changes no number either, and
    their main thread then compiles none of them."""
    base = ["env=pendulum_v1", "seeds=2", "env.num_envs=2", "warmup_steps=100",
            "log_every=50", "eval_every=50", "total_steps=150", "algo.hidden_sizes=[8,8]",
            "batch_size=16", "buffer_capacity=500", "eval_episodes=2", "progress=false",
            "tensorboard=false", "env.episode_length=40"]
    state_a, hist_a = driver.run(C.load([*base, "env.host_workers=0", "env.host_pinned=false",
                                         "env.host_overlap=off"]))
    monkeypatch.setattr(host_loop, "collector",
                        functools.partial(host_loop.collector, ahead=True))
    state_c, hist_c = _run_compiling_ahead(C.load([
        *base, "env.host_workers=0", "env.host_overlap=lagged", "env.host_pinned=false"]))
    warmup, train = hist_c[:2], hist_c[2:]  # 100 warm-up steps in chunks of 50
    for (m_a, _), (m_c, _) in zip(hist_a[:2], warmup, strict=True):
        np.testing.assert_array_equal(m_a["reward_mean"], m_c["reward_mean"])
    assert not np.array_equal(hist_a[2][0]["reward_mean"], train[0][0]["reward_mean"])

    assert env_pool.layout(4, 4, 3, None) == (3, 1)  # 2 workers step, 1 evaluates aside
    reported, compiled = [], []  # compiled: len(COMPILES) at each report
    on_chunk = run_writer.RunWriter.on_chunk

    def recording(self, state, metrics, *args):
        reported.append((int(metrics["env_steps"][0]), state is not None))
        compiled.append(len(COMPILES))
        return on_chunk(self, state, metrics, *args)

    monkeypatch.setattr(run_writer.RunWriter, "on_chunk", recording)
    assert T.main([*base, "env.host_workers=3", "env.host_pinned=true", "env.host_overlap=exact",
                   f"run_root={tmp_path}", "run_name=pool", "checkpoint_every=0"]) == 0
    assert reported == [(50, False), (100, False), (150, True)]  # 50: warm-up, aside too
    assert _steps_compiled_on_main(compiled[0]) == []  # reported after the warm-up's last chunk
    for lane in range(2):
        rows = [json.loads(x) for x in (tmp_path / "pool" / f"metrics_seed{lane}.jsonl")
                .read_text().splitlines()]
        for row, (m_a, r_a) in zip(rows, hist_a, strict=True):
            assert row["eval_return_mean"] == float(np.nanmean(r_a[lane]))
            for key in m_a:
                if not key.startswith("host/"):
                    assert row[key] == np.asarray(m_a[key])[lane].item(), key
    _, state_b, _ = checkpoint.load_latest(tmp_path / "pool")
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(state_a), state_b)


def test_evaluation_workers_aside_are_those_the_train_envs_leave_idle() -> None:
    """env.host_eval_workers: None takes the workers beyond the fewest holding as many train
    envs each as all of them; a number is capped to leave one worker stepping."""
    assert env_pool.eval_workers(None, 14, 18) == 5  # 2 train envs on each of 9 workers
    assert env_pool.eval_workers(None, 14, 14) == 0
    assert env_pool.eval_workers(None, 14, 1) == 13
    assert env_pool.eval_workers(3, 14, 18) == 3 and env_pool.eval_workers(20, 4, 2) == 3
    assert env_pool.eval_workers(None, 1, 1) == env_pool.eval_workers(0, 14, 1) == 0
    assert env_pool.layout(18, 90, None, 0)[1] == env_pool.layout(18, 0, 4, None)[1] == 0


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_lane_policy_is_the_agents_deterministic_action(algo: str) -> None:
    """Evaluation on the host acts as ``Agent.act(..., deterministic=True)`` on the device."""
    cfg = C.load(["env=hopper_v4", f"algo={algo}", "algo.hidden_sizes=[8,8]"])
    spec = gym_env.env_spec(cfg.env.name)
    agent = build_agent(cfg, spec.obs_dim, spec.action_dim)
    state = agent.init(jax.random.PRNGKey(3))
    obs = np.random.default_rng(0).normal(size=(4, spec.obs_dim)).astype(np.float32)
    want = gym_env.rescale_action(np.asarray(agent.act(state, obs, jax.random.PRNGKey(0), True)),
                                  spec.bounds)
    got = host_loop.lane_policy(cfg)(jax.device_get(agent.policy(state)))(obs)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    assert got.shape == (4, spec.action_dim)
