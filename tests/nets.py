"""Small networks shared by the loss tests."""

from __future__ import annotations

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.data import Bounded
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal


def sac_actor(obs: int, act: int) -> tuple[ProbabilisticActor, Bounded]:
    """A tanh-Gaussian policy (16 hidden units) and its action spec on [-1, 1]^act."""
    spec = Bounded(-1.0, 1.0, (act,))
    module = TensorDictModule(
        torch.nn.Sequential(
            MLP(in_features=obs, out_features=2 * act, num_cells=[16]), NormalParamExtractor()
        ),
        in_keys=["observation"],
        out_keys=["loc", "scale"],
    )
    actor = ProbabilisticActor(
        module, in_keys=["loc", "scale"], distribution_class=TanhNormal, spec=spec
    )
    return actor, spec
