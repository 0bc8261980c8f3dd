"""The replay state machine: storage + PER + CUER against a NumPy float64 reference.

Random sequences of batch inserts (with wrap-around), PER priority updates and CUER
consumption (duplicates included), the same for G batches at once (``update_every=
"iteration"``: PER's step-ordered write, CUER's draw-then-consume), sampling from both.
After every step the trees are checked node by node: parents equal the sum of their
children (exactly for the int32 CUER tree), no node is negative, leaves match the reference,
padding stays zero, and no draw ever lands on a zero-weight or unfilled slot. Each machine
runs eagerly, jitted, or vmapped over two seeds.

Driven by hypothesis in ``tests/test_replay_state_machine.py`` (a CI-sized budget) and by
``benchmarks/fuzz_replay.py`` (10^5 operations and more). ``ReplayMachine.steps_checked``
counts the rules run, each followed by the full check.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, precondition, rule

from cuer_jax import replay
from cuer_jax.replay import storage, sumtree

CAPACITIES = (1, 3, 8, 13)
BATCH = 4  # sampler batch size B (<= capacity is required, so capacity 1..3 use B = capacity)
ALPHA, EPS = 0.6, 1e-3
NUM_SEEDS = 2  # for the vmap variant
ITERATION_STEPS = 3  # G of the update_every="iteration" rules


def check_tree(tree: sumtree.SumTree, reference_leaves: np.ndarray, exact: bool) -> None:
    """Every node against the float64 reference; parents as sums of their children."""
    levels = [np.asarray(level) for level in tree.levels]
    k = levels[1].shape[0] // levels[0].shape[0]
    for level in levels:
        assert (level >= 0).all(), "negative node"
    leaf = levels[-1]
    n = reference_leaves.shape[0]
    assert (leaf[n:] == 0).all(), "padding leaf became non-zero"
    if exact:
        np.testing.assert_array_equal(leaf[:n], reference_leaves)
    else:
        np.testing.assert_allclose(leaf[:n], reference_leaves, rtol=1e-6, atol=0)
    for d in range(len(levels) - 1):
        child_sum = levels[d + 1].astype(np.float64).reshape(-1, k).sum(-1)
        parent = levels[d][: child_sum.shape[0]].astype(np.float64)
        assert (levels[d][child_sum.shape[0]:] == 0).all()
        if exact:
            np.testing.assert_array_equal(parent, child_sum)
        else:
            np.testing.assert_allclose(parent, child_sum, rtol=1e-6, atol=1e-30)


@functools.cache
def _built(capacity: int, arity: int, mode: str):
    """Samplers and (jitted) functions, cached so each shape compiles once per test process."""
    batch = min(BATCH, capacity)
    per = replay.per(capacity, batch, alpha=ALPHA, eps=EPS, arity=arity)
    cuer = replay.cuer(capacity, batch, initial_quota=3, arity=arity, stratified=arity == 3)
    # The update_every="iteration" rules act on the same states.
    per_it = replay.per(capacity, batch, alpha=ALPHA, eps=EPS, arity=arity,
                        update_every="iteration")
    cuer_it = replay.cuer(capacity, batch, initial_quota=3, arity=arity,
                          stratified=arity == 3, update_every="iteration")
    fns = {
        "storage_add": storage.add,
        "per_add": per.on_add, "cuer_add": cuer.on_add,
        "per_update": per.on_sampled, "cuer_update": cuer.on_sampled,
        "per_sample": per.sample, "cuer_sample": cuer.sample,
        # update_every="iteration" plans: PER's write after the updates, CUER's draws before.
        "per_write_many": lambda state, idx, td: replay.step_plan(per_it).end(
            state, None, (idx, td)),
        "cuer_draw_many": lambda state, keys: replay.step_plan(cuer_it).begin(state, keys)[::2],
    }
    if mode == "vmap":
        fns = {k: jax.jit(jax.vmap(f)) for k, f in fns.items()}
    elif mode == "jit":
        fns = {k: jax.jit(f) for k, f in fns.items()}
    return per, cuer, fns


class ReplayMachine(RuleBasedStateMachine):
    mode = "jit"  # "eager" | "jit" | "vmap": set by machine() below
    steps_checked = 0  # rules run and checked, over every instance (the fuzz runner's count)

    @initialize(capacity=st.sampled_from(CAPACITIES), arity=st.sampled_from([2, 3, 8]))
    def setup(self, capacity: int, arity: int) -> None:
        self.capacity = capacity
        self.batch = min(BATCH, capacity)
        self.quota = 3
        self.per, self.cuer, self.fns = _built(capacity, arity, self.mode)
        example = {"id": jnp.zeros((), jnp.int32)}
        states = (storage.init(example, capacity), self.per.init(), self.cuer.init())
        if self.mode == "vmap":
            states = jax.tree.map(lambda x: jnp.stack([x] * NUM_SEEDS), states)
        self.store, self.per_state, self.cuer_state = states
        # float64 / int64 reference
        self.ref_ids = np.full(capacity, -1, np.int64)
        self.ref_priority = np.zeros(capacity, np.float64)
        self.ref_max_priority = 1.0
        self.ref_quota = np.zeros(capacity, np.int64)
        self.cursor = 0
        self.filled = 0
        self.next_id = 0
        self.added = self.consumed = self.evicted = 0
        self.key = jax.random.PRNGKey(capacity * 7 + arity)

    # -- helpers --------------------------------------------------------------------------
    def _batched(self, x):
        x = jnp.asarray(x)
        return jnp.stack([x] * NUM_SEEDS) if self.mode == "vmap" else x

    def _per_seed(self, tree_state):
        if self.mode != "vmap":
            return [tree_state]
        return [jax.tree.map(lambda x, i=i: x[i], tree_state) for i in range(NUM_SEEDS)]

    def _keys(self):
        self.key, sub = jax.random.split(self.key)
        return jax.random.split(sub, NUM_SEEDS) if self.mode == "vmap" else sub

    # -- rules ----------------------------------------------------------------------------
    @rule(data=st.data())
    def add(self, data) -> None:
        # A few distinct widths (each is one compile): 1, 3, and the whole capacity.
        num = data.draw(st.sampled_from(sorted({1, min(3, self.capacity), self.capacity})),
                        label="E")
        ids = np.arange(self.next_id, self.next_id + num)
        self.next_id += num
        self.store, slots = self.fns["storage_add"](self.store, {"id": self._batched(ids)})
        slots_np = np.asarray(slots).reshape(-1, num)
        expected = (self.cursor + np.arange(num)) % self.capacity
        for row in slots_np:
            np.testing.assert_array_equal(row, expected)
        self.per_state = self.fns["per_add"](self.per_state, slots)
        self.cuer_state = self.fns["cuer_add"](self.cuer_state, slots)
        self.evicted += int(self.ref_quota[expected].sum())
        self.ref_ids[expected] = ids
        self.ref_priority[expected] = np.float32(self.ref_max_priority)
        self.ref_quota[expected] = self.quota
        self.added += self.quota * num
        self.cursor = (self.cursor + num) % self.capacity
        self.filled = min(self.filled + num, self.capacity)

    @precondition(lambda self: self.filled > 0)
    @rule(data=st.data())
    def per_update(self, data) -> None:
        idx = data.draw(st.lists(st.integers(0, self.filled - 1), min_size=self.batch,
                                 max_size=self.batch), label="indices")
        td = data.draw(st.lists(st.floats(-1e3, 1e3, width=32), min_size=self.batch,
                                max_size=self.batch), label="td")
        idx, td = np.asarray(idx, np.int32), np.asarray(td, np.float32)
        self.per_state = self.fns["per_update"](self.per_state, self._batched(idx),
                                                self._batched(td))
        prio = (np.abs(td.astype(np.float64)) + EPS) ** ALPHA
        for i in np.unique(idx):  # duplicates: the largest priority wins
            self.ref_priority[i] = prio[idx == i].max()
        self.ref_max_priority = max(self.ref_max_priority, float(prio.max()))

    @precondition(lambda self: self.filled > 0)
    @rule(data=st.data())
    def cuer_consume(self, data) -> None:
        idx = data.draw(st.lists(st.integers(0, self.filled - 1), min_size=self.batch,
                                 max_size=self.batch), label="indices")
        idx = np.asarray(idx, np.int32)
        self.cuer_state = self.fns["cuer_update"](self.cuer_state, self._batched(idx),
                                                  self._batched(np.zeros(self.batch, np.float32)))
        before = self.ref_quota.sum()
        np.subtract.at(self.ref_quota, idx, 1)  # multiplicity: a slot named twice loses two
        self.ref_quota = np.maximum(self.ref_quota, 0)
        self.consumed += int(before - self.ref_quota.sum())

    @precondition(lambda self: self.filled > 0)
    @rule(data=st.data())
    def per_write_many(self, data) -> None:
        """PER's iteration write of G = 3 batches: step order, the last step wins."""
        shape = (ITERATION_STEPS, self.batch)
        idx = np.asarray(data.draw(st.lists(st.integers(0, self.filled - 1),
                                            min_size=shape[0] * shape[1],
                                            max_size=shape[0] * shape[1]), label="indices"),
                         np.int32).reshape(shape)
        td = np.asarray(data.draw(st.lists(st.floats(-1e3, 1e3, width=32),
                                           min_size=idx.size, max_size=idx.size), label="td"),
                        np.float32).reshape(shape)
        self.per_state = self.fns["per_write_many"](self.per_state, self._batched(idx),
                                                    self._batched(td))
        prio = (np.abs(td.astype(np.float64)) + EPS) ** ALPHA
        for t in range(shape[0]):
            for i in np.unique(idx[t]):
                self.ref_priority[i] = prio[t][idx[t] == i].max()
        self.ref_max_priority = max(self.ref_max_priority, float(prio.max()))

    @precondition(lambda self: self.filled > 0)
    @rule()
    def cuer_draw_many(self) -> None:
        """CUER's iteration rule: G = 3 batches from the same quotas, then consumed at once."""
        # The same keys for every seed under vmap: their states stay equal to the reference.
        self.key, sub = jax.random.split(self.key)
        keys = self._batched(jax.random.split(sub, ITERATION_STEPS))
        self.cuer_state, batches = self.fns["cuer_draw_many"](self.cuer_state, keys)
        drawn = np.asarray(batches.indices).reshape(-1, ITERATION_STEPS * self.batch)
        assert (drawn < self.filled).all(), "CUER drew an unfilled slot"
        if self.ref_quota.sum() == 0:
            return  # uniform fallback: nothing changes
        assert (self.ref_quota[drawn] > 0).all(), "CUER drew a slot with zero quota"
        before = self.ref_quota.sum()
        np.subtract.at(self.ref_quota, drawn[0], 1)
        self.ref_quota = np.maximum(self.ref_quota, 0)
        self.consumed += int(before - self.ref_quota.sum())
        for row in drawn[1:]:
            np.testing.assert_array_equal(row, drawn[0])

    @precondition(lambda self: self.filled > 0)
    @rule()
    def sample_both(self) -> None:
        per_batch = self.fns["per_sample"](self.per_state, self._keys())
        cuer_batch = self.fns["cuer_sample"](self.cuer_state, self._keys())
        per_idx = np.asarray(per_batch.indices).reshape(-1)
        assert (per_idx < self.filled).all(), "PER drew an unfilled slot"
        assert (self.ref_priority[per_idx] > 0).all(), "PER drew a zero-priority slot"
        w = np.asarray(per_batch.weights)
        assert np.isfinite(w).all() and (w <= 1.0 + 1e-6).all() and (w > 0).all()
        cuer_idx = np.asarray(cuer_batch.indices).reshape(-1)
        assert (cuer_idx < self.filled).all(), "CUER drew an unfilled slot"
        if self.ref_quota.sum() > 0:
            assert (self.ref_quota[cuer_idx] > 0).all(), "CUER drew a slot with zero quota"
        # Storage holds what was written there.
        got = np.asarray(storage.gather(jax.tree.map(lambda x: x[0], self.store)
                                        if self.mode == "vmap" else self.store,
                                        per_idx[: self.batch])["id"])
        np.testing.assert_array_equal(got, self.ref_ids[per_idx[: self.batch]])

    # -- invariants -----------------------------------------------------------------------
    @invariant()
    def trees_match_reference(self) -> None:
        if not hasattr(self, "per_state"):
            return
        ReplayMachine.steps_checked += 1
        for per_state in self._per_seed(self.per_state):
            check_tree(per_state.tree, self.ref_priority, exact=False)
            np.testing.assert_allclose(float(per_state.max_priority), self.ref_max_priority,
                                       rtol=1e-6)
        for cuer_state in self._per_seed(self.cuer_state):
            check_tree(cuer_state.tree, self.ref_quota, exact=True)
            # Quota conservation: total = K * inserts - consumed - evicted.
            total = int(sumtree.total(cuer_state.tree))
            assert total == self.added - self.consumed - self.evicted
            assert int(cuer_state.quota_consumed) == self.consumed
            assert int(cuer_state.quota_evicted) == self.evicted


def machine(mode: str) -> type[ReplayMachine]:
    """The machine for one mode: "eager", "jit" or "vmap" (two seeds)."""
    return type(f"ReplayMachine_{mode}", (ReplayMachine,), {"mode": mode})
