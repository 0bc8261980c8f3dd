"""Behaviour of the storage and of the uniform / PER / CUER / CER samplers."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cuer_jax import replay
from cuer_jax.replay import stats as slot_stats
from cuer_jax.replay import storage, sumtree
from cuer_jax.replay.samplers import per as per_module

# --- storage ------------------------------------------------------------------------------


@pytest.mark.parametrize("capacity,num", [(10, 3), (7, 7), (5, 1), (6, 4)])
def test_storage_wraps_and_returns_slots(capacity: int, num: int) -> None:
    example = {"obs": jnp.zeros(2), "reward": jnp.zeros(())}
    buf = storage.init(example, capacity)
    add = jax.jit(storage.add)
    written = {}
    next_id = 0
    for _ in range(9):
        ids = np.arange(next_id, next_id + num, dtype=np.float32)
        batch = {"obs": jnp.stack([ids, -ids], 1), "reward": jnp.asarray(ids)}
        expected = (next_id + np.arange(num)) % capacity
        buf, slots = add(buf, batch)
        np.testing.assert_array_equal(slots, expected)
        for slot, i in zip(expected, ids, strict=True):
            written[int(slot)] = i
        next_id += num
    assert int(buf.size) == min(next_id, capacity)
    assert int(buf.cursor) == next_id % capacity
    got = storage.gather(buf, jnp.asarray(sorted(written)))
    np.testing.assert_array_equal(got["reward"], [written[s] for s in sorted(written)])
    np.testing.assert_array_equal(got["obs"][:, 1], -got["obs"][:, 0])


def test_gather_pending_equals_gather_after_add() -> None:
    example = {"obs": jnp.zeros(2), "done": jnp.zeros((), jnp.bool_)}
    buf = storage.init(example, 7)
    rng = np.random.default_rng(0)
    for t in range(6):  # wraps: 3 per add into 7 slots
        new = {"obs": jnp.asarray(rng.normal(size=(3, 2)), jnp.float32),
               "done": jnp.asarray(rng.random(3) < 0.5)}
        indices = jnp.asarray(rng.integers(0, 7, 16), jnp.int32)
        slots = storage.next_slots(buf, 3)
        before = jax.jit(storage.gather_pending)(buf, indices, new)
        buf, written = storage.add(buf, new)
        np.testing.assert_array_equal(written, slots)
        after = storage.gather(buf, indices)
        for key in example:
            np.testing.assert_array_equal(before[key], after[key], err_msg=f"{key} at {t}")


def test_storage_refuses_impossible_sizes() -> None:
    with pytest.raises(ValueError, match="capacity must be >= 1"):
        storage.init({"x": jnp.zeros(())}, 0)
    buf = storage.init({"x": jnp.zeros(())}, 4)
    with pytest.raises(ValueError, match="cannot add 5 transitions at once"):
        storage.add(buf, {"x": jnp.zeros(5)})


# --- construction errors -------------------------------------------------------------------


@pytest.mark.parametrize("make", [replay.uniform, replay.per, replay.cuer])
def test_impossible_sizes_are_refused(make) -> None:
    with pytest.raises(replay.ReplayConfigError, match="capacity must be an integer >= 1"):
        make(0, 1)
    with pytest.raises(replay.ReplayConfigError, match="lower batch_size or raise capacity"):
        make(100, 256)


def test_cuer_int32_overflow_is_refused_with_the_fix() -> None:
    with pytest.raises(replay.ReplayConfigError, match=r"overflow.*lower initial_quota"):
        replay.cuer(2**23, 256)  # 2^23 * 256 = 2^31
    replay.cuer(2**23 - 1, 256)  # just fits
    with pytest.raises(replay.ReplayConfigError, match="initial_quota must be an integer >= 1"):
        replay.cuer(10, 2, initial_quota=0)


def test_per_and_cer_settings_are_checked() -> None:
    with pytest.raises(replay.ReplayConfigError, match="eps must be > 0"):
        replay.per(10, 2, eps=0.0)
    with pytest.raises(replay.ReplayConfigError, match="beta_start"):
        replay.per(10, 2, beta_start=1.5)
    with pytest.raises(replay.ReplayConfigError, match="num_recent"):
        replay.cer(replay.uniform(10, 2), num_recent=3)


def test_tree_kernel_is_checked() -> None:
    for make in (replay.per, replay.cuer):
        with pytest.raises(replay.ReplayConfigError, match="tree_kernel must be one of"):
            make(10, 2, tree_kernel="triton")


@pytest.mark.parametrize("name", ["per", "cuer"])
def test_tree_kernels_draw_the_same_batches(name: str) -> None:
    """Every ``tree_kernel`` is the same sampler: 20 add/sample/update rounds (duplicates
    included) give the same batches and trees. The Pallas kernels run interpreted here;
    PER's float priorities may differ by one rounding step, so it compares within 1e-6."""
    make = {"per": replay.per, "cuer": replay.cuer}[name]
    kernels = ("jax", "native", "pallas")
    samplers = {k: make(256, 32, arity=8, tree_kernel=k) for k in kernels}

    def round_(sampler, state, key, t):
        state = sampler.on_add(state, (t * 8 + jnp.arange(8, dtype=jnp.int32)) % 256)
        batch = sampler.sample(state, key)
        td = jnp.sin(batch.indices.astype(jnp.float32))  # a function of the batch
        return sampler.on_sampled(state, batch.indices, td), batch.indices

    steps = {k: jax.jit(lambda st, key, t, s=s: round_(s, st, key, t)) for k, s in
             samplers.items()}
    states = {k: s.init() for k, s in samplers.items()}
    key = jax.random.PRNGKey(3)
    for t in range(20):
        key, sub = jax.random.split(key)
        drawn = {}
        for k in kernels:
            states[k], drawn[k] = steps[k](states[k], sub, jnp.int32(t))
        for k in kernels[1:]:
            if name == "cuer":
                np.testing.assert_array_equal(drawn[k], drawn["jax"], err_msg=k)
            else:  # a rounding step at an interval edge may move a draw; nearly never
                assert np.mean(np.asarray(drawn[k]) == np.asarray(drawn["jax"])) >= 0.95, k
    for k in kernels[1:]:
        for a, b in zip(states[k].tree.levels, states["jax"].tree.levels, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-6, err_msg=k)


def test_cuer_default_quota_is_bg_over_e() -> None:
    assert replay.default_quota(256) == 256  # the paper: one env, one update per step
    assert replay.default_quota(256, grad_steps=8, num_envs=16) == 128
    assert replay.default_quota(256, grad_steps=1, num_envs=3) == 86  # rounded up


# --- a synthetic stream (sampling does not depend on the data) ------------------------------


def run_stream(sampler: replay.Sampler, warmup_iters: int, iters: int, num_envs: int,
               grad_steps: int, key: jax.Array, td_fn=None):
    """Warm-up adds, then iterations of (add E, G x (sample, on_sampled)). Returns final state."""
    capacity = sampler.capacity

    def add(state, t):
        slots = (t * num_envs + jnp.arange(num_envs, dtype=jnp.int32)) % capacity
        return sampler.on_add(state, slots)

    def iteration(carry, t):
        state, key = carry
        state = add(state, t)
        for _ in range(grad_steps):
            key, sub = jax.random.split(key)
            batch = sampler.sample(state, sub)
            td = jnp.ones(sampler.batch_size) if td_fn is None else td_fn(batch.indices)
            state = sampler.on_sampled(state, batch.indices, td)
        return (state, key), None

    @jax.jit
    def go(key):
        state = jax.lax.fori_loop(0, warmup_iters, lambda t, s: add(s, t), sampler.init())
        (state, _), _ = jax.lax.scan(iteration, (state, key),
                                     jnp.arange(warmup_iters, warmup_iters + iters))
        return state

    return go(key)


@pytest.mark.parametrize("num_envs,grad_steps,batch,warmup", [(1, 1, 64, 600), (4, 2, 32, 200)])
def test_cuer_fairness_and_sample_age(num_envs: int, grad_steps: int, batch: int,
                                      warmup: int) -> None:
    # The capacity must be well above the quota's lifetime (~ age * ln K) for counts to be fair.
    capacity, iters = 8192, 12_000 // num_envs
    key = jax.random.PRNGKey(0)
    cuer = replay.cuer(capacity, batch, grad_steps=grad_steps, num_envs=num_envs)
    uni = replay.uniform(capacity, batch)
    # Mean age over the second half of the run (steady state).
    cuer_mid = run_stream(cuer, warmup, iters // 2, num_envs, grad_steps, key)
    cuer_state = replay.reset_window(cuer_mid)
    cuer_state = _continue(cuer, cuer_state, warmup + iters // 2, iters // 2, num_envs,
                           grad_steps, key)
    uni_state = run_stream(uni, warmup, iters, num_envs, grad_steps, key)
    d_cuer = jax.tree.map(float, cuer.diagnostics(cuer_state))
    d_uni = jax.tree.map(float, uni.diagnostics(uni_state))
    assert d_cuer["lifetime_count"] > 1000 and d_uni["lifetime_count"] > 1000
    assert d_cuer["lifetime_cv"] < 0.05
    assert d_cuer["lifetime_cv"] < 0.25 * d_uni["lifetime_cv"]
    assert d_cuer["lifetime_gini"] < 0.25 * d_uni["lifetime_gini"]
    # Little's law: the mean age in iterations is total / (B * G); we log it in transitions.
    total = d_cuer["tree_total"]
    expected_age = total / (batch * grad_steps) * num_envs
    assert d_cuer["expected_sample_age"] == pytest.approx(expected_age)
    assert abs(d_cuer["mean_sample_age"] - expected_age) <= 0.10 * expected_age
    # And it sits near the warm-up size, whatever the capacity: a recency kernel.
    assert abs(expected_age - warmup * num_envs) <= 0.10 * warmup * num_envs


def _continue(sampler, state, start, iters, num_envs, grad_steps, key):
    capacity = sampler.capacity

    def iteration(carry, t):
        state, key = carry
        slots = (t * num_envs + jnp.arange(num_envs, dtype=jnp.int32)) % capacity
        state = sampler.on_add(state, slots)
        for _ in range(grad_steps):
            key, sub = jax.random.split(key)
            batch = sampler.sample(state, sub)
            state = sampler.on_sampled(state, batch.indices, jnp.ones(sampler.batch_size))
        return (state, key), None

    (state, _), _ = jax.jit(lambda s, k: jax.lax.scan(iteration, (s, k),
                                                       jnp.arange(start, start + iters)))(
        state, jax.random.fold_in(key, 1))
    return state


def test_cuer_quota_conservation_with_evictions() -> None:
    capacity, batch = 50, 8  # small: transitions are overwritten with quota left
    cuer = replay.cuer(capacity, batch, initial_quota=5)
    state = run_stream(cuer, 10, 300, 3, 1, jax.random.PRNGKey(1))
    added = 5 * (10 + 300) * 3
    assert int(state.quota_added) == added
    assert int(state.quota_evicted) > 0
    total = int(sumtree.total(state.tree))
    assert total == added - int(state.quota_consumed) - int(state.quota_evicted)
    leaves = np.asarray(sumtree.leaves(state.tree, capacity))
    assert total == leaves.sum() and (leaves >= 0).all() and (leaves <= 5).all()


def test_cuer_duplicates_lose_their_multiplicity_and_clamp() -> None:
    cuer = replay.cuer(8, 4, initial_quota=2)
    state = cuer.on_add(cuer.init(), jnp.arange(4, dtype=jnp.int32))
    state = cuer.on_sampled(state, jnp.array([1, 1, 2, 2], jnp.int32), jnp.zeros(4))
    np.testing.assert_array_equal(sumtree.leaves(state.tree, 8)[:4], [2, 0, 0, 2])
    state = cuer.on_sampled(state, jnp.array([1, 3, 3, 3], jnp.int32), jnp.zeros(4))
    np.testing.assert_array_equal(sumtree.leaves(state.tree, 8)[:4], [2, 0, 0, 0])
    assert int(state.quota_consumed) == 2 + 2 + 2  # the clamp removed what was there, no more
    np.testing.assert_array_equal(state.stats.use_count[:4], [0, 3, 2, 3])


def test_cuer_uniform_fallback_when_total_is_zero() -> None:
    cuer = replay.cuer(16, 4, initial_quota=1)
    state = cuer.on_add(cuer.init(), jnp.arange(6, dtype=jnp.int32))
    state = cuer.on_sampled(state, jnp.arange(6, dtype=jnp.int32)[:4], jnp.zeros(4))
    state = cuer.on_sampled(state, jnp.array([4, 5, 4, 5], jnp.int32), jnp.zeros(4))
    assert int(sumtree.total(state.tree)) == 0
    sample = jax.jit(cuer.sample)
    seen = set()
    for i in range(50):
        seen |= set(np.asarray(sample(state, jax.random.PRNGKey(i)).indices).tolist())
    assert seen == set(range(6))  # uniform over the filled slots, never an empty one
    state = cuer.on_sampled(state, jnp.array([0, 1, 2, 3], jnp.int32), jnp.zeros(4))
    assert int(state.fallback_batches) == 1
    assert int(sumtree.total(state.tree)) == 0  # clamped, not negative


def test_cuer_draws_only_slots_with_quota() -> None:
    cuer = replay.cuer(32, 16, initial_quota=3)
    state = cuer.on_add(cuer.init(), jnp.arange(20, dtype=jnp.int32))
    state = cuer.on_sampled(state, jnp.repeat(jnp.arange(5, dtype=jnp.int32), 3)[:16],
                            jnp.zeros(16))
    quota = np.asarray(sumtree.leaves(state.tree, 32))
    for i in range(20):
        idx = np.asarray(cuer.sample(state, jax.random.PRNGKey(i)).indices)
        assert (quota[idx] > 0).all()


# --- PER -------------------------------------------------------------------------------------


def test_per_priorities_weights_and_running_max() -> None:
    per = replay.per(64, 8, alpha=0.6, eps=0.01, beta_start=0.4, beta_steps=10)
    state = per.on_add(per.init(), jnp.arange(10, dtype=jnp.int32))
    np.testing.assert_allclose(sumtree.leaves(state.tree, 64)[:10], 1.0)  # initial max is 1
    td = jnp.array([0.0, 5.0, 0.5, 0.0, 0.0, 0.0, 0.0, 100.0])
    idx = jnp.arange(8, dtype=jnp.int32)
    state = per.on_sampled(state, idx, td)
    expected = (np.abs(np.asarray(td)) + 0.01) ** 0.6
    np.testing.assert_allclose(sumtree.leaves(state.tree, 64)[:8], expected, rtol=1e-6)
    assert float(state.max_priority) == pytest.approx(expected.max(), rel=1e-6)
    # New transitions get the running max.
    state = per.on_add(state, jnp.array([20, 21], jnp.int32))
    np.testing.assert_allclose(sumtree.get(state.tree, jnp.array([20, 21])), expected.max(),
                               rtol=1e-6)
    # Importance weights: finite, <= 1, max exactly 1, and ordered opposite to probability.
    for i in range(20):
        batch = per.sample(state, jax.random.PRNGKey(i))
        w = np.asarray(batch.weights)
        assert np.isfinite(w).all() and (w <= 1.0).all() and w.max() == 1.0
        p = np.asarray(sumtree.get(state.tree, batch.indices))
        order = np.argsort(p)
        assert (np.diff(w[order]) <= 1e-6).all()


def test_per_beta_schedule_endpoints() -> None:
    assert float(per_module.beta_at(jnp.array(0), 0.4, 100)) == pytest.approx(0.4)
    assert float(per_module.beta_at(jnp.array(50), 0.4, 100)) == pytest.approx(0.7)
    assert float(per_module.beta_at(jnp.array(100), 0.4, 100)) == pytest.approx(1.0)
    assert float(per_module.beta_at(jnp.array(10_000), 0.4, 100)) == pytest.approx(1.0)
    per = replay.per(16, 4, beta_steps=3)
    state = per.on_add(per.init(), jnp.arange(8, dtype=jnp.int32))
    for _ in range(5):
        state = per.on_sampled(state, jnp.arange(4, dtype=jnp.int32), jnp.ones(4))
    assert float(per.diagnostics(state)["beta"]) == 1.0


def test_per_weights_correct_the_bias() -> None:
    """sum_i w_i f(i) over PER draws estimates the uniform mean of f (beta = 1)."""
    rng = np.random.default_rng(0)
    n = 200
    per = replay.per(n, 100, alpha=1.0, eps=1e-6, beta_start=1.0)
    state = per.on_add(per.init(), jnp.arange(n, dtype=jnp.int32))
    td = jnp.asarray(rng.uniform(0.1, 10.0, n).astype(np.float32))
    for start in (0, 100):
        idx = jnp.arange(100) + start
        state = per.on_sampled(state, idx.astype(jnp.int32), td[idx])
    f = jnp.asarray(rng.normal(size=n).astype(np.float32))
    keys = jax.random.split(jax.random.PRNGKey(0), 400)
    batches = jax.vmap(lambda k: per.sample(state, k))(keys)
    w = batches.weights
    # Unnormalised weights 1 / (N P(i)) recover the uniform mean; normalisation is a constant.
    p = sumtree.get(state.tree, batches.indices) / sumtree.total(state.tree)
    estimate = float(jnp.mean(f[batches.indices] / (n * p)))
    assert estimate == pytest.approx(float(f.mean()), abs=0.05)
    assert float(w.max()) == 1.0


def test_per_rejects_nan_eagerly_and_records_it_under_jit() -> None:
    per = replay.per(16, 4)
    state = per.on_add(per.init(), jnp.arange(8, dtype=jnp.int32))
    bad = jnp.array([1.0, jnp.nan, 2.0, jnp.inf])
    with pytest.raises(replay.NonFinitePriorityError, match="NaN/inf"):
        per.on_sampled(state, jnp.arange(4, dtype=jnp.int32), bad)
    before = np.asarray(sumtree.leaves(state.tree))
    state = jax.jit(per.on_sampled)(state, jnp.arange(4, dtype=jnp.int32), bad)
    after = np.asarray(sumtree.leaves(state.tree))
    assert np.isfinite(after).all() and np.isfinite(float(sumtree.total(state.tree)))
    np.testing.assert_array_equal(after[[1, 3]], before[[1, 3]])  # kept their old priority
    diag = per.diagnostics(state)
    assert int(diag["nonfinite_priorities"]) == 2
    with pytest.raises(replay.NonFinitePriorityError, match="2 NaN/inf TD errors at step 7"):
        replay.raise_if_unhealthy(diag, where=" at step 7")
    replay.raise_if_unhealthy(per.diagnostics(per.init()))  # healthy: no error


# --- CER -------------------------------------------------------------------------------------


@pytest.mark.parametrize("make", [replay.uniform, replay.per, replay.cuer])
def test_cer_puts_the_newest_transitions_in_every_batch(make) -> None:
    sampler = replay.cer(make(20, 8), num_recent=2)
    assert sampler.name.endswith("+cer")
    state = sampler.init()
    for t in range(7):  # 21 adds of 3: wraps around
        slots = (t * 3 + jnp.arange(3, dtype=jnp.int32)) % 20
        state = sampler.on_add(state, slots)
        batch = sampler.sample(state, jax.random.PRNGKey(t))
        newest = [int(slots[2]), int(slots[1])]
        assert np.asarray(batch.indices[-2:]).tolist() == newest
        assert np.asarray(batch.weights[-2:]).tolist() == [1.0, 1.0]
        state = sampler.on_sampled(state, batch.indices, jnp.ones(8))
    # The newest slot was written in the last round: its uses are its occurrences in that
    # batch, CER's forced one included (the inner draw may pick it too).
    used = int((np.asarray(batch.indices) == int(slots[2])).sum())
    assert used >= 1 and int(state.stats.use_count[int(slots[2])]) == used


# --- diagnostics and tracing --------------------------------------------------------------


def test_lifetime_moments_match_numpy() -> None:
    rng = np.random.default_rng(0)
    counts = rng.poisson(7.0, 5000)
    hist = np.bincount(counts, minlength=64)
    n, cv, gini = slot_stats.lifetime_moments(jnp.asarray(hist))
    ref_gini = np.abs(counts[:, None] - counts[None, :]).sum() / (2 * len(counts) ** 2
                                                                 * counts.mean())
    assert int(n) == 5000
    assert float(cv) == pytest.approx(counts.std() / counts.mean(), rel=1e-4)
    assert float(gini) == pytest.approx(ref_gini, rel=1e-4)


def test_use_counts_and_insert_steps() -> None:
    sampler = replay.uniform(4, 3)
    state = sampler.on_add(sampler.init(), jnp.array([0, 1, 2], jnp.int32))
    state = sampler.on_sampled(state, jnp.array([0, 0, 2], jnp.int32), jnp.zeros(3))
    np.testing.assert_array_equal(state.stats.use_count, [2, 0, 1, 0])
    np.testing.assert_array_equal(state.stats.insert_step, [0, 1, 2, -1])
    state = sampler.on_add(state, jnp.array([3, 0], jnp.int32))  # slot 0 overwritten: closes 2
    np.testing.assert_array_equal(state.stats.insert_step, [4, 1, 2, 3])
    assert int(state.stats.lifetime_hist[2]) == 1 and int(state.stats.lifetime_hist.sum()) == 1
    assert float(sampler.diagnostics(state)["mean_sample_age"]) == pytest.approx(
        np.mean([2, 2, 0]))  # ages at sampling time: clock 3, inserted at 0, 0, 2


@pytest.mark.parametrize("name", ["uniform", "per", "cuer", "cuer+cer"])
def test_no_retracing_and_vmapped_seeds_differ(name: str) -> None:
    makers = {"uniform": replay.uniform, "per": replay.per, "cuer": replay.cuer,
              "cuer+cer": lambda c, b: replay.cer(replay.cuer(c, b))}
    sampler = makers[name](256, 16)
    seeds = 3

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(state, keys, t):
        slots = (t * 4 + jnp.arange(4, dtype=jnp.int32)) % 256
        state = jax.vmap(sampler.on_add, in_axes=(0, None))(state, slots)
        batch = jax.vmap(sampler.sample)(state, keys)
        state = jax.vmap(sampler.on_sampled)(state, batch.indices,
                                             batch.indices.astype(jnp.float32))
        return state, batch.indices

    chex.clear_trace_counter()
    state = jax.vmap(lambda _: sampler.init())(jnp.arange(seeds))
    key = jax.random.PRNGKey(0)
    all_idx = []
    for t in range(30):
        key, sub = jax.random.split(key)
        state, idx = step(state, jax.random.split(sub, seeds), jnp.int32(t))
        all_idx.append(np.asarray(idx))
    all_idx = np.stack(all_idx)  # [T, seeds, B]
    assert not np.array_equal(all_idx[:, 0], all_idx[:, 1])
    # Same keys, same draws: reproducible.
    state2 = jax.vmap(lambda _: sampler.init())(jnp.arange(seeds))
    key = jax.random.PRNGKey(0)
    for t in range(30):
        key, sub = jax.random.split(key)
        state2, idx = step(state2, jax.random.split(sub, seeds), jnp.int32(t))
        np.testing.assert_array_equal(idx, all_idx[t])


def run_plan(sampler: replay.Sampler, state, keys, td_error):
    """The G steps of an iteration as the trainer runs them, through the sampler's plan:
    TD errors ``td_error`` [G, B] given in place of the agent's. Returns (state, batches)."""
    plan = replay.step_plan(sampler)
    held, carry, inputs = plan.begin(state, keys)
    batches, records = [], []
    for t in range(keys.shape[0]):
        step_input = jax.tree.map(lambda x, t=t: x[t], inputs)
        batch = plan.draw(carry, step_input)
        carry, record = plan.feed(carry, step_input, batch, td_error[t])
        batches.append(batch)
        records.append(record)
    stack = lambda xs: jax.tree.map(lambda *x: jnp.stack(x), *xs)  # noqa: E731
    return plan.end(held, carry, stack(records)), stack(batches)


@pytest.mark.parametrize("name", ["uniform", "cuer", "cuer_stratified", "cuer_pallas",
                                  "uniform+cer", "cuer+cer"])
def test_step_plan_equals_sample_then_on_sampled(name: str) -> None:
    """The sampler's plan (uniform and CUER: the G batches drawn before the updates, on a
    GPU one kernel) gives the batches and state of G calls of ``sample`` then ``on_sampled``
    with the same keys: while filling, once full (overwrites), and after the quota total ran
    dry (CUER's uniform fallback; the Pallas draw kernel interpreted)."""
    base, _, extra = name.partition("+")
    kernel = "pallas" if base == "cuer_pallas" else "auto"
    sampler = (replay.uniform(64, 8) if base == "uniform" else
               replay.cuer(64, 8, initial_quota=3, stratified=base == "cuer_stratified",
                           tree_kernel=kernel))
    if extra:
        sampler = replay.cer(sampler, 2)

    sample, on_sampled = jax.jit(sampler.sample), jax.jit(sampler.on_sampled)

    def one_by_one(state, keys):
        batches = []
        for key in keys:
            batch = sample(state, key)
            state = on_sampled(state, batch.indices, jnp.ones(8))
            batches.append(batch)
        return state, jax.tree.map(lambda *x: jnp.stack(x), *batches)

    ahead = jax.jit(lambda state, keys: run_plan(sampler, state, keys,
                                                 jnp.ones((keys.shape[0], 8))))
    state = sampler.init()
    on_add = jax.jit(sampler.on_add)
    for t in range(8):  # 8 x 16 adds: fills, then overwrites the 64 slots
        state = on_add(state, (t * 16 + jnp.arange(16, dtype=jnp.int32)) % 64)
        keys = jax.random.split(jax.random.PRNGKey(t), 5 if t % 2 else 16)
        a_state, a = one_by_one(state, keys)
        b_state, b = ahead(state, keys)
        np.testing.assert_array_equal(a.indices, b.indices, err_msg=f"round {t}")
        np.testing.assert_array_equal(a.weights, b.weights)
        for path, x in jax.tree_util.tree_flatten_with_path(a_state)[0]:
            y = dict(jax.tree_util.tree_flatten_with_path(b_state)[0])[path]
            if jnp.issubdtype(x.dtype, jnp.floating):  # the age window's sum of batch means
                np.testing.assert_allclose(x, y, rtol=1e-6, err_msg=str(path))
            else:
                np.testing.assert_array_equal(x, y, err_msg=str(path))
        state = b_state
    if base.startswith("cuer"):  # 16 draws of 8 per 16 x 3 quota added: it ran dry
        assert int(state.fallback_batches) > 0


@pytest.mark.parametrize("name", ["plain", "stratified", "pallas", "pallas_big"])
def test_cuer_iteration_update_every_draws_from_the_start_then_consumes(monkeypatch,
                                                                         name: str) -> None:
    """``update_every="iteration"`` (its plan): batch t is ``sample(state, keys[t])`` of the
    iteration's starting state for every t; then each slot loses its count over all G
    batches, clamped at 0 (the quota removed, the use counts and the fallback counter
    follow); with G = 1 it is the batch rule exactly. Pallas interpreted; "pallas_big": the
    consume has more entries than the Pallas update takes, so it goes through XLA's
    scatter."""
    if name == "pallas_big":
        monkeypatch.setattr(sumtree, "PALLAS_MAX_UPDATE", 16)
    kernel = "pallas" if name.startswith("pallas") else "auto"
    make = lambda update: replay.cuer(64, 8, initial_quota=3, stratified=name == "stratified",
                                      tree_kernel=kernel, update_every=update)
    sampler, per_batch = make("iteration"), make("batch")
    ahead = jax.jit(lambda state, keys: run_plan(sampler, state, keys,
                                                 jnp.zeros((keys.shape[0], 8))))
    sample = jax.jit(sampler.sample)
    on_add = jax.jit(sampler.on_add)
    state = sampler.init()
    for t in range(8):
        state = on_add(state, (t * 16 + jnp.arange(16, dtype=jnp.int32)) % 64)
        g = 1 if t == 0 else 10
        keys = jax.random.split(jax.random.PRNGKey(t), g)
        new_state, batches = ahead(state, keys)
        assert batches.indices.shape == (g, 8)
        for i in range(g):
            np.testing.assert_array_equal(batches.indices[i], sample(state, keys[i]).indices)
        np.testing.assert_array_equal(batches.weights, np.ones((g, 8)))
        before = np.asarray(sumtree.leaves(state.tree, 64))
        counts = np.bincount(np.asarray(batches.indices).reshape(-1), minlength=64)
        after = np.asarray(sumtree.leaves(new_state.tree, 64))
        dry = before.sum() == 0
        np.testing.assert_array_equal(after, before if dry else np.maximum(before - counts, 0))
        assert int(sumtree.total(new_state.tree)) == after.sum()
        assert int(new_state.quota_consumed - state.quota_consumed) == before.sum() - after.sum()
        assert int(new_state.fallback_batches - state.fallback_batches) == (g if dry else 0)
        np.testing.assert_array_equal(new_state.stats.use_count - state.stats.use_count, counts)
        if g == 1:  # one batch per iteration: the two rules are one
            b_state, b = run_plan(per_batch, state, keys, jnp.zeros((1, 8)))
            np.testing.assert_array_equal(b.indices, batches.indices)
            chex.assert_trees_all_close(b_state, new_state)
        state = new_state
    # Every quota used up: the batches are uniform over the filled slots, the tree unchanged.
    drain = jnp.repeat(jnp.arange(64, dtype=jnp.int32), 3)
    state = jax.jit(sampler.on_sampled)(state, drain, jnp.zeros(drain.shape))
    assert int(sumtree.total(state.tree)) == 0
    dry, batches = ahead(state, jax.random.split(jax.random.PRNGKey(9), 10))
    assert int(dry.fallback_batches - state.fallback_batches) == 10
    assert int(sumtree.total(dry.tree)) == 0 and len(np.unique(batches.indices)) > 32


def test_cuer_iteration_update_every_keeps_the_sample_age_and_fairness() -> None:
    """Over a long stream the iteration rule gives CUER's law: the same mean sample age
    (Little's law: total / (B G) iterations) and fair lifetime counts, like the batch rule."""
    capacity, batch, envs, g, warmup, iters = 8192, 32, 4, 8, 200, 2500
    diags = {}
    for update in ("batch", "iteration"):
        cuer = replay.cuer(capacity, batch, grad_steps=g, num_envs=envs, update_every=update)

        def add(state, t, cuer=cuer):
            return cuer.on_add(state, (t * envs + jnp.arange(envs, dtype=jnp.int32)) % capacity)

        def iteration(state, t, cuer=cuer, add=add):
            state = add(state, t)
            state, _ = run_plan(cuer, state, jax.random.split(jax.random.PRNGKey(t), g),
                                jnp.zeros((g, batch)))
            return jax.lax.cond(t == warmup + iters // 2, replay.reset_window, lambda s: s,
                                state), None

        @jax.jit
        def go(add=add, iteration=iteration, cuer=cuer):
            state = jax.lax.fori_loop(0, warmup, lambda t, s: add(s, t), cuer.init())
            return jax.lax.scan(iteration, state, jnp.arange(warmup, warmup + iters))[0]

        diags[update] = jax.tree.map(float, cuer.diagnostics(go()))
    for update, d in diags.items():
        assert d["lifetime_count"] > 1000, update
        assert d["lifetime_cv"] < 0.05, (update, d["lifetime_cv"])
        expected = d["expected_sample_age"]
        assert abs(d["mean_sample_age"] - expected) <= 0.10 * expected, (update, d)
    a, b = diags["batch"]["mean_sample_age"], diags["iteration"]["mean_sample_age"]
    assert abs(a - b) <= 0.05 * a, (a, b)


@pytest.mark.parametrize("name", ["stratified", "plain", "pallas"])
def test_per_iteration_update_draws_from_the_start_then_writes_in_step_order(name: str
                                                                             ) -> None:
    """PER's ``update_every="iteration"``: batch t is ``sample(state, keys[t])`` of the
    iteration's starting tree with beta at ``num_batches + t``; the write after the updates leaves
    the tree as G ``on_sampled`` calls in step order would (a slot's last step wins, the
    largest duplicate within it, NaN entries keep the leaf), with the same running max, NaN
    count and use counts; with G = 1 the whole state equals the batch rule's."""
    kernel = "pallas" if name == "pallas" else "auto"
    make = lambda update: replay.per(64, 8, stratified=name != "plain", tree_kernel=kernel,
                                     beta_steps=50, update_every=update)
    sampler, per_batch = make("iteration"), make("batch")
    with pytest.raises(replay.ReplayConfigError, match="update_every='batch'"):
        replay.cer(sampler, 2)
    plan = replay.step_plan(sampler)
    # The plan's two halves: the draws before the updates, the write after them.
    ahead = jax.jit(lambda state, keys: (lambda held, _, b: (held, b))(*plan.begin(state, keys)))
    record = jax.jit(lambda state, idx, td: plan.end(state, None, (idx, td)))
    sample, on_sampled = jax.jit(per_batch.sample), jax.jit(per_batch.on_sampled)
    state = jax.jit(sampler.on_add)(sampler.init(), jnp.arange(40, dtype=jnp.int32))
    rng = np.random.default_rng(0)
    for t, g in enumerate([1, 5, 7]):
        keys = jax.random.split(jax.random.PRNGKey(t), g)
        drawn_state, batches = ahead(state, keys)
        td = rng.normal(size=(g, 8)).astype(np.float32) * 3
        td[0, 1] = np.nan
        new = record(drawn_state, batches.indices, jnp.asarray(td))
        # The batch rule, step by step, from the same start (each draw from the start tree).
        ref = state
        for i in range(g):
            b = sample(state._replace(num_batches=state.num_batches + i), keys[i])
            np.testing.assert_array_equal(batches.indices[i], b.indices)
            np.testing.assert_allclose(batches.weights[i], b.weights, rtol=1e-6)
            ref = on_sampled(ref, b.indices, jnp.asarray(td[i]))
        np.testing.assert_allclose(sumtree.leaves(new.tree), sumtree.leaves(ref.tree),
                                   rtol=1e-6)
        assert float(sumtree.total(new.tree)) == pytest.approx(
            float(sumtree.leaves(new.tree).sum()), rel=1e-5)
        for field in ("max_priority", "num_batches", "nonfinite"):
            np.testing.assert_allclose(getattr(new, field), getattr(ref, field), rtol=1e-6)
        np.testing.assert_array_equal(new.stats.use_count, ref.stats.use_count)
        if g == 1:
            chex.assert_trees_all_close(new, ref, rtol=1e-6)
        state = new
    assert int(state.nonfinite) == 3
    # Duplicates across and within steps, NaN entries after a finite one and alone.
    idx = jnp.asarray([[3, 3, 5, 6, 7, 8, 9, 10], [3, 5, 11, 12, 13, 14, 15, 16],
                       [5, 9, 9, 2, 2, 2, 1, 0]], jnp.int32)
    td = np.ones((3, 8), np.float32)
    td[0, :2] = 2.0, 4.0
    td[1, 0] = td[2, 0] = td[2, 6] = np.nan  # slot 3: step 0's max stays; 5: NaN in step 2
    td[2, 1:3] = 0.5, 7.0
    ref = state
    for i in range(3):
        ref = on_sampled(ref, idx[i], jnp.asarray(td[i]))
    new = record(state, idx, jnp.asarray(td))
    np.testing.assert_allclose(sumtree.leaves(new.tree), sumtree.leaves(ref.tree), rtol=1e-6)


@pytest.mark.parametrize("name", ["per", "per_pallas", "per_uniform_draws", "per+cer"])
def test_per_plan_equals_on_sampled_then_sample(name: str) -> None:
    """PER's plan in the trainer (each step's priority write fused with the next step's
    draw, one GPU kernel; the counters and stats once after the G steps) gives the batches
    and state of ``sample`` then ``on_sampled`` with the same keys, NaN TD errors included
    (their leaves keep their value); the Pallas kernel interpreted; CER's newest entries on
    top (CER wraps PER's plan)."""
    base, _, extra = name.partition("+")
    sampler = replay.per(64, 8, tree_kernel="pallas" if base == "per_pallas" else "auto",
                         stratified=base != "per_uniform_draws")
    if extra:
        sampler = replay.cer(sampler, 2)
    sample, on_sampled = jax.jit(sampler.sample), jax.jit(sampler.on_sampled)
    state = jax.jit(sampler.on_add)(sampler.init(), jnp.arange(40, dtype=jnp.int32))
    rng = np.random.default_rng(0)
    tds = jnp.asarray(rng.normal(size=(12, 8)) * 3, jnp.float32)
    tds = tds.at[5, 2].set(jnp.nan)  # under jit: counted, the leaf keeps its priority
    tds = tds.at[7].multiply(10)  # a new running max priority
    keys = jax.random.split(jax.random.PRNGKey(0), 12)
    b_state, b = jax.jit(lambda s, k, td: run_plan(sampler, s, k, td))(state, keys, tds)
    a_state = state
    for t in range(12):
        a = sample(a_state, keys[t])
        np.testing.assert_array_equal(a.indices, b.indices[t], err_msg=f"step {t}")
        np.testing.assert_allclose(a.weights, b.weights[t], rtol=1e-6)
        a_state = on_sampled(a_state, a.indices, tds[t])
    for path, x in jax.tree_util.tree_flatten_with_path(a_state)[0]:
        y = dict(jax.tree_util.tree_flatten_with_path(b_state)[0])[path]
        np.testing.assert_allclose(x, y, rtol=1e-6, err_msg=str(path))
    assert int(b_state.nonfinite) == 1 and float(b_state.max_priority) > 1.0
    assert np.isfinite(np.asarray(b_state.tree.levels[-1])).all()
