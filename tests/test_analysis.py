"""The analysis package: the report reads what the runs wrote (plots, tables, IQM and bootstrap
intervals), and the study report's aggregates and results-page blocks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from analysis import report, study_report


def _fake_run(root: Path, loss: str, seed: int, returns: list[float], v_max: list[float],
              env: str = "Toy-v0", info: dict | None = None, total: int | None = None):
    """A finished run (evaluated every 1,000 frames up to its total), or, with a ``total``
    beyond its last evaluation, one cut short."""
    run = root / env / f"{loss}{(info or {}).get('label', '')}" / f"seed{seed}"
    (run / "logs" / "scalars" / "eval").mkdir(parents=True)
    (run / "logs" / "scalars" / "train").mkdir(parents=True)
    steps = [1000 * (i + 1) for i in range(len(returns))]
    info = dict(info or {})
    config = {"collector": {"total_frames": steps[-1] if total is None else total},
              **info.pop("config", {})}
    (run / "run.json").write_text(
        json.dumps({"algo": "sac", "env": env, "loss": loss, "seed": seed, "preset": "cpu",
                    "config": config, **info})
    )
    (run / "logs" / "scalars" / "eval" / "return.csv").write_text(
        "".join(f"{s},{r}\n" for s, r in zip(steps, returns, strict=True))
    )
    for name, values in (
        ("v_max", v_max),
        ("v_min", [-v for v in v_max]),
        ("projection_error", [1.0 / (i + 1) for i in range(len(v_max))]),
    ):
        (run / "logs" / "scalars" / "train" / f"{name}.csv").write_text(
            "".join(f"{s},{v}\n" for s, v in zip(steps, values, strict=True))
        )


def test_report_plots_and_table(tmp_path):
    finals = [10.0, 20.0, 30.0, 40.0]
    for seed, final in enumerate(finals):
        _fake_run(tmp_path / "runs", "ahl_gauss", seed, [0.0, final / 2, final], [1.0, 5.0, 6.0])
        _fake_run(tmp_path / "runs", "mse", seed, [0.0, 1.0, 2.0 + seed], [0.0, 0.0, 0.0])
    written = report.make_report([tmp_path / "runs"], tmp_path / "out")
    names = {p.name for p in written}
    assert {"returns.png", "interval.png", "projection_error.png", "results.md"} <= names
    for path in written:
        assert path.stat().st_size > 1000 or path.suffix == ".md"
    table = (tmp_path / "out" / "results.md").read_text()
    # mean 25 and IQM (mean of the middle two) 25; mse: finals 2..5 -> mean 3.5, IQM 3.5
    assert "| sac | Toy-v0 | ahl_gauss | 4 | 25.0 [" in table and "| 25.0 |" in table
    assert "| sac | Toy-v0 | mse | 4 | 3.5 [" in table
    assert table.index("ahl_gauss") < table.index("| mse |")  # sorted by mean return


def test_iqm_and_bootstrap_against_hand_computation():
    x = np.array([1.0, 2.0, 3.0, 4.0, 100.0, 5.0, 6.0, 7.0])
    # sorted 1..7,100: trimming 2 each side leaves 3, 4, 5, 6
    assert report.iqm(x) == pytest.approx(4.5)
    lo, hi = report.bootstrap_ci(np.array([5.0, 5.0, 5.0]), np.random.default_rng(0))
    assert lo == hi == 5.0
    lo, hi = report.bootstrap_ci(x, np.random.default_rng(0))
    assert lo < x.mean() < hi


@pytest.mark.parametrize("seed", range(5))
def test_bootstrap_endpoints_are_the_exact_percentiles_of_the_resampled_means(seed):
    """The bootstrap distribution worked by hand. Seeds 0, 0, 0, 1: a resample's mean is k / 4
    with k ~ Binomial(4, 1/4), whose CDF is 0.316, 0.738, 0.949, 0.996, 1 at k = 0..4; the
    2.5% and 97.5% points are 0 and 0.75. With 2,000 resamples the empirical CDF at 0.5 is
    0.949 +- 0.005 (one sd), 5 sd below 0.975, so any seed gives exactly these endpoints."""
    assert report.BOOTSTRAP_SAMPLES >= 2000
    rng = np.random.default_rng(seed)
    assert report.bootstrap_ci(np.array([0.0, 0.0, 0.0, 1.0]), rng) == (0.0, 0.75)


@pytest.mark.parametrize("seed", range(5))
def test_stratified_bootstrap_resamples_within_each_task(seed):
    """Task A's seeds 0, 0, 0, 1 and task B's 1, 1, 1, 1: resampling within each task, the pooled
    mean is (k + 4) / 8 with k ~ Binomial(4, 1/4) (as above), so the endpoints are exactly 0.5
    and 0.875; resampling the eight pooled values instead (k ~ Binomial(8, 5/8)) would put
    the lower one at 0.25 (its CDF at k = 1, 2 is 0.006, 0.036)."""
    scores = {"A": np.array([0.0, 0.0, 0.0, 1.0]), "B": np.ones(4)}
    lo_hi = study_report.stratified_bootstrap(scores, np.mean, np.random.default_rng(seed))
    assert lo_hi == (0.5, 0.875)


def test_report_groups_runs_by_method_and_tag(tmp_path):
    """Runs of one loss with different tags (reward scales, initial intervals) are different
    methods: by run.json's label, or, for runs written before it had one, by its config's tag."""
    for seed in range(2):
        _fake_run(tmp_path, "mse", seed, [0.0, 1.0], [0.0, 0.0], info={"label": "mse_x100"})
        _fake_run(tmp_path, "mse", seed, [0.0, 2.0], [0.0, 0.0], info={"config": {"tag": "_x1"}})
    groups = report.find_runs([tmp_path])
    assert {k[2] for k in groups} == {"mse_x1", "mse_x100"}
    assert all(len(runs) == 2 for runs in groups.values())


def test_study_aggregates_hand_worked(tmp_path):
    """Task A: first evaluations all 0, finals of m1 (10, 20) and m2 (5, 5): the best run is 20,
    so m1 scores 0.5, 1 and m2 0.25, 0.25. Task B: first evaluations 10 and 30 (mean 20), m1
    finals (20, 20) -> 0, m2 finals (120, 120) -> 1. Hopper-v5 uses D4RL's reference returns
    (-20.272305, 3234.3): a return of 1000 scores 1020.272305 / 3254.572305."""
    for seed in range(2):
        _fake_run(tmp_path, "m1", seed, [0.0, 10.0 * (seed + 1)], [1.0, 1.0], env="A")
        _fake_run(tmp_path, "m2", seed, [0.0, 5.0], [1.0, 1.0], env="A")
        _fake_run(tmp_path, "m1", seed, [10.0, 20.0], [1.0, 1.0], env="B")
        _fake_run(tmp_path, "m2", seed, [30.0, 120.0], [1.0, 1.0], env="B")
        _fake_run(tmp_path, "m1", seed, [0.0, 1000.0], [1.0, 1.0], env="Hopper-v5")
    scores = study_report.normalised_scores(report.find_runs([tmp_path]))
    np.testing.assert_allclose(scores["m1"]["sac/A"], [0.5, 1.0])
    np.testing.assert_allclose(scores["m2"]["sac/A"], [0.25, 0.25])
    np.testing.assert_allclose(scores["m1"]["sac/B"], [0.0, 0.0])
    np.testing.assert_allclose(scores["m2"]["sac/B"], [1.0, 1.0])
    np.testing.assert_allclose(scores["m1"]["sac/Hopper-v5"], [1020.272305 / 3254.572305] * 2)
    table = study_report.aggregate_table(report.find_runs([tmp_path]), np.random.default_rng(0))
    # m2 has no Hopper run: left out of the ranking (ranked over its two tasks it came first)
    assert "| m2 |" not in table
    assert "Left out, not on every task: m2 (no runs on sac/Hopper-v5)" in table
    assert "| m1 | 6 |" in table
    # on the tasks both have, m2: 0.25, 0.25, 1, 1 -> IQM (middle two) 0.625
    shared = {k: v for k, v in report.find_runs([tmp_path]).items() if k[1] != "Hopper-v5"}
    table = study_report.aggregate_table(shared, np.random.default_rng(0))
    assert "| m2 | 4 | 0.62 [" in table  # 0.625 printed with two decimals


def test_the_report_command_prints_its_table(tmp_path):
    # python -m analysis.report <dirs> --out <dir>, as the README and scripts/main.sh run it
    import subprocess
    import sys

    for seed in range(2):
        _fake_run(tmp_path / "runs", "mse", seed, [0.0, 5.0 + seed], [0.0, 0.0])
    result = subprocess.run(
        [sys.executable, "-m", "analysis.report", str(tmp_path / "runs"), "--out",
         str(tmp_path / "out")],
        cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True, timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert "| sac | Toy-v0 | mse | 2 | 5.5 [" in result.stdout
    assert (tmp_path / "out" / "returns.png").is_file()


def test_report_leaves_out_unfinished_runs_and_lists_them(tmp_path):
    # three seeds finished at 3,000 frames; a fourth killed at 2,000 of its 3,000 would enter
    # the table with its 2,000-frame return as a "final" one
    for seed in range(3):
        _fake_run(tmp_path / "runs", "mse", seed, [0.0, 5.0, 10.0], [0.0] * 3)
    _fake_run(tmp_path / "runs", "mse", 3, [0.0, 100.0], [0.0] * 2, total=3000)
    report.make_report([tmp_path / "runs"], tmp_path / "out")
    table = (tmp_path / "out" / "results.md").read_text()
    assert "| sac | Toy-v0 | mse | 3 | 10.0 [10.0, 10.0] | 10.0 |" in table
    assert "Left out, not finished (1" in table and "seed3" in table


def test_a_run_without_collector_total_frames_reads_its_preset_budget():
    # the first study's run.json predates collector.total_frames: its preset's budget says
    info = {"preset": "cpu", "config": {"collector": {"frames_per_batch": 50},
                                        "env": {"budget": {"cpu": {"total_frames": 10000},
                                                           "paper": {"total_frames": 5000000}}}}}
    assert report.total_frames(info) == 10000
    assert report.total_frames({"config": {"collector": {"total_frames": 7}}}) == 7
    assert report.total_frames({"config": {}}) is None


def test_normalised_scores_refuse_a_task_where_no_run_ends_above_r0(tmp_path):
    # first evaluations 100, finals 50 and 10: R_top - R_0 < 0 would score the worse run higher
    for seed in range(3):
        _fake_run(tmp_path, "a", seed, [100.0, 50.0], [1.0, 1.0], env="A")
        _fake_run(tmp_path, "b", seed, [100.0, 10.0], [1.0, 1.0], env="A")
    with pytest.raises(ValueError, match=r"sac/A: no run's final return \(50 at best\) exceeds "
                                         r"R_0 = 100"):
        study_report.normalised_scores(report.find_runs([tmp_path]))


def test_study_report_fills_the_results_page_blocks():
    """The page's prose stays; each marked block gets its table, however often it is refilled;
    a block name the report does not make is refused with the accepted names."""
    page = ("# Results\n\nprose before\n<!-- report:q1_aggregate -->\nold numbers\n"
            "<!-- /report:q1_aggregate -->\nprose after\n")
    once = study_report.fill_blocks(page, {"q1_aggregate": "| new |\n"})
    assert once == ("# Results\n\nprose before\n<!-- report:q1_aggregate -->\n| new |\n"
                    "<!-- /report:q1_aggregate -->\nprose after\n")
    assert study_report.fill_blocks(once, {"q1_aggregate": "| new |\n"}) == once
    with pytest.raises(ValueError, match=r"\['q9'\].*accepted: \['q1_aggregate'\]"):
        study_report.fill_blocks("<!-- report:q9 -->\nx\n<!-- /report:q9 -->\n",
                                 {"q1_aggregate": ""})


def test_study_dynamics_keeps_two_questions_cells_on_one_task_apart(tmp_path):
    """Q2 and its longer version both have an AHL cell on the same game: Q4 shows both."""
    _fake_run(tmp_path / "q2", "ahl_gauss", 0, [0.0, 1.0], [1.0, 2.0], env="Breakout")
    _fake_run(tmp_path / "q2_long", "ahl_gauss", 0, [0.0, 1.0], [1.0, 3.0], env="Breakout")
    _fake_run(tmp_path / "q2_long", "mse", 0, [0.0, 1.0], [0.0, 0.0], env="Breakout")
    cells = study_report.ahl_cells({"q2": tmp_path / "q2", "q2_long": tmp_path / "q2_long"})
    assert set(cells) == {("sac", "Breakout", "ahl_gauss"),
                          ("sac", "Breakout", "ahl_gauss (100k frames)")}
    table = study_report.dynamics_table(cells)
    assert "| ahl_gauss | 1 | 1 -> 2 |" in table
    assert "| ahl_gauss (100k frames) | 1 | 1 -> 3 |" in table


def _study2_run(root: Path, env: str, label: str, seed: int, final: float, *, total: int = 2000,
                last: int = 2000, interval=(-10.0, 10.0), targets=(0.0, 5.0), v_max=None):
    """A run of the second study: run.json as the recipes write it, evaluations at 1000 and
    ``last`` frames (first 0, then ``final``), and the support and target logs."""
    run = root / env / label / f"seed{seed}"
    for d in ("eval", "train"):
        (run / "logs" / "scalars" / d).mkdir(parents=True)
    (run / "run.json").write_text(json.dumps({
        "algo": "sac", "env": env, "loss": label.split("_pm")[0], "label": label, "seed": seed,
        "config": {"collector": {"total_frames": total}}}))
    scalars = run / "logs" / "scalars"
    (scalars / "eval" / "return.csv").write_text(f"1000,0.0\n{last},{final}\n")
    highs = v_max or [interval[1]] * 2
    steps = [1000 * (i + 1) for i in range(len(highs))]
    series = {"v_min": [interval[0]] * len(highs), "v_max": highs,
              "target_min": [targets[0]] * len(highs), "target_max": [targets[1]] * len(highs),
              "projection_error": [1.0] * len(highs)}
    for name, values in series.items():
        (scalars / "train" / f"{name}.csv").write_text(
            "".join(f"{s},{v}\n" for s, v in zip(steps, values, strict=True)))


def test_study2_counts_only_complete_runs(tmp_path):
    from analysis import study2_report

    _study2_run(tmp_path, "A", "mse", 0, 1.0)
    _study2_run(tmp_path, "A", "mse", 1, 1.0, last=1500)  # killed before its last evaluation
    groups, unfinished = study2_report.complete(report.find_runs([tmp_path]))
    assert [len(v) for v in groups.values()] == [1]
    assert [p.name for p in unfinished] == ["seed1"]


def test_study2_support_measures_hand_worked(tmp_path):
    """Interval [-10, 10], targets [0, 5]: a quarter of the width lies inside the targets' range
    and the width is 4x the range. v_max logged 1, 5, 4, 4.5, 3 moved back twice (5 -> 4 and
    4.5 -> 3), by 2.5 in all, with v_min at 0 and a final width of 3: 2.5 / 3 widths."""
    from analysis import study2_report

    _study2_run(tmp_path, "A", "two_sided_pm1", 0, 1.0)
    run = tmp_path / "A" / "two_sided_pm1" / "seed0"
    frames, inside = study2_report.inside_fraction(run)
    np.testing.assert_allclose(inside, [0.25, 0.25])
    assert study2_report.width_ratio(run) == pytest.approx(4.0)
    v_max = np.array([1.0, 5.0, 4.0, 4.5, 3.0])
    times, distance = study2_report.moves_back(v_max, -1, v_max - 0.0)
    assert (times, distance) == (2, pytest.approx(2.5 / 3.0))
    assert study2_report.moves_back(v_max, +1, v_max)[0] == 2  # as a lower end: 1->5, 4->4.5


def test_study2_oracle_and_iqm_against_hand_computation(tmp_path):
    """The oracle takes per task the grid cell of the best mean score; rliable's IQM of a
    runs x tasks matrix equals the 25%-trimmed mean of its entries."""
    from scipy.stats import trim_mean

    from analysis import study2_report

    finals = {"hl_gauss_pm10": {"A": [10, 20], "B": [90, 100]},
              "hl_gauss_pm1000": {"A": [30, 40], "B": [0, 10]},
              "two_sided_pm1": {"A": [35, 5], "B": [80, 100]}}
    for label, per_env in finals.items():
        for env, values in per_env.items():
            for seed, v in enumerate(values):
                _study2_run(tmp_path, env, label, seed, float(v))
    scores = study2_report.score_matrices(report.find_runs([tmp_path]))
    tasks = ["sac/A", "sac/B"]
    x, chosen = study2_report.oracle(scores, tasks)
    assert chosen == "A: hl_gauss_pm1000; B: hl_gauss_pm10"
    np.testing.assert_allclose(x, [[0.75, 0.9], [1.0, 1.0]])  # A: /40, B: /100 (first evals 0)
    table = study2_report.aggregate_table(
        {"two_sided_pm1": study2_report.as_matrix(scores["two_sided_pm1"], tasks)})
    expected = trim_mean([35 / 40, 5 / 40, 0.8, 1.0], 0.25)
    assert f"| two_sided_pm1 | 2 x 2 | {expected:.3f} [" in table


def test_study2_report_is_byte_identical_when_rerun(tmp_path):
    """The whole report from logs, twice: the same figures and tables to the byte, and the
    results page's report2 blocks filled without touching part one's report blocks."""
    import subprocess
    import sys

    logs = tmp_path / "logs" / "q1"
    for seed in range(3):
        for label, final in (("mse", 100.0), ("hl_gauss_pm10", 50.0 + seed),
                             ("hl_gauss_pm1000", 80.0 + seed), ("two_sided_pm1", 90.0 - seed)):
            for env in ("Hopper-v5", "Walker2d-v5"):
                _study2_run(logs, env, label, seed, final + 10 * seed, v_max=[1.0, 6.0, 5.0])
    page = tmp_path / "results.md"
    page.write_text("<!-- report:q1_tasks -->\nold\n<!-- /report:q1_tasks -->\n"
                    "<!-- report2:q1_claim -->\n<!-- /report2:q1_claim -->\n")
    outputs = []
    for k in range(2):
        out = tmp_path / f"out{k}"
        subprocess.run([sys.executable, "-m", "analysis.study2_report", str(tmp_path / "logs"),
                        "--out", str(out), "--results", str(page), "--reps", "100"], check=True,
                       capture_output=True, cwd=Path(__file__).resolve().parents[1])
        files = sorted(p for p in out.rglob("*") if p.is_file())
        outputs.append({p.relative_to(out): p.read_bytes() for p in files})
    assert outputs[0] == outputs[1]
    assert Path("figures/study2/q1/profiles.png") in outputs[0]
    text = page.read_text()
    assert "old" in text and "two_sided_pm1" in text and "Oracle" in text


def test_study2_task_rows_do_not_move_when_a_method_is_added(tmp_path):
    """Each row of part two's per-task table draws its bootstrap interval from its own
    generator: adding a cell (a later session's runs) leaves the rows already reported as they
    were, to the byte, while part one's shared-generator table is unchanged in behaviour."""
    logs = tmp_path / "logs"
    for seed in range(8):  # uneven finals: the interval's ends depend on the draws
        _study2_run(logs, "Hopper-v5", "two_sided_pm1", seed, 90.0 + 31.4159 * seed**1.37)

    def rows(out: Path) -> dict[str, str]:
        groups = report.find_runs([logs])
        report.make_report([], out, groups=groups, stable_rows=True)
        lines = (out / "results.md").read_text().splitlines()[2:]
        return {line.split("|")[3].strip(): line for line in lines}

    before = rows(tmp_path / "a")
    for seed in range(8):
        _study2_run(logs, "Hopper-v5", "mse", seed, 40.0 + 13.7 * seed**1.21)
    after = rows(tmp_path / "b")
    assert set(after) == {"two_sided_pm1", "mse"}
    assert after["two_sided_pm1"] == before["two_sided_pm1"]


def test_study2_dynamics_tables_keep_every_moving_method_and_start():
    """Q4 and Q5 read the cells whose interval moves, whatever their start or scale tag
    (``_pm1000``, ``_x0.01``, ``_first``: the two-sided support placed on the first batch), and
    leave the fixed intervals out."""
    from analysis import study2_report

    labels = [
        "two_sided_pm1000", "two_sided_first_x0.01", "dysel_x1", "running_stats_x100",
        "hl_gauss_pm10", "hl_gauss_x1", "mse_x1", "simba_v2_x1",
    ]
    groups = {("dqn", "CartPole-v1", label): [] for label in labels}
    kept = sorted(k[2] for k in study2_report._moving(groups))
    assert kept == ["dysel_x1", "running_stats_x100", "two_sided_first_x0.01", "two_sided_pm1000"]


def test_study2_q3_aggregates_each_environment_on_its_own(tmp_path):
    """Q3's aggregate is per environment: Pendulum cells that only some methods have do not drop
    CartPole's other methods from CartPole's aggregate. CartPole: mse's finals 10, 20, 30 at
    both scales over the best final 40 (first evaluations 0) give scores .25, .5, .75 twice,
    whose IQM (25%-trimmed mean of the six) is 0.5; Pendulum's only method scores 1 everywhere."""
    from analysis import study2_report

    logs = tmp_path / "q3"
    for seed, final in enumerate((10.0, 20.0, 30.0)):
        for scale in ("x1", "x100"):
            _study2_run(logs, "CartPole-v1", f"mse_{scale}", seed, final)
            _study2_run(logs, "CartPole-v1", f"two_sided_{scale}", seed, 40.0)
        _study2_run(logs, "Pendulum-v1", "two_sided_x1", seed, 7.0)
    named: dict[str, str] = {}
    groups, _ = study2_report.complete(report.find_runs([logs]))
    study2_report.question("q3", groups, tmp_path / "figures", named, reps=100)
    cartpole, pendulum = named["q3_aggregate"].split("Pendulum-v1, over its reward scales:")
    assert cartpole.startswith("CartPole-v1, over its reward scales:")
    assert "| mse | 3 x 2 | 0.500 [" in cartpole and "| two_sided | 3 x 2 | 1.000 [" in cartpole
    assert "| two_sided | 3 x 1 | 1.000 [" in pendulum and "mse" not in pendulum
    assert "Not in the aggregate" not in named["q3_aggregate"]
    for env in ("CartPole-v1", "Pendulum-v1"):
        assert (tmp_path / "figures" / "q3" / f"profiles_{env}.png").stat().st_size > 1000


def test_a_diverged_run_is_logged_complete_and_scores_as_no_learning(tmp_path):
    """A seed whose final evaluation is NaN (a NaN action gives NaN rewards) has that row in
    its log, so the study counts it as finished, and it scores 0, the untrained level, instead
    of being dropped (which would favour unstable methods) or poisoning the task's R_top."""
    from omegaconf import OmegaConf

    from analysis import study2_report
    from recipes.logs import log_metrics, make_logger

    for seed, final in ((0, 10.0), (1, float("nan")), (2, 5.0)):
        _study2_run(tmp_path, "A", "mse", seed, 0.0)
        run = tmp_path / "A" / "mse" / f"seed{seed}"
        (run / "logs" / "scalars" / "eval" / "return.csv").unlink()
        logger = make_logger(OmegaConf.create({"logger": {"backend": "csv"}}), run)
        log_metrics(logger, {"eval/return": 0.0}, 1000)
        log_metrics(logger, {"eval/return": final}, 2000)
    groups, unfinished = study2_report.complete(report.find_runs([tmp_path]))
    assert unfinished == [] and [len(v) for v in groups.values()] == [3]
    scores = study2_report.score_matrices(groups)
    # R_0 = 0 (every first evaluation), R_top = 10 (the best finite final)
    np.testing.assert_allclose(scores["mse"]["sac/A"], [1.0, 0.0, 0.5])


def test_a_run_reached_through_two_roots_counts_once(tmp_path):
    """``report runs runs/Toy-v0``: the runs under both roots are found twice and counted once
    (every seed counted twice before, in the table, the bands and the IQM)."""
    for seed in range(2):
        _fake_run(tmp_path / "runs", "mse", seed, [0.0, 10.0 * (seed + 1)], [0.0] * 2)
    groups = report.find_runs([tmp_path / "runs", tmp_path / "runs" / "Toy-v0"])
    assert {key: len(runs) for key, runs in groups.items()} == {("sac", "Toy-v0", "mse"): 2}


def test_two_copies_of_a_seed_in_one_group_are_refused(tmp_path):
    _fake_run(tmp_path / "a", "mse", 0, [0.0, 10.0], [0.0] * 2)
    _fake_run(tmp_path / "b", "mse", 0, [0.0, 20.0], [0.0] * 2)
    with pytest.raises(ValueError, match="are both seed 0 of sac/Toy-v0/mse"):
        report.find_runs([tmp_path / "a", tmp_path / "b"])


def test_finished_runs_of_different_lengths_in_one_group_are_refused(tmp_path):
    """Their "final" returns would be taken at 2,000 and 4,000 frames and averaged (and the
    curve cut to the shorter one's frames)."""
    _fake_run(tmp_path / "runs", "mse", 0, [0.0, 10.0], [0.0] * 2)
    _fake_run(tmp_path / "runs", "mse", 1, [0.0, 5.0, 8.0, 500.0], [0.0] * 4)
    with pytest.raises(ValueError, match=r"different lengths: .*seed0 \(2000 frames\), .*seed1 "
                                         r"\(4000 frames\)"):
        report.make_report([tmp_path / "runs"], tmp_path / "out")


def test_a_methods_performance_profile_band_does_not_move_when_another_is_added():
    from analysis import study2_report

    rng = np.random.default_rng(0)
    a, b = rng.uniform(0, 1, (5, 2)), rng.uniform(0, 1, (5, 2))
    taus = np.linspace(0.0, 1.0, 5)
    alone = study2_report.performance_profiles({"a": a}, taus, reps=200)
    both = study2_report.performance_profiles({"b": b, "a": a}, taus, reps=200)
    np.testing.assert_array_equal(alone[0]["a"], both[0]["a"])
    np.testing.assert_array_equal(alone[1]["a"], both[1]["a"])


def test_a_diverged_seed_is_counted_apart_in_the_report_table(tmp_path):
    """One of three seeds ends with a NaN return: the row's statistics are the finite seeds'
    (it read nan [nan, nan], and sorting on NaN left the row order undefined), and the seeds
    column says one diverged."""
    for seed, final in enumerate([10.0, 20.0, float("nan")]):
        _fake_run(tmp_path / "runs", "mse", seed, [0.0, final], [0.0] * 2)
    _fake_run(tmp_path / "runs", "hl_gauss", 0, [0.0, 50.0], [0.0] * 2)
    report.make_report([tmp_path / "runs"], tmp_path / "out")
    table = (tmp_path / "out" / "results.md").read_text().splitlines()
    rows = [line for line in table if line.startswith("| sac")]
    assert rows[0].startswith("| sac | Toy-v0 | hl_gauss | 1 |")
    assert rows[1].startswith("| sac | Toy-v0 | mse | 2 (+1 diverged) | 15.0 [")


def test_study2_aggregate_names_the_seeds_its_matrix_leaves_out(tmp_path):
    """rliable takes runs x tasks: a method with 3 complete seeds on A and 2 on B is
    aggregated over 2 x 2, and the table names the seed of A left out (it was dropped
    silently)."""
    from analysis import study2_report

    for env, values in (("A", [10.0, 20.0, 30.0]), ("B", [50.0, 60.0])):
        for seed, v in enumerate(values):
            _study2_run(tmp_path, env, "two_sided_pm1", seed, v)
    table, _, _ = study2_report._aggregate(
        report.find_runs([tmp_path]), "t", tmp_path / "profiles.png", reps=50
    )
    assert "| two_sided" in table and " 2 x 2 |" in table
    assert "left out of its aggregate" in table and "on sac/A: 1" in table


def test_study2_inside_curves_align_runs_by_frame():
    """Runs that logged at different frames are compared at the frames all of them logged (the
    plot stacked them by row: the value at 2,000 frames of one run beside another's at 1,500)."""
    from analysis import report, study2_report

    assert study2_report.on_common_frames is report.on_common_frames  # one alignment for both
    a = (np.array([1000, 2000, 3000]), np.array([0.1, 0.2, 0.3]))
    b = (np.array([1000, 1500, 2000, 3000]), np.array([0.5, 0.6, 0.7, 0.8]))
    grid, values = report.on_common_frames([a, b])
    np.testing.assert_array_equal(grid, [1000, 2000, 3000])
    np.testing.assert_allclose(values, [[0.1, 0.2, 0.3], [0.5, 0.7, 0.8]])
    assert report.on_common_frames([]) is None


def test_the_report_table_takes_the_iqm_not_the_mean(tmp_path):
    """Finals 0, 1, 2, 100 (hand-worked): the mean is 25.75, the IQM the mean of the middle two,
    1.5 (the other table fixtures have IQM = mean, so swapping one for the other went
    unnoticed)."""
    for seed, final in enumerate([0.0, 1.0, 2.0, 100.0]):
        _fake_run(tmp_path / "runs", "mse", seed, [0.0, final], [0.0] * 2)
    report.make_report([tmp_path / "runs"], tmp_path / "out")
    table = (tmp_path / "out" / "results.md").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| sac | Toy-v0 | mse"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[3] == "4" and cells[4].startswith("25.8 [") and cells[5] == "1.5"


def test_the_aggregate_says_how_each_task_was_normalised():
    """A MuJoCo task without D4RL reference returns (Swimmer) falls back to its own runs'
    range, not comparable with another study's: the note under the table says which tasks
    took which (it was silent)."""
    note = study_report.normalisation_note(["sac/Hopper-v5", "sac/Swimmer-v5", "dqn/Breakout"])
    d4rl, own = note.strip().removeprefix("Scores normalised by ").split("; by ")
    assert d4rl == "D4RL's random and expert returns on sac/Hopper-v5"
    assert own.endswith("on sac/Swimmer-v5, dqn/Breakout.")
    assert study_report.d4rl_reference("sac/Hopper-v5") == study_report.D4RL_REFERENCE["Hopper"]


@pytest.mark.parametrize("lines", [report.LEGEND_INSIDE, report.LEGEND_INSIDE + 1])
def test_a_long_legend_goes_beside_its_panel_clear_of_the_next(lines):
    """Up to LEGEND_INSIDE labelled lines the legend stays inside its panel; beyond, it lies to
    the right of the axes (Q3's 33 lines inside covered the curves, and tight_layout squeezed
    the panel to a strip), inside the figure and left of the next panel of the row."""
    fig, axes = report._figure(2)
    for ax in axes:
        for i in range(lines):
            ax.plot([0, 1], [i, i], label=f"method {i}")
        report._finish_panel(ax, "title", "return", 8)
    fig.tight_layout()  # as _save lays the panels out
    fig.canvas.draw()
    legend = axes[0].get_legend().get_window_extent()
    first, second = (ax.get_window_extent() for ax in axes)
    if lines > report.LEGEND_INSIDE:
        assert first.x1 < legend.x0 and legend.x1 < second.x0
        assert axes[1].get_legend().get_window_extent().x1 <= fig.bbox.x1
    else:
        assert first.x0 <= legend.x0 and legend.x1 <= first.x1
