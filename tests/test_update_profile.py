"""The update profile: its phases partition the update's ATen operations (their sum is the
count of the whole update taken without any tagging), a nested phase counts as itself, and a
tiny run prints the table."""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import update_profile as profile  # noqa: E402
import update_speed  # noqa: E402


class _Count(TorchDispatchMode):
    def __init__(self) -> None:
        super().__init__()
        self.n = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.n += 1
        return func(*args, **(kwargs or {}))


def _untagged_update_ops(algo: str, method: str, bins: int) -> int:
    # the same update as the profile's, counted whole, with nothing wrapped
    torch.manual_seed(0)
    step, batch_fn = update_speed.make_update(algo, method, bins)
    batches = [batch_fn() for _ in range(4)]
    for i in range(5):  # the profile's warm-up: the count is taken on the sixth update
        step(batches[i % 4])
    with _Count() as count:
        step(batches[0])
    return count.n


def test_the_phases_partition_the_update_and_a_decode_counts_as_itself():
    result = profile.profile("sac", "ahl_gauss", 11, updates=2)
    assert sum(result["ops"].values()) == _untagged_update_ops("sac", "ahl_gauss", 11)
    # SAC decodes three times, each the two-critic ensemble's stacked logits at once: the
    # actor's and the online critics' values with a graph, the target's without
    support = update_speed._support("ahl_gauss", 11)
    counts = []
    for grad in (True, True, False):
        logits = torch.randn(2, 256, 11, requires_grad=grad)
        with _Count() as one:
            support.decode(logits)
        counts.append(one.n)
    assert result["ops"]["support.decode"] == sum(counts)
    assert all(ms >= 0 for ms in result["ms"].values()) and result["total_ms"] > 0


def test_a_nested_phase_counts_in_the_outermost_one_and_leaves_the_stage():
    # hand-built: a stage running 2 ops and a tagged function of 3 ops that calls a tagged
    # function of 4 ops: the stage counts 2, the outer function 3 + 4, the inner one nothing
    phases = profile._Phases()
    inner = phases.wrap("support.decode", lambda x: x + 1 + 1 + 1 + 1)
    outer = phases.wrap("support.update", lambda x: inner(x * 2 * 2 * 2))
    x = torch.ones(3)
    with profile._CountOps(phases), phases.stage("backward"):
        outer(x - 1 - 1)
    assert dict(phases.ops) == {"backward": 2, "support.update": 7}
    assert phases.seconds["backward"] >= 0 and "support.decode" not in phases.seconds


def test_mse_has_no_support_phases_and_a_tiny_run_prints_the_table(capsys):
    lines = profile.main(["--methods", "mse", "hl_gauss", "--bins", "11", "--updates", "1"])
    assert capsys.readouterr().out.strip().endswith(lines[-1])
    rows = {line.split()[0]: line.split()[1:] for line in lines[2:]}
    for phase in profile.NESTED:
        assert rows[phase][0] == "0"  # mse's ops
    assert int(rows["whole"][3]) > int(rows["whole"][1])  # the whole update: hl_gauss > mse
