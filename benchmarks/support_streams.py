"""Support strategies as controllers, side by side on seeded synthetic target streams.

Each stream feeds batches of 256 Bellman-target stand-ins (no critic, no training) to every
strategy and measures what a user of the support cares about:

- ``cover``: updates until 99% of the stream's targets lie inside ``[v_min, v_max]``
  (``-`` if never within the stream);
- ``width/range``: final width over the width of the targets' range (1.0 is a perfect fit;
  HL-Gauss needs a margin of a few bins, so about 1.1 is what a good support ends at);
- ``wasted``: share of the final width outside the targets' range (bins never used);
- ``covered``: share of the targets inside the final interval.

The streams (``U[a, b]``: uniform targets; coverage is computed exactly, not sampled):

- ``grow``: from [-1, 1], ``U[-500, 300]`` for 2,000 updates;
- ``shrink``: from [-1000, 1000], ``U[-5, 5]`` for 5,000 updates;
- ``one_signed``: from [-1, 1], ``U[-1000, 0]`` for 3,000 updates;
- ``collapse``: from [-1, 1], ``U[0, 1e4]`` for 2,000 updates, then ``U[0, 10]`` for 10,000
  (``cover`` counts the updates after the switch until the width is below 2x the new range
  with 99% of the new targets inside);
- ``drift``: from [-1, 1], ``U[-a, 2a]`` with ``a`` growing 1% every 100 updates, 10,000
  updates (``covered`` is the worst coverage after 100 updates of warm-up, ``-`` for a stream
  shortened below that);
- ``gaussian``: from [-1, 1], ``N(30, 20^2)`` for 6,000 updates (range: +-3 sd; ``covered`` is
  the Gaussian mass inside); ``spread%`` and ``flips`` are the width's spread (its largest
  over its smallest value, minus 1) and the number of reversals of its direction over the last
  1,000 updates (moves within float32's rounding of the ends are not counted).

With no critic there are no logits: DySEL (``dysel``) runs without its cross-entropy term,
on its width and coverage terms only (what its ``update`` does when given no logits), which is
not the controller a training run uses.

Usage: ``.venv/bin/python benchmarks/support_streams.py [--scale 0.1] [--markdown]``
(``--scale`` shortens every stream, for a smoke run).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from bench_cli import positive

from torchrl_ahl.supports import (
    AdaptiveSupport,
    DySELSupport,
    FixedSupport,
    RunningStatsSupport,
    Support,
    TargetScaledSupport,
    TwoSidedAdaptiveSupport,
)

BATCH, BINS = 256, 51

# name -> factory(v_min, v_max); the reward-based heuristics need rewards, which these streams
# do not have, so they are left out
STRATEGIES: dict[str, Callable[[float, float], Support]] = {
    "fixed": lambda lo, hi: FixedSupport(lo, hi, BINS),
    "ahl_gauss": lambda lo, hi: AdaptiveSupport(lo, hi, BINS, targets="all"),
    "ahl_outside": lambda lo, hi: AdaptiveSupport(lo, hi, BINS, targets="outside"),
    "ahl_centred": lambda lo, hi: AdaptiveSupport(lo, hi, BINS, targets="all", track_centre=True),
    "two_sided": lambda lo, hi: TwoSidedAdaptiveSupport(lo, hi, BINS),
    # the same controller placed on the first batch's targets: the stream's start is ignored
    "two_sided_first": lambda lo, hi: TwoSidedAdaptiveSupport(lo, hi, BINS, initial="first_batch"),
    "dysel": lambda lo, hi: DySELSupport(lo, hi, BINS),
    "target_scaled": lambda lo, hi: TargetScaledSupport(lo, hi, BINS),
    "running_stats": lambda lo, hi: RunningStatsSupport(lo, hi, BINS),
}


@dataclass
class Phase:
    """``updates`` batches of targets in ``[low(t), high(t)]`` (uniform) or a Gaussian."""

    updates: int
    low: Callable[[int], float]
    high: Callable[[int], float]
    gaussian: tuple[float, float] | None = None  # (mean, sd)


def _const(x: float) -> Callable[[int], float]:
    return lambda t: x


STREAMS: dict[str, tuple[tuple[float, float], list[Phase]]] = {
    "grow": ((-1.0, 1.0), [Phase(2000, _const(-500.0), _const(300.0))]),
    "shrink": ((-1000.0, 1000.0), [Phase(5000, _const(-5.0), _const(5.0))]),
    "one_signed": ((-1.0, 1.0), [Phase(3000, _const(-1000.0), _const(0.0))]),
    "collapse": (
        (-1.0, 1.0),
        [Phase(2000, _const(0.0), _const(1e4)), Phase(10_000, _const(0.0), _const(10.0))],
    ),
    "drift": (
        (-1.0, 1.0),
        [Phase(10_000, lambda t: -10.0 * 1.01 ** (t / 100), lambda t: 20.0 * 1.01 ** (t / 100))],
    ),
    "gaussian": ((-1.0, 1.0), [Phase(6000, _const(-30.0), _const(90.0), gaussian=(30.0, 20.0))]),
}


def _coverage(v_min: float, v_max: float, low: float, high: float, gaussian) -> float:
    if gaussian is not None:
        mean, sd = gaussian
        cdf = lambda x: 0.5 * math.erfc(-(x - mean) / (sd * math.sqrt(2.0)))
        return cdf(v_max) - cdf(v_min)
    return max(0.0, min(v_max, high) - max(v_min, low)) / (high - low)


def run_stream(name: str, strategy: str, scale: float = 1.0, seed: int = 0) -> dict[str, str]:
    """Feed ``STREAMS[name]`` to a fresh ``STRATEGIES[strategy]``; the row of the table."""
    start, phases = STREAMS[name]
    support = STRATEGIES[strategy](*start)
    gen = torch.Generator().manual_seed(seed)
    cover, worst, widths, sizes, t = None, None, [], [], 0
    for index, phase in enumerate(phases):
        last = index == len(phases) - 1
        for step in range(max(1, int(phase.updates * scale))):
            low, high = phase.low(t), phase.high(t)
            if phase.gaussian is not None:
                y = torch.randn(BATCH, generator=gen) * phase.gaussian[1] + phase.gaussian[0]
            else:
                y = torch.rand(BATCH, generator=gen) * (high - low) + low
            support.update(y)
            t += 1
            v_min, v_max = support.v_min.item(), support.v_max.item()
            widths.append(v_max - v_min)
            sizes.append(max(abs(v_min), abs(v_max)))
            covered = _coverage(v_min, v_max, low, high, phase.gaussian)
            if last:
                if name == "collapse":
                    narrow = v_max - v_min < 2 * (high - low)
                    if cover is None and narrow and covered >= 0.99:
                        cover = step + 1
                elif cover is None and covered >= 0.99:
                    cover = t
                if step >= 100:
                    worst = covered if worst is None else min(worst, covered)
    inside = max(0.0, min(v_max, high) - max(v_min, low))
    tail = widths[-1000:]
    flips = count_flips(tail, sizes[-1000:])
    return {
        "stream": name,
        "strategy": strategy,
        "cover": "-" if cover is None else str(cover),
        "width/range": f"{(v_max - v_min) / (high - low):.3g}",
        "wasted": f"{1 - inside / (v_max - v_min):.1%}",
        "covered": _percent(worst) if name == "drift" else _percent(covered),
        "spread%": f"{max(tail) / min(tail) - 1:.1%}",
        "flips": str(flips),
        "interval": f"[{v_min:.4g}, {v_max:.4g}]",
    }


def count_flips(widths: list[float], sizes: list[float]) -> int:
    """Reversals of direction in a series of widths, counting only moves beyond the float32
    rounding of the interval (``sizes``: its largest end in magnitude at each step): each end
    is rounded to float32 on its own, so the width of an interval that only shifts changes by
    up to an ulp of each end, about 2 eps32 of the larger; a move of at most 4 eps32 of it is
    rounding, not a move."""
    eps = torch.finfo(torch.float32).eps
    changes = [
        b - a
        for a, b, size in zip(widths, widths[1:], sizes[1:], strict=False)
        if abs(b - a) > 4 * eps * size
    ]
    return sum((a > 0) != (b > 0) for a, b in zip(changes, changes[1:], strict=False))


def _percent(share: float | None) -> str:
    return "-" if share is None else f"{share:.1%}"


def main(argv: list[str] | None = None) -> None:
    """Parse the flags and print one row per stream and strategy."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=positive, default=1.0, help="shorten every stream")
    parser.add_argument("--streams", nargs="+", default=list(STREAMS), choices=list(STREAMS))
    parser.add_argument("--strategies", nargs="+", default=list(STRATEGIES))
    parser.add_argument("--markdown", action="store_true", help="print a Markdown table")
    args = parser.parse_args(argv)
    unknown = sorted(set(args.strategies) - set(STRATEGIES))
    if unknown:
        parser.error(f"--strategies: unknown {unknown}; valid choices: {', '.join(STRATEGIES)}")
    columns = ["stream", "strategy", "cover", "width/range", "wasted", "covered", "spread%"]
    columns += ["flips", "interval"]
    if args.markdown:
        print("| " + " | ".join(columns) + " |")
        print("|" + "---|" * len(columns))
    else:
        print("  ".join(f"{c:>14}" for c in columns))
    for stream in args.streams:
        for strategy in args.strategies:
            row = run_stream(stream, strategy, args.scale)
            cells = [row[c] for c in columns]
            if args.markdown:
                print("| " + " | ".join(cells) + " |", flush=True)
            else:
                print("  ".join(f"{c:>14}" for c in cells), flush=True)


if __name__ == "__main__":
    main()
