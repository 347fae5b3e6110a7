"""End-to-end frames per second of the recipes: collection, replay buffer and updates, as
:func:`recipes.loop.train` runs them (logging, evaluation and checkpoints aside; so too the
losses' diagnostics in eager steps, which ``train`` computes for the logged updates only).

Every combination of recipe (``dqn`` on CartPole, ``sac`` and ``td3`` on Pendulum, each with
its config's defaults), loss group and mode (``eager``, ``compiled``: ``compile.enabled=true``,
``cudagraphs``: compiled and captured, CUDA only) is built once, its buffer filled and its
update warmed up (compiled) first. Then each round times ``--frames`` frames (whole collected
batches) of every combination back to back, in a fresh random order each round, so that a
machine whose speed drifts from minute to minute slows every combination alike. The table gives each
combination's median frames/s with its interquartile range, and two ratios, each the median of
the per-round ratios with its interquartile range: against ``mse`` in the same mode, and
against ``eager`` for the same loss.

    .venv/bin/python benchmarks/recipe_throughput.py                       # every combination
    .venv/bin/python benchmarks/recipe_throughput.py --algos sac --rounds 9 --frames 500
    .venv/bin/python benchmarks/recipe_throughput.py --device cuda --modes eager,compiled,cudagraphs
"""

from __future__ import annotations

import argparse
import random
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from bench_cli import at_least, room_to_compile

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hydra import compose, initialize_config_dir  # noqa: E402
from torchrl.collectors import Collector, MultiSyncCollector  # noqa: E402
from torchrl.data import TensorDictReplayBuffer  # noqa: E402

from recipes import dqn, sac, td3  # noqa: E402
from recipes.config import LOSSES, check_config, resolve_device, seed_everything  # noqa: E402
from recipes.environments import make_env  # noqa: E402
from recipes.loop import (  # noqa: E402
    Agent,
    UpdateSchedule,
    learn,
    make_collector,
    make_reward_scaling,
    switches_diagnostics,
)
from recipes.replay import make_replay_buffer  # noqa: E402
from torchrl_ahl.rewards import RunningRewardScaling  # noqa: E402

BUILDERS = {"dqn": dqn.build, "sac": sac.build, "td3": td3.build}
LOSS_CHOICES = ("mse", "hl_gauss", "ahl_gauss", "two_sided", "dysel")
#: the settings that label a row (the loss, the mode, the device): not for --set
FIXED_KEYS = ("loss", "compile", "device")
MODES = {
    "eager": [],
    "compiled": ["compile.enabled=true"],
    "cudagraphs": ["compile.enabled=true", "compile.cudagraphs=true"],
}


@dataclass
class Pipeline:
    """One recipe's collector, buffer and agent, stepped one collected batch at a time."""

    name: tuple[str, str, str]
    agent: Agent
    collector: Collector | MultiSyncCollector
    buffer: TensorDictReplayBuffer
    schedule: UpdateSchedule
    device: torch.device
    batch_size: int
    frames_per_batch: int
    reward_scaling: RunningRewardScaling | None = None
    #: updates before the CUDA graphs are captured, which warming up must pass
    capture_after: int = 0
    #: ``learn``'s ``diagnostics``: off in eager steps, as ``train`` runs the updates no log
    #: point logs; ``None`` (left on) in compiled or captured ones, as ``train`` leaves them
    diagnostics: bool | None = False
    updates: int = 0
    frames: int = 0
    seconds: list[float] = field(default_factory=list)
    rates: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._batches = iter(self.collector)

    def run(self, batches: int) -> float:
        """Collect ``batches`` batches, store them and make the updates they owe; frames/s."""
        start, frames = time.perf_counter(), 0
        for _ in range(batches):
            batch = next(self._batches)
            if self.reward_scaling is not None:  # loss=simba_v2 or brc, as train() does
                # (train() also waits for reward_scaling.ready; the benchmark times updates
                # from the first batch, at scale 1 until then)
                self.reward_scaling.observe(batch)
            batch = batch.reshape(-1)
            frames += batch.numel()
            self.buffer.extend(batch)
            if len(self.buffer) >= self.batch_size:
                n = self.schedule(batch.numel())
                _, self.updates = learn(
                    self.agent,
                    self.buffer,
                    n,
                    self.updates,
                    self.device,
                    self.reward_scaling,
                    diagnostics=self.diagnostics,
                )
                self.collector.update_policy_weights_()
            self.agent.after_batch(self.frames + frames)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        self.frames += frames
        return frames / (time.perf_counter() - start)


def build_pipeline(
    algo: str, loss: str, mode: str, device: str, overrides: list[str], run_dir: Path
) -> Pipeline:
    """The recipe's config with ``loss``, ``mode`` and ``overrides``, checked as ``train`` checks
    it, and its pipeline (no random-action phase: the policy collects from the first batch)."""
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "conf"), version_base="1.3"):
        cfg = compose(
            config_name=algo,
            overrides=[f"loss={loss}", f"device={device}", *MODES[mode], *overrides],
        )
    check_config(cfg, algo)
    seed_everything(int(cfg.seed))
    dev = resolve_device(cfg.device)
    probe = make_env(cfg, train=True)
    agent = BUILDERS[algo](cfg, probe, dev)
    probe.close()
    collector = make_collector(cfg, agent.collect_policy, -1, 0, dev)
    collector.set_seed(int(cfg.seed))
    return Pipeline(
        name=(algo, loss, mode),
        agent=agent,
        collector=collector,
        buffer=make_replay_buffer(cfg, run_dir),
        schedule=UpdateSchedule(cfg.optim.updates_per_batch, cfg.collector.frames_per_batch),
        device=dev,
        batch_size=int(cfg.optim.batch_size),
        frames_per_batch=int(cfg.collector.frames_per_batch),
        reward_scaling=make_reward_scaling(cfg, dev),
        # CudaGraphModule captures a step at its compile.warmup-th call (warmup - 1 eager calls
        # first), and TD3's actor step runs every policy_delay updates: two calls of margin
        capture_after=(
            (int(cfg.compile.warmup) + 2) * (int(cfg.td3.policy_delay) if algo == "td3" else 1)
            if mode == "cudagraphs"
            else 0
        ),
        diagnostics=False if switches_diagnostics(cfg, agent) else None,
    )


def ratio_stats(numerator: list[float], denominator: list[float]) -> tuple[float, float, float]:
    """Median and interquartile range (25th, 75th percentiles) of the per-round ratios
    ``numerator[i] / denominator[i]``."""
    ratios = np.asarray(numerator, dtype=float) / np.asarray(denominator, dtype=float)
    q25, q50, q75 = np.percentile(ratios, [25, 50, 75])
    return float(q50), float(q25), float(q75)


def table(pipelines: list[Pipeline]) -> str:
    """The markdown table of frames/s and ratios (median [IQR])."""
    by_name = {p.name: p for p in pipelines}
    lines = [
        "| recipe | loss | mode | frames/s median [IQR] | vs mse (same mode) "
        "| vs eager (same loss) |",
        "|---|---|---|---|---|---|",
    ]
    for (algo, loss, mode), p in by_name.items():
        q25, q50, q75 = np.percentile(p.rates, [25, 50, 75])
        cells = [algo, loss, mode, f"{q50:.0f} [{q25:.0f}, {q75:.0f}]"]
        for ref in ((algo, "mse", mode), (algo, loss, "eager")):
            if ref in by_name and ref != p.name:
                m, lo, hi = ratio_stats(p.rates, by_name[ref].rates)
                cells.append(f"{m:.2f} [{lo:.2f}, {hi:.2f}]")
            else:
                cells.append("")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> str:
    """Build, warm up, time the interleaved rounds and print the table; returns it."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--algos", default="dqn,sac,td3")
    parser.add_argument("--losses", default=",".join(LOSS_CHOICES))
    parser.add_argument(
        "--modes", default=None, help="default: eager,compiled (+cudagraphs on CUDA)"
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--rounds", type=at_least(1), default=7)
    parser.add_argument(
        "--frames",
        type=at_least(1),
        default=200,
        help="frames per round and combination (rounded up to whole collected batches)",
    )
    parser.add_argument(
        "--warmup",
        type=at_least(1),
        default=3,
        help="batches before timing (at least 1: a compiled update compiles in its first)",
    )
    parser.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="Hydra overrides for every recipe, e.g. network.num_bins=101",
    )
    args = parser.parse_args(argv)
    algos = args.algos.split(",")
    losses = args.losses.split(",")
    # the rows' labels are the loss, the mode and the device: overrides may not change them
    fixed = [o for o in args.set if o.split("=")[0].lstrip("+~").split(".")[0] in FIXED_KEYS]
    if fixed:
        raise ValueError(
            f"--set {' '.join(fixed)}: the {', '.join(FIXED_KEYS)} settings are the rows' "
            "labels; choose them with --losses, --modes and --device"
        )
    cuda = resolve_device(args.device).type == "cuda"  # auto: CUDA where there is one
    modes = (args.modes or ("eager,compiled,cudagraphs" if cuda else "eager,compiled")).split(",")
    for name, values, valid in (("--algos", algos, BUILDERS), ("--modes", modes, MODES)):
        bad = [v for v in values if v not in valid]
        if bad:
            raise ValueError(
                f"{name}={','.join(bad)} is unknown; valid choices: {', '.join(valid)}"
            )
    for algo in algos:
        bad = [loss for loss in losses if loss not in LOSSES[algo]]
        if bad:
            raise ValueError(
                f"--losses={','.join(bad)} is not available in the {algo} recipe; "
                f"valid choices: {', '.join(LOSSES[algo])}"
            )
    if "cudagraphs" in modes and not cuda:
        raise ValueError("--modes=cudagraphs needs --device=cuda")
    torch.set_flush_denormal(True)  # as the recipes train; off at the end (process-wide flag)
    compiled = len(algos) * len(losses) * sum(m != "eager" for m in modes)
    try:
        with tempfile.TemporaryDirectory() as tmp, room_to_compile(compiled):
            pipelines = []
            for algo in algos:
                for loss in losses:
                    for mode in modes:
                        run_dir = Path(tmp) / f"{algo}_{loss}_{mode}"
                        p = build_pipeline(algo, loss, mode, args.device, args.set, run_dir)
                        start = time.perf_counter()
                        while len(p.buffer) < p.batch_size:  # fill, then warm up
                            p.run(1)
                        p.run(args.warmup)
                        while p.updates < p.capture_after:  # past the CUDA-graph capture
                            p.run(1)
                        print(
                            f"built and warmed up {algo} {loss} {mode} "
                            f"({time.perf_counter() - start:.0f} s)",
                            flush=True,
                        )
                        pipelines.append(p)
            shuffle = random.Random(0)
            for r in range(args.rounds):
                order = shuffle.sample(pipelines, len(pipelines))  # a fresh order each round
                for p in order:
                    p.rates.append(p.run(-(-args.frames // p.frames_per_batch)))
                print(f"round {r + 1}/{args.rounds} done", flush=True)
            for p in pipelines:
                p.collector.shutdown()
    finally:
        torch.set_flush_denormal(False)
    device = torch.cuda.get_device_name() if cuda else f"CPU ({torch.get_num_threads()} threads)"
    header = (
        f"{args.rounds} interleaved rounds of at least {args.frames} frames each (whole "
        f"collected batches), {device}, torch {torch.__version__}"
    )
    out = header + "\n\n" + table(pipelines)
    print(out, flush=True)
    return out


if __name__ == "__main__":
    main()
