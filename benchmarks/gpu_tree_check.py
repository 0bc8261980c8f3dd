"""On a GPU: do the Pallas sum-tree kernels (``gpu_tree``) agree with the pure-JAX path?

The CPU test suite runs the same kernels through Pallas's interpreter; this runs them compiled
by Triton on the device, where atomics and the block barrier are real. Per arity, dtype,
capacity, batch and seed count: descent (int32 exact; float32: every draw inside its leaf's
float64 interval up to float32 rounding, never a zero-weight leaf) and the four updates with
duplicate indices (int32 exact, float32 to 1e-5). Prints one row per case and exits 1 if any fails.
``--draw``: instead, CUER's G-batch draw kernel (``gpu_tree.draw_and_consume``) against the
scan of pure-JAX steps (indices, totals and trees exact), timed against that scan and against
a scan of the two per-step Pallas kernels (descend, then update); then CUER's
``update_every=iteration`` draw (G batches from one tree, one consume; Pallas vs pure JAX,
exact, timed beside the batch rule's kernel); then PER's fused kernel
(``gpu_tree.set_then_descend``) against the update and descent kernels (exact, µs per step).

    python benchmarks/gpu_tree_check.py [--draw [ARITY ...]]
"""

from __future__ import annotations

import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from cuer_jax import xla_flags
from cuer_jax.replay import gpu_tree, points, sumtree

xla_flags.apply()  # the training command's XLA:CPU flags


def case(arity: int, dtype, capacity: int, batch: int, seeds: int) -> tuple[bool, str]:
    keys = jax.random.split(jax.random.PRNGKey(arity * 7 + capacity), 4)

    def leaves(key):
        v = jax.random.uniform(key, (capacity,), jnp.float32, 0, 3)
        v = jnp.where(v < 0.6, 0, v)  # a fifth of the leaves weigh nothing
        return jnp.floor(v).astype(jnp.int32) if dtype == jnp.int32 else v

    values = jax.vmap(leaves)(jax.random.split(keys[0], seeds))
    tree = jax.vmap(lambda v: sumtree.from_leaves(v, arity))(values)
    tot = jax.vmap(sumtree.total)(tree)
    u = jax.random.uniform(keys[1], (seeds, batch)) * tot[:, None]
    if dtype == jnp.int32:
        u = jnp.floor(u).astype(jnp.int32)
    idx = jax.random.randint(keys[2], (seeds, batch), 0, max(capacity // 8, 1))  # duplicates
    new = (jax.random.uniform(keys[3], (seeds, batch)) * 4 - 1).astype(dtype)

    def run(prefix, update):
        @jax.jit
        def f(tree, u, idx, new):
            d = jax.vmap(lambda t, x: sumtree.descend(t, x, prefix))(tree, u)
            s = jax.vmap(lambda t, i, v: sumtree.set_leaves(t, i, jnp.abs(v), update))(
                tree, idx, new)
            c = jax.vmap(lambda t, i, v: sumtree.add_to_leaves(t, i, v, 0, update))(
                tree, idx, new)
            a = jax.vmap(lambda t, i, v: sumtree.add_to_leaves(t, i, v, None, update))(
                tree, idx, new)
            m = jax.vmap(lambda t, i: sumtree.add_to_leaves(t, i, -1, 0, update))(tree, idx)
            return d, s, c, a, m
        return jax.device_get(f(tree, u, idx, new))

    ref, got = run("masked", "jax"), run("pallas", "pallas")
    values = np.asarray(values)
    hit_zero = bool((np.take_along_axis(values, got[0], 1) == 0).any())
    same = float((ref[0] == got[0]).mean())
    if dtype == jnp.int32:
        ok_descend = same == 1.0 and not hit_zero
        where = ""
    else:
        # float32 prefix sums over 2^20 leaves round at ~total * 2^-24 per addition, which is
        # a few percent of one leaf's mass: the two methods sum in different orders, so a few
        # percent of draws near an interval edge go to a neighbour. Judge each method against
        # the float64 CDF instead: the chosen leaf's interval must hold u up to that rounding.
        cdf = np.cumsum(values.astype(np.float64), axis=1)
        tol = 8 * (len(tree.levels) + 1) * 2.0**-24 * cdf[:, -1:]

        def off(chosen):
            hi = np.take_along_axis(cdf, chosen, 1)
            lo = hi - np.take_along_axis(values.astype(np.float64), chosen, 1)
            u64 = np.asarray(u, np.float64)
            return float(((u64 < lo - tol) | (u64 > hi + tol)).mean())

        bad_ref, bad_got = off(ref[0]), off(got[0])
        ok_descend = bad_got == 0 and not hit_zero
        where = f", outside the float64 interval: jax {bad_ref:.4f}, pallas {bad_got:.4f}"
    tol = dict(rtol=0, atol=0) if dtype == jnp.int32 else dict(rtol=1e-5, atol=1e-5)
    ok_update = all(np.allclose(x, y, **tol) for r, g in zip(ref[1:], got[1:], strict=True)
                    for x, y in zip(r.levels, g.levels, strict=True))
    return ok_descend and ok_update, (f"descend same {same:.4f}{where}, zero-weight hit "
                                      f"{hit_zero}, updates {'equal' if ok_update else 'DIFFER'}")


def _median_us(f, *args, repeats: int = 5) -> float:
    jax.block_until_ready(f(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e6


def draw_case(arity: int, capacity: int, batch: int, steps: int, seeds: int
              ) -> tuple[bool, str]:
    """The draw kernel vs the scan: exact agreement, and µs per batch of each way."""
    key = jax.random.PRNGKey(arity + seeds)
    quota = jax.random.randint(key, (seeds, capacity), 0, 4)  # small quotas: clamps, zeros
    tree = jax.vmap(lambda v: sumtree.from_leaves(v, arity))(quota)
    words = jax.vmap(lambda k: jax.vmap(lambda q: points.draw_words(q, (batch,)))(
        jax.random.split(k, steps)))(jax.random.split(key, seeds))
    size = jnp.full((seeds,), capacity, jnp.int32)

    def pallas_steps(t, w, s):  # the interleaved trainer's two kernels per batch
        def step(t, sw):
            before = sumtree.total(t)
            p = points.below(sw[0], sw[1], jnp.where(before > 0, before, s))
            i = jnp.where(before > 0, sumtree.descend(t, p, "pallas"), p)
            return sumtree.add_to_leaves(t, i, -1, 0, "pallas"), (i, before)
        return jax.lax.scan(step, t, w)

    fns = {
        "kernel": jax.jit(jax.vmap(lambda t, w, s: sumtree.draw_and_consume(t, w, s))),
        "scan": jax.jit(jax.vmap(lambda t, w, s: sumtree.draw_and_consume(t, w, s, "masked",
                                                                            "jax"))),
        "pallas x2": jax.jit(jax.vmap(lambda t, w, s: (lambda r: (r[0], *r[1]))(
            pallas_steps(t, w, s)))),
    }
    out = {k: jax.device_get(f(tree, words, size)) for k, f in fns.items()}
    ok = all(np.array_equal(x, y) for k in ("kernel", "pallas x2")
             for x, y in zip(jax.tree.leaves(out[k]), jax.tree.leaves(out["scan"]), strict=True))
    us = {k: _median_us(f, tree, words, size) / steps for k, f in fns.items()}
    return ok, ", ".join(f"{k} {v:.1f} µs/batch" for k, v in us.items())


def set_case(arity: int, capacity: int, batch: int, steps: int, seeds: int
             ) -> tuple[bool, str]:
    """PER's fused kernel (priority write, then the next draw) vs the update kernel and the
    descent kernel one after the other: exact agreement, and µs per step of each way."""
    key = jax.random.PRNGKey(arity + seeds)
    k_tree, k_vals, k_frac = jax.random.split(key, 3)
    tree = jax.vmap(lambda v: sumtree.from_leaves(v, arity))(
        jax.random.uniform(k_tree, (seeds, capacity)))
    values = jax.random.uniform(k_vals, (seeds, steps, batch), maxval=3.0)
    fracs = jax.random.uniform(k_frac, (seeds, steps, batch))

    def run(fused: bool):
        def one_seed(t, vals, frs):
            def step(carry, x):
                t, idx = carry
                v, f = x
                if fused:
                    levels, nxt, mass, tot = gpu_tree.set_then_descend(t.levels, idx, v, f)
                else:
                    levels = gpu_tree.update(t.levels, idx, v, gpu_tree.SET)
                    tot = levels[0][0]
                    nxt = gpu_tree.descend(levels, f * tot)
                    mass = levels[-1][nxt]
                return (sumtree.SumTree(levels), nxt), (nxt, mass, tot)
            return jax.lax.scan(step, (t, jnp.arange(batch, dtype=jnp.int32)), (vals, frs))
        return jax.jit(jax.vmap(one_seed))

    fns = {"fused": run(True), "update + descend": run(False)}
    out = {k: jax.device_get(f(tree, values, fracs)) for k, f in fns.items()}
    ok = all(np.array_equal(x, y) for x, y in zip(
        jax.tree.leaves(out["fused"]), jax.tree.leaves(out["update + descend"]), strict=True))
    us = {k: _median_us(f, tree, values, fracs) / steps for k, f in fns.items()}
    return ok, ", ".join(f"{k} {v:.1f} µs/step" for k, v in us.items())


def iteration_case(arity: int, capacity: int, batch: int, steps: int, seeds: int
                   ) -> tuple[bool, str]:
    """CUER's ``update_every=iteration`` draw: G batches from one tree ([G, B] points, the
    Pallas descent vmapped into one launch), then one consume of all G x B draws; Pallas vs
    pure JAX, exact, and µs per batch, beside the serial kernel of the batch rule."""
    key = jax.random.PRNGKey(arity + seeds + 1)
    quota = jax.random.randint(key, (seeds, capacity), 0, 4)
    tree = jax.vmap(lambda v: sumtree.from_leaves(v, arity))(quota)
    words = jax.vmap(lambda k: jax.vmap(lambda q: points.draw_words(q, (batch,)))(
        jax.random.split(k, steps)))(jax.random.split(key, seeds))

    def iteration(prefix: str, update: str):
        def one_seed(t, w):
            p = points.below(w[:, 0], w[:, 1], sumtree.total(t))  # [G, B]
            i = sumtree.descend(t, p, prefix)
            return sumtree.add_to_leaves(t, i.reshape(-1), -1, 0, update), i
        return jax.jit(jax.vmap(one_seed))

    fns = {"pallas": iteration("pallas", "pallas"), "jax": iteration("masked", "jax")}
    out = {k: jax.device_get(f(tree, words)) for k, f in fns.items()}
    ok = all(np.array_equal(x, y) for x, y in zip(
        jax.tree.leaves(out["pallas"]), jax.tree.leaves(out["jax"]), strict=True))
    serial = jax.jit(jax.vmap(lambda t, w: sumtree.draw_and_consume(
        t, w, jnp.int32(capacity))))
    us = {**{f"iteration {k}": _median_us(f, tree, words) / steps for k, f in fns.items()},
          "batch rule kernel": _median_us(serial, tree, words) / steps}
    return ok, ", ".join(f"{k} {v:.1f} µs/batch" for k, v in us.items())


def _case_table(case, arities: tuple[int, ...], cases, steps_name: str, per: str) -> int:
    """Print one row per (arity, case) of ``case(arity, capacity, batch, steps, seeds)``;
    returns how many failed."""
    print(f"| arity | capacity | batch | {steps_name} | seeds | result | "
          f"time per {per} (all seeds) |")
    print("|---|---|---|---|---|---|---|")
    failed = 0
    for arity in arities:
        for capacity, batch, steps, seeds in cases:
            ok, detail = case(arity, capacity, batch, steps, seeds)
            failed += not ok
            print(f"| {arity} | {capacity} | {batch} | {steps} | {seeds} | "
                  f"{'PASS' if ok else 'FAIL'} | {detail} |", flush=True)
    return failed


def main_draw(arities: tuple[int, ...]) -> None:
    big = ((1 << 20, 256, 128, 1), (1 << 20, 256, 128, 16), (1000, 100, 7, 3))
    failed = _case_table(draw_case, arities, big, "G", "batch")
    print("\n# CUER update_every=iteration: G batches from one tree, one consume (int32)\n")
    failed += _case_table(iteration_case, arities, big, "G", "batch")
    print("\n# PER: priority write + next draw (gpu_tree.set_then_descend), float32\n")
    failed += _case_table(set_case, arities, ((1 << 20, 256, 128, 1), (1000, 100, 7, 3)),
                          "steps", "step")
    sys.exit(1 if failed else 0)


def main() -> None:
    device = jax.devices()[0]
    print(f"# gpu_tree vs pure JAX on {device.platform} ({device.device_kind}), jax "
          f"{jax.__version__}\n")
    if "--draw" in sys.argv[1:]:  # --draw [ARITY ...] (default 8 16 32)
        main_draw(tuple(int(a) for a in sys.argv[sys.argv.index("--draw") + 1:]) or (8, 16, 32))
    print("| arity | dtype | capacity | batch | seeds | result | detail |")
    print("|---|---|---|---|---|---|---|")
    failed = 0
    for arity in (8, 16, 32):
        for dtype in (jnp.float32, jnp.int32):
            for capacity, batch, seeds in ((1 << 20, 256, 1), (1 << 20, 256, 16),
                                           (1 << 20, 4096, 1), (1000, 100, 3), (77, 1, 1)):
                ok, detail = case(arity, dtype, capacity, batch, seeds)
                failed += not ok
                print(f"| {arity} | {jnp.dtype(dtype).name} | {capacity} | {batch} | {seeds} | "
                      f"{'PASS' if ok else 'FAIL'} | {detail} |", flush=True)
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
