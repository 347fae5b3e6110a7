"""Where one update's time goes: ATen operations and milliseconds per phase, for each method.

    .venv/bin/python benchmarks/update_profile.py [--algo sac] [--bins 51] [--updates 40]

Builds the same updates as ``benchmarks/update_speed.py`` (same networks, batches and losses)
and splits each into phases: the support's work inside the loss (``support.update``, the
target's ``support.encode``, the ``support.decode`` of every critic call, the per-target
``support.diagnostics`` and their reduction ``summarise_diagnostics``), the rest of the loss's
forward (networks, TorchRL's own loss code, the cross-entropy), the backward pass, and the
optimizer and target-network steps. A phase nested inside another counts in the outermost one
only (``support.diagnostics`` inside ``support.update`` counts as ``support.update``), and every
call of a phase's function within the update adds to it (SAC decodes three times).

Two measures per phase:

- ``ops``: ATen operations per update, counted with a ``TorchDispatchMode`` (deterministic: the
  same on any machine; the eager CPU cost of a small tensor is mostly per operation);
- ``ms``: milliseconds per update, the median over ``--updates`` updates timed without the
  dispatch mode, each phase with ``time.perf_counter`` around its calls (the noise of a shared
  machine applies; compare the phases of one run, not runs).

The methods are those of ``update_speed.py``; ``mse`` and ``mse_bins`` have no support phases.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch
from bench_cli import at_least
from torch.utils._python_dispatch import TorchDispatchMode
from update_speed import ALGOS, METHODS, loss_terms

import torchrl_ahl.objectives as objectives
from torchrl_ahl.supports import Support

#: the support's functions timed as phases of the loss's forward, in the printed order
SUPPORT_PHASES = ("update", "encode", "decode", "diagnostics")
NESTED = (*(f"support.{name}" for name in SUPPORT_PHASES), "summarise_diagnostics")
PHASES = (
    *NESTED,
    "rest of forward",
    "backward",
    "optimizer + target",
)


class _Phases:
    """Which phase the update is in, and per phase the operations counted and the seconds spent.

    The update's own stages (forward, backward, optimizer) are the base phase; a support
    function called inside a stage is a nested phase, counted as itself (its outermost call:
    ``support.diagnostics`` inside ``support.update`` counts as ``support.update``), and its
    time is taken out of the stage's."""

    def __init__(self) -> None:
        self.base = "rest of forward"
        self.stack: list[str] = []
        self.ops: Counter[str] = Counter()
        self.seconds: Counter[str] = Counter()

    @property
    def current(self) -> str:
        return self.stack[0] if self.stack else self.base

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """A stage of the update: its time, less that of the nested phases run inside it."""
        self.base = name
        nested = sum(self.seconds[p] for p in NESTED)
        start = time.perf_counter()
        try:
            yield
        finally:
            inside = sum(self.seconds[p] for p in NESTED)
            self.seconds[name] += time.perf_counter() - start - (inside - nested)
            self.base = "rest of forward"

    def wrap(self, name: str, fn: Callable) -> Callable:
        """``fn``, tagged as the nested phase ``name``."""

        def tagged(*args, **kwargs):
            outermost = not self.stack
            self.stack.append(name)
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.stack.pop()
                if outermost:
                    self.seconds[name] += time.perf_counter() - start

        return tagged


class _CountOps(TorchDispatchMode):
    """Counts every ATen operation into the current phase."""

    def __init__(self, phases: _Phases) -> None:
        super().__init__()
        self.phases = phases

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.phases.ops[self.phases.current] += 1
        return func(*args, **(kwargs or {}))


def _tag_nested_phases(phases: _Phases) -> Callable[[], None]:
    """Wraps the support's phase functions (class-wide) and the losses' reduction of the
    diagnostics; returns the function that restores them."""
    saved = {name: getattr(Support, name) for name in SUPPORT_PHASES}
    for name, fn in saved.items():
        setattr(Support, name, phases.wrap(f"support.{name}", fn))
    summarise = objectives.summarise_diagnostics
    objectives.summarise_diagnostics = phases.wrap("summarise_diagnostics", summarise)

    def restore() -> None:
        for name, fn in saved.items():
            setattr(Support, name, fn)
        objectives.summarise_diagnostics = summarise

    return restore


def profile(algo: str, method: str, bins: int, updates: int, warmup: int = 5) -> dict:
    """Per phase of one update of ``algo`` with ``method``: ``ops``, the ATen operations of
    one update, and ``ms``, the median milliseconds per update over ``updates`` updates; plus
    ``total_ms``, the median of the updates' whole times."""
    torch.manual_seed(0)
    loss, optim, updater, batch_fn = ALGOS[algo](method, bins)
    batches = [batch_fn() for _ in range(4)]
    phases = _Phases()

    def update(batch) -> None:
        with phases.stage("rest of forward"):
            total = loss_terms(loss(batch))
        with phases.stage("backward"):
            total.backward()
        with phases.stage("optimizer + target"):
            optim.step()
            optim.zero_grad(set_to_none=True)
            updater.step()

    restore = _tag_nested_phases(phases)
    try:
        for i in range(warmup):
            update(batches[i % 4])
        phases.ops.clear()
        with _CountOps(phases):
            update(batches[0])
        ops = {p: phases.ops.get(p, 0) for p in PHASES}
        per_update: dict[str, list[float]] = {p: [] for p in PHASES}
        totals = []
        for i in range(updates):
            phases.seconds.clear()
            start = time.perf_counter()
            update(batches[i % 4])
            totals.append((time.perf_counter() - start) * 1e3)
            for p in PHASES:
                per_update[p].append(phases.seconds.get(p, 0.0) * 1e3)
    finally:
        restore()
    return {
        "ops": ops,
        "ms": {p: statistics.median(v) for p, v in per_update.items()},
        "total_ms": statistics.median(totals),
    }


def report(algo: str, bins: int, results: dict[str, dict]) -> list[str]:
    """The table: one row per phase, an ``ops`` and an ``ms`` column per method, and the
    totals (the ops summed; the median whole update, which the phases' medians need not sum
    to)."""
    methods = list(results)
    head = f"{'phase':22}" + "".join(f" {m + ' ops':>14} {'ms':>7}" for m in methods)
    lines = [f"{algo}, {bins} bins", head]
    for p in PHASES:
        row = f"{p:22}"
        for m in methods:
            row += f" {results[m]['ops'][p]:14d} {results[m]['ms'][p]:7.2f}"
        lines.append(row)
    row = f"{'whole update':22}"
    for m in methods:
        row += f" {sum(results[m]['ops'].values()):14d} {results[m]['total_ms']:7.2f}"
    lines.append(row)
    return lines


def main(argv: list[str] | None = None) -> list[str]:
    """Parse the flags, profile each method and print (and return) the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", default="sac", choices=list(ALGOS))
    parser.add_argument(
        "--methods",
        nargs="+",
        default=["mse", "hl_gauss", "ahl_gauss", "two_sided"],
        choices=list(METHODS),
    )
    parser.add_argument("--bins", type=at_least(2), default=51)
    parser.add_argument("--updates", type=at_least(1), default=40, help="timed updates")
    parser.add_argument("--threads", type=at_least(1), default=None)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; ms: median per update")
    results = {m: profile(args.algo, m, args.bins, args.updates) for m in args.methods}
    lines = report(args.algo, args.bins, results)
    print("\n".join(lines), flush=True)
    return lines


if __name__ == "__main__":
    main()
