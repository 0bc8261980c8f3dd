"""Sweeps in one program (``cuer_jax.sweep``): lane (value point p, seed s) of a swept run
equals, bit for bit on CPU, the separate run with p's values and seed s; a swept run's
outputs label every lane; keys that cannot be traced are refused with the reason."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cuer_jax import config as C
from cuer_jax import driver, metrics, plan, report, run_writer, sweep
from cuer_jax import train as T
from cuer_jax.replay import stats as replay_stats

# Runs long enough that every buffer in the sweeps wraps (1500 env steps into 600 or 1000
# slots) and two evaluations happen.
TINY = ["env=pointmass", "seeds=2", "total_steps=1500", "warmup_steps=500", "log_every=500",
        "eval_every=500", "eval_episodes=2", "algo.hidden_sizes=[16,16]", "batch_size=32",
        "buffer_capacity=1000", "tensorboard=false", "progress=false"]
shares_sweeps = pytest.mark.xdist_group("sweeps")
# The CPUs this process may run on (XLA:CPU splits big fusions over them).
CPUS = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def assert_lanes_equal(swept: C.TrainConfig, point: int, swept_out, separate_out) -> None:
    """The lanes of ``point`` in the swept run's (state, history) equal the separate run's."""
    s = swept.seeds
    lanes = slice(point * s, (point + 1) * s)
    (state, history), (state1, history1) = swept_out, separate_out
    for (m, r), (m1, r1) in zip(history, history1, strict=True):
        assert m.keys() == m1.keys()
        for key in m:
            np.testing.assert_array_equal(np.asarray(m[key])[lanes], m1[key], err_msg=key)
        assert (r is None) == (r1 is None)
        if r is not None:
            np.testing.assert_array_equal(np.asarray(r)[lanes], r1)
    for a, b in zip(jax.tree.leaves(state.agent), jax.tree.leaves(state1.agent), strict=True):
        np.testing.assert_array_equal(np.asarray(a)[lanes], b)


def test_chunk_metric_sums_do_not_depend_on_the_lanes_beside_them() -> None:
    """The per-chunk metric sums (``metrics.ordered_sum``, over the iterations or G steps
    of one lane) are the same bits whether 2 or 16 lanes are vmapped; odd lengths and a
    length of one are summed exactly as a float64 reference rounds to float32's precision."""
    rng = np.random.default_rng(0)
    x = (rng.standard_normal((16, 37)) * np.exp(rng.uniform(-8, 8, (16, 37)))).astype(np.float32)
    lane_sums = jax.jit(jax.vmap(metrics.ordered_sum))
    np.testing.assert_array_equal(lane_sums(x[:2]), np.asarray(lane_sums(x))[:2])
    np.testing.assert_allclose(lane_sums(x), x.astype(np.float64).sum(axis=1),
                               rtol=1e-5, atol=1e-6 * np.abs(x).sum(axis=1).max())
    assert metrics.ordered_sum(x[0, :1]) == x[0, 0]
    np.testing.assert_allclose(metrics.ordered_mean(x[0]), x[0].astype(np.float64).mean(),
                               rtol=1e-5, atol=1e-6 * np.abs(x[0]).mean())


# CUER's quota x the buffer size: 2 x 2 points x 2 seeds = 8 lanes in one program.
QUOTA_BUFFER = [*TINY, "sampler=cuer", "sweep.sampler.initial_quota=[32,128]",
                "sweep.buffer_capacity=[600,1000]"]


@pytest.fixture(scope="module")
def quota_buffer_run():
    """The swept run, once for the tests below (one xdist worker runs them)."""
    return driver.run(C.load(QUOTA_BUFFER))


@shares_sweeps
def test_quota_and_buffer_sweep_lanes_equal_separate_runs(quota_buffer_run) -> None:
    """Two points, each differing from the other in both keys, against their separate
    runs."""
    swept = C.load(QUOTA_BUFFER)
    assert sweep.num_lanes(swept) == 8
    out = quota_buffer_run
    state = out[0]
    np.testing.assert_array_equal(state.storage.limit, [600, 600, 1000, 1000] * 2)
    np.testing.assert_array_equal(state.sampler.hyper.initial_quota, [32] * 4 + [128] * 4)
    # The lanes learn differently (the sweep is not one value repeated).
    actor = np.asarray(jax.tree.leaves(state.agent.actor_params)[0])
    assert not np.array_equal(actor[0], actor[2]) and not np.array_equal(actor[0], actor[4])
    assert not np.array_equal(actor[0], actor[1])  # seeds differ within a point
    for p, point in enumerate(sweep.points(swept)):
        if p in (0, 3):  # (32, 600) and (128, 1000)
            assert_lanes_equal(swept, p, out, driver.run(sweep.point_config(swept, point)))


@shares_sweeps
@pytest.mark.skipif(not jax.lib.__version__.startswith("0.10.") and CPUS > 1,
                    reason="on jaxlib 0.11+ XLA:CPU splits SAC's 16-lane gradient fusions over "
                           "the CPUs and rounds them differently from 2 lanes' (docs/sweeps.md); "
                           "the lanes agree on 0.10 and on one CPU")
def test_per_alpha_and_sac_sweep_lanes_equal_separate_runs() -> None:
    """PER's alpha x SAC's initial temperature and critic learning rate (an agent setting
    that only initialises the state, one used in every update)."""
    swept = C.load([*TINY, "algo=sac", "sampler=per", "sweep.sampler.alpha=[0.3,0.9]",
                    "sweep.algo.init_alpha=[0.1,1.0]", "sweep.algo.critic_lr=[3e-4,1e-3]"])
    out = driver.run(swept)
    state = out[0]
    np.testing.assert_array_equal(state.sampler.hyper.alpha[::2],
                                  np.float32([0.3] * 4 + [0.9] * 4))
    assert not np.array_equal(state.agent.log_alpha[0], state.agent.log_alpha[2])
    for p, point in enumerate(sweep.points(swept)):
        if p in (0, 7):  # every key at its first value, every key at its last
            assert_lanes_equal(swept, p, out, driver.run(sweep.point_config(swept, point)))


@shares_sweeps
def test_cli_sweep_labels_lanes_and_report_groups_them(tmp_path: Path, quota_buffer_run,
                                                       capsys) -> None:
    """The CLI run of the quota x buffer sweep, stopped at 1000 env steps and resumed to
    1500 (its programs come from the compilation cache): each metrics row names its lane's
    values and seed and equals the uninterrupted run's, the TensorBoard runs are per value
    point, the summary gives each point's final return, and the report reads one run per
    point."""
    args = [*QUOTA_BUFFER, "tensorboard=true", f"run_root={tmp_path}", "run_name=quota"]
    assert T.main([*args, "total_steps=1000"]) == 0
    run = tmp_path / "quota"
    assert T.main([f"resume={run}", "total_steps=1500"]) == 0
    _, history = quota_buffer_run  # uninterrupted
    lanes = [(quota, size, seed) for quota in (32, 128) for size in (600, 1000)
             for seed in (0, 1)]
    for lane, (quota, size, seed) in enumerate(lanes):
        rows = [json.loads(x) for x in (run / f"metrics_seed{lane}.jsonl").read_text()
                .splitlines()]
        assert [r["env_steps"] for r in rows] == [500, 1000, 1500]
        assert {(r["lane"], r["seed"], r["sampler.initial_quota"], r["buffer_capacity"])
                for r in rows} == {(lane, seed, quota, size)}
        for row, (chunk_metrics, returns) in zip(rows, history, strict=True):
            assert all(row[k] == np.asarray(v)[lane].item() for k, v in chunk_metrics.items())
            assert (returns is None) == ("eval_return_mean" not in row)
        label = f"initial_quota={quota},buffer_capacity={size}"
        assert any((run / "tb" / label / f"seed{seed}").iterdir())
    summary = (run / "summary.txt").read_text()
    assert "| 4 value points x 2 seed(s) = 8 lanes |" in summary
    assert ("sweep    initial_quota=128,buffer_capacity=600: final" in summary
            and "(lanes 4-5)" in summary)
    runs = report.load_runs(run)
    assert [(r.sampler, r.capacity) for r in runs] == [
        ("cuer initial_quota=32", 600), ("cuer initial_quota=32", 1000),
        ("cuer initial_quota=128", 600), ("cuer initial_quota=128", 1000)]
    assert [r.returns.shape[0] for r in runs] == [2] * 4
    assert runs[1].counters["use_count"].shape == (2, 1000)
    # Each lane's filled size is its own buffer's, not the allocated 1000 slots.
    assert [r.counters["size"].tolist() for r in runs] == [[600, 600], [1000, 1000]] * 2
    with np.load(run / "replay_counters.npz") as full:  # each point's first seed only, as
        kept = {k: full[k][::2] for k in full.files}   # benchmarks/pack_runs.py keeps them
    assert kept["env_steps"].tolist() == [1500] * 4
    np.savez(run / "replay_counters.npz", **kept)
    for point, small in zip(runs, report.load_runs(run), strict=True):
        assert small.counters["seed"].tolist() == point.counters["seed"][:1].tolist()
        np.testing.assert_array_equal(small.counters["use_count"], point.counters["use_count"][:1])
    code = report.main([str(run), "--out", str(tmp_path / "report"), "--reps", "50"])
    assert code == 0, capsys.readouterr().err
    assert "cuer initial_quota=128 600" in (tmp_path / "report" / "report.md").read_text()


def test_replay_counters_give_each_lane_its_own_buffer_size(tmp_path: Path) -> None:
    """A swept lane of 6 slots in a buffer allocated for 10: replay_counters.npz gives it
    size 6, so the report's older-half fairness is its separate 6-slot run's."""
    rng = np.random.default_rng(0)
    lanes = []
    for capacity in (6, 10):
        lane = replay_stats.init(capacity, hist_bins=4)
        # 15 transitions added: slot i holds one of the last `capacity` (order immaterial).
        lanes.append(lane._replace(
            num_added=jnp.int32(15), insert_step=jnp.arange(15 - capacity, 15, dtype=jnp.int32),
            use_count=jnp.asarray(rng.integers(0, 50, capacity), jnp.int32)))
    alone = lanes[0]
    # The swept lane: the same 6 slots, then 4 of the allocation it never writes.
    lanes[0] = alone._replace(use_count=jnp.pad(alone.use_count, (0, 4)),
                              insert_step=jnp.pad(alone.insert_step, (0, 4), constant_values=-1))
    swept = jax.tree.map(lambda *x: jnp.stack(x), *lanes)
    run_writer.write_replay_counters(tmp_path / "replay_counters.npz",
                                     SimpleNamespace(stats=swept), first_seed=0, env_steps=15)
    counters = report.load_counters(tmp_path)
    np.testing.assert_array_equal(counters["size"], [6, 10])
    swept_lane = report.count_fairness(counters["use_count"][:1], counters["insert_step"][:1],
                                       counters["size"][:1])
    assert swept_lane == report.count_fairness(np.asarray(alone.use_count)[None],
                                               np.asarray(alone.insert_step)[None], [6])


@pytest.mark.parametrize("override,message", [
    ("sweep.batch_size=[32,64]", "sweep.batch_size cannot be swept in one program: it sets "
                                 "the shape of every batch; make it an axis of an experiment"),
    ("sweep.sampler.name=[per,cuer]", "sweep.sampler.name runs samplers side by side in the "
                                      "Gymnasium host loop only; pointmass runs in the jitted "
                                      "loop: make it an axis of an experiment"),
    ("sweep.sampler.alpha=[0.5]", "sweep.sampler.alpha cannot be swept: sampler.alpha is not "
                                  "a traced value of this run's program; sweepable with "
                                  "algo=td3 and sampler=cuer: buffer_capacity, "
                                  "sampler.initial_quota, algo.actor_lr"),
    ("sweep.sampler.initial_quota=8", "sweep.sampler.initial_quota must be a non-empty list"),
    ("sweep.sampler.initial_quota=[8,8]", "lists a value twice"),
    ("sweep.buffer_capacity=[16,1000]", "sweep point buffer_capacity=16: batch_size (32) is "
                                        "larger than buffer_capacity (16)"),
    ("sweep.sampler.initial_quota=[8,10000000]", "sweep point initial_quota=10000000: "
                                                 "sampler: capacity x initial_quota"),
])
def test_sweep_keys_that_cannot_run_are_refused(override: str, message: str) -> None:
    with pytest.raises(C.ConfigError) as err:
        C.load([*TINY, "sampler=cuer", override])
    assert message in str(err.value)


@pytest.mark.parametrize("overrides,message", [
    (["sweep.sampler.name=[per,per]"], "sweep.sampler.name lists a sampler twice: ['per', 'per']"),
    (["sweep.sampler.name=[uniform,cuerr]"], "sweep.sampler.name: 'cuerr' is not a sampler; "
                                             "samplers: cuer, per, "),
    (["sweep.sampler.name=uniform"], "sweep.sampler.name must be a non-empty list of sampler "
                                     "names, e.g. sweep.sampler.name=[uniform,per,cuer]"),
    (["sweep.sampler.name=[uniform,cuer]", "sweep.sampler.initial_quota=[4,8]"],
     "sweep.sampler.initial_quota with sweep.sampler.name: not every sampler has "
     "sampler.initial_quota"),
    (["sweep.sampler.name=[uniform,cuer]", "sampler.initial_quota=100000000"],
     "sampler: capacity x initial_quota = 100000 x 100000000"),
])
def test_sampler_groups_that_cannot_run_are_refused(overrides: list[str], message: str) -> None:
    with pytest.raises(C.ConfigError) as err:
        C.load(["env=pendulum_v1", "sampler=cuer", *overrides])
    assert message in str(err.value)


def test_host_loop_sweep_lanes_equal_separate_runs() -> None:
    """The thesis's buffer ablation as one Gymnasium host-loop run: uniform replay at two
    buffer sizes (the smaller ring wraps) x 2 seeds; each point's lanes equal its own run."""

    base = ["env=pendulum_v1", "sampler=uniform", "seeds=2", "warmup_steps=100",
            "log_every=50", "eval_every=100", "total_steps=400", "algo.hidden_sizes=[8,8]",
            "batch_size=16", "eval_episodes=2", "progress=false", "tensorboard=false",
            "env.episode_length=40", "buffer_capacity=1000"]
    swept = C.load([*base, "sweep.buffer_capacity=[300,1000]"])
    assert sweep.num_lanes(swept) == 4
    state, history = driver.run(swept)
    np.testing.assert_array_equal(state.storage.limit, [300, 300, 1000, 1000])
    strip = [{k: v for k, v in m.items() if not k.startswith("host/")} for m, _ in history]
    separate = driver.run(sweep.point_config(swept, sweep.points(swept)[0]))
    strip1 = [({k: v for k, v in m.items() if not k.startswith("host/")}, r)
              for m, r in separate[1]]
    assert_lanes_equal(swept, 0, (state, list(zip(strip, [r for _, r in history],
                                                     strict=True))), (separate[0], strip1))
    assert not np.array_equal(history[-1][1][:2], history[-1][1][2:])  # the points differ


# uniform, PER and CUER side by side (sweep.sampler.name): lane groups of one host-loop run.
GROUPS = ["env=pendulum_v1", "sampler=cuer", "seeds=2", "warmup_steps=100", "log_every=50",
          "eval_every=100", "total_steps=200", "algo.hidden_sizes=[8,8]", "batch_size=16",
          "eval_episodes=2", "progress=false", "tensorboard=false", "env.episode_length=40",
          "buffer_capacity=120", "sweep.sampler.name=[uniform,per,cuer]"]


@pytest.fixture(scope="module")
def sampler_groups_run():
    """The three samplers' run, once for the tests below (one xdist worker runs them)."""
    config = C.load(GROUPS)
    return config, driver.run(config)


def host_metrics(history: list) -> list:
    return [({k: v for k, v in m.items() if not k.startswith("host/")}, r) for m, r in history]


@shares_sweeps
def test_sampler_groups_equal_separate_runs(sampler_groups_run) -> None:
    """Each sampler's lanes compute, bit for bit, what the separate run of that sampler does
    (so each follows its own sampler's rule): every state leaf, evaluation return and metric
    but the logged critic loss, which agrees to float32 rounding (the agent's update runs
    over all lanes at once); a metric another sampler lacks is None in its lanes; CUER's lanes
    conserve their quota through evictions (the 120-slot ring wraps)."""
    config, (state, history) = sampler_groups_run
    assert set(state.sampler) == set(state.storage) == {"uniform", "per", "cuer"}
    groups = plan.make(config).group_states(state)
    for g, name in enumerate(["uniform", "per", "cuer"]):
        separate = C.load([o for o in GROUPS if not o.startswith("sweep.")] + [f"sampler={name}"])
        assert separate.sampler == sweep.point_config(config, sweep.points(config)[g]).sampler
        state1, history1 = driver.run(separate)
        lanes = slice(2 * g, 2 * g + 2)
        for (m, r), (m1, r1) in zip(host_metrics(history), host_metrics(history1), strict=True):
            mine = {k: v for k, v in m.items() if np.asarray(v)[lanes][0] is not None}
            assert mine.keys() == m1.keys()
            for key in m1:
                got = np.asarray(m[key])[lanes].astype(m1[key].dtype)
                if key == "critic_loss":  # its batch mean rounds differently over 6 lanes
                    np.testing.assert_allclose(got, m1[key], rtol=1e-6, err_msg=name)
                else:
                    np.testing.assert_array_equal(got, m1[key], err_msg=f"{name} {key}")
            if r is not None:
                np.testing.assert_array_equal(np.asarray(r)[lanes], r1)
        for a, b in zip(jax.tree.leaves(groups[g]), jax.tree.leaves(state1), strict=True):
            np.testing.assert_array_equal(a, b, err_msg=name)
    m = history[-1][0]
    assert list(m["replay/beta"][:2]) == [None, None] and m["replay/beta"][2] is not None
    cuer = jax.device_get(state.sampler["cuer"])
    assert (cuer.quota_evicted > 0).all()
    from cuer_jax.replay import sumtree
    for lane in range(2):
        tree = jax.tree.map(lambda x, i=lane: x[i], cuer.tree)
        total = int(sumtree.total(tree))
        assert total == cuer.quota_added[lane] - cuer.quota_consumed[lane] - cuer.quota_evicted[
            lane] == int(np.asarray(sumtree.leaves(tree, 120)).sum())


@shares_sweeps
def test_cli_sampler_groups_label_lanes_resume_and_report(tmp_path: Path, sampler_groups_run,
                                                          capsys) -> None:
    """The CLI run of the three samplers, resumed from its checkpoint at 100 env steps (as
    if killed before the last one was written): each metrics row names its lane's sampler
    and equals the uninterrupted run's, the summary gives each sampler's final return, the
    replay counters hold every lane, and the report reads one run per sampler, labelled as
    separate runs are. A longer resume is refused: PER's lanes anneal beta over
    total_steps."""
    _, (_, history) = sampler_groups_run
    args = [*GROUPS, "tensorboard=true", f"run_root={tmp_path}", "run_name=groups",
            "checkpoint_every=100"]
    assert T.main(args) == 0
    run = tmp_path / "groups"
    shutil.rmtree(run / "checkpoints" / "200")
    (run / "summary.txt").unlink()
    assert T.main([f"resume={run}", "total_steps=300"]) == 2
    assert "PER anneals beta over total_steps" in capsys.readouterr().err
    assert T.main([f"resume={run}"]) == 0
    for lane in range(6):
        name, seed = ["uniform", "per", "cuer"][lane // 2], lane % 2
        rows = [json.loads(x) for x in (run / f"metrics_seed{lane}.jsonl").read_text()
                .splitlines()]
        assert [r["env_steps"] for r in rows] == [50, 100, 150, 200]
        assert {(r["lane"], r["seed"], r["sampler.name"]) for r in rows} == {(lane, seed, name)}
        for row, (chunk_metrics, returns) in zip(rows, host_metrics(history), strict=True):
            present = {k: np.asarray(v)[lane] for k, v in chunk_metrics.items()}
            assert {k: row[k] for k in row if k in chunk_metrics} == {
                k: v.item() for k, v in present.items() if v is not None}
            assert (returns is None) == ("eval_return_mean" not in row)
        assert any((run / "tb" / f"sampler={name}" / f"seed{seed}").iterdir())
    summary = (run / "summary.txt").read_text()
    assert "task     Pendulum-v1 | td3 | uniform,per,cuer | 3 value points x 2 seed(s)" in summary
    assert "sweep    sampler=per: final" in summary and "(lanes 2-3)" in summary
    runs = report.load_runs(run)
    assert [r.sampler for r in runs] == ["uniform", "per", "cuer"]
    assert [r.returns.shape[0] for r in runs] == [2] * 3
    assert [r.counters["use_count"].shape for r in runs] == [(2, 120)] * 3
    code = report.main([str(run), "--out", str(tmp_path / "report"), "--reps", "50"])
    assert code == 0, capsys.readouterr().err
