"""TorchRL losses with a categorical critic trained by classification: HL-Gauss, AHL-Gaussian
and the support heuristics, for DQN, SAC and TD3.

Each loss subclasses TorchRL's own (:class:`~torchrl.objectives.DQNLoss`,
:class:`~torchrl.objectives.SACLoss`, :class:`~torchrl.objectives.TD3Loss`) and replaces only
the critic's regression: the critic predicts logits over the support's bins and is trained
with the cross-entropy against the encoded Bellman target (Farebrother et al. 2024, "Stop
Regressing"; the AHL-Gaussian paper, ICLR 2025 submission). Target computation, double DQN,
target policy smoothing, delayed targets, entropy and alpha losses, priorities and priority
weights, reductions and the tensordict-free call are TorchRL's.

Which method a loss implements is decided by its support alone: a
:class:`~torchrl_ahl.FixedSupport` makes it HL-Gauss (or two-hot), an
:class:`~torchrl_ahl.AdaptiveSupport` makes it AHL-Gaussian, a heuristic support makes it that
baseline. The encoding (HL-Gauss or two-hot) is a property of the support too.

The support is held once, by the loss (``loss.support``); the critic's decoder refers to the
same instance. The loss's value estimator hands every batch of Bellman targets to
``support.update`` before they are encoded; for AHL-Gaussian that is one gradient step of the
interval on the projection error, taken inside the loss (no ``loss_support`` term, nothing for
the user's optimizer to do, and ``SoftUpdate`` / ``HardUpdate`` never see the support).

Every forward also returns detached diagnostics: ``v_min``, ``v_max``, the mean absolute
``projection_error`` and mean ``truncated_mass`` of the targets, and the
``out_of_range_fraction`` of targets outside the support (per sample with ``reduction="none"``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.envs.utils import step_mdp
from torchrl.objectives import DistributionalDQNLoss, DQNLoss, SACLoss, TD3Loss
from torchrl.objectives.utils import _select_action_value

from torchrl_ahl.estimators import TargetRecorderMixin, attach_support, record_targets
from torchrl_ahl.modules import find_support
from torchrl_ahl.supports import Support

__all__ = [
    "DIAGNOSTIC_KEYS",
    "TARGET_KEYS",
    "AHLGaussianDQNLoss",
    "AHLGaussianSACLoss",
    "AHLGaussianTD3Loss",
    "C51DQNLoss",
    "MSEDQNLoss",
    "MSESACLoss",
    "MSETD3Loss",
]

DIAGNOSTIC_KEYS = ("v_min", "v_max", "projection_error", "truncated_mass", "out_of_range_fraction")
"""The support diagnostics every categorical loss (and C51) returns beside its loss terms."""
TARGET_KEYS = ("target_min", "target_max")
"""The range of the batch's Bellman targets, returned by every loss of this package (MSE too)."""


def _scalar_diagnostics(
    values: dict[str, Tensor], per_sample: dict[str, Tensor], shape: torch.Size, reduction: str
) -> dict[str, Tensor]:
    """Batch-level ``values`` and per-sample ``per_sample`` diagnostics, shaped like the loss:
    per sample (scalars broadcast) with ``reduction="none"``, else scalars (means)."""
    if reduction == "none":
        out = {k: v.expand(shape) for k, v in values.items()}
        out.update(per_sample)
        return out
    out = dict(values)
    out.update({k: v.mean() for k, v in per_sample.items()})
    return out


def _target_range(target: Tensor) -> dict[str, Tensor]:
    target = target.detach()
    return {"target_min": target.min(), "target_max": target.max()}


def _select_action_logits(action_space: str, action: Tensor, logits: Tensor) -> Tensor:
    """The ``(..., num_bins)`` logits of the taken action, from ``(..., num_actions, num_bins)``."""
    if action_space == "categorical":
        if action.ndim == logits.ndim - 2:
            action = action.unsqueeze(-1)
        index = action.unsqueeze(-1).expand(*action.shape, logits.shape[-1])
        return logits.gather(-2, index).squeeze(-2)
    return (logits * action.unsqueeze(-1).to(logits.dtype)).sum(-2)


class _CategoricalCriticMixin:
    """What the three losses share: the support, its estimator, the cross-entropy, diagnostics."""

    support: Support

    def _init_support(self, critic: nn.Module, support: Support | None) -> None:
        found = find_support(critic)
        if support is None:
            support = found
        if support is None:
            raise ValueError(
                f"{type(self).__name__} needs a support: pass support=... and build the critic "
                "with torchrl_ahl.CategoricalQValueActor / CategoricalQValueCritic (or a "
                "SupportDecoder) on the same support"
            )
        if not isinstance(support, Support):
            raise TypeError(f"support must be a torchrl_ahl Support, got {type(support).__name__}")
        if found is not None and found is not support:
            raise ValueError(
                "the critic decodes its logits with a different support than the one given to "
                "the loss: build both from the same Support instance"
            )
        self.support = support

    def make_value_estimator(self, value_type=None, **hyperparams):
        """TorchRL's ``make_value_estimator``; the estimator then hands its targets to the
        support (see :mod:`torchrl_ahl.estimators`)."""
        super().make_value_estimator(value_type, **hyperparams)
        attach_support(self._value_estimator, self.support)
        return self

    @property
    def value_estimator(self):
        estimator = super().value_estimator
        if getattr(estimator, "support", None) is not self.support:
            attach_support(estimator, self.support)
        return estimator

    @value_estimator.setter
    def value_estimator(self, value) -> None:
        self._value_estimator = value

    def _cross_entropy(self, logits: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
        """``-sum_i p_i(target) log softmax(logits)_i`` and the target probabilities."""
        probs = self.support.encode(target.detach())
        loss = -(probs * torch.log_softmax(logits, dim=-1)).sum(-1)
        return loss, probs

    def _diagnostics(self, target: Tensor, probs: Tensor) -> dict[str, Tensor]:
        diag = self.support.diagnostics(target, probs)
        values = {"v_min": diag["v_min"], "v_max": diag["v_max"], **_target_range(target)}
        per_target = {
            "projection_error": diag["projection_error"],
            "truncated_mass": diag["truncated_mass"],
            "out_of_range_fraction": diag["out_of_range"],
        }
        return _scalar_diagnostics(values, per_target, target.shape, self.reduction)


class AHLGaussianDQNLoss(_CategoricalCriticMixin, DQNLoss):
    """DQN with a categorical critic trained by cross-entropy (HL-Gauss, AHL-Gaussian, ...).

    Same arguments as TorchRL's :class:`~torchrl.objectives.DQNLoss` (``delay_value``,
    ``double_dqn``, ``action_space``, ``reduction``, ``use_prioritized_weights``), except
    ``loss_function``, plus the ``support``. The value network writes the logits
    ``(..., num_actions, num_bins)`` under ``action_value_logits`` and the decoded values under
    ``action_value`` (see :class:`~torchrl_ahl.CategoricalQValueActor`).

    The ``td_error`` priority is the squared error of the decoded chosen-action value, as in
    ``DQNLoss``. Output: ``loss`` and the diagnostics.

    Args:
        value_network: a :class:`~torchrl_ahl.CategoricalQValueActor` or equivalent.
        support: the critic's support; found in the value network when omitted.
    """

    @dataclass
    class _AcceptedKeys(DQNLoss._AcceptedKeys):
        """DQNLoss's keys plus ``action_value_logits`` (default ``"action_value_logits"``),
        where the value network writes its logits."""

        action_value_logits: NestedKey = "action_value_logits"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss", *DIAGNOSTIC_KEYS, *TARGET_KEYS]

    def __init__(
        self,
        value_network: nn.Module,
        *,
        support: Support | None = None,
        delay_value: bool = True,
        double_dqn: bool = False,
        action_space=None,
        reduction: str | None = None,
        use_prioritized_weights: str | bool = "auto",
    ) -> None:
        super().__init__(
            value_network,
            delay_value=delay_value,
            double_dqn=double_dqn,
            action_space=action_space,
            reduction=reduction,
            use_prioritized_weights=use_prioritized_weights,
        )
        self._init_support(value_network, support)

    def _double_dqn_next_value(self, td_copy: TensorDictBase) -> Tensor:
        # DQNLoss's double DQN: online network picks the action, target network values it
        step_td = step_mdp(td_copy, keep_other=False)
        step_td_copy = step_td.clone(False)
        with self.value_network_params.data.to_module(
            self.value_network, preserve_module_state=False
        ):
            self.value_network(step_td)
            next_action = step_td.get(self.tensor_keys.action)
        with self.target_value_network_params.to_module(
            self.value_network, preserve_module_state=False
        ):
            self.value_network(step_td_copy)
            next_pred_val = step_td_copy.get(self.tensor_keys.action_value)
        return _select_action_value(self.action_space, next_action, next_pred_val, keepdim=True)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """The cross-entropy of the taken action's logits against the encoded TD target."""
        td_copy = tensordict.clone(False)
        next_value = self._double_dqn_next_value(td_copy) if self.double_dqn else None
        # the target first: the estimator updates the support that encodes it
        target_value = self.value_estimator.value_estimate(
            td_copy, target_params=self.target_value_network_params, next_value=next_value
        ).squeeze(-1)
        with self.value_network_params.to_module(self.value_network, preserve_module_state=False):
            self.value_network(td_copy)
        action = tensordict.get(self.tensor_keys.action)
        logits = _select_action_logits(
            self.action_space, action, td_copy.get(self.tensor_keys.action_value_logits)
        )
        pred_val_index = _select_action_value(
            self.action_space, action, td_copy.get(self.tensor_keys.action_value)
        )
        with torch.no_grad():
            priority = (pred_val_index - target_value).pow(2).unsqueeze(-1)
        if tensordict.device is not None:
            priority = priority.to(tensordict.device)
        tensordict.set(self.tensor_keys.priority, priority, inplace=True)

        loss, probs = self._cross_entropy(logits, target_value)
        loss = self._reduce_loss(
            loss, tensordict=tensordict, weights=self._maybe_get_priority_weight(tensordict)
        )
        td_out = TensorDict(loss=loss, **self._diagnostics(target_value, probs))
        self._clear_weakrefs(
            tensordict, td_out, "value_network_params", "target_value_network_params"
        )
        return td_out


class AHLGaussianSACLoss(_CategoricalCriticMixin, SACLoss):
    """SAC (v2, no state-value network) with a categorical Q-critic trained by cross-entropy.

    Same arguments as TorchRL's :class:`~torchrl.objectives.SACLoss`, except ``value_network``
    and ``loss_function``, plus the ``support``. Actor, entropy and alpha losses are SAC's own:
    the actor maximises the decoded ``state_action_value`` of the critic ensemble. The critic
    loss is the cross-entropy of every ensemble member's logits against the encoded soft
    Bellman target, summed over members as ``SACLoss`` sums its regression losses.

    Args:
        actor_network: the stochastic policy.
        qvalue_network: a :class:`~torchrl_ahl.CategoricalQValueCritic` or equivalent (one
            module; ``num_qvalue_nets`` copies of its parameters are made).
        support: the critic's support; found in the critic when omitted.
    """

    @dataclass
    class _AcceptedKeys(SACLoss._AcceptedKeys):
        """SACLoss's keys plus ``state_action_value_logits`` (default
        ``"state_action_value_logits"``), where the critic writes its logits."""

        state_action_value_logits: NestedKey = "state_action_value_logits"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        actor_network: nn.Module,
        qvalue_network: nn.Module,
        *,
        support: Support | None = None,
        **kwargs,
    ) -> None:
        for unsupported in ("value_network", "loss_function"):
            if kwargs.get(unsupported) is not None:
                raise ValueError(
                    f"AHLGaussianSACLoss does not take {unsupported}: it implements SAC v2 "
                    "with a cross-entropy critic loss"
                )
        super().__init__(actor_network, qvalue_network, **kwargs)
        self._init_support(qvalue_network, support)
        self.__dict__["_last_diagnostics"] = None

    @property
    def out_keys(self):
        if self._out_keys is None:
            keys = ["loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy"]
            self._out_keys = [*keys, *DIAGNOSTIC_KEYS, *TARGET_KEYS]
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values):
        self._out_keys = values

    def qvalue_v2_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        """Cross-entropy of each critic's logits against the encoded soft Bellman target."""
        weights = self._maybe_get_priority_weight(tensordict)
        target_value = self._compute_target_v2(tensordict)
        tensordict_expand = self._vmap_qnetworkN0(
            tensordict.select(*self.qvalue_network.in_keys, strict=False),
            self.qvalue_network_params,
        )
        logits = tensordict_expand.get(self.tensor_keys.state_action_value_logits)
        pred_val = tensordict_expand.get(self.tensor_keys.state_action_value).squeeze(-1)
        loss_qval, probs = self._cross_entropy(logits, target_value)
        loss_qval = self._reduce_loss(loss_qval.sum(0), tensordict=tensordict, weights=weights)
        self.__dict__["_last_diagnostics"] = self._diagnostics(target_value, probs)
        td_error = (pred_val - target_value).abs().detach().max(0)[0]
        return loss_qval, {"td_error": td_error}

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """SACLoss's forward, plus the support diagnostics."""
        td_out = super().forward(tensordict)
        diagnostics = self.__dict__["_last_diagnostics"]
        self.__dict__["_last_diagnostics"] = None
        td_out.update(diagnostics)
        return td_out


class AHLGaussianTD3Loss(_CategoricalCriticMixin, TD3Loss):
    """TD3 with a categorical Q-critic trained by cross-entropy.

    Same arguments as TorchRL's :class:`~torchrl.objectives.TD3Loss` (target policy smoothing
    ``policy_noise`` / ``noise_clip``, delayed actor and critic targets, ``num_qvalue_nets``),
    except ``loss_function``, plus the ``support``. The target is TD3's clipped double-Q target,
    computed from the decoded values of the target critics; the actor maximises the decoded
    value of the first critic. Policy delays are the training loop's, as with ``TD3Loss``.

    Args:
        actor_network: the deterministic policy.
        qvalue_network: a :class:`~torchrl_ahl.CategoricalQValueCritic` or equivalent.
        support: the critic's support; found in the critic when omitted.
    """

    @dataclass
    class _AcceptedKeys(TD3Loss._AcceptedKeys):
        """TD3Loss's keys plus ``state_action_value_logits`` (default
        ``"state_action_value_logits"``), where the critic writes its logits."""

        state_action_value_logits: NestedKey = "state_action_value_logits"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = [*TD3Loss.out_keys, *DIAGNOSTIC_KEYS, *TARGET_KEYS]

    def __init__(
        self,
        actor_network: nn.Module,
        qvalue_network: nn.Module,
        *,
        support: Support | None = None,
        **kwargs,
    ) -> None:
        if kwargs.get("loss_function") is not None:
            raise ValueError(
                "AHLGaussianTD3Loss does not take loss_function: it uses cross-entropy"
            )
        super().__init__(actor_network, qvalue_network, **kwargs)
        self._init_support(qvalue_network, support)

    def value_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict]:
        """Cross-entropy of each critic's logits against the encoded clipped double-Q target."""
        weights = self._maybe_get_priority_weight(tensordict)
        tensordict = tensordict.clone(False)
        act = tensordict.get(self.tensor_keys.action)
        # drawn first, as in TD3Loss, so that seeded runs match it
        noise = (torch.randn_like(act) * self.policy_noise).clamp(-self.noise_clip, self.noise_clip)
        with torch.no_grad():
            next_td_actor = step_mdp(tensordict).select(*self.actor_network.in_keys, strict=False)
            with self.target_actor_network_params.to_module(
                self.actor_network, preserve_module_state=False
            ):
                next_td_actor = self.actor_network(next_td_actor)
            next_action = (next_td_actor.get(self.tensor_keys.action) + noise).clamp(
                self.min_action, self.max_action
            )
            next_td_actor.set(self.tensor_keys.action, next_action)
            next_val_td = next_td_actor.select(*self.qvalue_network.in_keys, strict=False).expand(
                self.num_qvalue_nets, *next_td_actor.batch_size
            )
            next_target_q1q2 = (
                self._vmap_qvalue_network00(next_val_td, self.target_qvalue_network_params)
                .get(self.tensor_keys.state_action_value)
                .squeeze(-1)
            )
        next_target_qvalue = next_target_q1q2.min(0)[0]
        tensordict.set(
            ("next", self.tensor_keys.state_action_value), next_target_qvalue.unsqueeze(-1)
        )
        # the target before the online critics: the estimator updates the support
        target_value = self.value_estimator.value_estimate(tensordict).squeeze(-1)
        qval_td = tensordict.select(*self.qvalue_network.in_keys, strict=False).expand(
            self.num_qvalue_nets, *tensordict.batch_size
        )
        current_td = self._vmap_qvalue_network00(qval_td, self.qvalue_network_params)
        logits = current_td.get(self.tensor_keys.state_action_value_logits)
        current_qvalue = current_td.get(self.tensor_keys.state_action_value).squeeze(-1)
        loss_qval, probs = self._cross_entropy(logits, target_value)
        loss_qval = self._reduce_loss(loss_qval.sum(0), tensordict=tensordict, weights=weights)
        metadata = {
            "td_error": (current_qvalue - target_value).pow(2).detach(),
            "next_state_value": next_target_qvalue.detach(),
            "pred_value": current_qvalue.detach(),
            "target_value": target_value.detach(),
            **self._diagnostics(target_value, probs),
        }
        self._clear_weakrefs(
            tensordict,
            "actor_network_params",
            "qvalue_network_params",
            "target_actor_network_params",
            "target_qvalue_network_params",
        )
        return loss_qval, metadata


class _TargetRangeMixin:
    """TorchRL's own loss, unchanged, plus the range of its Bellman targets in the output."""

    def make_value_estimator(self, value_type=None, **hyperparams):
        """TorchRL's ``make_value_estimator``; the estimator then keeps its last targets."""
        super().make_value_estimator(value_type, **hyperparams)
        record_targets(self._value_estimator)
        return self

    @property
    def value_estimator(self):
        estimator = super().value_estimator
        if not isinstance(estimator, TargetRecorderMixin):
            record_targets(estimator)
        return estimator

    @value_estimator.setter
    def value_estimator(self, value) -> None:
        self._value_estimator = value

    def _with_target_range(self, td_out: TensorDictBase) -> TensorDictBase:
        target = self.value_estimator.__dict__.pop("_last_target", None)
        if target is None:
            raise RuntimeError(f"{type(self).__name__}: the value estimator computed no target")
        target = target.squeeze(-1) if target.ndim > 1 else target
        if self.reduction == "none":
            target = target.reshape(-1)
        td_out.update(_scalar_diagnostics(_target_range(target), {}, target.shape, self.reduction))
        return td_out


class MSEDQNLoss(_TargetRangeMixin, DQNLoss):
    """TorchRL's :class:`~torchrl.objectives.DQNLoss` (the MSE baseline, ``loss_function="l2"``
    by default), returning also ``target_min`` and ``target_max``: the range of the batch's
    Bellman targets, which the categorical losses report too. Same arguments as ``DQNLoss``."""

    out_keys = ["loss", *TARGET_KEYS]

    def __init__(self, value_network: nn.Module, *, loss_function: str = "l2", **kwargs) -> None:
        super().__init__(value_network, loss_function=loss_function, **kwargs)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """``DQNLoss.forward`` plus the target range."""
        return self._with_target_range(super().forward(tensordict))


class MSESACLoss(_TargetRangeMixin, SACLoss):
    """TorchRL's :class:`~torchrl.objectives.SACLoss` (SAC v2, ``loss_function="l2"`` by
    default), returning also ``target_min`` and ``target_max``. Same arguments as ``SACLoss``."""

    def __init__(self, actor_network: nn.Module, qvalue_network: nn.Module, **kwargs) -> None:
        kwargs.setdefault("loss_function", "l2")
        super().__init__(actor_network, qvalue_network, **kwargs)

    @property
    def out_keys(self):
        if self._out_keys is None:
            keys = ["loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy"]
            self._out_keys = [*keys, *TARGET_KEYS]
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values):
        self._out_keys = values

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``SACLoss.forward`` plus the target range."""
        return self._with_target_range(super().forward(tensordict))


class MSETD3Loss(_TargetRangeMixin, TD3Loss):
    """TorchRL's :class:`~torchrl.objectives.TD3Loss` (``loss_function="l2"`` by default),
    returning also ``target_min`` and ``target_max``. Same arguments as ``TD3Loss``."""

    out_keys = [*TD3Loss.out_keys, *TARGET_KEYS]

    def __init__(self, actor_network: nn.Module, qvalue_network: nn.Module, **kwargs) -> None:
        kwargs.setdefault("loss_function", "l2")
        super().__init__(actor_network, qvalue_network, **kwargs)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``TD3Loss.forward`` plus the target range."""
        return self._with_target_range(super().forward(tensordict))


class C51DQNLoss(DistributionalDQNLoss):
    """TorchRL's :class:`~torchrl.objectives.DistributionalDQNLoss` (C51, Bellemare et al.
    2017), returning also the support diagnostics of the categorical losses.

    The loss is TorchRL's, computed by TorchRL's code. The diagnostics use the quantities that
    code computes (the online network's next action and the target network's next-state atom
    probabilities ``p_j``, captured as the value network returns them), for the atoms ``z_j``
    on ``[v_min, v_max]`` and the Bellman-updated atoms ``Tz_j = r + gamma^n (1 - d) z_j``:

    - the target ``y = sum_j p_j Tz_j`` (reported as ``target_min`` / ``target_max``);
    - ``projection_error``: ``|sum_j p_j clip(Tz_j) - y|``; the projection onto the atoms keeps
      the mean of the clipped atoms, so this is exactly how far the projected target's mean is
      from ``y``;
    - ``truncated_mass``: ``sum_j p_j [Tz_j outside [v_min, v_max]]``, the mass clipping moves;
    - ``out_of_range_fraction``: targets ``y`` outside ``[v_min, v_max]``.

    Same arguments as ``DistributionalDQNLoss``.
    """

    out_keys = ["loss", *DIAGNOSTIC_KEYS, *TARGET_KEYS]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """``DistributionalDQNLoss.forward`` plus the diagnostics."""
        calls: list[tuple[Tensor, Tensor]] = []

        def capture(module, args, output):
            keys = self.tensor_keys
            calls.append((output.get(keys.action), output.get(keys.action_value)))

        handle = self.value_network.register_forward_hook(capture)
        try:
            td_out = super().forward(tensordict)
        finally:
            handle.remove()
        if len(calls) != 3:
            raise RuntimeError(
                "C51DQNLoss expects DistributionalDQNLoss.forward to call the value network three "
                f"times (online now, online next, target next), it called it {len(calls)} times: "
                "this TorchRL version computes its target differently"
            )
        td_out.update(self._diagnostics(tensordict, next_action=calls[1][0], log_p=calls[2][1]))
        return td_out

    @torch.no_grad()
    def _diagnostics(
        self, tensordict: TensorDictBase, next_action: Tensor, log_p: Tensor
    ) -> dict[str, Tensor]:
        atoms = self.value_network_params["support"].detach()
        batch = tensordict.shape[0]
        if self.action_space == "categorical":
            index = next_action.reshape(batch)
        else:
            index = next_action.argmax(-1).reshape(batch)
        p = log_p.exp()[torch.arange(batch, device=log_p.device), :, index]  # (batch, atoms)
        reward = tensordict.get(("next", self.tensor_keys.reward)).reshape(batch, 1)
        done = tensordict.get(("next", self.tensor_keys.done))
        terminated = tensordict.get(("next", self.tensor_keys.terminated), default=done)
        not_terminal = 1.0 - terminated.reshape(batch, 1).to(reward.dtype)
        steps = tensordict.get(self.tensor_keys.steps_to_next_obs, None)
        discount = self.gamma if steps is None else self.gamma ** steps.reshape(batch, 1)
        tz = reward + not_terminal * discount * atoms
        v_min, v_max = atoms.min(), atoms.max()
        target = (p * tz).sum(-1)
        clipped = (p * tz.clamp(v_min, v_max)).sum(-1)
        per_sample = {
            "projection_error": (clipped - target).abs(),
            "truncated_mass": (p * ((tz < v_min) | (tz > v_max)).to(p.dtype)).sum(-1),
            "out_of_range_fraction": ((target < v_min) | (target > v_max)).to(p.dtype),
        }
        values = {"v_min": v_min, "v_max": v_max, **_target_range(target)}
        return _scalar_diagnostics(values, per_sample, target.shape, self.reduction)
