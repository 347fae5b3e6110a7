"""Categorical critics: networks that output logits over a support's bins and the decoded value.

A categorical critic is a TorchRL module that writes two entries: the logits over the
support's bins (``"action_value_logits"`` or ``"state_action_value_logits"``) and the decoded
scalar value under TorchRL's usual key (``"action_value"`` for DQN, ``"state_action_value"`` for
SAC and TD3), so that ``QValueModule``, exploration modules, actors and actor losses work
unchanged.

The decoder refers to its support without registering it as a submodule: the support is held
once, by the loss, and never copied into the critic's target parameters or once per member of
an ensemble (TorchRL's ``convert_to_functional`` would otherwise do both). The decoder's
``state_dict`` still includes the support's state (under ``<decoder>.support.``), so a critic saved
with ``state_dict()`` and loaded with ``load_state_dict()`` decodes with the interval it was
trained on. TorchRL builds functional parameters from ``named_parameters`` and
``named_buffers``, never from ``state_dict``, so the support stays out of them.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from functools import partial

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.data import Composite, TensorSpec
from torchrl.data.utils import _find_action_space
from torchrl.modules import DistributionalQValueModule, QValueModule

from torchrl_ahl.supports import Support

__all__ = [
    "SupportDecoder",
    "BinsView",
    "CategoricalQValueActor",
    "CategoricalQValueCritic",
    "find_support",
    "greedy_one_hot",
    "break_ties",
]


def greedy_one_hot(value: Tensor) -> Tensor:
    """One-hot of ``argmax(value, -1)``: exactly one action per row, ties to the lowest index.

    TorchRL's ``QValueModule`` (one-hot action spaces) marks *every* action whose value equals
    the maximum, so tied values give a multi-hot "action": DQN losses then sum the tied
    actions' values (or logits) as if they were one, and ``DistributionalDQNLoss`` fails with a
    view error. Ties are not rare with categorical critics: once the targets lie beyond a
    fixed support, every action's distribution piles into the top bin and their decoded values
    become equal to the last bit (C51 on CartPole with rewards x100 hit it within 3,000 frames).
    """
    return torch.nn.functional.one_hot(value.argmax(-1), value.shape[-1]).to(torch.long)


def _greedy_distributional(module: DistributionalQValueModule, value: Tensor) -> Tensor:
    return greedy_one_hot(module._support_expected(value))


def break_ties(module: nn.Module) -> nn.Module:
    """Make every TorchRL Q-value module inside ``module`` pick one action when values tie.

    Replaces the one-hot action function of each ``QValueModule`` and
    ``DistributionalQValueModule`` (TorchRL's actors build theirs inside their constructors)
    with :func:`greedy_one_hot`; actions without ties are unchanged (a parity test against
    TorchRL guards this), and so are the other action spaces, whose ``argmax`` already picks
    one. Returns ``module``, changed in place.
    """
    for m in module.modules():
        if isinstance(m, DistributionalQValueModule):
            m.action_func_mapping["one_hot"] = partial(_greedy_distributional, m)
        elif isinstance(m, QValueModule):
            m.action_func_mapping["one_hot"] = greedy_one_hot
    return module


def deepcopy_module(module: nn.Module, memo: dict) -> nn.Module:
    """``copy.deepcopy``'s default for ``module`` (a new instance, its ``__dict__`` deep-copied
    with ``memo``), for classes whose ``__deepcopy__`` first seeds ``memo``."""
    copied = type(module).__new__(type(module))
    memo[id(module)] = copied
    for name, value in module.__dict__.items():
        copied.__dict__[name] = copy.deepcopy(value, memo)
    return copied


class SupportDecoder(nn.Module):
    """Maps logits ``(..., num_bins)`` to the value they represent, ``E_softmax[centres]``.

    The support is held by reference (not a submodule), but its state is part of the decoder's
    ``state_dict`` under ``support.``: saving a critic saves its interval, and loading restores
    it into the support the decoder refers to (which is the loss's too). ``copy.deepcopy`` of a
    critic keeps that reference: the copy decodes on the live interval, not on a frozen copy of
    it (pickling, as ``torch.save`` does, copies the support).

    Args:
        support: the support whose centres decode the logits. Held by reference only.
        keepdim: keep a trailing singleton dimension (TorchRL's ``state_action_value`` has
            shape ``(..., 1)``).

    Examples:
        >>> import torch
        >>> from torchrl_ahl import FixedSupport
        >>> decoder = SupportDecoder(FixedSupport(-1.0, 1.0, num_bins=4))
        >>> decoder(torch.tensor([[0.0, 0.0, 0.0, 0.0], [-1e9, -1e9, -1e9, 0.0]]))
        tensor([0.0000, 0.7500])
        >>> sorted(decoder.state_dict())
        ['support.lower', 'support.num_skipped_updates', 'support.upper']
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

    def __deepcopy__(self, memo: dict) -> SupportDecoder:
        # a copy of a critic (TorchRL's loss.get_stateful_net, a user's evaluation copy) decodes
        # with the same support as the original, the loss's, which moves: a deep copy of it
        # would decode on the interval of the moment it was made. An independent support is
        # built and given explicitly.
        memo.setdefault(id(self.support), self.support)
        return deepcopy_module(self, memo)

    def extra_repr(self) -> str:
        return f"num_bins={self.support.num_bins}, keepdim={self.keepdim}"

    def _apply(self, fn, recurse: bool = True):
        # .to(device), .double(), .cuda(), ... of a critic move its support too, as they would
        # a registered buffer: a critic moved alone (as TorchRL's examples move their networks,
        # before the loss) must not decode on a support left on another device. Idempotent when
        # the loss that holds the same support is moved as well.
        super()._apply(fn, recurse)
        self.support._apply(fn, recurse)
        return self

    def _save_to_state_dict(self, destination, prefix, keep_vars) -> None:
        super()._save_to_state_dict(destination, prefix, keep_vars)
        for name, value in self.support.state_dict(keep_vars=keep_vars).items():
            destination[f"{prefix}support.{name}"] = value

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ) -> None:
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )
        own = f"{prefix}support."
        # nn.Module reports keys of unregistered children as unexpected: these are the support's
        unexpected_keys[:] = [k for k in unexpected_keys if not k.startswith(own)]
        state = {k[len(own) :]: v for k, v in state_dict.items() if k.startswith(own)}
        result = self.support.load_state_dict(state, strict=False)
        missing_keys.extend(own + k for k in result.missing_keys)
        unexpected_keys.extend(own + k for k in result.unexpected_keys)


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
    writes ``action``, ``chosen_action_value`` and ``action_value`` as for a plain DQN (with
    tied values broken to one action, :func:`break_ties`).

    Args:
        network: the torso and head, any ``nn.Module``.
        support: the support of the critic (the same instance goes to the loss).
        spec: the action spec (one-hot or categorical).
        in_keys: the network's input keys (default ``["observation"]``).
        logits_key: where the logits are written (default ``"action_value_logits"``).
        action_value_key: where the decoded values are written (default ``"action_value"``).
        action_mask_key: a boolean ``(..., num_actions)`` entry of the allowed actions, passed
            to TorchRL's ``QValueModule`` (masked actions are never chosen); default none.

    Saving and loading: as for :class:`CategoricalQValueCritic`, ``state_dict()`` holds the
    weights and the support's state and ``load_state_dict()`` restores both; the trained
    network of a loss is also ``loss.critic_state_dict()``. Weights loaded without the
    support's entries decode on whatever interval the support holds, silently wrong.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import OneHot
        >>> from torchrl.modules import MLP
        >>> from torchrl_ahl import CategoricalQValueActor, FixedSupport
        >>> support = FixedSupport(-10.0, 10.0, num_bins=51)
        >>> actor = CategoricalQValueActor(
        ...     MLP(in_features=4, out_features=2 * 51, num_cells=[32]), support, OneHot(2)
        ... )
        >>> td = actor(TensorDict(observation=torch.randn(8, 4), batch_size=[8]))
        >>> td["action_value_logits"].shape, td["action_value"].shape, td["action"].shape
        (torch.Size([8, 2, 51]), torch.Size([8, 2]), torch.Size([8, 2]))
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
        action_mask_key: NestedKey | None = None,
    ) -> None:
        space_name = _find_action_space(spec)
        if space_name not in ("one_hot", "categorical"):
            raise ValueError(
                f"CategoricalQValueActor got a {type(spec).__name__} spec (action space "
                f"{space_name!r}): it needs a OneHot or Categorical spec, one value (one "
                "histogram) per action"
            )
        # env.full_action_spec is a Composite holding the action's spec, as QValueActor accepts
        action = spec["action"] if isinstance(spec, Composite) and "action" in spec.keys() else spec
        if isinstance(action, Composite):
            raise ValueError(
                f"CategoricalQValueActor got a Composite spec without an 'action' entry (keys: "
                f"{list(action.keys())}): pass the action's OneHot or Categorical spec"
            )
        space = getattr(action, "space", None)
        num_actions = int(space.n) if hasattr(space, "n") else int(action.shape[-1])
        head = nn.Sequential(network, BinsView(num_actions, support.num_bins))
        super().__init__(
            TensorDictModule(head, in_keys=list(in_keys), out_keys=[logits_key]),
            TensorDictModule(
                SupportDecoder(support), in_keys=[logits_key], out_keys=[action_value_key]
            ),
            break_ties(
                QValueModule(
                    spec=spec, action_value_key=action_value_key, action_mask_key=action_mask_key
                )
            ),
        )
        self.spec = spec
        self.logits_key = logits_key

    @property
    def support(self) -> Support:
        """The support decoding this critic's logits."""
        return find_support(self)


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

    Saving and loading: ``state_dict()`` holds the network's weights *and* the support's state
    (``...support.lower``, ``...support.upper``, ...), and ``load_state_dict()`` restores both,
    into the support this critic was built on (the loss's, if it shares it). A critic trained
    inside a loss: take its state with the loss's ``critic_state_dict()`` (the trained weights
    of one ensemble member plus the support). Otherwise (weights loaded with ``strict=False``
    without the support's entries, or copied parameter by parameter) the critic decodes its
    logits with whatever interval its support holds: the bins are the same, their values are
    not, and the decoded Q is silently wrong. Loading with the default ``strict=True`` reports
    the missing ``support.`` entries instead.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.modules import MLP
        >>> from torchrl_ahl import AdaptiveSupport, CategoricalQValueCritic
        >>> support = AdaptiveSupport(-1.0, 1.0, num_bins=51)
        >>> critic = CategoricalQValueCritic(MLP(in_features=3 + 1, out_features=51), support)
        >>> td = TensorDict(observation=torch.randn(8, 3), action=torch.randn(8, 1), batch_size=[8])
        >>> critic(td)["state_action_value"].shape
        torch.Size([8, 1])
        >>> state = critic.state_dict()  # the weights and the interval
        >>> fresh = CategoricalQValueCritic(
        ...     MLP(in_features=3 + 1, out_features=51), AdaptiveSupport(-5.0, 5.0, num_bins=51)
        ... )
        >>> _ = fresh.load_state_dict(state)
        >>> fresh.support.v_max
        tensor(1.)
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

    @property
    def support(self) -> Support:
        """The support decoding this critic's logits."""
        return find_support(self)

    def forward_logits(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The first half of :meth:`forward`: the network's logits, written into
        ``tensordict``, not decoded."""
        return self.module[0](tensordict)

    def forward_value(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The second half of :meth:`forward`: the logits in ``tensordict`` decoded into its
        value entry. With this class's defaults ``forward_value(forward_logits(td))`` is
        ``forward(td)`` (see :meth:`_splits_like_forward`); the losses call the halves apart so
        that an ensemble's logits, computed under ``vmap``, are decoded once for all its members
        outside it."""
        return self.module[1](tensordict)

    def _splits_like_forward(self) -> bool:
        # TensorDictSequential's forward is the two halves in order only when it writes into
        # its input (inplace None, the default, or True), returns every entry, requires every
        # input, is not overridden, and no hook would run on the whole critic's call
        return (
            len(self.module) == 2
            and getattr(self, "inplace", None) in (None, True)
            and not getattr(self, "_select_before_return", False)
            and not self.partial_tolerant
            and type(self).forward is CategoricalQValueCritic.forward
            and not (self._forward_hooks or self._forward_pre_hooks)
        )


def find_support(module: nn.Module) -> Support | None:
    """The support decoding ``module``'s logits, or ``None``; raises if there are several."""
    supports = {id(m.support): m.support for m in module.modules() if isinstance(m, SupportDecoder)}
    if len(supports) > 1:
        raise ValueError(
            f"the critic decodes with {len(supports)} different supports; a critic (and all the "
            "members of its ensemble) must share one"
        )
    return next(iter(supports.values()), None)
