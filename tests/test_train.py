"""The trainer end to end: learning thresholds, truncation semantics, seeds, reproducibility."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cuer_jax import config as C
from cuer_jax import driver, loop

ROOT = Path(__file__).resolve().parent.parent

# Small, fast settings for Pendulum: 64x64 nets, lr 1e-3, 9k env steps, 2 seeds vmapped. At
# these settings every sampler with TD3 and SAC swings up by 6k-8k steps: the last three
# evaluations (7k-9k) averaged -230..-350 (jax 0.10.2), against a threshold of -600.
FAST = ["total_steps=9000", "warmup_steps=1000", "log_every=1000", "eval_every=1000",
        "algo.hidden_sizes=[64,64]", "algo.actor_lr=1e-3", "algo.critic_lr=1e-3",
        "eval_episodes=5", "buffer_capacity=20000", "batch_size=128", "seeds=2",
        "progress=false", "tensorboard=false"]
# SAC's temperature learns at the networks' rate (a key only SAC's config has).
ALGO = {"td3": ["algo=td3"], "sac": ["algo=sac", "algo.alpha_lr=1e-3"]}

# Pendulum-v1: a uniformly random policy scores about -1200..-1500 per 200-step episode and a
# policy that never swings up stays below about -900; a policy that swings up and balances
# scores -150..-250. The threshold needs most evaluation episodes to swing up.
PENDULUM_THRESHOLD = -600.0


def final_returns(config: C.TrainConfig) -> np.ndarray:
    _, history = driver.run(config)
    evals = [np.nanmean(r, axis=1) for _, r in history if r is not None]  # [evals][seeds]
    return np.stack(evals[-3:])  # the last three evaluations


# Every sampler with TD3, and SAC with CUER: a sampler hands the agent indices and weights the
# same way for both agents (the weights' effect on each agent's loss is test_agents'), and the
# host loop's learning tests (test_gym_env) run SAC too.
@pytest.mark.slow
@pytest.mark.parametrize("algo,sampler", [("td3", "uniform"), ("td3", "per"), ("td3", "cuer"),
                                          ("sac", "cuer")])
def test_learns_pendulum(algo: str, sampler: str) -> None:
    returns = final_returns(C.load([*ALGO[algo], f"sampler={sampler}", *FAST]))
    assert np.isfinite(returns).all()
    assert returns.mean() > PENDULUM_THRESHOLD, returns


def test_truncation_bootstraps_and_termination_does_not() -> None:
    """Stored transitions: terminal only on true termination; next_obs is the real final obs."""
    cfg = C.load(["env=pointmass", "env.num_envs=4", "env.episode_length=20", "warmup_steps=400",
                  "log_every=400", "total_steps=800", "eval_every=400", "batch_size=32",
                  "buffer_capacity=400", "seeds=1"])
    trainer = loop.make_train(cfg)
    state = trainer.init(jax.random.PRNGKey(0))
    state, _ = jax.jit(trainer.warmup_chunk)(state)
    data = jax.device_get(state.storage.data)
    # Replay the same actions through the env by hand (one jitted step at a time, outside the
    # trainer's scan: equal up to float rounding).
    env = trainer.env
    env_state, _ = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 3)[1])
    key = jax.random.split(jax.random.PRNGKey(0), 3)[2]

    @jax.jit
    def replay_step(env_state, key):
        key, k_act, k_env = jax.random.split(key, 3)
        action = jax.random.uniform(k_act, (4, env.action_dim), jnp.float32, -1.0, 1.0)
        return action, *env.step(env_state, action, k_env), key

    terminated_seen = truncated_seen = 0
    for t in range(cfg.log_every // cfg.env.num_envs):
        slots = (t * 4 + np.arange(4)) % cfg.buffer_capacity
        np.testing.assert_allclose(data.obs[slots], env_state.obs, rtol=1e-5, atol=1e-6)
        action, env_state, ts, key = replay_step(env_state, key)
        np.testing.assert_allclose(data.action[slots], action, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(data.terminal[slots], ts.terminated)
        np.testing.assert_allclose(data.next_obs[slots], ts.next_obs, rtol=1e-5, atol=1e-6)
        ended = np.asarray(ts.terminated + ts.truncated) > 0
        if ended.any():
            # The stored next_obs is the final observation, not the reset one we act on next.
            assert not np.allclose(data.next_obs[slots][ended], np.asarray(ts.obs)[ended])
        terminated_seen += int(ts.terminated.sum())
        truncated_seen += int(ts.truncated.sum())
    assert truncated_seen > 0  # time limits were hit and stored with terminal = 0
    assert data.terminal.sum() == terminated_seen


# One small config (3 seeds) for the reproducibility test and the CLI run after it: one
# pytest-xdist worker runs both, in order, so the CLI run loads every program from the suite's
# compilation cache.
SMALL = ["total_steps=3000", "warmup_steps=1000", "log_every=1000", "eval_every=1000",
         "algo.hidden_sizes=[32,32]", "buffer_capacity=5000", "batch_size=64", "eval_episodes=2",
         "seeds=3"]
shares_small = pytest.mark.xdist_group("train_small")


@shares_small
def test_seeds_differ_and_a_seed_reproduces() -> None:
    state3, hist3 = driver.run(C.load(SMALL))
    returns = np.stack([r for _, r in hist3 if r is not None])  # [evals, seeds, episodes]
    assert not np.allclose(returns[:, 0], returns[:, 1])
    assert not np.allclose(returns[:, 1], returns[:, 2])
    actor = jax.tree.leaves(state3.agent.actor_params)[0]
    assert not np.allclose(actor[0], actor[1])
    # Same config, same seeds: bit-identical metrics and parameters on CPU (a second run of
    # the same config, which compiles nothing new).
    state_b, hist_b = driver.run(C.load(SMALL))
    for (ma, ra), (mb, rb) in zip(hist3, hist_b, strict=True):
        for key in ma:
            np.testing.assert_array_equal(ma[key], mb[key], err_msg=key)
        if ra is not None:
            np.testing.assert_array_equal(ra, rb)
    for a, b in zip(jax.tree.leaves(state3), jax.tree.leaves(state_b), strict=True):
        np.testing.assert_array_equal(a, b)


def test_chunks_are_traced_once() -> None:
    cfg = C.load(["total_steps=3000", "warmup_steps=1000", "log_every=500", "eval_every=1000",
                  "algo.hidden_sizes=[16,16]", "buffer_capacity=4000", "batch_size=32",
                  "eval_episodes=1", "sampler=per"])
    fns = loop.compile_trainer(loop.make_train(cfg))
    state = fns.init(loop.seed_keys(0, 1))
    for _ in range(2):
        state, _ = fns.warmup_chunk(state)
    for _ in range(4):  # would raise AssertionError on a second trace
        state, _ = fns.train_chunk(state)


# The phase-schedule, draw-ahead and update_every tests below build their trainers from this
# one config (TD3 with policy delay 3, 4 envs, 10 iterations per chunk, 2 seeds), so that the
# trainer two tests share (the static-schedule CUER trainer at G = 4) compiles once per run:
# its programs are identical and come from the suite's compilation cache the second time.
# One xdist worker runs them, in order.
PHASE_BASE = ["algo.hidden_sizes=[16,16]", "buffer_capacity=200", "batch_size=32",
              "algo.policy_delay=3", "env.num_envs=4", "log_every=40", "eval_every=1000",
              "warmup_steps=120", "total_steps=1000", "seeds=2"]
shares_trainers = pytest.mark.xdist_group("train_phase_schedules")


@shares_trainers
def test_static_update_schedule_matches_the_run_time_branch() -> None:
    """The trainer hands TD3 every seed's phase, unbatched (loop.vmap_train_chunk): the
    same actor steps (delay 3, G = 4: every start phase; on CPU the conditional loop) and
    the same agent, to rounding, as branching on each seed's counter. The loop itself, for
    every G, delay and start phase and each of its forms, is tested on a toy step in
    test_schedule.py."""
    grad_steps = 4
    cfg = C.load([*PHASE_BASE, f"grad_steps={grad_steps}", "sampler=cuer"])
    trainer = loop.make_train(cfg)
    state = jax.jit(loop.map_seeds(trainer.init))(loop.seed_keys(0, 2))
    state, _ = jax.jit(jax.vmap(trainer.warmup_chunk))(state)
    run_time = jax.jit(jax.vmap(trainer.train_chunk))
    static = jax.jit(loop.vmap_train_chunk(trainer.train_chunk))
    a = b = state
    for _ in range(3):  # 3 chunks of 10 iterations: every start phase when 3 does not divide G
        a, metrics_a = run_time(a)
        b, metrics_b = static(b)
        np.testing.assert_array_equal(metrics_a["actor_updated"], metrics_b["actor_updated"])
    steps = 30 * grad_steps
    assert int(b.agent.step[0]) == steps
    np.testing.assert_allclose(np.asarray(metrics_b["actor_updated"]),
                               sum(t % 3 == 0 for t in range(20 * grad_steps, steps))
                               / (10 * grad_steps),
                               rtol=1e-6)
    for x, y in zip(jax.tree.leaves(a.agent), jax.tree.leaves(b.agent), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-3, atol=1e-4)


@shares_trainers
@pytest.mark.parametrize("sampler,grad_steps", [
    ("cuer", 4), ("cuer_cer", 3), ("per", 4), ("per_cer", 3)])
def test_sampler_plans_train_like_sampling_in_the_update_loop(monkeypatch, sampler: str,
                                                              grad_steps: int) -> None:
    """Each sampler's step plan (CUER: an iteration's G batches drawn before its G updates;
    PER: each step's batch drawn at the end of the step before, fused with its priority
    write) trains with the same batches, so the same agent (to rounding) and the same
    sampler state, as the sequential plan, sampling and updating the sampler inside the
    update loop (G = 4: a start phase known at run time; 3: unrolled; CER over both)."""
    cfg = C.load([*PHASE_BASE, f"grad_steps={grad_steps}", f"sampler={sampler}"])
    ahead = loop.make_train(cfg)
    build = loop.build_sampler
    monkeypatch.setattr(loop, "build_sampler",
                        lambda config: build(config)._replace(plan=None))
    interleaved = loop.make_train(cfg)
    results = []
    for trainer in (ahead, interleaved):
        state = jax.jit(loop.map_seeds(trainer.init))(loop.seed_keys(0, 2))
        state, _ = jax.jit(jax.vmap(trainer.warmup_chunk))(state)
        chunk = jax.jit(loop.vmap_train_chunk(trainer.train_chunk))
        for _ in range(3):  # 30 iterations of 4 adds after 120: the 200 slots wrap
            state, metrics = chunk(state)
        results.append((state, metrics))
    (a, metrics_a), (b, metrics_b) = results
    for x, y in zip(jax.tree.leaves(a.sampler), jax.tree.leaves(b.sampler), strict=True):
        if jnp.issubdtype(x.dtype, jnp.floating):  # the age window's sum of batch means
            np.testing.assert_allclose(x, y, rtol=1e-5)
        else:
            np.testing.assert_array_equal(x, y)
    for x, y in zip(jax.tree.leaves(a.agent), jax.tree.leaves(b.agent), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(metrics_a["critic_loss"], metrics_b["critic_loss"], rtol=1e-4)
    assert int(a.sampler.stats.use_count.sum()) > 0


@shares_trainers
@pytest.mark.parametrize("sampler,grad_steps", [("cuer", 1), ("cuer", 4), ("per", 1),
                                                ("per", 4)])
def test_iteration_update_every_trains(sampler: str, grad_steps: int) -> None:
    """``sampler.update_every=iteration`` in the trainer: with one gradient step per
    iteration it is the batch rule (same agent, same sampler state); with four, CUER's quotas
    are conserved (added = held + consumed + evicted), PER's tree holds the priorities of
    what it drew, and the losses stay finite."""
    base = [*PHASE_BASE, f"grad_steps={grad_steps}", f"sampler={sampler}"]
    states = []
    # The batch rule's run is compared only at G = 1 (at G = 4 the rules draw differently).
    for update in ("batch", "iteration") if grad_steps == 1 else ("iteration",):
        trainer = loop.make_train(C.load([*base, f"sampler.update_every={update}"]))
        state = jax.jit(loop.map_seeds(trainer.init))(loop.seed_keys(0, 2))
        state, _ = jax.jit(jax.vmap(trainer.warmup_chunk))(state)
        chunk = jax.jit(loop.vmap_train_chunk(trainer.train_chunk))
        for _ in range(3):
            state, metrics = chunk(state)
        states.append(state)
    iteration_rule = states[-1]
    s = iteration_rule.sampler
    held = np.asarray(s.tree.levels[0][:, 0])
    if sampler == "cuer":
        np.testing.assert_array_equal(
            np.asarray(s.quota_added), held + np.asarray(s.quota_consumed + s.quota_evicted))
    else:  # TD-error priorities were written: not all leaves hold the running max any more
        leaves = np.asarray(s.tree.levels[-1][:, :200])
        assert (leaves < np.asarray(s.max_priority)[:, None] * (1 - 1e-6)).any(axis=1).all()
        np.testing.assert_allclose(held, leaves.sum(axis=1), rtol=1e-4)
    assert np.isfinite(np.asarray(metrics["critic_loss"])).all()
    assert int(s.stats.use_count.sum()) > 0
    if grad_steps == 1:  # two programs: equal to rounding (jaxlib 0.12: 1.9e-6 relative in
        # one Adam mu entry; 0.11: 1.2e-10 absolute in one near zero)
        chex.assert_trees_all_close(states[0], iteration_rule, rtol=1e-5, atol=1e-8)


@pytest.mark.parametrize("sampler,envs,grad_steps", [("cuer", 1, 1), ("per", 1, 1),
                                                      ("uniform_cer", 4, 4)])
def test_train_chunk_copies_no_capacity_sized_array(sampler: str, envs: int,
                                                    grad_steps: int) -> None:
    """The replay state is updated in place: the compiled chunk holds no copy of any array
    with a capacity-sized axis (XLA added such copies for one env per seed, ~6 per iteration,
    until the one-slot writes were made two-element scatters; G = 4 at delay 3 reads the
    buffer in a loop over the steps)."""
    import re

    capacity = 12_345  # no other axis of the program has this size
    cfg = C.load(["algo.hidden_sizes=[16,16]", f"buffer_capacity={capacity}", "batch_size=32",
                  f"sampler={sampler}", f"env.num_envs={envs}", "log_every=500",
                  f"grad_steps={grad_steps}", f"algo.policy_delay={3 if grad_steps > 1 else 2}",
                  "eval_every=1000", "warmup_steps=1000", "total_steps=2000"])
    fns = loop.compile_trainer(loop.make_train(cfg))
    state = fns.init(loop.seed_keys(0, 1))
    hlo = fns.train_chunk.lower(state).compile().as_text()
    padded = {capacity, -(-capacity // 8) * 8}  # the sum-tree pads its leaves to the arity
    copies = [line.strip()[:160] for line in hlo.splitlines()
              if re.search(r" copy\(", line) and any(
                  int(d) in padded for d in re.findall(r"\d+", line.split("copy(")[0]
                                                       .split("=")[1]))]
    assert not copies, copies


@shares_small
def test_cli_run_writes_the_outputs(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    args = [*SMALL, "eval_every=2000", f"run_root={tmp_path}", "run_name=smoke",
            "progress=false"]
    result = subprocess.run([sys.executable, "-m", "cuer_jax.train", *args], env=env,
                            capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    run = tmp_path / "smoke"
    for name in ("config.yaml", "metrics_seed0.jsonl", "metrics_seed1.jsonl",
                 "metrics_seed2.jsonl", "learning_curve.png", "summary.txt"):
        assert (run / name).exists(), name
    assert any((run / "tb" / "seed0").iterdir())
    rows = [json.loads(line) for line in (run / "metrics_seed0.jsonl").read_text().splitlines()]
    assert [r["env_steps"] for r in rows] == [1000, 2000, 3000]
    # eval_every=2000: at 2000 and at the end, not at 1000
    assert [("eval_return_mean" in r) for r in rows] == [False, True, True]
    assert rows[-1]["grad_steps"] == 2000 and "critic_loss" in rows[-1]
    assert "replay/mean_sample_age" in rows[-1] and "replay/tree_total" in rows[-1]
    assert "final" in result.stdout and str(run) in result.stdout


def test_reset_modes_train_as_every_step_when_episodes_end_together() -> None:
    """Short episodes (7 steps) so that resets happen often: ``lazy`` trains bit for bit as
    ``every_step`` (its cond skips only steps where no env of any seed finished). Pendulum's
    episodes all end together at the time limit, so each time the pool is short and refills
    from the step's E keys, which are every_step's: ``pool`` too trains bit for bit as
    ``every_step`` here (not in general). That a seed does not depend on the seeds beside
    it is tested on the envs (test_envs)."""
    over = ["total_steps=600", "warmup_steps=200", "log_every=200", "eval_every=600",
            "algo.hidden_sizes=[16,16]", "buffer_capacity=1000", "batch_size=32",
            "eval_episodes=1", "env.num_envs=4", "env.episode_length=7", "sampler=cuer",
            "seeds=2"]
    runs = {m: driver.run(C.load([*over, f"env.resets={m}"]))
            for m in ("every_step", "lazy", "pool")}

    def same(a, b) -> bool:
        return all(np.array_equal(x, y) for x, y in
                   zip(jax.tree.leaves(a[0].agent), jax.tree.leaves(b[0].agent), strict=True))

    assert same(runs["lazy"], runs["every_step"])
    assert same(runs["pool"], runs["every_step"])
    pool = runs["pool"][0].env.pool
    assert runs["lazy"][0].env.pool is None
    np.testing.assert_array_equal(pool.used, [4, 4])  # refilled at the last episode end


def test_unknown_reset_mode_is_a_config_error() -> None:
    with pytest.raises(C.ConfigError, match="env.resets must be one of every_step, lazy, "
                                            "pool, got 'often'"):
        C.load(["env.resets=often"])
    assert C.load([]).env.resets == "pool"
