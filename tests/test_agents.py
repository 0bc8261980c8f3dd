"""Tests for the TD3 / SAC agents in ``cuer_jax.agents``.

Compilation dominates the run time on CPU, so jitted functions are cached per (algorithm,
config) and shared between tests; every test uses a small network except where stated.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, stats

from cuer_jax.agents import (
    SACConfig,
    TD3Config,
    Transition,
    make_sac,
    make_td3,
    sac_target,
    tanh_gaussian_log_prob,
    tanh_gaussian_sample,
    td3_target,
)

OBS_DIM = 5
ACT_DIM = 2
B = 16
SMALL_TD3 = TD3Config(hidden_sizes=(32, 32))
SMALL_SAC = SACConfig(hidden_sizes=(32, 32))
ALGOS = ["td3", "sac"]


def _agent(algo: str, cfg=None):
    """(agent, jit(init), jit(update), jit(act, static deterministic)) for a config, cached."""
    if cfg is None:
        cfg = SMALL_TD3 if algo == "td3" else SMALL_SAC
    key = (algo, repr(cfg))  # configs are mutable dataclasses (unhashable): keyed by repr
    if key not in _AGENTS:
        agent = (make_td3 if algo == "td3" else make_sac)(OBS_DIM, ACT_DIM, cfg)
        _AGENTS[key] = (agent, jax.jit(agent.init), jax.jit(agent.update),
                        jax.jit(agent.act, static_argnums=3))
    return _AGENTS[key]


_AGENTS: dict = {}


def _batch(seed: int, n: int = B) -> Transition:
    """A random batch (numpy RNG: avoids compiling jax.random for every shape); 30% terminal."""
    rng = np.random.default_rng(seed)
    return Transition(
        obs=jnp.asarray(rng.normal(size=(n, OBS_DIM)), jnp.float32),
        action=jnp.asarray(rng.uniform(-1.0, 1.0, size=(n, ACT_DIM)), jnp.float32),
        reward=jnp.asarray(rng.normal(size=n), jnp.float32),
        next_obs=jnp.asarray(rng.normal(size=(n, OBS_DIM)), jnp.float32),
        terminal=jnp.asarray(rng.uniform(size=n) < 0.3, jnp.float32),
    )


def _max_abs_diff(a, b) -> float:
    diffs = jax.tree.map(lambda x, y: np.max(np.abs(np.asarray(x) - np.asarray(y))), a, b)
    return float(max(jax.tree.leaves(diffs)))


def _assert_tree_equal(a, b) -> None:
    jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)), a, b)


def _assert_tree_close(a, b, rtol: float = 1e-6, atol: float = 1e-7) -> None:
    jax.tree.map(
        lambda x, y: np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol),
        a,
        b,
    )


def _polyak_ref(online, target, tau: float):
    return jax.tree.map(
        lambda o, t: tau * np.asarray(o) + (1.0 - tau) * np.asarray(t), online, target
    )


def _constant_output(params, value: float):
    """Zero the kernel and set the bias of every ``out`` layer: the network outputs ``value``."""

    def f(path, x):
        names = [getattr(k, "key", None) for k in path]
        if "out" not in names:
            return x
        return jnp.zeros_like(x) if names[-1] == "kernel" else jnp.full_like(x, value)

    return jax.tree_util.tree_map_with_path(f, params)


# --------------------------------------------------------------------------------------------
# Pure target functions
# --------------------------------------------------------------------------------------------


def test_td3_target_formula() -> None:
    r = jnp.array([1.0, -2.0, 0.5])
    d = jnp.array([0.0, 1.0, 0.0])
    q1 = jnp.array([3.0, 10.0, -1.0])
    q2 = jnp.array([2.0, 20.0, 4.0])
    y = td3_target(r, d, q1, q2, 0.9)
    np.testing.assert_allclose(y, [1.0 + 0.9 * 2.0, -2.0, 0.5 + 0.9 * -1.0], rtol=1e-6)


def test_sac_target_formula() -> None:
    r = jnp.array([1.0, -2.0, 0.5])
    d = jnp.array([0.0, 1.0, 0.0])
    q1 = jnp.array([3.0, 10.0, -1.0])
    q2 = jnp.array([2.0, 20.0, 4.0])
    logp = jnp.array([0.5, -3.0, 1.0])
    y = sac_target(r, d, q1, q2, logp, 0.2, 0.9)
    expected = [1.0 + 0.9 * (2.0 - 0.1), -2.0, 0.5 + 0.9 * (-1.0 - 0.2)]
    np.testing.assert_allclose(y, expected, rtol=1e-6)


# --------------------------------------------------------------------------------------------
# act / update shapes
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
def test_act_shapes_range_and_determinism(algo: str) -> None:
    _, init, _, act = _agent(algo)
    state = init(jax.random.PRNGKey(0))
    k1, k2 = jax.random.PRNGKey(1), jax.random.PRNGKey(2)
    rng = np.random.default_rng(0)
    for lead in [(), (3, 4)]:
        # Large observations saturate the tanh; the exploration noise must not push TD3 out.
        obs = jnp.asarray(100.0 * rng.normal(size=(*lead, OBS_DIM)), jnp.float32)
        for det in (True, False):
            a = act(state, obs, k1, det)
            assert a.shape == (*lead, ACT_DIM)
            assert a.dtype == jnp.float32
            assert bool(jnp.all(jnp.abs(a) <= 1.0))
    obs = jnp.asarray(rng.normal(size=(64, OBS_DIM)), jnp.float32)
    np.testing.assert_array_equal(act(state, obs, k1, True), act(state, obs, k2, True))
    assert not np.allclose(act(state, obs, k1, False), act(state, obs, k2, False))
    assert not np.allclose(act(state, obs, k1, False), act(state, obs, k1, True))


@pytest.mark.parametrize("algo", ALGOS)
def test_update_shapes_and_dtypes(algo: str) -> None:
    _, init, update, _ = _agent(algo)
    state = init(jax.random.PRNGKey(0))
    new_state, info = update(state, _batch(1), jnp.ones(B), jax.random.PRNGKey(2))
    # Same pytree structure, shapes and dtypes: required to carry the state through lax.scan.
    assert jax.tree.structure(new_state) == jax.tree.structure(state)
    for x, y in zip(jax.tree.leaves(state), jax.tree.leaves(new_state), strict=True):
        assert x.shape == y.shape and x.dtype == y.dtype
    assert new_state.step.dtype == jnp.int32 and int(new_state.step) == 1
    expected = {"td_error", "critic_loss", "actor_loss", "q_mean"}
    if algo == "sac":
        expected |= {"alpha", "entropy"}
    assert expected <= set(info)
    assert info["td_error"].shape == (B,)
    for k, v in info.items():
        assert v.dtype == jnp.float32, k
        assert bool(jnp.all(jnp.isfinite(v))), k
        if k != "td_error":
            assert v.shape == (), k
    assert bool(jnp.all(info["td_error"] >= 0))
    assert _max_abs_diff(state.critic_params, new_state.critic_params) > 0


# --------------------------------------------------------------------------------------------
# TD3 delayed updates and Polyak averaging; SAC Polyak every step
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("delay", [2, 3])
@pytest.mark.parametrize("phase", ["run_time", "static", "traced"])
def test_td3_delayed_actor_and_polyak(delay: int, phase: str) -> None:
    """Every way to pick the branch (run time from state.step; a static phase, as the learner
    passes it on a GPU; a traced phase, as it passes it on CPU) follows the schedule, and
    critic-only steps report the last actor loss."""
    cfg = SMALL_TD3 if delay == 2 else TD3Config(hidden_sizes=(32, 32), policy_delay=delay)
    tau = cfg.tau
    agent, init, update, _ = _agent("td3", cfg)
    assert agent.update_period == delay
    phase_of = {"run_time": lambda t: (), "static": lambda t: (t % delay,),
                "traced": lambda t: (jnp.int32(t % delay),)}[phase]
    if phase == "static":
        update = jax.jit(agent.update, static_argnums=4)
    elif phase == "traced":
        update = jax.jit(agent.update)
    state = init(jax.random.PRNGKey(0))
    last_actor_loss = None
    for t in range(2 * delay):
        args = (state, _batch(10 + t), jnp.ones(B), jax.random.PRNGKey(100 + t))
        new, info = update(*args, *phase_of(t))
        assert int(new.step) == t + 1
        if t % delay == 0:
            last_actor_loss = float(info["actor_loss"])
        assert float(info["actor_loss"]) == last_actor_loss
        assert _max_abs_diff(state.critic_params, new.critic_params) > 0  # critic every step
        if t % delay == 0:
            assert float(info["actor_updated"]) == 1.0
            assert _max_abs_diff(state.actor_params, new.actor_params) > 1e-6
            _assert_tree_close(
                new.target_actor_params,
                _polyak_ref(new.actor_params, state.target_actor_params, tau),
            )
            _assert_tree_close(
                new.target_critic_params,
                _polyak_ref(new.critic_params, state.target_critic_params, tau),
            )
            assert _max_abs_diff(state.target_critic_params, new.target_critic_params) > 0
        else:
            assert float(info["actor_updated"]) == 0.0
            _assert_tree_equal(new.actor_params, state.actor_params)
            _assert_tree_equal(new.actor_opt_state, state.actor_opt_state)
            _assert_tree_equal(new.target_actor_params, state.target_actor_params)
            _assert_tree_equal(new.target_critic_params, state.target_critic_params)
        state = new


def test_td3_phase_must_be_in_the_period() -> None:
    agent, init, _, _ = _agent("td3")
    with pytest.raises(ValueError, match=r"phase must be in \[0, policy_delay=2\), got 2"):
        agent.update(init(jax.random.PRNGKey(0)), _batch(0), jnp.ones(B),
                     jax.random.PRNGKey(1), 2)


def test_sac_polyak_every_step() -> None:
    _, init, update, _ = _agent("sac")
    state = init(jax.random.PRNGKey(0))
    for t in range(3):
        new, _ = update(state, _batch(10 + t), jnp.ones(B), jax.random.PRNGKey(100 + t))
        assert _max_abs_diff(state.actor_params, new.actor_params) > 1e-6
        _assert_tree_close(
            new.target_critic_params,
            _polyak_ref(new.critic_params, state.target_critic_params, SMALL_SAC.tau),
        )
        assert _max_abs_diff(state.target_critic_params, new.target_critic_params) > 0
        state = new


# --------------------------------------------------------------------------------------------
# Terminal handling
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
def test_terminal_target_is_reward(algo: str) -> None:
    """With critics and target critics outputting a constant c, |y - Q| reveals the target."""
    c = 5.0
    _, init, update, _ = _agent(algo)
    state = init(jax.random.PRNGKey(0))
    state = state._replace(
        critic_params=_constant_output(state.critic_params, c),
        target_critic_params=_constant_output(state.target_critic_params, c),
    )
    batch = _batch(1)
    term = jnp.arange(B) % 2 == 0
    batch = batch._replace(terminal=term.astype(jnp.float32))
    _, info = update(state, batch, jnp.ones(B), jax.random.PRNGKey(2))
    td = np.asarray(info["td_error"])
    r = np.asarray(batch.reward)
    t = np.asarray(term)
    np.testing.assert_allclose(info["q_mean"], c, rtol=1e-6)
    # Terminal: y = r exactly, so |y - Q| = |r - c|.
    np.testing.assert_allclose(td[t], np.abs(r[t] - c), rtol=1e-5, atol=1e-5)
    if algo == "td3":
        # Non-terminal: y = r + gamma * c (target smoothing cannot change a constant critic).
        np.testing.assert_allclose(
            td[~t], np.abs(r[~t] + SMALL_TD3.gamma * c - c), rtol=1e-5, atol=1e-5
        )
    else:
        # Non-terminal: y = r + gamma * (c - alpha * logp'), which is not r.
        assert np.all(np.abs(td[~t] - np.abs(r[~t] - c)) > 0.5)


# --------------------------------------------------------------------------------------------
# Importance weights
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
def test_zero_weights_remove_samples(algo: str) -> None:
    """With w = e_0 the critic update only depends on sample 0 (others may be anything)."""
    _, init, update, _ = _agent(algo)
    state = init(jax.random.PRNGKey(0))
    batch = _batch(1)
    other = _batch(2)
    # Same sample 0, different samples 1..B-1 (including a huge reward).
    mixed = jax.tree.map(lambda a, o: o.at[0].set(a[0]), batch, other)
    mixed = mixed._replace(reward=mixed.reward.at[1].set(1e4))
    e0 = jnp.zeros(B).at[0].set(1.0)
    key = jax.random.PRNGKey(3)
    s_a, info_a = update(state, batch, e0, key)
    s_b, info_b = update(state, mixed, e0, key)
    _assert_tree_close(s_a.critic_params, s_b.critic_params, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(info_a["critic_loss"], info_b["critic_loss"], rtol=1e-6)
    np.testing.assert_allclose(info_a["td_error"][0], info_b["td_error"][0], rtol=1e-6)
    # With uniform weights the other samples do matter.
    s_c, _ = update(state, batch, jnp.ones(B), key)
    s_d, _ = update(state, mixed, jnp.ones(B), key)
    assert _max_abs_diff(s_c.critic_params, s_d.critic_params) > 1e-5
    # The loss is linear in the weights: mean(w * sum_i (y - Q_i)^2).
    _, info_1 = update(state, batch, jnp.ones(B), key)
    _, info_2 = update(state, batch, 2.0 * jnp.ones(B), key)
    np.testing.assert_allclose(info_2["critic_loss"], 2.0 * info_1["critic_loss"], rtol=1e-6)
    sq = np.asarray(info_1["td_error"]) ** 2
    # max_i |y - Q_i|^2 <= sum_i (y - Q_i)^2 <= 2 max_i |y - Q_i|^2, sample by sample.
    assert sq.mean() <= float(info_1["critic_loss"]) * (1 + 1e-5)
    assert float(info_1["critic_loss"]) <= 2 * sq.mean() * (1 + 1e-5)


# --------------------------------------------------------------------------------------------
# SAC tanh-Gaussian and temperature
# --------------------------------------------------------------------------------------------


def test_tanh_gaussian_log_prob_matches_change_of_variables() -> None:
    mu, log_std = 0.3, math.log(0.6)
    n = 200_000
    mean = jnp.full((n, 1), mu, jnp.float32)
    ls = jnp.full((n, 1), log_std, jnp.float32)
    a, logp = tanh_gaussian_sample(mean, ls, jax.random.PRNGKey(0))
    assert a.shape == (n, 1) and logp.shape == (n,)
    a64 = np.asarray(a[:, 0], np.float64)
    keep = np.abs(a64) < 0.999  # atanh of a float32 near +-1 is ill-conditioned
    ref = stats.norm.logpdf(np.arctanh(a64), mu, math.exp(log_std)) - np.log1p(-(a64**2))
    np.testing.assert_allclose(np.asarray(logp)[keep], ref[keep], rtol=1e-4, atol=2e-3)

    # The density exp(logp) integrates to one over (-1, 1) ...
    def density(x: float) -> float:
        u = jnp.asarray([[np.arctanh(x)]], jnp.float32)
        logp = tanh_gaussian_log_prob(u, jnp.float32(mu), jnp.float32(log_std))
        return float(jnp.exp(logp[0]))

    total, _ = integrate.quad(density, -1 + 1e-7, 1 - 1e-7, limit=200)
    assert abs(total - 1.0) < 1e-3
    # ... and matches the Monte Carlo distribution of the samples.
    for lo, hi in [(-0.5, 0.0), (0.2, 0.6), (0.8, 0.99)]:
        mass, _ = integrate.quad(density, lo, hi)
        frac = float(np.mean((a64 > lo) & (a64 < hi)))
        assert abs(mass - frac) < 4 * math.sqrt(frac * (1 - frac) / n) + 1e-3, (lo, hi)


def test_tanh_gaussian_log_prob_sums_over_dims_and_is_stable() -> None:
    u = jnp.array([[0.1, -2.0, 30.0]], jnp.float32)
    m = jnp.array([[0.0, -1.0, 29.0]], jnp.float32)
    s = jnp.array([[0.0, -0.5, 0.3]], jnp.float32)
    joint = tanh_gaussian_log_prob(u, m, s)
    per_dim = [
        float(tanh_gaussian_log_prob(u[:, i : i + 1], m[:, i : i + 1], s[:, i : i + 1])[0])
        for i in range(3)
    ]
    np.testing.assert_allclose(float(joint[0]), sum(per_dim), rtol=1e-6)
    # u = 30: tanh(u) == 1 in float32, yet the log-Jacobian stays finite and exact.
    expected = stats.norm.logpdf(30.0, 29.0, math.exp(0.3)) - 2 * (
        math.log(2.0) - 30.0 - math.log1p(math.exp(-60.0))
    )
    np.testing.assert_allclose(per_dim[2], expected, rtol=1e-5)
    assert np.isfinite(float(joint[0]))


@pytest.mark.parametrize("high_entropy", [True, False])
def test_sac_alpha_moves_towards_target_entropy(high_entropy: bool) -> None:
    """Entropy above the target (-|A|) -> alpha decreases; below it -> alpha increases.

    The fresh actor (std ~ 1) has entropy above -2; forcing log_std = -5 gives about
    2 * (-5 + 0.5 * log(2 pi e)) ~ -7 < -2.
    """
    _, init, update, _ = _agent("sac")
    state = init(jax.random.PRNGKey(0))
    if not high_entropy:
        bias_value = jnp.array([0.0] * ACT_DIM + [-5.0] * ACT_DIM)
        actor = _constant_output(state.actor_params, 0.0)
        actor["params"]["mlp"]["out"]["bias"] = bias_value
        state = state._replace(actor_params=actor)
    np.testing.assert_allclose(float(jnp.exp(state.log_alpha)), SMALL_SAC.init_alpha, rtol=1e-6)
    new, info = update(state, _batch(1), jnp.ones(B), jax.random.PRNGKey(2))
    entropy = float(info["entropy"])
    np.testing.assert_allclose(float(info["alpha"]), SMALL_SAC.init_alpha, rtol=1e-6)
    if high_entropy:
        assert entropy > -ACT_DIM
        assert float(new.log_alpha) < float(state.log_alpha)
    else:
        assert entropy < -ACT_DIM - 3
        assert float(new.log_alpha) > float(state.log_alpha)
    # Adam's first step moves log_alpha by ~lr in the direction of -grad.
    step = abs(float(new.log_alpha - state.log_alpha))
    np.testing.assert_allclose(step, SMALL_SAC.alpha_lr, rtol=1e-2)


# --------------------------------------------------------------------------------------------
# vmap over seeds
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
def test_vmap_over_seeds(algo: str) -> None:
    agent, _, update, _ = _agent(algo)
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    states = jax.jit(jax.vmap(agent.init))(keys)
    v_update = jax.jit(jax.vmap(agent.update, in_axes=(0, None, None, 0)))
    actor_kernel = states.actor_params["params"]["mlp"]["hidden_0"]["kernel"]
    critic_kernel = states.critic_params["params"]["critics"]["mlp"]["hidden_0"]["kernel"]
    for kernel in (actor_kernel, critic_kernel):
        assert kernel.shape[0] == 3
        assert not np.allclose(kernel[0], kernel[1]) and not np.allclose(kernel[1], kernel[2])
    single = jax.tree.map(lambda x: x[0], states)
    batch = _batch(1)
    for t in range(2):  # covers both branches of the TD3 delay
        ukeys = jax.random.split(jax.random.PRNGKey(10 + t), 3)
        states, info = v_update(states, batch, jnp.ones(B), ukeys)
        assert info["td_error"].shape == (3, B) and info["critic_loss"].shape == (3,)
        assert bool(jnp.all(jnp.isfinite(info["td_error"])))
        td = np.asarray(info["td_error"])
        assert not np.allclose(td[0], td[1]) and not np.allclose(td[1], td[2])
        # Seed 0 under vmap equals the un-vmapped update (lax.cond -> select is correct).
        single, single_info = update(single, batch, jnp.ones(B), ukeys[0])
        _assert_tree_close(jax.tree.map(lambda x: x[0], states), single, rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(td[0], single_info["td_error"], rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(states.step, [2, 2, 2])


# --------------------------------------------------------------------------------------------
# Learning sanity check
# --------------------------------------------------------------------------------------------

BANDIT_OBS, BANDIT_ACT, BANDIT_N = 4, 2, 8192


def _bandit_reward(obs: jax.Array, action: jax.Array) -> jax.Array:
    return -jnp.sum(jnp.square(action - 0.8 * obs[..., :BANDIT_ACT]), axis=-1)


@pytest.mark.parametrize("algo", ALGOS)
def test_learns_contextual_bandit(algo: str) -> None:
    """Offline contextual bandit: obs ~ U[-1,1]^4, reward = -||a - 0.8 obs[:2]||^2, terminal=1.

    Reference values of the mean reward: uniform random actions -1.09 (2/3 + 2*0.64/3); the best
    observation-independent action (a = 0) -0.43. The threshold -0.06 is 7x better than any
    policy that ignores the observation, so it requires the critic to fit Q(s, a) and the actor
    to climb it (a wrong-sign actor loss, a frozen actor or a critic fed the wrong observation
    all fail). Working agents reach about -0.01 (TD3) and -0.025 (SAC; its actor is trained for
    a stochastic policy) after 2000 updates, across 6 training seeds and 2 data seeds.
    """
    if algo == "td3":
        agent = make_td3(BANDIT_OBS, BANDIT_ACT, TD3Config(hidden_sizes=(64, 64)))
    else:
        agent = make_sac(BANDIT_OBS, BANDIT_ACT, SACConfig(hidden_sizes=(64, 64)))
    rng = np.random.default_rng(42)

    def uniform(*shape: int) -> jax.Array:
        return jnp.asarray(rng.uniform(-1.0, 1.0, size=shape), jnp.float32)

    obs, action = uniform(BANDIT_N, BANDIT_OBS), uniform(BANDIT_N, BANDIT_ACT)
    data = Transition(
        obs=obs,
        action=action,
        reward=_bandit_reward(obs, action),
        next_obs=uniform(BANDIT_N, BANDIT_OBS),
        terminal=jnp.ones((BANDIT_N,), jnp.float32),
    )

    @jax.jit
    def train(key: jax.Array):
        k_init, k_loop = jax.random.split(key)

        def body(state, k):
            k_idx, k_upd = jax.random.split(k)
            idx = jax.random.randint(k_idx, (128,), 0, BANDIT_N)
            batch = jax.tree.map(lambda x: x[idx], data)
            state, info = agent.update(state, batch, jnp.ones((128,)), k_upd)
            return state, info["critic_loss"]

        return jax.lax.scan(body, agent.init(k_init), jax.random.split(k_loop, 2000))

    state, losses = train(jax.random.PRNGKey(0))
    eval_obs = uniform(4096, BANDIT_OBS)
    greedy = agent.act(state, eval_obs, jax.random.PRNGKey(1), True)
    mean_reward = float(jnp.mean(_bandit_reward(eval_obs, greedy)))
    assert bool(jnp.all(jnp.isfinite(losses)))
    assert float(jnp.mean(losses[-100:])) < float(jnp.mean(losses[:100]))
    assert mean_reward > -0.06, mean_reward
