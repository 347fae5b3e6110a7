"""Small networks and batches shared by the loss tests.

Each builder draws its parameters from the global torch generator in a fixed order (the
policy, then the critic, as the tests call them), so that a test seeding before it gets the
same networks every run.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded, OneHot
from torchrl.modules import MLP, Actor, ProbabilisticActor, TanhNormal

from torchrl_ahl import CategoricalQValueActor, CategoricalQValueCritic, Support


def mlp(in_features: int, out_features: int, hidden: int = 16) -> MLP:
    """TorchRL's MLP with one hidden layer of ``hidden`` units."""
    return MLP(in_features=in_features, out_features=out_features, num_cells=[hidden])


def sac_actor(obs: int, act: int, hidden: int = 16) -> tuple[ProbabilisticActor, Bounded]:
    """A tanh-Gaussian policy and its action spec on [-1, 1]^act."""
    spec = Bounded(-1.0, 1.0, (act,))
    module = TensorDictModule(
        nn.Sequential(mlp(obs, 2 * act, hidden), NormalParamExtractor()),
        in_keys=["observation"],
        out_keys=["loc", "scale"],
    )
    actor = ProbabilisticActor(
        module, in_keys=["loc", "scale"], distribution_class=TanhNormal, spec=spec
    )
    return actor, spec


def td3_actor(obs: int, act: int, hidden: int = 16, *, tanh: bool = False) -> tuple[Actor, Bounded]:
    """A deterministic policy (squashed by a ``tanh`` when asked) and its action spec on
    [-1, 1]^act."""
    spec = Bounded(-1.0, 1.0, (act,))
    net = mlp(obs, act, hidden)
    return Actor(nn.Sequential(net, nn.Tanh()) if tanh else net, spec=spec), spec


def dqn_actor(
    support: Support, obs: int, n_actions: int, hidden: int = 16
) -> tuple[CategoricalQValueActor, OneHot]:
    """A categorical Q-value actor on ``support`` over ``n_actions`` one-hot actions, and its
    action spec."""
    spec = OneHot(n_actions)
    net = mlp(obs, n_actions * support.num_bins, hidden)
    return CategoricalQValueActor(net, support, spec), spec


def categorical_critic(
    support: Support,
    obs: int,
    act: int,
    hidden: int = 16,
    *,
    out_features: int | None = None,
    logits_key: str = "state_action_value_logits",
) -> CategoricalQValueCritic:
    """A categorical Q-critic on ``support`` (``out_features`` logits, default its bins)."""
    net = mlp(obs + act, out_features or support.num_bins, hidden)
    return CategoricalQValueCritic(net, support, logits_key=logits_key)


def plain_critic(obs: int, act: int, hidden: int = 16) -> TensorDictModule:
    """A scalar Q-critic writing ``state_action_value``, as TorchRL's losses expect."""
    return TensorDictModule(
        mlp(obs + act, 1, hidden),
        in_keys=["observation", "action"],
        out_keys=["state_action_value"],
    )


def transitions(
    action: torch.Tensor,
    obs: int,
    gen: torch.Generator | None = None,
    *,
    reward_scale: float = 1.0,
    done: torch.Tensor | None = None,
    terminated: torch.Tensor | None = None,
) -> TensorDict:
    """A batch of transitions for ``action`` (batch size its first dimension): observations,
    next observations and rewards (times ``reward_scale``) drawn from ``gen`` in that order;
    ``done`` and ``terminated`` all False unless given."""
    batch = action.shape[0]
    no = torch.zeros(batch, 1, dtype=torch.bool)
    return TensorDict(
        {
            "observation": torch.randn(batch, obs, generator=gen),
            "action": action,
            "next": {
                "observation": torch.randn(batch, obs, generator=gen),
                "reward": torch.randn(batch, 1, generator=gen) * reward_scale,
                "done": no.clone() if done is None else done,
                "terminated": no.clone() if terminated is None else terminated,
            },
        },
        [batch],
    )
