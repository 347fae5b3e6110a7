"""The Hydra recipes end to end: every loss runs, bad combinations fail early, runs resume after
being killed, seeds repeat, and the report reads what the runs wrote."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"
sys.path.insert(0, str(RECIPES))

import common  # noqa: E402
import dqn  # noqa: E402
import report  # noqa: E402
import sac  # noqa: E402
import td3  # noqa: E402

BUILDERS = {"dqn": dqn.build, "sac": sac.build, "td3": td3.build}
PYTHON = sys.executable
ENV = {**os.environ, "RL_WARNINGS": "False", "OMP_NUM_THREADS": "1"}


def tiny(algo: str, run_dir: Path, *overrides: str):
    """A composed config with a budget of a few hundred frames."""
    with initialize_config_dir(config_dir=str(RECIPES / "conf"), version_base="1.3"):
        return compose(
            config_name=algo,
            overrides=[
                f"+run_dir={run_dir}",
                f"env.budget.cpu.total_frames={200 if algo == 'dqn' else 150}",
                "env.budget.cpu.init_random_frames=50",
                "env.budget.cpu.log_every=50",
                "env.budget.cpu.eval_every=100",
                "env.budget.cpu.checkpoint_every=100",
                "logger.eval_episodes=1",
                "logger.progress=false",
                "optim.batch_size=16",
                "network.hidden=[16]",
                "network.num_bins=11",
                *(
                    []
                    if algo == "dqn"
                    else ["collector.frames_per_batch=25", "optim.updates_per_batch=5"]
                ),
                *overrides,
            ],
        )


CASES = [(algo, loss) for algo in ("dqn", "sac", "td3") for loss in common.LOSSES[algo]]


@pytest.mark.parametrize("algo,loss", CASES)
def test_every_loss_trains_and_logs(algo, loss, tmp_path):
    cfg = tiny(algo, tmp_path, f"loss={loss}")
    metrics = common.train(cfg, algo, BUILDERS[algo])
    assert metrics["frames"] == cfg.env.budget.cpu.total_frames
    assert np.isfinite(metrics["eval/return"])
    scalars = tmp_path / "logs" / "scalars"
    logged = {str(p.relative_to(scalars))[:-4] for p in scalars.rglob("*.csv")}
    assert {"eval/return", "time/fps", "time/updates_per_second"} <= logged
    critic_loss = "train/loss" if algo == "dqn" else "train/loss_qvalue"
    assert critic_loss in logged
    # every method logs the range of its Bellman targets; all but MSE (which has no support)
    # log the support diagnostics too
    for key in ("target_min", "target_max"):
        assert f"train/{key}" in logged, key
    if loss != "mse":
        for key in (
            "v_min",
            "v_max",
            "projection_error",
            "truncated_mass",
            "out_of_range_fraction",
        ):
            assert f"train/{key}" in logged, key
    assert (tmp_path / "checkpoints" / "latest").is_file()
    info = json.loads((tmp_path / "run.json").read_text())
    assert (info["algo"], info["loss"]) == (algo, loss)


@pytest.mark.parametrize("algo,env", [
    ("dqn", ["env=minatar", "env.name=Breakout"]),
    ("dqn", ["env=minatar", "env.name=SpaceInvaders", "loss=c51"]),
    ("dqn", ["env=atari", "env.name=Pong", "env.max_episode_steps=200"]),
    ("sac", ["env=mujoco", "env.name=HalfCheetah-v5", "env.max_episode_steps=100"]),
    ("td3", ["env=dmc", "env.domain=finger", "env.task=spin", "env.max_episode_steps=100"]),
])
def test_every_environment_kind_runs(algo, env, tmp_path):
    kind = env[0].split("=")[1]
    cfg = tiny(algo, tmp_path, *env, "env.budget.cpu.buffer_size=1000")
    assert cfg.env.kind == ("gym" if kind == "mujoco" else kind)
    metrics = common.train(cfg, algo, BUILDERS[algo])
    assert np.isfinite(metrics["eval/return"])


@pytest.mark.parametrize("options", [
    ["replay_buffer.prioritized=true"],
    ["replay_buffer.storage=memmap", "logger.backend=tensorboard"],
    ["collector.num_workers=2"],
])
def test_collector_buffer_and_logger_options(options, tmp_path):
    cfg = tiny("dqn", tmp_path, *options)
    assert np.isfinite(common.train(cfg, "dqn", dqn.build)["eval/return"])


@pytest.mark.parametrize(
    "algo,override,message",
    [
        ("sac", "loss=c51", "loss=c51 is not available in the sac recipe; valid choices: mse,"),
        ("td3", "loss=c51", "valid choices: mse, hl_gauss, ahl_gauss"),
        (
            "dqn",
            "env=pendulum",
            "the dqn recipe needs discrete actions: env=cartpole, minatar, atari",
        ),
        (
            "sac",
            "env=minatar",
            "the sac recipe needs continuous actions: env=pendulum, mujoco, dmc",
        ),
        ("sac", "preset=huge", "preset=huge is unknown; valid choices: cpu, paper"),
    ],
)
def test_invalid_combinations_fail_before_any_environment(algo, override, message, tmp_path):
    result = subprocess.run(
        [PYTHON, str(RECIPES / f"{algo}.py"), override, f"hydra.run.dir={tmp_path}"],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=300,
    )
    assert result.returncode != 0
    assert message in result.stderr
    assert not (tmp_path / "run.json").exists()  # nothing ran


def test_same_seed_repeats(tmp_path):
    """Relaunching a command with the same seed repeats the run up to float rounding: CPU
    reductions are not bitwise repeatable across processes (about 1e-7 relative per op), and
    the difference grows with the updates (measured up to 1.1e-5 relative after 1,500 frames),
    so 1e-3 here; another seed differs by more than 1e-2."""
    curves = {}
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        subprocess.run(
            [
                PYTHON,
                str(RECIPES / "dqn.py"),
                f"hydra.run.dir={tmp_path / name}",
                f"seed={seed}",
                "env.budget.cpu.total_frames=1500",
                "env.budget.cpu.log_every=500",
                "env.budget.cpu.eval_every=1500",
                "logger.progress=false",
                "logger.eval_episodes=2",
            ],
            check=True,
            capture_output=True,
            env=ENV,
            timeout=600,
        )
        curves[name] = {
            key: report.read_scalar(tmp_path / name, key)[1]
            for key in ("train/loss", "train/v_max", "train/return", "eval/return")
        }
    for key, values in curves["a"].items():
        np.testing.assert_allclose(values, curves["b"][key], rtol=1e-3, err_msg=key)
    assert not np.allclose(curves["a"]["train/loss"], curves["c"]["train/loss"], rtol=1e-2)


def _wait_for_checkpoint(run_dir: Path, proc: subprocess.Popen, min_frames: int, timeout: float):
    pointer = run_dir / "checkpoints" / "latest"
    deadline = time.time() + timeout
    while time.time() < deadline:
        assert proc.poll() is None, proc.stdout.read()
        if pointer.is_file():
            frames = int(pointer.read_text().strip().split("_")[1])
            if frames >= min_frames:
                return frames
        time.sleep(0.2)
    raise TimeoutError("no checkpoint written")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_killed_run_resumes_from_its_checkpoint(sig, tmp_path):
    command = [
        PYTHON,
        str(RECIPES / "dqn.py"),
        f"hydra.run.dir={tmp_path}",
        "env.budget.cpu.total_frames=6000",
        "env.budget.cpu.init_random_frames=200",
        "env.budget.cpu.checkpoint_every=1000",
        "env.budget.cpu.log_every=500",
        "env.budget.cpu.eval_every=100000",
        "logger.progress=false",
        "logger.eval_episodes=1",
        "network.hidden=[32]",
    ]
    proc = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV
    )
    _wait_for_checkpoint(tmp_path, proc, 2000, timeout=600)
    proc.send_signal(sig)
    output = proc.communicate(timeout=300)[0]
    pointer = (tmp_path / "checkpoints" / "latest").read_text().strip()
    saved = int(pointer.split("_")[1])
    if sig == signal.SIGTERM:
        assert f"checkpoint written at {saved} frames" in output
    assert saved < 6000
    resumed = subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=900)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert f"at {saved} frames" in resumed.stdout
    final = int((tmp_path / "checkpoints" / "latest").read_text().strip().split("_")[1])
    assert final == 6000
    # the curves continue from the saved frame without duplicated or missing steps
    steps = [
        int(line.split(",")[0])
        for line in (tmp_path / "logs" / "scalars" / "train" / "updates.csv")
        .read_text()
        .splitlines()
    ]
    assert steps == sorted(set(steps)) and steps[-1] == 6000


def _fake_run(root: Path, loss: str, seed: int, returns: list[float], v_max: list[float],
              env: str = "Toy-v0", info: dict | None = None):
    run = root / env / f"{loss}{(info or {}).get('label', '')}" / f"seed{seed}"
    (run / "logs" / "scalars" / "eval").mkdir(parents=True)
    (run / "logs" / "scalars" / "train").mkdir(parents=True)
    (run / "run.json").write_text(
        json.dumps({"algo": "sac", "env": env, "loss": loss, "seed": seed, "preset": "cpu",
                    **(info or {})})
    )
    steps = [1000 * (i + 1) for i in range(len(returns))]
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
    import study_report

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
    # m2: 0.25, 0.25, 1, 1 -> IQM (middle two) 0.625; m1 without Hopper: 0.5, 1, 0, 0
    assert "| m2 | 4 | 0.62 [" in table  # 0.625 printed with two decimals
    assert "| m1 | 6 |" in table


def test_study_report_fills_the_results_page_blocks():
    """The page's prose stays; each marked block gets its table, however often it is refilled;
    a block name the report does not make is refused with the accepted names."""
    import study_report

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
    import study_report

    _fake_run(tmp_path / "q2", "ahl_gauss", 0, [0.0, 1.0], [1.0, 2.0], env="Breakout")
    _fake_run(tmp_path / "q2_long", "ahl_gauss", 0, [0.0, 1.0], [1.0, 3.0], env="Breakout")
    _fake_run(tmp_path / "q2_long", "mse", 0, [0.0, 1.0], [0.0, 0.0], env="Breakout")
    cells = study_report.ahl_cells({"q2": tmp_path / "q2", "q2_long": tmp_path / "q2_long"})
    assert set(cells) == {("sac", "Breakout", "ahl_gauss"),
                          ("sac", "Breakout", "ahl_gauss (100k frames)")}
    table = study_report.dynamics_table(cells)
    assert "| ahl_gauss | 1 | 1 -> 2 |" in table
    assert "| ahl_gauss (100k frames) | 1 | 1 -> 3 |" in table
