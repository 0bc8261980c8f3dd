"""The report (cuer_jax/report.py) on synthetic run data with known answers."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats as sps
from test_run_writer import record_figures

from cuer_jax import config as C
from cuer_jax import report as R

REPS = 300


def make_run(task: str, sampler: str, finals: np.ndarray, algo: str = "td3",
             capacity: int = 1000, steps: int = 3000, counters: dict | None = None) -> R.Run:
    """A Run whose seeds' evaluations ramp linearly to ``finals`` [S] over 3 evaluations."""
    finals = np.asarray(finals, np.float64)
    eval_steps = np.array([steps // 3, 2 * steps // 3, steps])
    returns = finals[:, None] * np.array([0.2, 0.6, 1.0])[None, :]
    chunk_steps = np.arange(1, 4) * (steps // 3)
    diags = {k: np.full((finals.size, 3), np.nan) for k in R.DIAGNOSTICS}
    diags["replay/mean_sample_age"][:] = 100.0
    return R.Run(f"/runs/{algo}_{task}_{sampler}_{capacity}", algo, task, sampler, capacity,
                 steps, True, eval_steps, returns, chunk_steps, diags, 0.0, counters)


# ----------------------------------------------------------------------------- statistics

def test_iqm_and_mean_known_answers() -> None:
    scores = {"a": np.arange(1.0, 9.0)[:, None]}  # 1..8: IQM = mean(3, 4, 5, 6) = 4.5
    point, ci = R.interval_estimates(scores, REPS, 0)
    assert point["a"][0] == pytest.approx(4.5)
    assert point["a"][1] == pytest.approx(4.5)
    skewed = {"b": np.array([0.0, 0, 1, 1, 1, 1, 100, 100])[:, None]}  # IQM drops 2 each end
    point, _ = R.interval_estimates(skewed, REPS, 0)
    assert point["b"][0] == pytest.approx(1.0)
    assert point["b"][1] == pytest.approx(204 / 8)
    assert ci["a"].shape == (2, 2) and ci["a"][0, 0] <= 4.5 <= ci["a"][1, 0]


def test_interval_is_a_stratified_bootstrap() -> None:
    """Seeds are resampled within each task: with every task constant over seeds, any
    resample has the same mean, so the interval collapses; a bootstrap over the pooled
    (seed, task) scores, or over tasks, would not."""
    scores = {"a": np.stack([np.zeros(10), np.ones(10)], axis=1)}  # [10 seeds, 2 tasks]
    point, ci = R.interval_estimates(scores, REPS, 0)
    assert point["a"][1] == pytest.approx(0.5)
    np.testing.assert_allclose(ci["a"][:, 1], [0.5, 0.5], atol=1e-12)


def test_interval_width_matches_theory() -> None:
    """The 95% bootstrap interval of a mean of n normal draws is about +-1.96 sigma / sqrt(n)."""
    x = np.random.default_rng(0).normal(0.0, 1.0, size=(400, 1))
    point, ci = R.interval_estimates({"a": x}, 2000, 0)
    half = (ci["a"][1, 1] - ci["a"][0, 1]) / 2
    assert half == pytest.approx(1.96 * x.std() / 20, rel=0.15)
    assert ci["a"][0, 1] < point["a"][1] < ci["a"][1, 1]


def test_probability_of_improvement_known_answers() -> None:
    scores = {"cuer": np.array([[1.0], [2.0], [3.0]]), "uniform": np.array([[0.0], [1.5], [5.0]]),
              "per": np.array([[-3.0], [-2.0], [-1.0]]), "same": np.array([[1.0], [2.0], [3.0]])}
    point, ci = R.improvement(scores, "cuer", REPS, 0)
    assert set(point) == {"cuer,uniform", "cuer,per", "cuer,same"}
    assert point["cuer,uniform"] == pytest.approx(5 / 9)  # 5 of the 9 pairs are wins
    assert point["cuer,per"] == pytest.approx(1.0)
    assert point["cuer,same"] == pytest.approx(0.5)  # ties count half
    np.testing.assert_allclose(ci["cuer,per"], [1.0, 1.0])
    assert ci["cuer,uniform"][0] <= 5 / 9 <= ci["cuer,uniform"][1]


def test_probability_of_improvement_averages_over_tasks() -> None:
    cuer = np.array([[1.0, 0.0], [1.0, 0.0]])  # wins task 0, loses task 1
    other = np.array([[0.0, 1.0], [0.0, 1.0]])
    point, _ = R.improvement({"cuer": cuer, "uniform": other}, "cuer", REPS, 0)
    assert point["cuer,uniform"] == pytest.approx(0.5)


def test_mean_ci_is_the_student_t_interval() -> None:
    mean, half = R.mean_ci(np.array([[0.0, 10.0], [2.0, 10.0]]))  # [2 seeds, 2 points]
    np.testing.assert_allclose(mean, [1.0, 10.0])
    np.testing.assert_allclose(half, [sps.t.ppf(0.975, 1) * 1.0, 0.0])
    values = np.random.default_rng(0).normal(size=(16, 3))
    _, half = R.mean_ci(values)
    np.testing.assert_allclose(half, sps.t.ppf(0.975, 15) * sps.sem(values, axis=0),
                               rtol=1e-12)


def test_normalise_and_final_scores() -> None:
    out = R.normalise({"a": np.array([[0.0, 10.0], [5.0, 20.0]])}, np.array([0.0, 10.0]),
                      np.array([10.0, 20.0]))
    np.testing.assert_allclose(out["a"], [[0.0, 0.0], [0.5, 1.0]])
    returns = np.array([[1.0, 2.0, 3.0], [4.0, np.nan, 6.0]])
    np.testing.assert_allclose(R.final_scores(returns, 1), [3.0, 6.0])
    np.testing.assert_allclose(R.final_scores(returns, 2), [2.5, 6.0])


def test_area_under_curve_and_steps_to_threshold() -> None:
    steps = np.array([1000, 2000, 4000])
    returns = np.array([[0.0, 2.0, 2.0], [1.0, np.nan, 3.0], [5.0, 5.0, 5.0]])
    # trapezoids: (0+2)/2*1000 + (2+2)/2*2000 = 5000 over 3000 steps; the NaN is left out:
    # (1+3)/2*3000 over 3000 steps
    np.testing.assert_allclose(R.area_under_curve(returns, steps), [5000 / 3000, 2.0, 5.0])
    np.testing.assert_allclose(R.area_under_curve(returns[:, :1], steps[:1]), [0.0, 1.0, 5.0])
    np.testing.assert_array_equal(R.steps_to_threshold(returns, steps, 2.0),
                                  [2000, 4000, 1000])
    np.testing.assert_array_equal(R.steps_to_threshold(returns, steps, 6.0),
                                  [np.nan, np.nan, np.nan])
    # evaluations during the warm-up (steps <= after) do not count
    np.testing.assert_array_equal(R.steps_to_threshold(returns, steps, 2.0, after=2000),
                                  [4000, 4000, 4000])


def test_performance_profile_known_answer() -> None:
    scores = {"a": np.array([[0.1], [0.4], [0.6], [0.9]])}
    profiles, _ = R.performance_profiles(scores, np.array([0.0, 0.5, 1.0]), 50, 0)
    np.testing.assert_allclose(profiles["a"], [1.0, 0.5, 0.0])


def test_gini_and_count_fairness() -> None:
    assert R.gini(np.full(10, 3.0)) == pytest.approx(0.0)
    assert R.gini(np.array([0.0, 0, 0, 8])) == pytest.approx(3 / 4)  # (N-1)/N
    assert R.gini(np.array([1.0, 3.0])) == pytest.approx(0.25)  # |1-3| / (2 * 2^2 * 2) * 2^2
    # Slots 0..5 filled (inserted at 0..5), 6..7 never: the older half is slots 0, 1, 2.
    use = np.array([[4, 4, 4, 9, 9, 9, 0, 0]])
    ins = np.array([[0, 1, 2, 3, 4, 5, -1, -1]])
    mean, cv, g = R.count_fairness(use, ins, np.array([6]))
    assert (mean, cv, g) == pytest.approx((4.0, 0.0, 0.0))
    use = np.array([[2, 6, 0, 0]])  # older half of 4 = slots inserted at 0 and 1
    ins = np.array([[0, 1, 2, 3]])
    mean, cv, g = R.count_fairness(use, ins, np.array([4]))
    assert (mean, cv, g) == pytest.approx((4.0, 0.5, 0.25))


def test_count_profile_bins_counts_by_insertion_time() -> None:
    ins = np.tile(np.arange(100), (3, 1))
    base = np.arange(100) // 10
    use = np.stack([base, base + 1, base + 2])  # [3 seeds, 100 slots]; seeds differ by 1
    ins[:, 90:] = -1  # never written: left out
    x, mean, half = R.count_profile(use, ins, bins=9)
    np.testing.assert_allclose(x, np.arange(9) * 10 + 5)
    np.testing.assert_allclose(mean, np.arange(9) + 1)
    np.testing.assert_allclose(half, np.full(9, sps.t.ppf(0.975, 2) / math.sqrt(3)))


# ----------------------------------------------------------------------------- grouping

def test_step_ticks_are_short() -> None:
    assert [R.steps_label(x) for x in (0, 500, 5e4, 1.5e5, 1e6, 1.25e6)] == [
        "0", "500", "50k", "150k", "1M", "1.25M"]


def test_every_line_of_a_figure_has_its_own_colour() -> None:
    # The buffer ablation beside the study: no "uniform", so "uniform 1M" keeps uniform's
    # colour; the other sizes must not take one close to per's or cuer's.
    order = ["uniform 1M", "uniform 50k", "uniform 100k", "uniform 250k", "per", "cuer"]
    colours = [R.colour(name, order) for name in order]
    assert len(set(colours)) == len(order)
    assert colours[0] == R.KNOWN_COLOURS["uniform"] and colours[-1] == R.KNOWN_COLOURS["cuer"]
    assert not set(colours[1:4]) & set(R.KNOWN_COLOURS.values())
    sweep = ["uniform", "cuer initial_quota=8", "cuer initial_quota=16"]
    assert [R.colour(n, sweep) for n in sweep][:2] == [R.KNOWN_COLOURS["uniform"],
                                                         R.KNOWN_COLOURS["cuer"]]


def test_labels_add_the_buffer_size_only_where_needed() -> None:
    runs = [make_run("hopper", "uniform", [1.0], capacity=100_000),
            make_run("hopper", "uniform", [1.0], capacity=250_000),
            make_run("hopper", "cuer", [1.0], capacity=1_000_000),
            make_run("ant", "uniform", [1.0], capacity=1_000_000)]
    assert R.labels(runs) == ["uniform 100k", "uniform 250k", "cuer", "uniform"]
    with pytest.raises(R.ReportError, match="same buffer size"):
        R.labels([make_run("ant", "cuer", [1.0]), make_run("ant", "cuer", [2.0])])


def test_score_table_refuses_runs_that_cannot_be_compared() -> None:
    runs = [make_run("ant", "uniform", [1.0]), make_run("ant", "cuer", [1.0]),
            make_run("hopper", "uniform", [1.0])]
    with pytest.raises(R.ReportError, match="missing: cuer on hopper"):
        R.score_table(runs, R.labels(runs), 1)
    runs = [make_run("ant", "uniform", [1.0]), make_run("ant", "cuer", [1.0], steps=6000)]
    with pytest.raises(R.ReportError, match="different env steps"):
        R.score_table(runs, R.labels(runs), 1)
    runs = [make_run("ant", "cuer", [1.0, 2.0]), make_run("hopper", "cuer", [1.0])]
    with pytest.raises(R.ReportError, match="different seed counts"):
        R.score_table(runs, R.labels(runs), 1)
    runs = [make_run("hopper", "cuer", [3.0, 4.0]), make_run("ant", "uniform", [1.0, 2.0]),
            make_run("ant", "cuer", [5.0, 6.0]), make_run("hopper", "uniform", [7.0, 8.0])]
    tasks, order, scores = R.score_table(runs, R.labels(runs), 1)
    assert tasks == ["ant", "hopper"] and order == ["uniform", "cuer"]
    np.testing.assert_allclose(scores["cuer"], [[5.0, 3.0], [6.0, 4.0]])


# ----------------------------------------------------------------------------- whole report

def test_build_report_writes_markdown_csv_and_figures(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    figures = record_figures(monkeypatch)  # each saved figure's legends, checked as drawn
    rng = np.random.default_rng(1)
    counters = {"use_count": rng.integers(0, 10, (4, 1000)).astype(np.int32),
                "insert_step": np.tile(np.arange(1000, dtype=np.int32), (4, 1)),
                "size": np.full(4, 1000, np.int32), "seed": np.arange(4, dtype=np.int32)}
    runs = []
    for task, offset in (("ant", 0.0), ("hopper", 100.0)):
        task_runs = [make_run(task, "uniform", offset + np.array([1.0, 2.0, 3.0, 4.0])),
                     make_run(task, "per", offset + np.array([0.0, 0.5, 1.0, 1.5])),
                     make_run(task, "cuer", offset + np.array([10.0, 11.0, 12.0, 13.0]),
                              counters=counters)]
        if task == "hopper":  # no episode ended in its warm-ups
            task_runs = [run._replace(random_return=math.nan) for run in task_runs]
        else:  # the claim a paper config records, on one of the task's runs
            task_runs[2] = task_runs[2]._replace(thesis_says="CUER ahead of both")
        runs += task_runs
    path = R.build_report(runs, tmp_path, reps=REPS)
    text = path.read_text()
    for name in ("td3_learning_curves.png", "td3_aggregate.png", "td3_improvement.png",
                 "td3_profiles.png", "td3_sample_counts.png", "td3_replay_diagnostics.png"):
        assert (tmp_path / name).stat().st_size > 1000, name
        assert f"({name})" in text, name
    # CUER beats every seed of both others on both tasks: P = 1 with a collapsed interval.
    assert "| uniform | 1.00 [1.00, 1.00] |" in text and "| per | 1.00 [1.00, 1.00] |" in text
    # Per-task IQM of cuer on ant: mean of the middle two of 10..13.
    assert "| cuer | 4 | 11.5 [" in text
    # The spread over seeds: s.d. of 10..13 (and of 0, 0.5, 1, 1.5) with ddof 1.
    assert "| sampler | ant s.d. | hopper s.d. |" in text
    assert "| cuer | 1.3 | 1.3 |" in text and "| per | 0.6 | 0.6 |" in text
    assert ("Normalisation per task: ant: random 0.0, best 11.5, hopper: lowest final score "
            "100.0 (no warm-up episode ended), best 111.5") in text
    assert "No lifetime fairness" in text  # no lifetime rows in the synthetic diagnostics
    # Sample efficiency: the curves ramp 0.2, 0.6, 1.0 x the final score over 1k, 2k, 3k
    # steps, so a seed's AUC is 0.6 x its final (cuer on ant: IQM of 6.0..7.8 = 6.9); the
    # threshold is the lowest sampler mean final (per's: 0.75 on ant, which per's seeds of
    # final 1.0 and 1.5 reach at 3k and 2k, its others never; uniform's at 3k, 2k, 2k, 1k).
    assert "(ant: 0.8, hopper: 100.8)" in text
    assert "| uniform | 1.5 [0.6, 2.4] | 2k (4/4) | 61.5 [" in text
    assert "| per | 0.4 [0.0, 0.9] | 2.5k (2/4) | 60.5 [" in text
    assert "| cuer | 6.9 [6.0, 7.8] | 1k (4/4) | 66.9 [" in text
    # Per task, the thesis's claim (where a run's config records one) beside what we measured.
    assert ("| task | the thesis says | P(cuer > uniform), final | P(cuer > per), final | "
            "P(cuer > uniform), AUC | P(cuer > per), AUC | we measured |") in text
    assert ("| ant | CUER ahead of both | " + "1.00 [1.00, 1.00] | " * 4 + "final: ahead of "
            "uniform, ahead of per; AUC: ahead of uniform, ahead of per |") in text
    assert "| hopper | - | 1.00 [1.00, 1.00] |" in text
    rows = (tmp_path / "final_scores.csv").read_text().splitlines()
    assert rows[0] == "algo,task,sampler,seed,final_score,run_dir" and len(rows) == 1 + 24
    # 4 seeds: bands are the seeds' min..max, and the text says what the intervals are.
    assert "the seeds' min..max for fewer (a t-interval over 2-4 seeds is wider" in text
    assert ("With as few as 4 seeds for a sampler (below 5), this section's bootstrap "
            "intervals are narrow by construction") in text
    # No legend covers a panel; one legend per figure, below the panels (rliable's
    # interval and improvement plots label their rows instead).
    assert [over for texts, over in figures if texts] == [[]] * 4
    assert [texts for texts, _ in figures if texts] == [
        [f"{n} (4 seeds; band: min..max)" for n in ("uniform", "per", "cuer")],  # curves
        ["uniform", "per", "cuer"],  # performance profiles
        ["cuer (4 seeds; band: min..max)"],  # sample counts: only cuer has counters
        [f"{n} (4 seeds; band: min..max)" for n in ("uniform", "per", "cuer")]]  # diagnostics


def test_per_task_verdicts_follow_the_intervals() -> None:
    assert R.verdict("per", 0.6, 0.9) == "ahead of per"
    assert R.verdict("per", 0.1, 0.4) == "behind per"
    assert R.verdict("per", 0.3, 0.7) == "level with per"
    # cuer equal to uniform seed for seed (P = 0.5 exactly), below every per seed (P = 0).
    runs = [make_run("ant", "uniform", np.arange(1.0, 7.0)),
            make_run("ant", "per", np.arange(11.0, 17.0)),
            make_run("ant", "cuer", np.arange(1.0, 7.0))]
    tasks, order, scores = R.score_table(runs, R.labels(runs), 1)
    cells = {(r.task, n): r for r, n in zip(runs, R.labels(runs), strict=True)}
    aucs = {n: scores[n] * 0.6 for n in order}
    lines = R.per_task_lines(tasks, order, cells, scores, aucs, REPS, 0)
    assert lines[0] == "### Per task: cuer against each other sampler"  # no claims recorded
    row = lines[-2].split(" | ")
    assert row[0] == "| ant" and row[1].startswith("0.50 [") and row[2] == "0.00 [0.00, 0.00]"
    assert row[-1] == ("final: level with uniform, behind per; AUC: level with uniform, behind "
                       "per |")


def test_load_run_reads_a_run_directory(tmp_path: Path) -> None:
    cfg = C.load(["env=pointmass", "sampler=cuer", "seeds=2", "total_steps=3000",
                  "warmup_steps=1000", "log_every=1000", "eval_every=2000", "batch_size=32",
                  "buffer_capacity=4000"])
    (tmp_path / "config.yaml").write_text(C.to_yaml(cfg))
    for seed in range(2):
        rows = [{"env_steps": 1000, "episodes": 2.0, "train_episode_return": -50.0 - seed},
                {"env_steps": 2000, "eval_return_mean": 1.0 + seed,
                 "replay/mean_sample_age": 7.0, "replay/lifetime_count": 0.0,
                 "replay/lifetime_cv": 0.0},
                {"env_steps": 3000, "eval_return_mean": 3.0 + seed,
                 "replay/mean_sample_age": 9.0, "replay/lifetime_count": 5.0,
                 "replay/lifetime_cv": 0.25}]
        (tmp_path / f"metrics_seed{seed}.jsonl").write_text(
            "\n".join(json.dumps(r) for r in rows) + "\n")
    np.savez(tmp_path / "replay_counters.npz", use_count=np.ones((2, 4000), np.int32),
             insert_step=np.zeros((2, 4000), np.int32), size=np.full(2, 3000),
             seed=np.arange(2))
    run = R.load_run(tmp_path)
    assert (run.algo, run.task, run.sampler, run.capacity) == ("td3", "pointmass", "cuer", 4000)
    assert not run.finished  # no summary.txt
    np.testing.assert_array_equal(run.eval_steps, [2000, 3000])
    np.testing.assert_allclose(run.returns, [[1.0, 3.0], [2.0, 4.0]])
    np.testing.assert_allclose(run.diagnostics["replay/mean_sample_age"][:, 1:],
                               [[7.0, 9.0], [7.0, 9.0]])
    # Lifetime fairness only counts once some transition was overwritten.
    np.testing.assert_allclose(run.diagnostics["replay/lifetime_cv"][0], [np.nan, np.nan, 0.25])
    assert run.random_return == pytest.approx(-50.5)
    assert run.counters["use_count"].shape == (2, 4000)
    assert run.settings["batch_size"] == 32 and run.settings["algo.hidden_sizes"] == [256, 256]
    assert run.thesis_says == ""  # no paper config
    (tmp_path / "config.yaml").write_text(C.to_yaml(C.load(["paper=td3_hopper_v4"])))
    assert R.load_run(tmp_path).thesis_says.startswith("figure 3.4: CUER's gains are less")


def test_until_cuts_every_run_at_a_common_step(tmp_path: Path, capsys) -> None:
    counters = {"use_count": np.ones((2, 10), np.int32)}
    run = make_run("ant", "cuer", [10.0, 20.0], counters=counters)  # evaluations at 1k, 2k, 3k
    cut = R.cut_at(run, 2500)
    assert cut.eval_steps.tolist() == [1000, 2000] and cut.chunk_steps.tolist() == [1000, 2000]
    np.testing.assert_allclose(R.final_scores(cut.returns), [6.0, 12.0])  # 0.6 x the finals
    assert cut.counters is None and cut.diagnostics["replay/mean_sample_age"].shape == (2, 2)
    assert R.cut_at(run, 3000) is run  # nothing cut: counters and all kept
    stopped = make_run("ant", "cuer", [10.0, 20.0],
                       counters={**counters, "env_steps": np.full(2, 2000)})
    assert R.cut_at(stopped, 2500).counters is stopped.counters  # taken before the cut
    with pytest.raises(R.ReportError, match=r"no evaluation at or before env step 500 \(its "
                       r"first is at 1000\): pass a larger --until"):
        R.cut_at(run, 500)
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "config.yaml").write_text("")
    out = tmp_path / "out"
    assert R.main([str(tmp_path / "a"), "--until", "500", "--out", str(out)],
                  load=lambda d: [run]) == 2
    assert capsys.readouterr().err.startswith(f"report error: {run.path}: no evaluation at or ")
    assert not out.exists()
    assert R.main([str(tmp_path / "a"), "--until", "0"]) == 2
    assert capsys.readouterr().err == ("report error: --until 0: STEPS must be a whole number "
                                       ">= 1 (--until 250000, or per task --until "
                                       "Ant-v4=250000)\n")


def test_until_cuts_each_task_at_its_own_step(tmp_path: Path, capsys) -> None:
    runs = [make_run(task, sampler, [10.0, 20.0] if sampler == "uniform" else [15.0])
            for task in ("ant", "hopper") for sampler in ("uniform", "cuer")]
    assert R.parse_until(["ant=2000", "1000"]) == {"ant": 2000, None: 1000}
    ant, _, hopper, _ = R.cut_runs(runs, {"ant": 2000, None: 1000})
    assert ant.eval_steps.tolist() == [1000, 2000] and hopper.eval_steps.tolist() == [1000]
    assert R.cut_runs(runs, {"hopper": 2000})[0] is runs[0]  # a task not named stays whole
    with pytest.raises(R.ReportError, match=r"names task\(s\) walker that no run holds "
                       r"\(tasks: ant, hopper\)"):
        R.cut_runs(runs, {"walker": 2000})
    with pytest.raises(R.ReportError, match="task ant is cut twice: pass one --until per task"):
        R.parse_until(["ant=2000", "ant=1000"])
    with pytest.raises(R.ReportError, match="--until ant=2.5e5: STEPS must be a whole number"):
        R.parse_until(["ant=2.5e5"])
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "config.yaml").write_text("")
    out = tmp_path / "out"
    assert R.main([str(tmp_path / "a"), "--until", "ant=2000", "--until", "1000", "--out",
                   str(out), "--reps", "20"], load=lambda d: runs) == 0
    capsys.readouterr()
    text = (out / "report.md").read_text()
    assert "Runs cut (`--until`): ant's at 2000, every other run at 1000 (env steps)" in text
    assert "| td3 | hopper | cuer | 1k | 1 | 1000 / 3000 |" in text
    assert "| td3 | ant | cuer | 1k | 1 | 2000 / 3000 |" in text
    # one seed has no spread: a dash, not nan (uniform at the cuts: 0.6 x (10, 20) on ant,
    # 0.2 x on hopper)
    assert "| uniform | 4.2 | 1.4 |" in text and "| cuer | - | - |" in text
    assert "nan" not in text
    # nor a bootstrap interval or a verdict of P(cuer > uniform): cuer's one seed
    assert "final: one seed: no verdict on uniform; AUC: one seed: no verdict on uniform" in text
    assert not any(f"{v} uniform" in text for v in ("ahead of", "behind", "level with"))
    assert "| uniform | 0.50 (one seed) |" in text


def test_cli_bad_input_gives_one_message(tmp_path: Path, capsys) -> None:
    assert R.main([]) == 2
    assert "no run directories given" in capsys.readouterr().err
    assert R.main([str(tmp_path / "nope")]) == 2
    assert "no such directory" in capsys.readouterr().err
    assert R.main([str(tmp_path)]) == 2
    assert "is not a run directory" in capsys.readouterr().err
    runs = {Path("/x/a"): make_run("ant", "uniform", [1.0]),
            Path("/x/b"): make_run("hopper", "cuer", [1.0])}
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    for d in ("a", "b"):
        (tmp_path / d / "config.yaml").write_text("")
    code = R.main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "out")],
                  load=lambda d: [runs[Path("/x") / d.name]])
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("report error:") and "missing: uniform on hopper" in err
    assert "Traceback" not in err
    assert not (tmp_path / "out").exists()  # a refused report leaves no directory behind
    # Bad options and an unwritable --out are refused before any run is read.
    assert R.main([str(tmp_path / "a"), "--reps", "-5"]) == 2
    assert capsys.readouterr().err == "report error: --reps must be >= 1, got -5\n"
    assert R.main([str(tmp_path / "a"), "--last", "0"]) == 2
    assert capsys.readouterr().err == "report error: --last must be >= 1, got 0\n"
    assert R.main([str(tmp_path / "a"), "--seed", "-1"]) == 2  # NumPy's seeding would raise
    assert capsys.readouterr().err == "report error: --seed must be in [0, 4294967295], got -1\n"
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    for out in (blocker, blocker / "report"):  # an existing file; a path under a file
        assert R.main([str(tmp_path / "a"), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"report error: cannot write the report directory {out} (")
        assert err.endswith("): pass --out a writable directory\n") and err.count("\n") == 1


def test_random_level_falls_back_to_the_lowest_final_score() -> None:
    assert R.random_level([-100.0, -200.0, math.nan], np.array([5.0, 1.0])) == -150.0
    assert R.random_level([math.nan, math.nan], np.array([5.0, 1.0])) == 1.0


def test_bootstrap_is_reproducible_and_leaves_numpy_state_alone() -> None:
    x = {"cuer": np.random.default_rng(0).normal(size=(10, 2)),
         "uniform": np.random.default_rng(1).normal(size=(10, 2))}
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    a = R.interval_estimates(x, REPS, 7)[1]["cuer"]
    b = R.interval_estimates(x, REPS, 7)[1]["cuer"]
    c = R.interval_estimates(x, REPS, 8)[1]["cuer"]
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    np.testing.assert_array_equal(R.improvement(x, "cuer", REPS, 7)[1]["cuer,uniform"],
                                  R.improvement(x, "cuer", REPS, 7)[1]["cuer,uniform"])
    np.testing.assert_array_equal(np.random.get_state()[1], before)


def test_settings_line_names_shared_and_differing_keys() -> None:
    a = make_run("ant", "cuer", [1.0])._replace(settings={"batch_size": 256, "seed": 0,
                                                          "algo.hidden_sizes": [64, 64]})
    b = make_run("ant", "uniform", [1.0])._replace(settings={"batch_size": 128, "seed": 0,
                                                             "algo.hidden_sizes": [64, 64]})
    line = R.settings_line([a, b])
    assert "`seed` 0" in line and "`algo.hidden_sizes` [64, 64]" in line
    assert "Differing between runs: `batch_size` 256 / 128" in line


@pytest.mark.parametrize("text,message", [
    (b"", "is empty"), (b"seed: [0\n", "is not valid YAML at line 2"),
    (b"just a string\n", "holds a str, not a mapping of config keys")])
def test_a_run_whose_config_yaml_is_broken_is_one_report_error(
        tmp_path: Path, capsys, text: bytes, message: str) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_bytes(text)
    out = tmp_path / "out"
    assert R.main([str(run), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"report error: {run / 'config.yaml'} {message}: put back"), err
    assert err.count("\n") == 1 and not out.exists()


def test_a_metrics_file_cut_short_is_one_report_error(tmp_path: Path, capsys) -> None:
    from cuer_jax import config as C

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text(C.to_yaml(C.load([])))
    (run / "metrics_seed0.jsonl").write_text('{"env_steps": 1000}\n{"env_st')  # a killed write
    assert R.main([str(run), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"report error: {run}: a metrics_seed*.jsonl line is not JSON (")
    assert f"resume the run (python -m cuer_jax.train resume={run})" in err
    assert err.count("\n") == 1 and not (tmp_path / "out").exists()
