"""The README's support-streams benchmark runs, and its measurements mean what they say."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import support_streams  # noqa: E402


def test_script_prints_the_table():
    """The command the README gives, shortened by --scale: one row per stream and strategy."""
    out = subprocess.run(
        [
            sys.executable,
            "benchmarks/support_streams.py",
            "--scale",
            "0.01",
            "--markdown",
            "--streams",
            "grow",
            "one_signed",
            "--strategies",
            "two_sided",
            "fixed",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    ).stdout.splitlines()
    assert out[0].startswith("| stream | strategy | cover |")
    rows = [line.split(" | ") for line in out[2:]]
    assert [(r[0].strip("| "), r[1]) for r in rows] == [
        ("grow", "two_sided"),
        ("grow", "fixed"),
        ("one_signed", "two_sided"),
        ("one_signed", "fixed"),
    ]


def test_fixed_support_row_is_the_hand_computed_one():
    """A fixed [-1, 1] on targets in [-500, 300]: never covers, width/range 2/800, nothing of
    the width outside the targets, 2/800 of the targets covered."""
    row = support_streams.run_stream("grow", "fixed", scale=0.005)
    assert row["cover"] == "-"
    assert row["width/range"] == f"{2 / 800:.3g}"
    assert row["wasted"] == "0.0%"
    assert row["covered"] == f"{2 / 800:.1%}"
    assert row["interval"] == "[-1, 1]"


def test_flips_count_reversals_of_real_moves_and_not_rounding():
    """A width that grows, shrinks and grows again reverses twice; one that only jitters by the
    float32 rounding of its ends (an interval near 100 shifted along) never reverses."""
    assert support_streams.count_flips([10.0, 11.0, 10.5, 12.0], [6.0] * 4) == 2
    ulp = 2.0 ** (6 - 23)  # an ulp of float32 at 100 (2^6 <= 100 < 2^7)
    jitter = [50.0, 50.0 + 2 * ulp, 50.0, 50.0 + 2 * ulp, 50.0 - 2 * ulp]  # both ends rounded
    assert support_streams.count_flips(jitter, [100.0] * 5) == 0


def test_coverage_is_exact_for_uniform_and_gaussian_targets():
    assert support_streams._coverage(-1.0, 1.0, 0.0, 4.0, None) == 0.25
    assert support_streams._coverage(5.0, 6.0, 0.0, 4.0, None) == 0.0
    # +-1.96 sd holds 95% of a Gaussian
    mass = support_streams._coverage(30 - 1.96 * 20, 30 + 1.96 * 20, 0, 1, (30.0, 20.0))
    assert abs(mass - 0.95) < 1e-4


def test_collapse_counts_a_narrow_interval_as_covering_only_if_it_holds_the_targets():
    """A fixed [-1, 1] is narrower than twice U[0, 10] from the start but holds 10% of it:
    it never covers."""
    row = support_streams.run_stream("collapse", "fixed", scale=0.01)
    assert row["cover"] == "-"
    assert row["covered"] == "10.0%"


def test_a_drift_stream_shorter_than_its_warm_up_reports_no_coverage():
    """``covered`` on drift is the worst coverage after 100 updates: a stream of 50 has none."""
    row = support_streams.run_stream("drift", "fixed", scale=0.005)
    assert row["covered"] == "-"


def test_a_scale_that_is_not_positive_is_refused_naming_the_flag(capsys):
    import pytest

    for bad in ("-5", "inf", "nan"):  # inf overflowed int(updates * scale) with a traceback
        with pytest.raises(SystemExit):
            support_streams.main(["--scale", bad])
        assert f"argument --scale: must be a finite number > 0, got {bad}" in (
            capsys.readouterr().err
        )
