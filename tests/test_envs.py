"""Tests of cuer_jax.envs: Pendulum physics, time-limit/termination semantics, fresh resets,
the brax adapter ('fast' and one real-physics task) and vmap over an outer seed axis."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cuer_jax.envs import (
    ENV_NAMES,
    RESET_MODES,
    EnvState,
    VecEnv,
    make_env,
    make_pendulum,
    make_pointmass,
)
from cuer_jax.envs.base import build_vec_env
from cuer_jax.envs.brax_env import BRAX_BACKENDS, action_bounds
from cuer_jax.envs.pendulum import pendulum_dynamics, pendulum_obs

Policy = Callable[[jax.Array, jax.Array], jax.Array]  # (obs [E, obs_dim], key) -> action


def random_policy(env: VecEnv) -> Policy:
    def policy(obs: jax.Array, key: jax.Array) -> jax.Array:
        return jax.random.uniform(key, (env.num_envs, env.action_dim), minval=-1.0, maxval=1.0)

    return policy


def rollout_fn(env: VecEnv, policy: Policy, num_steps: int) -> Callable:
    """key -> (obs0 [E, d], cores_before [T, E, ...], actions [T, E, a], EnvStep [T, E, ...]).

    ``cores_before[t]`` is the backend state that step t acted on."""

    def run(key: jax.Array):
        k_reset, k_steps = jax.random.split(key)
        state, obs0 = env.reset(k_reset)

        def body(state: EnvState, k: jax.Array):
            k_act, k_env = jax.random.split(k)
            action = policy(state.obs, k_act)
            new_state, ts = env.step(state, action, k_env)
            return new_state, (state.core, action, ts)

        _, (cores, actions, ts) = jax.lax.scan(body, state, jax.random.split(k_steps, num_steps))
        return obs0, cores, actions, ts

    return run


def check_bookkeeping(ts, episode_length: int, resets_differ: bool = True) -> int:
    """Check flags, episode return/length and obs vs next_obs against a manual NumPy pass over
    the rewards. ``resets_differ``: the final obs of an episode never equals the reset obs
    (false for brax's 'fast', whose non-moving env sits at its start). Returns the number of
    finished episodes."""
    rew = np.asarray(ts.reward, np.float64)
    term = np.asarray(ts.terminated)
    trunc = np.asarray(ts.truncated)
    obs, next_obs = np.asarray(ts.obs), np.asarray(ts.next_obs)
    num_steps, num_envs = rew.shape
    assert ts.reward.dtype == jnp.float32 and ts.terminated.dtype == jnp.float32
    assert ts.truncated.dtype == jnp.float32 and ts.episode_return.dtype == jnp.float32
    assert ts.episode_length.dtype == jnp.int32
    assert set(np.unique(term)) <= {0.0, 1.0} and set(np.unique(trunc)) <= {0.0, 1.0}
    run_ret, run_len = np.zeros(num_envs), np.zeros(num_envs, np.int64)
    episodes = 0
    for t in range(num_steps):
        run_ret += rew[t]
        run_len += 1
        assert not np.any((term[t] == 1) & (trunc[t] == 1)), t
        np.testing.assert_array_equal(trunc[t], ((run_len >= episode_length) & (term[t] == 0)))
        done = (term[t] + trunc[t]) > 0
        np.testing.assert_allclose(
            ts.episode_return[t], np.where(done, run_ret, 0.0), rtol=1e-5, atol=1e-4
        )
        np.testing.assert_array_equal(ts.episode_length[t], np.where(done, run_len, 0))
        # Where the episode goes on, the next obs is the obs to act on; where it ended, the
        # obs to act on is a reset obs, not the final one.
        np.testing.assert_array_equal(obs[t][~done], next_obs[t][~done])
        if resets_differ:
            assert np.all(np.any(obs[t][done] != next_obs[t][done], axis=-1)), t
        episodes += int(done.sum())
        run_ret[done] = 0.0
        run_len[done] = 0
    return episodes


# ----------------------------------------------------------------------------- pendulum physics


def np_pendulum_step(th: float, thdot: float, u: float) -> tuple[np.ndarray, float, np.ndarray]:
    """Gymnasium Pendulum-v1 step equations in float64 NumPy: -> (obs, reward, new_state)."""
    g, m, length, dt, max_speed, max_torque = 10.0, 1.0, 1.0, 0.05, 8.0, 2.0
    u = float(np.clip(u, -max_torque, max_torque))
    norm_th = ((th + np.pi) % (2 * np.pi)) - np.pi
    cost = norm_th**2 + 0.1 * thdot**2 + 0.001 * u**2
    new_thdot = thdot + (3 * g / (2 * length) * np.sin(th) + 3.0 / (m * length**2) * u) * dt
    new_thdot = float(np.clip(new_thdot, -max_speed, max_speed))
    new_th = th + new_thdot * dt
    obs = np.array([np.cos(new_th), np.sin(new_th), new_thdot])
    return obs, -cost, np.array([new_th, new_thdot])


def _pendulum_multi_step(states: np.ndarray, actions: np.ndarray):
    """Run the VecEnv step from given states [E, 2] for actions [T, E, 1] in [-1, 1]."""
    num_envs = states.shape[0]
    env = make_env("pendulum", num_envs)
    state, _ = env.reset(jax.random.PRNGKey(0))
    state = state._replace(core=jnp.asarray(states, jnp.float32))

    def body(s, a):
        s, ts = env.step(s, a, jax.random.PRNGKey(1))
        return s, (ts.next_obs, ts.reward)

    _, (next_obs, rew) = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(state, actions)
    return np.asarray(next_obs), np.asarray(rew)


def test_pendulum_matches_numpy_reference():
    rng = np.random.default_rng(0)
    num_envs, num_steps = 32, 6
    states = np.stack(
        [rng.uniform(-3 * np.pi, 3 * np.pi, num_envs), rng.uniform(-8, 8, num_envs)], axis=1
    )
    # Include saturating actions, so the clip of thdot at max_speed is exercised too.
    actions = rng.uniform(-1.2, 1.2, (num_steps, num_envs, 1)).astype(np.float32)
    next_obs, rew = _pendulum_multi_step(states, actions)
    for i in range(num_envs):
        th, thdot = states[i]
        for t in range(num_steps):
            u = 2.0 * float(np.clip(actions[t, i, 0], -1.0, 1.0))
            obs, r, (th, thdot) = np_pendulum_step(th, thdot, u)
            np.testing.assert_allclose(next_obs[t, i], obs, atol=2e-4, err_msg=f"{i},{t}")
            np.testing.assert_allclose(rew[t, i], r, rtol=1e-5, atol=2e-4, err_msg=f"{i},{t}")
    assert np.any(np.abs(next_obs[..., 2]) == 8.0)  # saturation happened


def test_pendulum_matches_gymnasium():
    gym = pytest.importorskip("gymnasium")
    rng = np.random.default_rng(1)
    num_envs, num_steps = 8, 5
    states = np.stack([rng.uniform(-np.pi, np.pi, num_envs), rng.uniform(-8, 8, num_envs)], axis=1)
    actions = rng.uniform(-1, 1, (num_steps, num_envs, 1)).astype(np.float32)
    next_obs, rew = _pendulum_multi_step(states, actions)
    genv = gym.make("Pendulum-v1")
    for i in range(num_envs):
        genv.reset(seed=i)
        genv.unwrapped.state = states[i].astype(np.float64).copy()
        for t in range(num_steps):
            obs, r, term, trunc, _ = genv.step(2.0 * actions[t, i])
            assert not term and not trunc
            np.testing.assert_allclose(next_obs[t, i], obs, atol=2e-4, err_msg=f"{i},{t}")
            np.testing.assert_allclose(rew[t, i], r, rtol=1e-5, atol=2e-4, err_msg=f"{i},{t}")
    genv.close()


def test_pendulum_reset_distribution_and_random_return():
    env = make_env("pendulum", 256)
    assert (env.obs_dim, env.action_dim, env.episode_length) == (3, 1, 200)
    state, obs = jax.jit(env.reset)(jax.random.PRNGKey(3))
    th = np.arctan2(np.asarray(obs[:, 1]), np.asarray(obs[:, 0]))
    np.testing.assert_allclose(np.asarray(pendulum_obs(state.core)), obs)
    assert np.all(np.abs(obs[:, 2]) <= 1.0) and np.std(obs[:, 2]) > 0.4  # U[-1, 1]: std .58
    assert th.min() < -2.8 and th.max() > 2.8 and abs(np.std(th) - np.pi / np.sqrt(3)) < 0.25
    # Random policy: one full episode per env, return in the known range.
    env = make_env("pendulum", 64)
    _, _, _, ts = jax.jit(rollout_fn(env, random_policy(env), 200))(jax.random.PRNGKey(4))
    assert np.all(np.asarray(ts.truncated[-1]) == 1.0)
    mean_return = float(np.mean(ts.episode_return[-1]))
    assert -1500 < mean_return < -1000, mean_return


# ------------------------------------------------------------------ truncation / termination


def test_pendulum_truncation_and_true_final_obs():
    episode_length, num_steps, num_envs = 5, 17, 3
    env = make_env("pendulum", num_envs, episode_length=episode_length)
    obs0, cores, actions, ts = jax.jit(rollout_fn(env, random_policy(env), num_steps))(
        jax.random.PRNGKey(0)
    )
    assert ts.next_obs.shape == (num_steps, num_envs, 3) and ts.reward.shape == (17, 3)
    assert np.all(np.asarray(ts.terminated) == 0.0)
    expected_trunc = np.zeros((num_steps, num_envs))
    expected_trunc[episode_length - 1 :: episode_length] = 1.0
    np.testing.assert_array_equal(ts.truncated, expected_trunc)
    assert check_bookkeeping(ts, episode_length) == 3 * num_envs
    # next_obs is the true successor of the state the step acted on, also at the time limit
    # (not the reset obs); and the obs to act on is exactly the state the env continues from.
    ref_state, ref_rew = jax.vmap(jax.vmap(pendulum_dynamics))(cores, 2.0 * actions[..., 0])
    np.testing.assert_allclose(ts.next_obs, pendulum_obs(ref_state), atol=1e-6)
    np.testing.assert_allclose(ts.reward, ref_rew, atol=1e-6)
    np.testing.assert_allclose(ts.obs[:-1], pendulum_obs(cores[1:]), atol=1e-6)
    np.testing.assert_allclose(obs0, pendulum_obs(cores[0]), atol=1e-6)


def _greedy_pointmass(obs: jax.Array, key: jax.Array) -> jax.Array:
    return jnp.clip((obs[:, 2:] - obs[:, :2]) / 0.1, -1.0, 1.0)


def test_pointmass_termination_at_goal():
    num_envs, episode_length, num_steps = 4, 40, 90
    env = make_env("pointmass", num_envs, episode_length=episode_length)
    assert (env.obs_dim, env.action_dim) == (4, 2)
    obs0, _, _, ts = jax.jit(rollout_fn(env, _greedy_pointmass, num_steps))(jax.random.PRNGKey(0))
    episodes = check_bookkeeping(ts, episode_length)
    term, trunc = np.asarray(ts.terminated), np.asarray(ts.truncated)
    assert np.all(trunc == 0.0)  # the greedy policy always reaches the goal in <= 29 steps
    assert episodes == term.sum() >= 3 * num_envs
    # terminated exactly when the TRUE next obs is within the goal radius
    nobs = np.asarray(ts.next_obs)
    dist = np.linalg.norm(nobs[..., :2] - nobs[..., 2:], axis=-1)
    np.testing.assert_array_equal(term, (dist < 0.1).astype(np.float32))
    np.testing.assert_allclose(ts.reward, -dist, atol=1e-6)
    # the obs to act on after termination is a fresh start, far from the old goal in general
    obs = np.asarray(ts.obs)
    done = term == 1.0
    assert np.all(np.linalg.norm(obs[done] - nobs[done], axis=-1) > 1e-3)
    assert np.all(np.asarray(ts.episode_length)[done] <= 29)


def test_pointmass_truncation_without_reaching_goal():
    num_envs, episode_length, num_steps = 8, 7, 30
    env = make_env("pointmass", num_envs, episode_length=episode_length)
    # Move away from the goal: never terminates (unless it starts within the radius).
    away = lambda obs, key: -_greedy_pointmass(obs, key)
    obs0, _, _, ts = jax.jit(rollout_fn(env, away, num_steps))(jax.random.PRNGKey(5))
    check_bookkeeping(ts, episode_length)
    assert np.all(np.asarray(ts.terminated) == 0.0)
    expected = np.zeros((num_steps, num_envs))
    expected[episode_length - 1 :: episode_length] = 1.0
    np.testing.assert_array_equal(ts.truncated, expected)
    np.testing.assert_array_equal(np.asarray(ts.episode_length)[expected == 1], episode_length)


def test_terminated_wins_over_truncated_on_the_same_step():
    # With a time limit of 1 and a start within the radius, the first step both terminates and
    # hits the limit: it must count as terminated (no bootstrap), not truncated.
    env = make_env("pointmass", 2, episode_length=1)
    state, _ = env.reset(jax.random.PRNGKey(0))
    core = jnp.array([[0.0, 0.0, 0.01, 0.0], [0.0, 0.0, 0.9, 0.0]])
    state = state._replace(core=core, obs=core)
    _, ts = jax.jit(env.step)(state, jnp.zeros((2, 2)), jax.random.PRNGKey(1))
    np.testing.assert_array_equal(ts.terminated, [1.0, 0.0])
    np.testing.assert_array_equal(ts.truncated, [0.0, 1.0])
    np.testing.assert_array_equal(ts.episode_length, [1, 1])
    np.testing.assert_allclose(ts.next_obs, core)


# ---------------------------------------------------------------------------- fresh resets


@pytest.mark.parametrize("resets", RESET_MODES)
@pytest.mark.parametrize("name", ["pendulum", "pointmass"])
def test_resets_are_fresh(name: str, resets: str):
    num_envs, episode_length, num_steps = 4, 2, 60
    env = make_env(name, num_envs, episode_length=episode_length, resets=resets)
    obs0, _, _, ts = jax.jit(rollout_fn(env, random_policy(env), num_steps))(jax.random.PRNGKey(7))
    done = np.asarray(ts.terminated + ts.truncated) > 0
    reset_obs = np.concatenate([np.asarray(obs0), np.asarray(ts.obs)[done]])
    assert len(reset_obs) >= num_envs * (1 + num_steps // (2 * episode_length))
    # all starts differ (across envs and across resets of one env)
    assert len(np.unique(reset_obs, axis=0)) == len(reset_obs)
    assert np.all(reset_obs.std(axis=0) > 0.2)


# ------------------------------------------------------------------------------- brax adapter


def test_brax_fast_matches_raw_env_with_true_final_obs():
    from brax import envs as brax_envs

    num_envs, episode_length, num_steps = 2, 3, 7
    env = make_env("fast", num_envs, episode_length=episode_length)
    assert (env.name, env.obs_dim, env.action_dim) == ("fast", 2, 1)
    assert make_env("fast", 1).episode_length == 1000
    # env 0 accelerates (action > 0), env 1 does not
    actions = jnp.tile(jnp.array([[0.5], [-0.5]]), (num_steps, 1, 1))
    state, obs0 = env.reset(jax.random.PRNGKey(0))

    def body(s, a):
        s, ts = env.step(s, a, jax.random.PRNGKey(1))
        return s, ts

    _, ts = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(state, actions)
    check_bookkeeping(ts, episode_length, resets_differ=False)

    raw = brax_envs.get_environment("fast")
    raw_state = jax.vmap(raw.reset)(jax.random.split(jax.random.PRNGKey(0), num_envs))
    np.testing.assert_array_equal(obs0, raw_state.obs)
    for t in range(num_steps):
        if t % episode_length == 0:
            raw_state = jax.vmap(raw.reset)(jax.random.split(jax.random.PRNGKey(2), num_envs))
        raw_state = jax.vmap(raw.step)(raw_state, actions[t])
        np.testing.assert_allclose(ts.next_obs[t], raw_state.obs, rtol=1e-6, err_msg=str(t))
        np.testing.assert_allclose(ts.reward[t], raw_state.reward, rtol=1e-6, err_msg=str(t))
    assert np.all(np.asarray(ts.terminated) == 0.0)
    np.testing.assert_array_equal(ts.truncated[:, 0], [0, 0, 1, 0, 0, 1, 0])
    # true final obs of the accelerating env at the time limit: moved; obs to act on: reset
    assert float(ts.next_obs[2, 0, 0]) > 0.0 and float(ts.next_obs[2, 0, 1]) > 0.0
    np.testing.assert_array_equal(ts.obs[2], np.zeros((2, 2)))
    np.testing.assert_allclose(ts.episode_return[2], np.asarray(ts.reward[:3]).sum(0), rtol=1e-6)


def test_brax_hopper_spring_true_final_obs_and_fresh_resets():
    """One real-physics task (hopper on the cheap 'spring' pipeline, E=2, time limit 3).

    Compiled with XLA's backend optimisation level 0 to halve the CPU compile time."""
    num_envs, episode_length, num_steps = 2, 3, 7
    env = make_env("hopper", num_envs, episode_length=episode_length, backend="spring")
    assert (env.name, env.obs_dim, env.action_dim, env.num_envs) == ("hopper", 11, 3, 2)
    run = jax.jit(rollout_fn(env, random_policy(env), num_steps))
    key = jax.random.PRNGKey(0)
    compiled = run.lower(key).compile({"xla_backend_optimization_level": 0})
    obs0, cores, _, ts = compiled(key)
    assert obs0.shape == (num_envs, 11) and obs0.dtype == jnp.float32
    assert ts.next_obs.shape == (num_steps, num_envs, 11) and ts.obs.shape == ts.next_obs.shape
    assert ts.reward.shape == (num_steps, num_envs) and ts.episode_length.shape == (7, 2)
    assert np.all(np.isfinite(np.asarray(ts.next_obs))) and np.all(np.isfinite(ts.reward))
    assert jax.tree.leaves(cores)[0].shape[:2] == (num_steps, num_envs)
    check_bookkeeping(ts, episode_length)
    # A healthy hopper is not unhealthy after 3 steps from its init pose: the time limit ends
    # every episode here.
    assert np.all(np.asarray(ts.terminated) == 0.0)
    expected = np.zeros((num_steps, num_envs))
    expected[episode_length - 1 :: episode_length] = 1.0
    np.testing.assert_array_equal(ts.truncated, expected)
    # Reset obs are in brax's reset distribution (velocities ~ U[-5e-3, 5e-3]); the true final
    # obs after 3 steps of random torques are not, so next_obs was not overwritten by a reset.
    done = expected == 1.0
    reset_obs = np.concatenate([np.asarray(obs0), np.asarray(ts.obs)[done]])
    final_obs = np.asarray(ts.next_obs)[done]
    assert np.all(np.abs(reset_obs[:, 5:]) <= 5e-3 + 1e-6)
    assert np.all(np.abs(final_obs[:, 5:]).max(axis=-1) > 2e-2)
    # Fresh resets: every start differs (across envs and across resets of one env).
    assert len(np.unique(reset_obs, axis=0)) == len(reset_obs) == 3 * num_envs


def test_action_bounds():
    assert action_bounds("hopper", np.array([[-1.0, 1.0]] * 3)) is None
    assert action_bounds("humanoid", np.array([[-0.4, 0.4]] * 17)) is None  # scales itself
    assert action_bounds("ant", np.array([[-np.inf, np.inf]] * 2)) is None
    assert action_bounds("fast", None) is None
    low, high = action_bounds("walker2d", np.array([[-0.4, 0.4], [0.0, 2.0]]))
    np.testing.assert_allclose(low, [-0.4, 0.0])
    np.testing.assert_allclose(high, [0.4, 2.0])


# ------------------------------------------------------------------------- vmap over seeds


@pytest.mark.parametrize("resets", RESET_MODES)
@pytest.mark.parametrize("name", ["pendulum", "pointmass"])
def test_vmap_over_outer_seed_axis(name: str, resets: str):
    env = make_env(name, 3, episode_length=4, resets=resets)
    run = rollout_fn(env, random_policy(env), 10)
    k1, k2 = jax.random.PRNGKey(1), jax.random.PRNGKey(2)
    batched = jax.jit(jax.vmap(run))
    out_diff = batched(jnp.stack([k1, k2]))
    out_same = batched(jnp.stack([k1, k1]))
    for leaf in jax.tree.leaves(out_same):
        np.testing.assert_array_equal(leaf[0], leaf[1])
    _, _, _, ts = out_diff
    assert not np.allclose(ts.next_obs[0], ts.next_obs[1])
    assert not np.allclose(ts.reward[0], ts.reward[1])
    # a row of the batch is the unbatched run of that seed
    single = jax.jit(run)(k2)
    for a, b in zip(jax.tree.leaves(single), jax.tree.leaves(out_diff), strict=True):
        np.testing.assert_allclose(a, b[1], rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("make", [make_pendulum, make_pointmass])
def test_lazy_and_eager_reset_agree(make: Callable[..., VecEnv]):
    outs = []
    for mode in ("lazy", "every_step"):
        env = make(3, episode_length=4, resets=mode)
        outs.append(jax.jit(rollout_fn(env, random_policy(env), 13))(jax.random.PRNGKey(9)))
    for a, b in zip(jax.tree.leaves(outs[0]), jax.tree.leaves(outs[1]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)


# ------------------------------------------------------------------ how resets are computed


def counter_env(num_envs: int, resets: str, episode_length: int = 1000) -> VecEnv:
    """A task whose episodes end when the action says so (action > 0.5 terminates): the
    state is a counter started at a uniform random value, and obs shows it."""

    def single_reset(key):
        start = jax.random.uniform(key, ())
        return start, start[None]

    def single_step(core, action):
        return core + 1.0, (core + 1.0)[None], jnp.zeros(()), action[0] > 0.5

    return build_vec_env("counter", 1, 1, num_envs, episode_length, single_reset, single_step,
                         resets=resets)


def counter_run(env: VecEnv, key: jax.Array, ends: jax.Array):
    """Step ``env`` with ``ends`` [T, E] (1: that env's episode ends at that step); returns
    the states after each step and the EnvSteps, both with a leading T axis."""

    def body(state, xs):
        end, k = xs
        state, ts = env.step(state, end[:, None], k)
        return state, (state, ts)

    state, _ = env.reset(jax.random.fold_in(key, 0))
    keys = jax.random.split(jax.random.fold_in(key, 1), ends.shape[0])
    return jax.lax.scan(body, state, (ends.astype(jnp.float32), keys))[1]


def test_pool_hands_out_its_start_states_in_order_and_refills_when_short():
    num_envs, num_steps = 5, 40
    env = counter_env(num_envs, "pool")
    ends = jax.random.bernoulli(jax.random.PRNGKey(3), 0.3, (num_steps, num_envs))
    ends = ends.at[7].set(True)  # every env at once: a refill whatever was left
    states, ts = jax.jit(counter_run, static_argnums=0)(env, jax.random.PRNGKey(0), ends)
    pool_obs, used = np.asarray(states.pool.obs[..., 0]), np.asarray(states.pool.used)
    ends, obs = np.asarray(ends), np.asarray(ts.obs[..., 0])
    left, refills = 0, 0  # the pool starts empty
    for t in range(num_steps):
        finished = int(ends[t].sum())
        if finished > left:  # refilled with E fresh states, the leftovers dropped
            refills += 1
            first = 0
        else:
            first = num_envs - left
            np.testing.assert_array_equal(pool_obs[t], pool_obs[t - 1])
        assert used[t] == first + finished
        left = num_envs - used[t]
        # the k-th finished env (in env order) starts from the pool's next-k-th state
        np.testing.assert_array_equal(obs[t][ends[t]], pool_obs[t][first:first + finished])
    assert refills >= 4 and ends[7].all()
    # every start state handed out once only: all episode starts differ
    starts = obs[ends]
    assert len(np.unique(starts)) == len(starts) == ends.sum()
    assert np.all((starts >= 0) & (starts < 1))


@pytest.mark.parametrize("resets", RESET_MODES)
def test_a_seed_does_not_depend_on_the_seeds_beside_it(resets: str):
    """The lazy cond and the pool's refill run when any seed needs them: a seed that did not
    must come out bit-for-bit as it would alone."""
    num_envs, num_steps = 3, 30
    env = counter_env(num_envs, resets)
    run = jax.jit(jax.vmap(lambda k, e: counter_run(env, k, e)))
    ends_a = jax.random.bernoulli(jax.random.PRNGKey(1), 0.1, (num_steps, num_envs))
    ends_b = jax.random.bernoulli(jax.random.PRNGKey(2), 0.6, (num_steps, num_envs))
    never = jnp.zeros_like(ends_a)
    keys = jnp.stack([jax.random.PRNGKey(10), jax.random.PRNGKey(11)])
    with_busy = run(keys, jnp.stack([ends_a, ends_b]))
    with_idle = run(keys, jnp.stack([ends_a, never]))
    alone = jax.jit(lambda k, e: counter_run(env, k, e))(keys[0], ends_a)
    for x, y, z in zip(*map(jax.tree.leaves, (with_busy, with_idle, alone)), strict=True):
        np.testing.assert_array_equal(x[0], y[0])
        np.testing.assert_array_equal(x[0], z)


def test_lazy_and_every_step_give_the_same_numbers_under_vmap():
    ends = jax.random.bernoulli(jax.random.PRNGKey(4), 0.2, (2, 25, 4))
    keys = jnp.stack([jax.random.PRNGKey(5), jax.random.PRNGKey(6)])
    outs = [jax.jit(jax.vmap(lambda k, e, m=m: counter_run(counter_env(4, m), k, e)))(keys, ends)
            for m in ("lazy", "every_step")]
    for a, b in zip(*map(jax.tree.leaves, outs), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("resets", ["lazy", "pool"])
def test_the_reset_stays_a_cond_under_a_vmap_over_seeds(resets: str):
    """Under vmap a batched predicate would turn the cond into a select of both branches
    (the reset computed on every step); the unbatched "any" keeps it skippable."""
    env = counter_env(4, resets)
    state, _ = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
    step = jax.vmap(env.step)
    jaxpr = jax.make_jaxpr(step)(state, jnp.zeros((3, 4, 1)), jax.random.split(
        jax.random.PRNGKey(1), 3))
    assert "cond[" in str(jaxpr)
    every = counter_env(4, "every_step")
    state, _ = jax.vmap(every.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
    assert "cond[" not in str(jax.make_jaxpr(jax.vmap(every.step))(
        state, jnp.zeros((3, 4, 1)), jax.random.split(jax.random.PRNGKey(1), 3)))


def test_vmap_with_new_style_keys():
    env = make_env("pendulum", 2, episode_length=3)
    run = rollout_fn(env, random_policy(env), 5)
    keys = jax.random.split(jax.random.key(0), 2)
    _, _, _, ts = jax.jit(jax.vmap(run))(keys)
    assert ts.next_obs.shape == (2, 5, 2, 3)
    assert not np.allclose(ts.next_obs[0], ts.next_obs[1])


# ------------------------------------------------------------------------------------ errors


def test_unknown_env_name():
    with pytest.raises(ValueError, match="unknown env 'cartpole'") as err:
        make_env("cartpole", 2)
    for name in ENV_NAMES:
        assert name in str(err.value)
    assert set(ENV_NAMES) == {
        "pendulum",
        "pointmass",
        "ant",
        "halfcheetah",
        "hopper",
        "humanoid",
        "walker2d",
        "fast",
    }


def test_unknown_backend():
    with pytest.raises(ValueError, match="unknown backend 'physx'") as err:
        make_env("hopper", 2, backend="physx")
    for backend in ("generalized", "mjx", "positional", "spring"):
        assert backend in str(err.value)
    assert set(BRAX_BACKENDS) == {"generalized", "mjx", "positional", "spring"}
    # the lists duplicated in cuer_jax.envs (to keep brax out of its import) are in sync, and
    # brax knows all the tasks
    from brax import envs as brax_envs

    import cuer_jax.envs as envs_pkg
    from cuer_jax.envs import brax_env

    assert envs_pkg.BRAX_BACKENDS == brax_env.BRAX_BACKENDS
    assert envs_pkg.BRAX_TASKS == brax_env.BRAX_TASKS
    for task in brax_env.BRAX_TASKS:
        assert task in brax_envs._envs, task
    with pytest.raises(ValueError, match="unknown backend 'mjx' for env 'pendulum'"):
        make_env("pendulum", 2, backend="mjx")
    assert make_env("pendulum", 2, backend="jax").name == "pendulum"


def test_mujoco_without_geom_solmix_is_one_error_naming_the_install(monkeypatch):
    """mujoco 4.1 dropped MjModel.geom_solmix, which brax 0.14's own pipelines read at reset:
    the adapter refuses up front instead of an AttributeError deep in brax."""
    import mujoco

    class ModelWithoutSolmix:  # what mujoco 4.1's MjModel looks like to the check
        pass

    monkeypatch.setattr(mujoco, "MjModel", ModelWithoutSolmix)
    monkeypatch.setattr(mujoco, "__version__", "4.1.0")
    for backend in (None, "generalized", "positional", "spring"):
        with pytest.raises(ValueError, match=r"mujoco 4\.1\.0 no longer has: install mujoco "
                           r"3\.x \(pip install 'mujoco>=3\.3,<4'") as err:
            make_env("hopper", 2, backend=backend)
        assert f"brax's {backend or 'generalized'} pipeline" in str(err.value)
    # MJX does not read it; brax's 'fast' env has no physics: neither is refused by the check
    from cuer_jax.envs import brax_env

    brax_env.check_mujoco("hopper", "mjx")
    assert make_env("fast", 2).name == "fast"


def test_unknown_reset_mode():
    with pytest.raises(ValueError,
                       match="unknown resets 'sometimes'; valid: every_step, lazy, pool"):
        make_env("pendulum", 2, resets="sometimes")


def test_bad_shapes_and_sizes():
    env = make_env("pendulum", 2)
    state, _ = env.reset(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="action must have shape"):
        env.step(state, jnp.zeros((2, 2)), jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="num_envs"):
        make_env("pendulum", 0)
    with pytest.raises(ValueError, match="episode_length"):
        make_env("pointmass", 2, episode_length=0)
