"""The update-speed benchmark: its ratios are medians of per-round ratios with their quartiles,
and every method's update runs (eagerly; ``--compile`` wraps the same step in TorchRL's
``compile_with_warmup``, which ``tests/test_compile.py`` covers through the recipes)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import update_speed as bench  # noqa: E402


def test_report_gives_the_median_and_quartiles_of_per_round_ratios():
    # per-round ratios to mse 2, 2, 3, 4: median 2.5, quartiles 2 and 3.25 (inclusive method);
    # the ratio of the medians (5 / 2) happens to agree, the spread it would hide does not
    times = {"mse": [1.0, 2.0, 2.0, 2.0], "hl_gauss": [2.0, 4.0, 6.0, 8.0]}
    lines = bench.report("sac", 11, times)
    assert lines[1].split()[3:] == ["5.00", "2.500", "[2.000,", "3.250]", "1.000", "[1.000,",
                                    "1.000]"]


@pytest.mark.parametrize("algo", ["sac", "td3", "dqn"])
def test_every_method_updates(algo):
    methods = bench.METHODS
    times = bench.time_algo(algo, 11, repeats=2, steps=1, methods=methods)
    assert set(times) == set(methods)
    assert all(len(t) == 2 and min(t) > 0 for t in times.values())


def test_mse_bins_regresses_the_mean_of_as_many_outputs_as_bins():
    import torch

    critic = bench._critic("mse_bins", 11, None)
    obs, act = torch.randn(4, bench.OBS), torch.randn(4, bench.ACT)
    inner = critic.module.net
    assert inner[-1].out_features == 11
    torch.testing.assert_close(critic.module(obs, act), inner(obs, act).mean(-1, keepdim=True))
    per_action = bench._MeanOfOutputs(torch.nn.Identity(), actions=3)
    x = torch.arange(12.0).reshape(2, 6)  # 3 actions x 2 outputs: means of consecutive pairs
    torch.testing.assert_close(per_action(x), torch.tensor([[0.5, 2.5, 4.5], [6.5, 8.5, 10.5]]))


@pytest.mark.parametrize(
    ("flag", "value", "minimum"),
    [("--repeats", "0", 1), ("--steps", "0", 1), ("--threads", "0", 1), ("--bins", "1", 2)],
)
def test_out_of_range_flags_are_refused_naming_the_flag(flag, value, minimum, capsys):
    with pytest.raises(SystemExit):
        bench.main([flag, value])
    err = capsys.readouterr().err
    assert f"argument {flag}: must be an integer >= {minimum}, got {value}" in err


def test_the_cpu_clock_is_refused_with_several_threads(capsys):
    with pytest.raises(SystemExit):
        bench.main(["--clock", "cpu", "--threads", "2"])
    assert "--clock cpu needs --threads 1" in capsys.readouterr().err


def test_a_compiled_update_leaves_the_target_update_outside(monkeypatch):
    """``--compile`` compiles the loss, backward and optimizer step, not the target update:
    HardUpdate's Python counter would make every call recompile (DQN ran out of
    recompilations in its first round). The compiled function (recorded, not compiled here)
    leaves the counter alone; the update steps it once."""
    wrapped = []
    monkeypatch.setattr(bench, "compile_with_warmup", lambda f, warmup: wrapped.append(f) or f)
    parts = bench.ALGOS["dqn"]
    seen = {}

    def recording(method, bins):
        loss, optim, updater, batch_fn = parts(method, bins)
        seen["updater"] = updater
        return loss, optim, updater, batch_fn

    monkeypatch.setitem(bench.ALGOS, "dqn", recording)
    step, batch_fn = bench.make_update("dqn", "hl_gauss", 11, compile=True)
    (learn,) = wrapped
    batch = batch_fn()
    learn(batch)
    assert seen["updater"].counter == 0
    step(batch)
    assert seen["updater"].counter == 1


def test_a_tiny_cpu_clock_run_prints_every_method(capsys):
    # --clock cpu --threads 1, the README's command for a shared machine
    import torch

    threads = torch.get_num_threads()
    try:
        bench.main(["--algos", "sac", "--bins", "11", "--repeats", "2", "--steps", "1",
                    "--threads", "1", "--clock", "cpu", "--methods", "mse", "hl_gauss"])
    finally:
        torch.set_num_threads(threads)  # process-wide: the worker's later tests keep theirs
    lines = capsys.readouterr().out.splitlines()
    assert "1 threads" in lines[0] and "cpu ms per update" in lines[0]
    rows = [line.split() for line in lines[2:]]
    assert [r[2] for r in rows] == ["mse", "hl_gauss"] and rows[0][4] == "1.000"


def test_diagnostics_variants_are_the_categorical_losses_without_diagnostics(capsys):
    """``--diagnostics off|both`` times each categorical method built with
    ``log_diagnostics=False`` (``<method>-nodiag``), compared with ``hl_gauss-nodiag`` where
    that was timed; the MSE losses are TorchRL's own, as they are."""
    assert bench.labels(("mse", "hl_gauss", "ahl_gauss"), "on") == ("mse", "hl_gauss", "ahl_gauss")
    assert bench.labels(("mse", "ahl_gauss"), "off") == ("mse", "ahl_gauss-nodiag")
    assert bench.labels(("mse_bins", "hl_gauss"), "both") == (
        "mse_bins",
        "hl_gauss",
        "hl_gauss-nodiag",
    )
    step, batch_fn = bench.make_update("sac", "ahl_gauss-nodiag", 11)
    batch = batch_fn()
    step(batch)
    parts = bench.ALGOS["sac"]("ahl_gauss", 11, False)
    assert parts[0].log_diagnostics is False
    times = {"mse": [1.0, 1.0], "hl_gauss": [2.0, 2.0], "hl_gauss-nodiag": [1.5, 1.5],
             "ahl_gauss-nodiag": [1.5, 3.0]}
    line = bench.report("sac", 11, times)[-1].split()
    assert line[2] == "ahl_gauss-nodiag" and line[-3] == "1.500"  # median of 1.0 and 2.0
    bench.main(["--algos", "sac", "--bins", "11", "--repeats", "1", "--steps", "1",
                "--methods", "mse", "ahl_gauss", "--diagnostics", "both"])
    out = capsys.readouterr().out
    assert "ahl_gauss-nodiag" in out and "ahl_gauss " in out
