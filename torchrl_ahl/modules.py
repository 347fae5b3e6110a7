"""Categorical critics: networks that output logits over a support's bins and the decoded value.

A categorical critic is a TorchRL module that writes two entries: the logits over the
support's bins (``"action_value_logits"`` or ``"state_action_value_logits"``) and the decoded
scalar value under TorchRL's usual key (``"action_value"`` for DQN, ``"state_action_value"`` for
SAC and TD3), so that ``QValueModule``, exploration modules, actors and actor losses work
unchanged.

The decoder refers to its support without registering it as a submodule: the support is held
once, by the loss, and never copied into the critic's target parameters or once per member of
an ensemble (TorchRL's ``convert_to_functional`` would otherwise do both).
"""

from __future__ import annotations

from collections.abc import Sequence

from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.data import TensorSpec
from torchrl.modules import QValueModule

from torchrl_ahl.supports import Support

__all__ = [
    "SupportDecoder",
    "BinsView",
    "CategoricalQValueActor",
    "CategoricalQValueCritic",
    "find_support",
]


class SupportDecoder(nn.Module):
    """Maps logits ``(..., num_bins)`` to the value they represent, ``E_softmax[centres]``.

    Args:
        support: the support whose centres decode the logits. Held by reference only.
        keepdim: keep a trailing singleton dimension (TorchRL's ``state_action_value`` has
            shape ``(..., 1)``).
    """

    def __init__(self, support: Support, *, keepdim: bool = False) -> None:
        super().__init__()
        if not isinstance(support, Support):
            raise TypeError(f"support must be a torchrl_ahl Support, got {type(support).__name__}")
        self.__dict__["support"] = support  # not a submodule: see the module docstring
        self.keepdim = keepdim

    def forward(self, logits: Tensor) -> Tensor:
        value = self.support.decode(logits)
        return value.unsqueeze(-1) if self.keepdim else value

    def extra_repr(self) -> str:
        return f"num_bins={self.support.num_bins}, keepdim={self.keepdim}"


class BinsView(nn.Module):
    """Reshapes a flat ``(..., num_actions * num_bins)`` output to ``(..., num_actions, num_bins)``.

    Raises a ``ValueError`` naming both sizes when the network's output does not match.
    """

    def __init__(self, num_actions: int, num_bins: int) -> None:
        super().__init__()
        self.num_actions = num_actions
        self.num_bins = num_bins

    def forward(self, x: Tensor) -> Tensor:
        expected = self.num_actions * self.num_bins
        if x.shape[-1] != expected:
            raise ValueError(
                f"the critic outputs {x.shape[-1]} features but num_actions * num_bins = "
                f"{self.num_actions} * {self.num_bins} = {expected} are needed"
            )
        return x.unflatten(-1, (self.num_actions, self.num_bins))


class CategoricalQValueActor(TensorDictSequential):
    """A DQN policy with a categorical critic: logits, decoded action values, greedy action.

    ``network`` maps the observation to ``num_actions * num_bins`` features; they are written
    as ``(..., num_actions, num_bins)`` logits under ``logits_key``, decoded into
    ``action_value`` and passed to TorchRL's :class:`~torchrl.modules.QValueModule`, which
    writes ``action``, ``chosen_action_value`` and ``action_value`` as for a plain DQN.

    Args:
        network: the torso and head, any ``nn.Module``.
        support: the support of the critic (the same instance goes to the loss).
        spec: the action spec (one-hot or categorical).
        in_keys: the network's input keys (default ``["observation"]``).
        logits_key: where the logits are written (default ``"action_value_logits"``).
        action_value_key: where the decoded values are written (default ``"action_value"``).
    """

    def __init__(
        self,
        network: nn.Module,
        support: Support,
        spec: TensorSpec,
        *,
        in_keys: Sequence[NestedKey] = ("observation",),
        logits_key: NestedKey = "action_value_logits",
        action_value_key: NestedKey = "action_value",
    ) -> None:
        space = getattr(spec, "space", None)
        num_actions = int(space.n) if hasattr(space, "n") else int(spec.shape[-1])
        head = nn.Sequential(network, BinsView(num_actions, support.num_bins))
        super().__init__(
            TensorDictModule(head, in_keys=list(in_keys), out_keys=[logits_key]),
            TensorDictModule(
                SupportDecoder(support), in_keys=[logits_key], out_keys=[action_value_key]
            ),
            QValueModule(spec=spec, action_value_key=action_value_key),
        )
        self.spec = spec
        self.logits_key = logits_key


class CategoricalQValueCritic(TensorDictSequential):
    """A state-action critic (SAC, TD3) with a categorical output.

    ``network`` maps ``in_keys`` (by default observation and action, concatenated by TorchRL's
    ``MLP``) to ``num_bins`` logits, written under ``logits_key``; their decoded value goes to
    ``state_action_value`` with shape ``(..., 1)`` as TorchRL's losses expect.

    Args:
        network: any ``nn.Module`` taking the ``in_keys`` as positional arguments.
        support: the support of the critic (the same instance goes to the loss).
        in_keys: default ``["observation", "action"]``.
        logits_key: default ``"state_action_value_logits"``.
        value_key: default ``"state_action_value"``.
    """

    def __init__(
        self,
        network: nn.Module,
        support: Support,
        *,
        in_keys: Sequence[NestedKey] = ("observation", "action"),
        logits_key: NestedKey = "state_action_value_logits",
        value_key: NestedKey = "state_action_value",
    ) -> None:
        super().__init__(
            TensorDictModule(network, in_keys=list(in_keys), out_keys=[logits_key]),
            TensorDictModule(
                SupportDecoder(support, keepdim=True), in_keys=[logits_key], out_keys=[value_key]
            ),
        )
        self.logits_key = logits_key


def find_support(module: nn.Module) -> Support | None:
    """The support decoding ``module``'s logits, or ``None``; raises if there are several."""
    supports = {id(m.support): m.support for m in module.modules() if isinstance(m, SupportDecoder)}
    if len(supports) > 1:
        raise ValueError(
            f"the critic decodes with {len(supports)} different supports; a critic (and all the "
            "members of its ensemble) must share one"
        )
    return next(iter(supports.values()), None)
