"""Time a full update (loss, backward, optimizer step, target update) of MSE, fixed HL-Gauss,
AHL-Gaussian and the learned supports, side by side in one run, and print the ratios.

    .venv/bin/python benchmarks/update_speed.py [--algos sac] [--bins 101] [--repeats 40]

SAC and TD3: HalfCheetah sizes (17 observations, 6 actions), 256x256 MLPs, batch 256.
DQN: Nature CNN on 4x84x84 frames, 6 actions, batch 32. The methods are timed in interleaved
rounds: each round times every method back to back (``--steps`` updates each, in a fresh
random order), so that a slow spell of a shared machine hits every method of that round
alike. The ratios are computed per round (a method's time over ``mse``'s, or over
``hl_gauss``'s, in the same round) and summarised by their median and interquartile range
over the rounds: the drift of the machine from one round to the next cancels in each ratio.
Subnormal floats are flushed to zero, as in the recipes.

Methods: ``mse`` (TorchRL's own loss), ``hl_gauss`` (FixedSupport [-10, 10]), ``ahl_gauss``
(AdaptiveSupport, the paper's objective over every target, started at HL-Gauss's [-10, 10]:
the same encoding work, so the ratio to ``hl_gauss`` is the cost of adapting; on SAC its
interval starts growing about 170 updates in, as the targets bootstrapped from the four fixed
batches run away, and grows at every update after that, so most timed updates take the full
step), ``ahl_pm1``
(AdaptiveSupport started at [-1, 1], whose interval grows during the whole benchmark because
most targets stay outside it: the worst case), ``two_sided`` (TwoSidedAdaptiveSupport
started at [-10, 10]) and ``dysel`` (DySELSupport started at [-10, 10]; its update uses the
critic's logits). ``mse_bins`` is not a method but a floor: TorchRL's MSE loss on a critic with
as many outputs as bins, regressed on their mean (the categorical last layer's cost, without
any encoding, decoding or support).

The categorical losses compute their diagnostics at every update by default (the loss's
``log_diagnostics``); ``--diagnostics off`` times them without (``<method>-nodiag``), as the
recipes run every update but the one each log point logs, and ``--diagnostics both`` times
both side by side.
"""

from __future__ import annotations

import argparse
import functools
import operator
import random
import statistics
import time
from collections.abc import Callable

import torch
from bench_cli import at_least, room_to_compile
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl._utils import compile_with_warmup
from torchrl.data import Bounded, OneHot
from torchrl.modules import MLP, Actor, ConvNet, ProbabilisticActor, QValueActor, TanhNormal
from torchrl.objectives import DQNLoss, HardUpdate, SACLoss, SoftUpdate, TD3Loss

from torchrl_ahl import (
    AdaptiveSupport,
    AHLGaussianDQNLoss,
    AHLGaussianSACLoss,
    AHLGaussianTD3Loss,
    CategoricalQValueActor,
    CategoricalQValueCritic,
    DySELSupport,
    FixedSupport,
    TwoSidedAdaptiveSupport,
)

OBS, ACT = 17, 6
SCALAR = ("mse", "mse_bins")  # TorchRL's own MSE loss
NO_DIAGNOSTICS = "-nodiag"  # a categorical method built with log_diagnostics=False


def _continuous_batch(batch: int) -> TensorDict:
    return TensorDict(
        {
            "observation": torch.randn(batch, OBS),
            "action": torch.rand(batch, ACT) * 2 - 1,
            "next": {
                "observation": torch.randn(batch, OBS),
                "reward": torch.randn(batch, 1),
                "done": torch.zeros(batch, 1, dtype=torch.bool),
                "terminated": torch.zeros(batch, 1, dtype=torch.bool),
            },
        },
        [batch],
    )


def _support(method: str, bins: int):
    if method == "hl_gauss":
        return FixedSupport(-10.0, 10.0, bins)
    if method == "ahl_gauss":  # HL-Gauss's interval, adapted: the cost of the adaptation alone
        return AdaptiveSupport(-10.0, 10.0, bins)
    if method == "two_sided":
        return TwoSidedAdaptiveSupport(-10.0, 10.0, bins)
    if method == "dysel":
        return DySELSupport(-10.0, 10.0, bins)
    return AdaptiveSupport(-1.0, 1.0, bins)  # ahl_pm1: started confined, growing all along


class _MeanOfOutputs(torch.nn.Module):
    """``net``'s outputs averaged into one value, or one per action (``mse_bins``: a
    categorical critic's wide last layer, without its bins)."""

    def __init__(self, net: torch.nn.Module, actions: int | None = None) -> None:
        super().__init__()
        self.net = net
        self.actions = actions

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        out = self.net(*inputs)
        if self.actions is None:
            return out.mean(-1, keepdim=True)
        return out.unflatten(-1, (self.actions, -1)).mean(-1)


def _critic(method: str, bins: int, support):
    net = MLP(
        in_features=OBS + ACT,
        out_features=1 if method == "mse" else bins,
        num_cells=[256, 256],
        activation_class=torch.nn.ReLU,
    )
    if method in ("mse", "mse_bins"):
        net = _MeanOfOutputs(net) if method == "mse_bins" else net
        return TensorDictModule(
            net, in_keys=["observation", "action"], out_keys=["state_action_value"]
        )
    return CategoricalQValueCritic(net, support)


def sac_parts(method: str, bins: int, diagnostics: bool = True) -> tuple:
    """SAC's loss, optimizer, target updater and batch maker for ``method`` (a categorical
    loss computing its diagnostics or not)."""
    spec = Bounded(-1.0, 1.0, (ACT,))
    body = MLP(
        in_features=OBS, out_features=2 * ACT, num_cells=[256, 256], activation_class=torch.nn.ReLU
    )
    actor = ProbabilisticActor(
        TensorDictModule(
            torch.nn.Sequential(body, NormalParamExtractor()),
            in_keys=["observation"],
            out_keys=["loc", "scale"],
        ),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        spec=spec,
    )
    support = None if method in SCALAR else _support(method, bins)
    critic = _critic(method, bins, support)
    if method in SCALAR:
        loss = SACLoss(actor, critic, action_spec=spec, loss_function="l2")
    else:
        loss = AHLGaussianSACLoss(
            actor, critic, support=support, action_spec=spec, log_diagnostics=diagnostics
        )
    loss.make_value_estimator(gamma=0.99)
    updater = SoftUpdate(loss, tau=0.005)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-4)
    return loss, optim, updater, lambda: _continuous_batch(256)


def td3_parts(method: str, bins: int, diagnostics: bool = True) -> tuple:
    """TD3's loss, optimizer, target updater and batch maker for ``method`` (a categorical
    loss computing its diagnostics or not)."""
    spec = Bounded(-1.0, 1.0, (ACT,))
    actor = Actor(
        torch.nn.Sequential(
            MLP(
                in_features=OBS,
                out_features=ACT,
                num_cells=[256, 256],
                activation_class=torch.nn.ReLU,
            ),
            torch.nn.Tanh(),
        ),
        spec=spec,
    )
    support = None if method in SCALAR else _support(method, bins)
    critic = _critic(method, bins, support)
    if method in SCALAR:
        loss = TD3Loss(actor, critic, action_spec=spec, loss_function="l2")
    else:
        loss = AHLGaussianTD3Loss(
            actor, critic, support=support, action_spec=spec, log_diagnostics=diagnostics
        )
    loss.make_value_estimator(gamma=0.99)
    updater = SoftUpdate(loss, tau=0.005)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-4)
    return loss, optim, updater, lambda: _continuous_batch(256)


def nature_cnn(out_features: int) -> torch.nn.Module:
    """Mnih et al. 2015's network: three convolutions and a 512-unit layer."""
    return torch.nn.Sequential(
        ConvNet(
            in_features=4,
            num_cells=[32, 64, 64],
            kernel_sizes=[8, 4, 3],
            strides=[4, 2, 1],
            activation_class=torch.nn.ReLU,
        ),
        MLP(
            in_features=3136,
            out_features=out_features,
            num_cells=[512],
            activation_class=torch.nn.ReLU,
        ),
    )


def dqn_parts(method: str, bins: int, diagnostics: bool = True) -> tuple:
    """DQN's loss, optimizer, target updater and batch maker for ``method`` (a categorical
    loss computing its diagnostics or not)."""
    actions = 6
    spec = OneHot(actions)
    if method in SCALAR:
        net = nature_cnn(actions)
        if method == "mse_bins":
            net = _MeanOfOutputs(nature_cnn(actions * bins), actions)
        loss = DQNLoss(
            QValueActor(net, spec=spec, in_keys=["pixels"]),
            action_space=spec,
            loss_function="l2",
            delay_value=True,
        )
    else:
        support = _support(method, bins)
        actor = CategoricalQValueActor(
            nature_cnn(actions * bins), support, spec, in_keys=["pixels"]
        )
        loss = AHLGaussianDQNLoss(
            actor, support=support, action_space=spec, log_diagnostics=diagnostics
        )
    loss.make_value_estimator(gamma=0.99)
    updater = HardUpdate(loss, value_network_update_interval=1000)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-4)

    def batch_fn():
        return TensorDict(
            {
                "pixels": torch.rand(32, 4, 84, 84),
                "action": spec.rand((32,)),
                "next": {
                    "pixels": torch.rand(32, 4, 84, 84),
                    "reward": torch.randn(32, 1),
                    "done": torch.zeros(32, 1, dtype=torch.bool),
                    "terminated": torch.zeros(32, 1, dtype=torch.bool),
                },
            },
            [32],
        )

    return loss, optim, updater, batch_fn


def loss_terms(out: TensorDict) -> torch.Tensor:
    """The sum of a loss output's ``loss*`` entries (SAC: actor, critic and alpha; TD3: actor
    and critic; DQN: the one loss), added left to right."""
    return functools.reduce(operator.add, [out[k] for k in out.keys() if k.startswith("loss")])


ALGOS = {"sac": sac_parts, "td3": td3_parts, "dqn": dqn_parts}


def make_update(
    name: str, method: str, bins: int, compile: bool = False
) -> tuple[Callable, Callable]:
    """The full update of ``name`` with ``method`` (loss, backward, optimizer step, target
    update) and its batch maker; ``method`` ending in ``-nodiag`` is the categorical loss
    built with ``log_diagnostics=False``. With ``compile``, the loss, backward and optimizer
    step are ``torch.compile``-d after one eager call (TorchRL's ``compile_with_warmup``, as the
    recipes' ``compile.enabled``) and the target update stays eager, as in the recipes:
    ``HardUpdate`` counts in a Python integer, which a compiled step would recompile for at
    every call (DQN's ran out of recompilations in its first round and then ran eagerly)."""
    if method.endswith(NO_DIAGNOSTICS):
        parts = ALGOS[name](method.removesuffix(NO_DIAGNOSTICS), bins, False)
    else:
        parts = ALGOS[name](method, bins)
    loss, optim, updater, batch_fn = parts

    def learn(batch):
        loss_terms(loss(batch)).backward()
        optim.step()
        optim.zero_grad(set_to_none=True)

    if compile:
        learn = compile_with_warmup(learn, warmup=1)

    def step(batch):
        learn(batch)
        updater.step()

    return step, batch_fn


METHODS = ("mse", "mse_bins", "hl_gauss", "ahl_gauss", "ahl_pm1", "two_sided", "dysel")
DIAGNOSTICS = ("on", "off", "both")


def labels(methods: tuple[str, ...], diagnostics: str = "on") -> tuple[str, ...]:
    """The timed variants of ``methods``: each categorical method with its diagnostics
    (``"on"``), without them (``"off"``: ``<method>-nodiag``) or both, side by side; the MSE
    losses as they are."""
    out = []
    for m in methods:
        if m in SCALAR or diagnostics == "on":
            out.append(m)
        elif diagnostics == "off":
            out.append(m + NO_DIAGNOSTICS)
        else:
            out += [m, m + NO_DIAGNOSTICS]
    return tuple(out)


def _quartiles(values: list[float]) -> tuple[float, float, float]:
    """Median and first and third quartiles (``statistics.quantiles``, inclusive method)."""
    if len(values) < 2:
        return values[0], values[0], values[0]
    q1, median, q3 = statistics.quantiles(values, n=4, method="inclusive")
    return median, q1, q3


CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}


def time_algo(
    name: str,
    bins: int,
    repeats: int,
    steps: int,
    methods: tuple[str, ...] = METHODS,
    clock: str = "wall",
    compile: bool = False,
) -> dict[str, list[float]]:
    """Milliseconds per update of each method, one entry per interleaved round, on ``clock``:
    ``"wall"`` (elapsed) or ``"cpu"`` (the process's CPU time, which leaves out the time other
    processes hold the cores; meant for ``--threads 1``, where no thread waits on another).

    With ``compile``, every method's whole update (loss, backward, optimizer step, target
    update) is ``torch.compile``-d after one eager call (TorchRL's ``compile_with_warmup``, as
    the recipes' ``compile.enabled``), and compiled during the warm-up, before any timing."""
    now = CLOCKS[clock]
    torch.manual_seed(0)
    runners = {m: make_update(name, m, bins, compile) for m in methods}
    with room_to_compile(len(methods) if compile else 0):
        return _time_rounds(runners, methods, repeats, steps, now)


def _time_rounds(runners, methods, repeats: int, steps: int, now) -> dict[str, list[float]]:
    batches = {m: [fn() for _ in range(4)] for m, (_, fn) in runners.items()}
    for m, (step, _) in runners.items():  # warm-up
        for i in range(5):
            step(batches[m][i % 4])
    times: dict[str, list[float]] = {m: [] for m in methods}
    order = list(methods)
    for _ in range(repeats):
        random.shuffle(order)
        for m in order:
            step = runners[m][0]
            start = now()
            for i in range(steps):
                step(batches[m][i % 4])
            times[m].append((now() - start) / steps * 1e3)
    return times


def report(name: str, bins: int, times: dict[str, list[float]]) -> list[str]:
    """One line per method: its median time, and the median [IQR] of its per-round ratios to
    ``mse`` and to ``hl_gauss`` (``hl_gauss-nodiag`` for a method without diagnostics, where
    it was timed; the ratios where those were timed)."""
    lines = []
    for m, t in times.items():
        line = f"{name:5} {bins:>4} {m:16} {statistics.median(t):9.2f}"
        fixed = "hl_gauss"
        if m.endswith(NO_DIAGNOSTICS) and fixed + NO_DIAGNOSTICS in times:
            fixed += NO_DIAGNOSTICS  # the cost of adapting, both without diagnostics
        for base in ("mse", fixed):
            if base in times:
                ratios = [a / b for a, b in zip(t, times[base], strict=True)]
                median, q1, q3 = _quartiles(ratios)
                line += f"   {median:6.3f} [{q1:5.3f}, {q3:5.3f}]"
            else:
                line += f"   {'-':>6} {'':14}"
        lines.append(line)
    return lines


def main(argv: list[str] | None = None) -> None:
    """Parse the flags, time every algorithm's methods and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), choices=list(ALGOS))
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--bins", type=at_least(2), default=101, help="bins for SAC and TD3")
    parser.add_argument("--dqn-bins", type=at_least(2), default=51)
    parser.add_argument("--repeats", type=at_least(1), default=40, help="interleaved rounds")
    parser.add_argument("--steps", type=at_least(1), default=5, help="updates per method per round")
    parser.add_argument("--threads", type=at_least(1), default=None)
    parser.add_argument(
        "--diagnostics",
        choices=DIAGNOSTICS,
        default="on",
        help="the categorical losses with their diagnostics (on, the loss's default), without "
        "them (off: <method>-nodiag, as the recipes' updates between log points) or both",
    )
    parser.add_argument(
        "--clock",
        choices=list(CLOCKS),
        default="wall",
        help="wall: elapsed time; cpu: the process's CPU time (with --threads 1 on a shared "
        "machine)",
    )
    parser.add_argument(
        "--compile",
        action="store_true",
        help="torch.compile every method's update (compiled against compiled; compiling takes "
        "1 to 1.5 minutes per method on a 2-core CPU)",
    )
    args = parser.parse_args(argv)
    if args.clock == "cpu" and args.threads != 1:
        # the process's CPU time adds every thread's, spin-waiting included: per update only
        # where one thread does all the work
        parser.error("--clock cpu needs --threads 1 (it adds up the CPU time of every thread)")
    if args.threads:
        torch.set_num_threads(args.threads)
    random.seed(0)
    torch.set_flush_denormal(True)
    methods = labels(tuple(m for m in METHODS if m in args.methods), args.diagnostics)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"{args.repeats} interleaved rounds x {args.steps} updates"
        f"{', every update compiled' if args.compile else ''}; {args.clock} ms per update "
        "(median of rounds), per-round ratios as median [first quartile, third quartile]"
    )
    print(
        f"{'algo':5} {'bins':>4} {'method':16} {'ms':>9}   {'/mse [IQR]':21}"
        "   /hl_gauss [IQR] (-nodiag: /hl_gauss-nodiag)"
    )
    for name in args.algos:
        bins = args.dqn_bins if name == "dqn" else args.bins
        for line in report(
            name,
            bins,
            time_algo(name, bins, args.repeats, args.steps, methods, args.clock, args.compile),
        ):
            print(line, flush=True)


if __name__ == "__main__":
    main()
