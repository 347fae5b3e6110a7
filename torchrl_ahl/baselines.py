"""The baselines of the study: TorchRL's own losses (MSE, C51) with the diagnostics of the
categorical losses, so that every run logs the same columns.

- :class:`MSEDQNLoss`, :class:`MSESACLoss`, :class:`MSETD3Loss`: TorchRL's
  :class:`~torchrl.objectives.DQNLoss`, :class:`~torchrl.objectives.SACLoss`,
  :class:`~torchrl.objectives.TD3Loss` (the "MSE" rows of the AHL-Gaussian paper's comparisons),
  plus ``target_min`` / ``target_max``, the range of the batch's Bellman targets;
- :class:`C51DQNLoss`: TorchRL's :class:`~torchrl.objectives.DistributionalDQNLoss` (C51,
  Bellemare et al. 2017) plus every diagnostic of :data:`~torchrl_ahl.DIAGNOSTIC_KEYS`.

None of them patches TorchRL's value estimators: the DQN target is computed by the same code
as :class:`~torchrl_ahl.AHLGaussianDQNLoss`'s (``DQNTargetMixin``, checked against ``DQNLoss``),
SAC's by ``SACLoss._compute_target_v2``, TD3's is in ``TD3Loss``'s own output, and C51's
diagnostics are computed from the batch and the networks.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from torch import Tensor, nn
from torchrl.envs.utils import step_mdp
from torchrl.objectives import DistributionalDQNLoss, DQNLoss, LossModule, SACLoss, TD3Loss
from torchrl.objectives.utils import distance_loss

from torchrl_ahl import functional as F
from torchrl_ahl.objectives import (
    SAC_LOSS_KEYS,
    TARGET_KEYS,
    TD3_LOSS_KEYS,
    DiagnosticsSwitch,
    DQNTargetMixin,
    check_batch,
    check_loss_options,
    loss_mask,
    summarise_diagnostics,
)

__all__ = ["MSEDQNLoss", "MSESACLoss", "MSETD3Loss", "C51DQNLoss"]


def _target_range(
    loss: LossModule, tensordict: TensorDictBase, target: Tensor
) -> dict[str, Tensor]:
    """``target_min`` / ``target_max`` over the finite targets that ``loss``'s mask keeps."""
    target = target.detach()
    valid = loss_mask(loss, tensordict, target)
    return summarise_diagnostics({}, {}, target, F._finite(target), loss.reduction, valid=valid)


class MSEDQNLoss(DiagnosticsSwitch, DQNTargetMixin, DQNLoss):
    """TorchRL's :class:`~torchrl.objectives.DQNLoss` (the MSE baseline, ``loss_function="l2"``
    by default), returning also ``target_min`` and ``target_max``: the range of the batch's
    Bellman targets, which the categorical losses report too. Same arguments as ``DQNLoss``,
    plus ``log_diagnostics`` (default ``True``: return the range; see
    :class:`~torchrl_ahl.objectives.DiagnosticsSwitch`).

    ``forward`` is ``DQNLoss.forward`` (torchrl 0.15.0) with the target kept for the range;
    ``tests/test_parity_torchrl.py`` checks its loss and priorities equal ``DQNLoss``'s. One
    difference: a non-finite target's ``td_error`` priority is 0, not NaN.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import OneHot
        >>> from torchrl.modules import MLP, QValueActor
        >>> _ = torch.manual_seed(0)
        >>> actor = QValueActor(MLP(in_features=4, out_features=2), spec=OneHot(2))
        >>> loss = MSEDQNLoss(actor, action_space="one-hot", delay_value=True)
        >>> no = torch.zeros(8, 1, dtype=torch.bool)
        >>> batch = TensorDict(
        ...     observation=torch.randn(8, 4), action=OneHot(2).rand((8,)),
        ...     next=TensorDict(observation=torch.randn(8, 4), reward=torch.ones(8, 1),
        ...                     done=no, terminated=no.clone().fill_(True), batch_size=[8]),
        ...     batch_size=[8],
        ... )
        >>> out = loss(batch)  # every transition terminal: the target is the reward
        >>> out["target_min"].item(), out["target_max"].item()
        (1.0, 1.0)
    """

    _loss_keys = ("loss",)
    _diagnostic_keys = TARGET_KEYS

    def __init__(self, value_network: nn.Module, *, loss_function: str = "l2", **kwargs) -> None:
        check_loss_options(type(self).__name__, kwargs)
        super().__init__(value_network, loss_function=loss_function, **kwargs)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """``DQNLoss.forward`` plus the target range."""
        check_batch(self, tensordict)
        td_copy, _, pred_val_index = self._online_values(tensordict)
        target_value = self.td_target(td_copy)
        self._set_priority(tensordict, pred_val_index, target_value)
        loss = distance_loss(pred_val_index, target_value, self.loss_function)
        loss = self._reduce_loss(
            loss, tensordict=tensordict, weights=self._maybe_get_priority_weight(tensordict)
        )
        td_out = TensorDict(loss=loss)
        if self.log_diagnostics:
            td_out.update(_target_range(self, tensordict, target_value))
        self._clear_weakrefs(
            tensordict, td_out, "value_network_params", "target_value_network_params"
        )
        return td_out


class MSESACLoss(DiagnosticsSwitch, SACLoss):
    """TorchRL's :class:`~torchrl.objectives.SACLoss` (SAC v2, ``loss_function="l2"`` by
    default), returning also ``target_min`` and ``target_max`` of the soft Bellman targets that
    ``SACLoss._compute_target_v2`` computes. Same arguments as ``SACLoss``, except
    ``value_network`` (SAC v1, whose target is the value network's: this package's losses are
    SAC v2), plus ``log_diagnostics`` (see :class:`~torchrl_ahl.objectives.DiagnosticsSwitch`)."""

    _loss_keys = SAC_LOSS_KEYS
    _diagnostic_keys = TARGET_KEYS

    def __init__(self, actor_network: nn.Module, qvalue_network: nn.Module, **kwargs) -> None:
        check_loss_options(type(self).__name__, kwargs)
        if kwargs.get("value_network") is not None:
            raise ValueError(
                "MSESACLoss does not take value_network: it is SAC v2, the baseline of "
                "AHLGaussianSACLoss (use torchrl.objectives.SACLoss for SAC v1)"
            )
        kwargs.setdefault("loss_function", "l2")
        super().__init__(actor_network, qvalue_network, **kwargs)
        self.__dict__["_pending_target"] = None

    def _compute_target_v2(self, tensordict: TensorDictBase) -> Tensor:
        target = super()._compute_target_v2(tensordict)
        # SACLoss.forward does not return the target: keep it for this forward's output
        self.__dict__["_pending_target"] = target.detach()
        return target

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``SACLoss.forward`` plus the target range."""
        check_batch(self, tensordict)
        td_out = super().forward(tensordict)
        target = self.__dict__["_pending_target"]
        self.__dict__["_pending_target"] = None
        if self.log_diagnostics:
            td_out.update(_target_range(self, tensordict, target))
        return td_out


class MSETD3Loss(DiagnosticsSwitch, TD3Loss):
    """TorchRL's :class:`~torchrl.objectives.TD3Loss` (``loss_function="l2"`` by default),
    returning also ``target_min`` and ``target_max`` of its ``target_value``. Same arguments as
    ``TD3Loss``, plus ``log_diagnostics`` (see
    :class:`~torchrl_ahl.objectives.DiagnosticsSwitch`)."""

    _loss_keys = TD3_LOSS_KEYS
    _diagnostic_keys = TARGET_KEYS

    def __init__(self, actor_network: nn.Module, qvalue_network: nn.Module, **kwargs) -> None:
        check_loss_options(type(self).__name__, kwargs)
        kwargs.setdefault("loss_function", "l2")
        super().__init__(actor_network, qvalue_network, **kwargs)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``TD3Loss.forward`` plus the target range."""
        check_batch(self, tensordict)
        td_out = super().forward(tensordict)
        if self.log_diagnostics:
            td_out.update(_target_range(self, tensordict, td_out["target_value"]))
        return td_out


class C51DQNLoss(DiagnosticsSwitch, DistributionalDQNLoss):
    """TorchRL's :class:`~torchrl.objectives.DistributionalDQNLoss` (C51, Bellemare et al.
    2017), returning also the support diagnostics of the categorical losses.

    The loss is TorchRL's, computed by TorchRL's code. The diagnostics are computed from the
    batch and the networks, as C51 defines its target: the online network's greedy next action
    ``a*``, the target network's next-state atom probabilities ``p_j`` at ``a*``, the atoms
    ``z_j`` on ``[v_min, v_max]`` and the Bellman-updated atoms ``Tz_j = r + gamma^n (1 - d) z_j``:

    - the target ``y = sum_j p_j Tz_j`` (reported as ``target_min`` / ``target_max``);
    - ``projection_error``: ``|sum_j p_j clip(Tz_j) - y|``; the projection onto the atoms keeps
      the mean of the clipped atoms, so this is exactly how far the projected target's mean is
      from ``y``;
    - ``truncated_mass``: ``sum_j p_j [Tz_j outside [v_min, v_max]]``, the mass clipping moves;
    - ``out_of_range_fraction``: targets ``y`` outside ``[v_min, v_max]``;
    - ``nonfinite_target_fraction``: targets ``y`` that are not finite.

    That costs two more forward passes of the network on the next observations, without
    gradients (none with ``log_diagnostics=False``). Same arguments as
    ``DistributionalDQNLoss``, plus ``log_diagnostics`` (default ``True``; see
    :class:`~torchrl_ahl.objectives.DiagnosticsSwitch`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import OneHot
        >>> from torchrl.modules import MLP, DistributionalQValueActor
        >>> _ = torch.manual_seed(0)
        >>> net = torch.nn.Sequential(MLP(in_features=4, out_features=51 * 2),
        ...                           torch.nn.Unflatten(-1, (51, 2)))
        >>> actor = DistributionalQValueActor(
        ...     net, support=torch.linspace(-10.0, 10.0, 51), spec=OneHot(2)
        ... )
        >>> loss = C51DQNLoss(actor, gamma=0.99, delay_value=True)
        >>> no = torch.zeros(8, 1, dtype=torch.bool)
        >>> batch = TensorDict(
        ...     observation=torch.randn(8, 4), action=OneHot(2).rand((8,)),
        ...     next=TensorDict(observation=torch.randn(8, 4), reward=torch.full((8, 1), 20.0),
        ...                     done=no, terminated=no.clone().fill_(True), batch_size=[8]),
        ...     batch_size=[8],
        ... )
        >>> out = loss(batch)  # terminal, reward 20: every atom lands at 20, clipped to 10
        >>> out["projection_error"].item(), out["truncated_mass"].item()
        (10.0, 1.0)
    """

    _loss_keys = ("loss",)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """``DistributionalDQNLoss.forward`` plus the diagnostics."""
        check_batch(self, tensordict)
        td_out = super().forward(tensordict)
        if self.log_diagnostics:  # after the loss: a network that draws random numbers
            td_out.update(self._diagnostics(tensordict))  # computes the same loss either way
        return td_out

    @torch.no_grad()
    def _next_atom_probs(self, tensordict: TensorDictBase) -> Tensor:
        """``p_j(s', a*)`` of the target network, ``a*`` the online network's greedy action,
        shape ``(batch, atoms)``: C51's double-Q next-state distribution."""
        next_td = step_mdp(tensordict.clone(False))
        with self.value_network_params.to_module(self.value_network, preserve_module_state=False):
            next_action = self.value_network(next_td.clone(False)).get(self.tensor_keys.action)
        with self.target_value_network_params.to_module(
            self.value_network, preserve_module_state=False
        ):
            log_p = self.value_network(next_td).get(self.tensor_keys.action_value)
        batch = tensordict.shape[0]
        if self.action_space == "categorical":
            index = next_action.reshape(batch)
        else:
            index = next_action.argmax(-1).reshape(batch)
        return log_p.exp()[torch.arange(batch, device=log_p.device), :, index]

    @torch.no_grad()
    def _diagnostics(self, tensordict: TensorDictBase) -> dict[str, Tensor]:
        atoms = self.value_network_params["support"].detach()
        p = self._next_atom_probs(tensordict)
        batch = p.shape[0]
        reward = tensordict.get(("next", self.tensor_keys.reward)).reshape(batch, 1).to(p.dtype)
        done = tensordict.get(("next", self.tensor_keys.done))
        terminated = tensordict.get(("next", self.tensor_keys.terminated), default=done)
        not_terminal = 1.0 - terminated.reshape(batch, 1).to(p.dtype)
        steps = tensordict.get(self.tensor_keys.steps_to_next_obs, None)
        discount = self.gamma if steps is None else self.gamma ** steps.reshape(batch, 1)
        tz = reward + not_terminal * discount * atoms
        v_min, v_max = atoms.min(), atoms.max()
        target = (p * tz).sum(-1)
        clipped = (p * tz.clamp(v_min, v_max)).sum(-1)
        per_target = {
            "projection_error": (clipped - target).abs(),
            "truncated_mass": (p * ((tz < v_min) | (tz > v_max)).to(p.dtype)).sum(-1),
            "out_of_range_fraction": ((target < v_min) | (target > v_max)).to(p.dtype),
        }
        values = {"v_min": v_min, "v_max": v_max}
        finite = F._finite(target)
        valid = loss_mask(self, tensordict, target.reshape(tensordict.shape))
        valid = None if valid is None else valid.reshape(target.shape)
        return summarise_diagnostics(values, per_target, target, finite, self.reduction, valid)
