"""The recipe-throughput benchmark: its ratios are medians of per-round ratios with their
interquartile range, its pipelines make the updates their recipes would, and a tiny run prints
its table."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import recipe_throughput as bench  # noqa: E402

TINY = ["network.hidden=[16]", "optim.batch_size=16", "network.num_bins=11"]


def test_ratio_is_the_median_of_per_round_ratios_with_its_iqr():
    # per-round ratios 2, 2, 3, 4: median 2.5, quartiles 2 and 3.25 (linear interpolation);
    # the ratio of the medians (5 / 2 = 2.5 here too) would hide the spread
    assert bench.ratio_stats([2, 4, 6, 8], [1, 2, 2, 2]) == pytest.approx((2.5, 2.0, 3.25))


def test_a_pipeline_makes_the_updates_its_recipe_owes(tmp_path):
    """One update per frame, as SAC's defaults, once the buffer holds a sample."""
    overrides = [*TINY, "collector.frames_per_batch=10", "optim.updates_per_batch=10"]
    p = bench.build_pipeline("sac", "ahl_gauss", "eager", "cpu", overrides, tmp_path)
    p.run(1)  # 10 frames: not yet a sample of 16
    assert (p.frames, p.updates) == (10, 0)
    assert p.run(2) > 0
    assert (p.frames, p.updates) == (30, 20)
    p.collector.shutdown()


def test_a_tiny_run_prints_the_table(capsys):
    out = bench.main(["--algos", "dqn", "--losses", "mse,ahl_gauss", "--modes", "eager",
                      "--rounds", "2", "--frames", "8", "--warmup", "1", "--set", *TINY])
    printed = capsys.readouterr().out
    assert out in printed
    rows = [line for line in out.splitlines() if line.startswith("| dqn")]
    assert [row.split(" | ")[1:3] for row in rows] == [["mse", "eager"], ["ahl_gauss", "eager"]]
    assert rows[1].split(" | ")[4].count("[") == 1  # ahl_gauss vs mse: median [IQR]


def test_unknown_choices_name_the_option_and_the_accepted_values():
    with pytest.raises(ValueError, match="--modes=jit is unknown; valid choices: eager"):
        bench.main(["--modes", "jit"])
    with pytest.raises(ValueError, match="--losses=c51 is not available in the sac recipe"):
        bench.main(["--algos", "sac", "--losses", "c51"])
    with pytest.raises(ValueError, match="--modes=cudagraphs needs --device=cuda"):
        bench.main(["--modes", "cudagraphs"])
    # the rows' labels (loss, mode, device) cannot be overridden behind their backs
    for override in ("loss=mse", "compile.enabled=false", "device=cuda"):
        with pytest.raises(ValueError, match="settings are the rows' labels"):
            bench.main(["--set", override])


def test_simba_v2_pipelines_scale_rewards_as_train_does(tmp_path, monkeypatch):
    # loss=simba_v2 divides the sampled rewards by its running scale: the benchmark's pipeline
    # observes every collected batch and hands the scaling to each update, as train() does
    from torchrl_ahl.rewards import SimbaV2RewardScaling

    calls = {"observe": 0, "scale": 0}
    observe, scale = SimbaV2RewardScaling.observe, SimbaV2RewardScaling.__call__

    def counted_observe(self, batch):
        calls["observe"] += 1
        return observe(self, batch)

    def counted_scale(self, sample):
        calls["scale"] += 1
        return scale(self, sample)

    monkeypatch.setattr(SimbaV2RewardScaling, "observe", counted_observe)
    monkeypatch.setattr(SimbaV2RewardScaling, "__call__", counted_scale)
    overrides = [*TINY, "collector.frames_per_batch=10", "optim.updates_per_batch=10"]
    p = bench.build_pipeline("sac", "simba_v2", "eager", "cpu", overrides, tmp_path)
    p.run(3)
    assert calls == {"observe": 3, "scale": p.updates} and p.updates == 20
    p.collector.shutdown()


@pytest.mark.parametrize("flag", ["--rounds", "--frames", "--warmup"])
def test_counts_below_one_are_refused_naming_the_flag(flag, capsys):
    with pytest.raises(SystemExit):
        bench.main([flag, "0"])
    assert f"argument {flag}: must be an integer >= 1, got 0" in capsys.readouterr().err


def test_room_to_compile_lets_each_of_many_updates_compile_its_own_frames():
    """A frame recompiled once per guarded object (here: 12 distinct tags; in the benchmarks,
    each pipeline's optimizers) falls back to eager after Dynamo's default 8; inside
    ``room_to_compile`` every one gets its graph, and the default is back afterwards."""
    import torch
    import torch._dynamo
    from bench_cli import room_to_compile
    from torch._dynamo.utils import counters

    def graphs(tags) -> int:
        torch._dynamo.reset()
        counters.clear()
        f = torch.compile(lambda x, tag: x + len(tag) if tag.endswith("0") else x - 1,
                          backend="eager")
        for tag in tags:
            f(torch.ones(2), tag)
        return counters["stats"]["unique_graphs"]

    tags = [f"t{i}0" for i in range(12)]
    limit = torch._dynamo.config.recompile_limit
    assert graphs(tags) == limit == 8
    with room_to_compile(2):
        assert graphs(tags) == 12
    assert torch._dynamo.config.recompile_limit == limit


@pytest.mark.skipif(not torch.cuda.is_available(), reason="the README's GPU benchmark line "
                    "(--device cuda, CUDA graphs) needs a CUDA device; this machine has none")
def test_the_gpu_line_times_every_mode_on_cuda(capsys):
    """``--device cuda --modes eager,compiled,cudagraphs`` (the README's GPU command), tiny."""
    out = bench.main(["--device", "cuda", "--algos", "sac", "--losses", "mse,ahl_gauss",
                      "--modes", "eager,compiled,cudagraphs", "--rounds", "2", "--frames", "50",
                      "--warmup", "1", "--set", *TINY])
    rows = [line for line in out.splitlines() if line.startswith("| sac")]
    assert {row.split(" | ")[2] for row in rows} == {"eager", "compiled", "cudagraphs"}
