"""The losses under ``torch.compile(fullgraph=True)``, on the CPU.

Each case compiles a loss (every algorithm, every support strategy at least once, the
baselines) with ``fullgraph=True``, so that a graph break, and with it any host sync
(``.item()``, ``bool(tensor)``, boolean-mask indexing), is an error. It then runs a few
updates, with targets large enough that the learned and heuristic supports move, checks that
no step after the first recompiles (``error_on_recompile``, and Dynamo's ``unique_graphs``
counter), and compares every output, gradient and support buffer with an eager twin fed the
same batches and the same random seeds.

As in TorchRL's ``compile_with_warmup``, the first update runs eagerly: ``SACLoss`` builds its
target entropy lazily on the first call, replacing a tensor of its action spec (a guard on
its strides would recompile the second step otherwise). ``Tensor.backward`` and
``Optimizer.step`` stay outside the compiled frame (Dynamo graph-breaks on both by design); the
backward pass is still compiled, by AOTAutograd, from the compiled forward. The backend is
``aot_eager`` (Dynamo and AOTAutograd, without Inductor's code generation, which would take
minutes on a small CPU): what it traces is what Inductor compiles.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
import torch._dynamo
from nets import categorical_critic, dqn_actor, mlp, plain_critic, sac_actor, td3_actor, transitions
from tensordict import TensorDict
from torch import nn
from torch._dynamo.utils import counters
from torchrl.data import OneHot
from torchrl.modules import DistributionalQValueActor, QValueActor

from torchrl_ahl import AHLGaussianDQNLoss, AHLGaussianSACLoss, AHLGaussianTD3Loss, Support
from torchrl_ahl import supports as S
from torchrl_ahl.baselines import C51DQNLoss, MSEDQNLoss, MSESACLoss, MSETD3Loss

B, OBS, ACT, N_ACTIONS, BINS, HIDDEN = 16, 3, 2, 3, 11, 8
STEPS = 3  # compiled updates after the eager warm-up
BACKEND = "aot_eager"

SUPPORTS: dict[str, Callable[[], Support]] = {
    "fixed": lambda: S.FixedSupport(-10.0, 10.0, BINS),
    "adaptive": lambda: S.AdaptiveSupport(-1.0, 1.0, BINS, lr=0.05),
    "adaptive_outside": lambda: S.AdaptiveSupport(-1.0, 1.0, BINS, lr=0.05, targets="outside"),
    "two_sided": lambda: S.TwoSidedAdaptiveSupport(-1.0, 1.0, BINS),
    "two_sided_first_batch": lambda: S.TwoSidedAdaptiveSupport(
        -1.0, 1.0, BINS, initial="first_batch"
    ),
    "dysel": lambda: S.DySELSupport(-1.0, 1.0, BINS, lr=0.05),
    "target_scaled": lambda: S.TargetScaledSupport(-1.0, 1.0, BINS),
    "reward_range": lambda: S.RewardRangeSupport(-1.0, 1.0, BINS),
    "normalised_reward": lambda: S.NormalisedRewardSupport(-1.0, 1.0, BINS),
    "running_stats": lambda: S.RunningStatsSupport(-1.0, 1.0, BINS, momentum=0.5),
    # the other branches of the encoding and of AdaptiveSupport's update, in one case
    "two_hot_symlog_centre": lambda: S.AdaptiveSupport(
        -1.0, 1.0, BINS, lr=0.05, encoding="two_hot", symlog=True, track_centre=True
    ),
}


def _batch(step: int, discrete: bool) -> TensorDict:
    """A batch whose rewards grow with ``step``, so that the targets leave any support."""
    gen = torch.Generator().manual_seed(step)
    if discrete:
        action = nn.functional.one_hot(
            torch.randint(N_ACTIONS, (B,), generator=gen), N_ACTIONS
        ).bool()
    else:
        action = torch.rand(B, ACT, generator=gen) * 2 - 1
    terminated = torch.rand(B, 1, generator=gen) < 0.25
    return transitions(
        action,
        OBS,
        gen,
        reward_scale=3.0 * (step + 1),
        done=terminated.clone(),
        terminated=terminated,
    )


def _dqn(support: Support | None) -> nn.Module:
    if support is None:
        spec = OneHot(N_ACTIONS)
        actor = QValueActor(mlp(OBS, N_ACTIONS, HIDDEN), spec=spec)
        return MSEDQNLoss(actor, action_space=spec, delay_value=True)
    actor, spec = dqn_actor(support, OBS, N_ACTIONS, HIDDEN)
    return AHLGaussianDQNLoss(actor, action_space=spec, delay_value=True)


def _c51(support: Support | None) -> nn.Module:
    net = nn.Sequential(mlp(OBS, BINS * N_ACTIONS, HIDDEN), nn.Unflatten(-1, (BINS, N_ACTIONS)))
    actor = DistributionalQValueActor(
        net, support=torch.linspace(-10.0, 10.0, BINS), spec=OneHot(N_ACTIONS)
    )
    return C51DQNLoss(actor, gamma=0.99, delay_value=True)


def _critic(support: Support | None) -> nn.Module:
    if support is None:
        return plain_critic(OBS, ACT, HIDDEN)
    return categorical_critic(support, OBS, ACT, HIDDEN)


def _sac(support: Support | None) -> nn.Module:
    actor, spec = sac_actor(OBS, ACT)
    if support is None:
        return MSESACLoss(actor, _critic(None), action_spec=spec)
    return AHLGaussianSACLoss(actor, _critic(support), action_spec=spec)


def _td3(support: Support | None) -> nn.Module:
    actor, spec = td3_actor(OBS, ACT, HIDDEN, tanh=True)
    if support is None:
        return MSETD3Loss(actor, _critic(None), action_spec=spec)
    return AHLGaussianTD3Loss(actor, _critic(support), action_spec=spec)


ALGOS = {"dqn": _dqn, "c51": _c51, "sac": _sac, "td3": _td3}
LOSS_TERMS = {
    "dqn": ("loss",),
    "c51": ("loss",),
    "sac": ("loss_actor", "loss_qvalue", "loss_alpha"),
    "td3": ("loss_actor", "loss_qvalue"),
}

# TorchRL's DistributionalQValueActor checks its input on the host
# (``if (log_softmax_values > 0).any()`` in ``_support_expected``): C51 cannot compile whole
C51_BREAKS = pytest.mark.xfail(
    reason="TorchRL's DistributionalQValueActor branches on a tensor (a host sync)",
    raises=torch._dynamo.exc.Unsupported,
    strict=True,
)
# every strategy once with DQN, every algorithm with the learned supports of the paper
# (AdaptiveSupport) and of this package (TwoSidedAdaptiveSupport), the DQN baselines (MSE, C51;
# the MSE SAC and TD3 baselines compile too, but add 20 seconds each). Kept this small because
# tracing TorchRL's losses takes 5 to 20 seconds a case on a small CPU.
CASES = [
    *(("dqn", name) for name in SUPPORTS),
    *((algo, name) for algo in ("sac", "td3") for name in ("adaptive", "two_sided")),
    ("sac", "dysel"),  # the ensemble's mean log-probabilities handed to the support
    ("dqn", None),
    pytest.param("c51", None, marks=C51_BREAKS),
]


def _build(algo: str, support_name: str | None) -> tuple[nn.Module, Support | None]:
    torch.manual_seed(0)
    support = None if support_name is None else SUPPORTS[support_name]()
    loss = ALGOS[algo](support)
    if algo != "c51":
        loss.make_value_estimator(gamma=0.99)
    return loss, support


def _update(
    loss: nn.Module, algo: str, step: int, forward: Callable | None = None
) -> tuple[TensorDict, dict[str, torch.Tensor]]:
    """One update of ``loss`` (``forward``, default ``loss`` itself, then backward and an SGD
    step); returns the output and the gradients."""
    torch.manual_seed(1000 + step)
    batch = _batch(step, discrete=algo in ("dqn", "c51"))
    out = (loss if forward is None else forward)(batch)
    sum(out[k] for k in LOSS_TERMS[algo]).backward()
    grads = {}
    with torch.no_grad():
        for name, p in loss.named_parameters():
            if p.grad is not None:
                grads[name] = p.grad.clone()
                p.sub_(1e-2 * p.grad)
                p.grad = None
    return out.detach(), grads


def _close(actual: torch.Tensor, expected: torch.Tensor, what: str) -> None:
    torch.testing.assert_close(actual, expected, rtol=1e-4, atol=1e-5, msg=lambda m: f"{what}: {m}")


@pytest.mark.parametrize(("algo", "support_name"), CASES, ids=lambda x: str(x))
def test_loss_compiles_fullgraph_without_recompiling(algo: str, support_name: str | None) -> None:
    torch._dynamo.reset()
    counters.clear()
    eager, eager_support = _build(algo, support_name)
    loss, support = _build(algo, support_name)
    compiled = torch.compile(loss, fullgraph=True, backend=BACKEND)
    intervals = []
    for step in range(STEPS + 1):
        expected, expected_grads = _update(eager, algo, step)
        if step == 0:  # warm-up, eager (compile_with_warmup)
            actual, grads = _update(loss, algo, step)
        elif step == 1:
            actual, grads = _update(loss, algo, step, compiled)
            graphs = counters["stats"]["unique_graphs"]
        else:
            with torch._dynamo.config.patch(error_on_recompile=True):
                actual, grads = _update(loss, algo, step, compiled)
        assert set(actual.keys()) == set(expected.keys())
        for key in expected.keys():
            _close(actual[key], expected[key], f"step {step}, output {key}")
        assert grads.keys() == expected_grads.keys()
        for name in grads:
            _close(grads[name], expected_grads[name], f"step {step}, gradient of {name}")
        if support is not None:
            for name, value in eager_support.state_dict().items():
                _close(support.state_dict()[name], value, f"step {step}, support {name}")
            intervals.append((support.v_min.item(), support.v_max.item()))
    assert not counters["graph_break"], dict(counters["graph_break"])
    assert graphs == 1
    assert counters["stats"]["unique_graphs"] == graphs
    if support_name not in (None, "fixed"):  # the interval moved while compiled
        assert len(set(intervals[1:])) > 1, intervals
