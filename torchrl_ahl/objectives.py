"""TorchRL losses with a categorical critic trained by classification: HL-Gauss, AHL-Gaussian
and the support heuristics, for DQN, SAC and TD3.

Each loss subclasses TorchRL's own (:class:`~torchrl.objectives.DQNLoss`,
:class:`~torchrl.objectives.SACLoss`, :class:`~torchrl.objectives.TD3Loss`) and replaces only
the critic's regression: the critic predicts logits over the support's bins and is trained
with the cross-entropy against the encoded Bellman target (Farebrother et al. 2024, "Stop
Regressing"; the AHL-Gaussian paper, ICLR 2025 submission). Target computation (TorchRL's value
estimators, unchanged), double DQN, target policy smoothing, delayed targets, entropy and alpha
losses, priorities and priority weights, reductions and the tensordict-free call are TorchRL's.

Which method a loss implements is decided by its support alone: a
:class:`~torchrl_ahl.FixedSupport` makes it HL-Gauss (or two-hot), an
:class:`~torchrl_ahl.AdaptiveSupport` makes it AHL-Gaussian, a heuristic support makes it that
baseline. The encoding (HL-Gauss or two-hot) is a property of the support too.

The support is held once, by the loss (``loss.support``); the critic's decoder refers to the
same instance. The order of operations is the same in every loss and reads top to bottom in its
critic loss (``forward`` for DQN, ``qvalue_v2_loss`` for SAC, ``value_loss`` for TD3): run the
online critic, compute the Bellman target with TorchRL's value estimator, call
``self.support.update(target, reward, logits=...)`` once, encode the target on the updated
support, take the cross-entropy. The actor's loss decodes the critic on the interval of the
moment TorchRL's forward computes it: after the update in SAC (``SACLoss.forward`` computes the
critic loss first), before it in TD3 (``TD3Loss.forward`` computes the actor loss first); the
interval moves by at most a relative 1% a step (AdaptiveSupport's defaults), and each loss keeps
TorchRL's order of its terms. Nothing else moves the support: calling the value estimator
yourself (to log a target, say) leaves it as it is, and ``support.eval()`` freezes it. For
AHL-Gaussian the update is one gradient step of the interval on the projection error (no
``loss_support`` term, nothing for the user's optimizer to do, and ``SoftUpdate`` /
``HardUpdate`` never see the support).

A non-finite target (a NaN or inf reward in one transition) is masked out of the critic loss:
that sample's cross-entropy is replaced by 0 on the device (``torch.where``, no host sync;
eagerly on the CPU, where a sync is free, a batch without one skips that masking), its
``td_error`` priority is 0, and the batch's support update is skipped (see
:meth:`~torchrl_ahl.Support.update`); ``nonfinite_target_fraction`` counts such samples.
Positions TorchRL's loss mask drops (:func:`loss_mask`) are left out of the support update and
the diagnostics as they are out of the loss.

Every forward also returns detached diagnostics (:data:`DIAGNOSTIC_KEYS`, :data:`TARGET_KEYS`):
``v_min``, ``v_max``, the mean absolute ``projection_error`` and mean ``truncated_mass`` of the
finite targets, the ``out_of_range_fraction`` of targets outside the support, the
``nonfinite_target_fraction``, and the range of the finite targets (per sample with
``reduction="none"``). ``log_diagnostics=False`` (:class:`DiagnosticsSwitch`) leaves them out
and skips their work; nothing else changes.

The baselines (TorchRL's MSE losses and C51 with the same diagnostics) are in
:mod:`torchrl_ahl.baselines`.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.envs.utils import step_mdp
from torchrl.objectives import DQNLoss, LossModule, SACLoss, TD3Loss
from torchrl.objectives.utils import _select_action_value, _vmap_func

from torchrl_ahl import functional as F
from torchrl_ahl.modules import CategoricalQValueCritic, deepcopy_module, find_support
from torchrl_ahl.supports import Support, _on_host

__all__ = [
    "DIAGNOSTIC_KEYS",
    "DiagnosticsSwitch",
    "TARGET_KEYS",
    "AHLGaussianDQNLoss",
    "AHLGaussianSACLoss",
    "AHLGaussianTD3Loss",
]

DIAGNOSTIC_KEYS = (
    "v_min",
    "v_max",
    "projection_error",
    "truncated_mass",
    "out_of_range_fraction",
    "nonfinite_target_fraction",
)
"""The support diagnostics every categorical loss (and C51) returns beside its loss terms."""
TARGET_KEYS = ("target_min", "target_max")
"""The range of the batch's finite Bellman targets, returned by every loss of this package (MSE
too)."""
SAC_LOSS_KEYS = ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy")
"""``SACLoss``'s outputs (SAC v2), before the diagnostics."""
TD3_LOSS_KEYS = (
    "loss_actor",
    "loss_qvalue",
    "pred_value",
    "state_action_value_actor",
    "next_state_value",
    "target_value",
)
"""``TD3Loss``'s outputs, before the diagnostics (torchrl 0.15.0's ``TD3Loss.out_keys``; a
literal: once a ``TD3Loss`` is built, TensorDict replaces that class attribute by a property)."""


def check_batch(loss: nn.Module, tensordict: TensorDictBase) -> None:
    """Raise a ``ValueError`` naming ``loss`` if ``tensordict`` holds no transition.

    A shape check only (no host sync); the losses call it before any other work, since an empty
    batch would otherwise surface as a NaN mean or an error deep inside TorchRL.
    """
    if 0 in tensordict.batch_size:
        raise ValueError(
            f"{type(loss).__name__} got an empty batch (tensordict batch_size="
            f"{tuple(tensordict.batch_size)}): sample at least one transition"
        )


REDUCTIONS = (None, "mean", "sum", "none")
"""The ``reduction`` values TorchRL's losses accept (``None`` is ``"mean"``)."""


def check_loss_options(loss: str, options: dict) -> None:
    """Refuse a ``reduction`` or ``num_qvalue_nets`` among a loss's keyword ``options`` that
    TorchRL would accept at construction and fail on only later (an unknown reduction in the
    first forward, after the support has already moved; no critic in a vmap error), with an
    error naming ``loss``, the argument and the accepted values."""
    reduction = options.get("reduction")
    if reduction not in REDUCTIONS:
        raise ValueError(f"{loss} got reduction={reduction!r}: it must be one of {REDUCTIONS}")
    if "num_qvalue_nets" in options:
        n = options["num_qvalue_nets"]
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"{loss} got num_qvalue_nets={n!r}: it must be an integer >= 1")


def check_one_critic(loss: str, critic: object) -> None:
    """Refuse a list of critics (TorchRL's SAC and TD3 take one): a categorical ensemble is
    ``num_qvalue_nets`` copies of one critic's parameters, decoded once for all its members on
    one support."""
    if isinstance(critic, (list, tuple)):
        raise TypeError(
            f"{loss} takes one critic module (num_qvalue_nets copies of its parameters are "
            f"made), not a {type(critic).__name__} of critics: their ensemble call decodes once "
            "for all members, on one support"
        )


def loss_mask(loss: LossModule, tensordict: TensorDictBase, like: Tensor) -> Tensor | None:
    """The validity mask TorchRL's ``_reduce_loss`` applies to ``loss``'s batch, shaped like
    ``like`` (the batch's targets), or ``None``: the entries of ``loss.loss_mask_key`` (by
    default ``("collector", "mask")`` and ``"shifted_valid"``, ANDed), found as
    ``LossModule._reduce_loss`` finds them (torchrl 0.15.0, torchrl/objectives/common.py). The
    support update and the diagnostics leave out the positions it masks, as the loss does."""
    mask = None
    for key in loss._loss_mask_keys():
        found = tensordict.get(key, default=None)
        if found is not None:
            found = loss._expand_loss_mask(found, like)
            mask = found if mask is None else mask & found
    return mask


def summarise_diagnostics(
    values: dict[str, Tensor],
    per_target: dict[str, Tensor],
    target: Tensor,
    finite: Tensor | None,
    reduction: str,
    valid: Tensor | None = None,
) -> dict[str, Tensor]:
    """The loss output's diagnostics from the batch-level ``values`` (e.g. ``v_min``) and the
    ``per_target`` ones (e.g. ``projection_error``), over the ``finite`` targets only, and
    among them only the ``valid`` ones when a validity mask is given (the loss mask TorchRL's
    ``_reduce_loss`` applies; see :func:`loss_mask`).

    With ``reduction="none"``: one entry per sample (batch-level values broadcast, non-finite
    or masked targets' entries 0). Otherwise: scalars, per-target values averaged over the
    finite valid targets. Adds ``target_min`` / ``target_max`` (``+inf`` / ``-inf`` when no
    target counts) and ``nonfinite_target_fraction`` (of the valid targets). ``finite=None``
    says that every target is finite (a caller that checked it on the host).

    No host sync, except eagerly on the CPU (where one costs nothing): there a batch without a
    mask whose targets are all finite, the usual one, is summarised without the selects that
    leave targets out (the same values in 6 or 7 operator calls instead of 19).
    """
    target = target.detach()
    # every target counts: the selects that leave targets out are the identity (and a masked
    # sum over its count the mean), so they are skipped; known without a sync only from the
    # caller (finite=None) or, eagerly on the CPU, where a sync costs nothing
    everyone = (
        valid is None
        and target.numel() > 0
        and (finite is None or (_on_host(target) and bool(finite.all())))
    )
    if everyone:
        low, high = torch.aminmax(target)
    else:
        if finite is None:
            finite = torch.ones_like(target, dtype=torch.bool)
        counted = finite if valid is None else finite & valid
        nonfinite = (~finite if valid is None else valid & ~finite).to(target.dtype)
        low = torch.where(counted, target, float("inf")).min()
        high = torch.where(counted, target, -float("inf")).max()
    values = {**values, "target_min": low, "target_max": high}
    if not per_target:  # MSE's losses: the target range only
        if reduction == "none":
            return {k: v.expand(target.shape) for k, v in values.items()}
        return values
    # one (k, batch) tensor for the k per-target diagnostics: one select and one sum, not k
    names = list(per_target)
    stacked = torch.stack([per_target[k] for k in names])
    if not everyone:
        stacked = torch.where(counted, stacked, 0.0)
    if reduction == "none":
        out = {k: v.expand(target.shape) for k, v in values.items()}
        out.update(zip(names, stacked.unbind(0), strict=True))
        out["nonfinite_target_fraction"] = torch.zeros_like(target) if everyone else nonfinite
        return out
    out = dict(values)
    # over every batch dimension: a (time, batch) sample reduces to scalars too
    stacked = stacked.flatten(1)
    if everyone:
        out.update(zip(names, stacked.mean(-1).unbind(0), strict=True))
        out["nonfinite_target_fraction"] = target.new_zeros(())
        return out
    count = counted.sum().clamp_min(1).to(target.dtype)
    out.update(zip(names, (stacked.sum(-1) / count).unbind(0), strict=True))
    if valid is None:
        out["nonfinite_target_fraction"] = nonfinite.mean()
    else:
        out["nonfinite_target_fraction"] = nonfinite.sum() / valid.sum().clamp_min(1)
    return out


class DiagnosticsSwitch:
    """``log_diagnostics``: whether a forward computes and returns the diagnostics, as TorchRL's
    PPO losses have ``log_explained_variance``. Mixed into every loss of this package.

    On (the default), a forward returns :data:`DIAGNOSTIC_KEYS` and :data:`TARGET_KEYS` (the MSE
    baselines: the latter only) beside the loss terms. Off, it computes and returns the loss
    terms only: the same losses, gradients, priorities and support update, bitwise (the
    diagnostics are detached and move nothing), without their cost (SAC at 51 bins: about 3%
    of an update on a CPU; C51: two more forward passes of the network, after its loss, so that
    a network with dropout draws other random numbers only after the update's). A training loop that
    logs every few thousand updates turns them on for the update it logs only, as the recipes
    do. ``out_keys`` follows the switch unless set explicitly.
    """

    #: the loss terms (and TorchRL's own outputs) a forward always returns
    _loss_keys: tuple[str, ...] = ()
    #: what it adds with ``log_diagnostics``
    _diagnostic_keys: tuple[str, ...] = (*DIAGNOSTIC_KEYS, *TARGET_KEYS)

    def __init__(self, *args, log_diagnostics: bool = True, **kwargs) -> None:
        # set (and checked) first: TorchRL's __init__ may read out_keys
        self.log_diagnostics = log_diagnostics
        super().__init__(*args, **kwargs)

    @property
    def log_diagnostics(self) -> bool:
        """Whether a forward computes and returns the diagnostics (default ``True``)."""
        return self.__dict__.get("_log_diagnostics", True)

    @log_diagnostics.setter
    def log_diagnostics(self, value: bool) -> None:
        if not isinstance(value, bool):
            raise TypeError(
                f"{type(self).__name__}.log_diagnostics must be True or False, got {value!r}"
            )
        self.__dict__["_log_diagnostics"] = value

    @property
    def out_keys(self) -> list:
        """The loss terms, then the diagnostics when :attr:`log_diagnostics` is on (or the keys
        set explicitly, e.g. by ``select_out_keys``)."""
        keys = self.__dict__.get("_out_keys")
        return self.out_keys_source if keys is None else keys

    @out_keys.setter
    def out_keys(self, values) -> None:
        # the full list (reset_out_keys writes it back) is no selection: out_keys follows the
        # switch again
        values = None if values is None else list(values)
        self.__dict__["_out_keys"] = None if values == self.out_keys_source else values

    @property
    def out_keys_source(self) -> list:
        """Every key a forward writes, before ``select_out_keys``: the loss terms, then the
        diagnostics when :attr:`log_diagnostics` is on."""
        return [*self._loss_keys, *(self._diagnostic_keys if self.log_diagnostics else ())]


class _CategoricalCriticMixin(DiagnosticsSwitch):
    """What the three losses share: the support, the masked cross-entropy, diagnostics, export."""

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
        # a critic of this package names the key it writes its logits under: read them there
        written = getattr(critic, "logits_key", None)
        field = self._logits_field
        if written is not None and getattr(self.tensor_keys, field) == getattr(
            self.default_keys, field
        ):
            self.set_keys(**{field: written})

    #: the ``tensor_keys`` field naming the critic's logits
    _logits_field = "state_action_value_logits"

    def __deepcopy__(self, memo: dict):
        # a copy of the loss is independent of the original: it gets its own support, and its
        # copied critic decodes with that one (a critic copied alone keeps the loss's support:
        # SupportDecoder.__deepcopy__), whatever order the copy visits them in
        support = self.__dict__["_modules"]["support"]
        if id(support) not in memo:
            memo[id(support)] = copy.deepcopy(support, memo)
        copied = deepcopy_module(self, memo)
        if any(k.startswith("_vmap_q") for k in copied.__dict__):  # SAC's and TD3's
            # the ensemble's vmapped critic calls are closures over the critic they were built
            # for: copied as they are, they decoded the copy's logits with the original's
            # critic, hence its support; rebuilt on the copy's own critic
            copied._make_vmap()
        return copied

    def _logits(self, tensordict: TensorDictBase) -> Tensor:
        """The critic's logits in ``tensordict`` (written by the critic's call), or a
        ``KeyError`` that names the key read, the key the critic writes and the fix."""
        key = getattr(self.tensor_keys, self._logits_field)
        logits = tensordict.get(key, default=None)
        if logits is None:
            critic = self._critic_module()[0]
            written = getattr(critic, "logits_key", None)
            hint = (
                f"; the critic writes them under {written!r}: call "
                f"loss.set_keys({self._logits_field}={written!r})"
                if written is not None
                else "; point loss.set_keys(" + self._logits_field + "=...) at the key the "
                "critic writes its (..., num_bins) logits under"
            )
            raise KeyError(
                f"{type(self).__name__} found no critic logits under {key!r} in the critic's "
                f"output{hint}"
            )
        return logits

    def __setattr__(self, name: str, value) -> None:
        # ``loss.value_estimator = estimator``: TorchRL's property setter stores it as the
        # loss's estimator, but nn.Module's __setattr__ catches a module value first and
        # registers it as a submodule named "value_estimator", which the property never reads
        # (the loss went on with its own estimator). Stored where the property reads it, and
        # its discount checked against the support's, as make_value_estimator does.
        if name == "value_estimator":
            super().__setattr__("_value_estimator", value)
            self._check_discount()
            return
        super().__setattr__(name, value)

    def make_value_estimator(self, value_type=None, **hyperparams):
        """TorchRL's ``make_value_estimator``, refusing a discount other than the support's
        when the support has one (the reward heuristics' interval ``r / (1 - gamma)``): a
        support built for ``gamma=0.99`` under targets discounted by 0.9 puts most of its bins
        above any reachable value."""
        out = super().make_value_estimator(value_type, **hyperparams)
        self._check_discount()
        return out

    def _support_rewards(self, tensordict: TensorDictBase) -> Tensor | None:
        """The batch's rewards as the support reads them (``None`` unless it ``uses_rewards``).

        With n-step returns (TorchRL's ``MultiStep``: ``("next", "reward")`` holds the
        discounted sum ``R = sum_{k<n} gamma^k r_{t+k}`` and the value estimator's
        ``steps_to_next_obs`` entry holds ``n``), each reward is handed over as its per-step
        equivalent ``R (1 - gamma) / (1 - gamma^n)``: a constant reward ``r`` gives back ``r``,
        and ``|R| <= r_max (1 - gamma^n) / (1 - gamma)`` keeps the equivalent within
        ``r_max``, so the reward heuristics' ``r / (1 - gamma)`` still bounds the values (it was
        ``(1 - gamma^n) / (1 - gamma)`` times too wide: 2.97x at n = 3, gamma = 0.99)."""
        if not self.support.uses_rewards:
            return None
        reward = tensordict.get(("next", self.tensor_keys.reward), None)
        estimator = self.value_estimator
        steps = tensordict.get(estimator.tensor_keys.steps_to_next_obs, None)
        if reward is None or steps is None:
            return reward
        gamma = float(estimator.gamma)
        steps = steps.to(reward.dtype).reshape(reward.shape)
        return reward * ((1.0 - gamma) / (1.0 - gamma**steps))

    def _check_discount(self) -> None:
        support = getattr(self, "support", None)  # None while TorchRL's __init__ runs
        estimator = getattr(self, "_value_estimator", None)
        wanted = getattr(support, "gamma", None)
        gamma = getattr(estimator, "gamma", None)
        if wanted is None or gamma is None:
            return
        gamma = float(gamma)
        if not math.isclose(gamma, wanted, rel_tol=1e-6, abs_tol=1e-7):
            raise ValueError(
                f"{type(self).__name__}'s value estimator discounts with gamma={gamma:.6g} but "
                f"its {type(support).__name__} was built with gamma={wanted}: build the support "
                f"with gamma={gamma:.6g} or call loss.make_value_estimator(gamma={wanted})"
            )

    def _cross_entropy(
        self, logits: Tensor, target: Tensor, valid: Tensor | None = None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Per-sample ``-sum_i p_i(target) log softmax(logits)_i`` and the diagnostics (none
        unless :attr:`log_diagnostics`).

        ``logits`` is ``(..., batch, num_bins)`` (a leading ensemble dimension broadcasts),
        ``target`` is ``(batch,)``. A non-finite target is encoded as 0 and its cross-entropy
        replaced by 0 (select, not multiply: ``nan * 0`` is ``nan``, in the backward pass too),
        so it neither trains the critic nor poisons its gradients.
        """
        target = target.detach()
        # eagerly on the CPU a host sync costs nothing: a batch of finite targets (the usual
        # one) has nothing to mask (finite=None: summarise_diagnostics knows it too)
        finite, safe_target = None, target
        if not (_on_host(target) and bool(F._all_finite(target))):
            finite = F._finite(target)
            # 0 where not finite: where(finite, target, 0) in one op
            safe_target = torch.nan_to_num(target, nan=0.0, posinf=0.0, neginf=0.0)
        probs = self.support.encode(safe_target)
        loss = -(probs * torch.log_softmax(logits, dim=-1)).sum(-1)
        if finite is not None:
            loss = torch.where(finite, loss, torch.zeros_like(loss))
        if not self.log_diagnostics:
            return loss, {}
        diag = self.support.diagnostics(safe_target, probs)
        per_target = {
            "projection_error": diag["projection_error"],
            "truncated_mass": diag["truncated_mass"],
            "out_of_range_fraction": diag["out_of_range"],
        }
        values = {"v_min": diag["v_min"], "v_max": diag["v_max"]}
        return loss, summarise_diagnostics(
            values, per_target, target, finite, self.reduction, valid=valid
        )

    def _ensemble_critic_loss(
        self, tensordict: TensorDictBase, logits: Tensor, target: Tensor, weights: Tensor | None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """The critic loss of SAC and TD3: update the support on the ``target`` (with the
        ensemble's logits for the strategies that read them: DySEL), then the cross-entropy of
        the ``(num_critics, batch, num_bins)`` ``logits``, summed over the critics and reduced
        with the priority ``weights``. Returns the loss and the diagnostics.

        A logits-reading support gets the members' mean log-probabilities as its logits: its
        critic term is then the ensemble's mean cross-entropy, whose gradient with respect to the
        interval is the mean of the members' (the log-softmax it takes of them shifts each row
        by a constant, to which that gradient is blind: the encoding's derivatives sum to 0).
        It read the first member's alone before 2026-12-24."""
        valid = loss_mask(self, tensordict, target)
        ensemble = None
        if self.support.uses_logits:  # in at least float32, as the support reads logits
            work = logits.detach().to(F._compute_dtype(logits))
            ensemble = torch.log_softmax(work, dim=-1).mean(0)
        self.support.update(target, self._support_rewards(tensordict), logits=ensemble, mask=valid)
        loss, diagnostics = self._cross_entropy(logits, target, valid)
        loss = self._reduce_loss(loss.sum(0), tensordict=tensordict, weights=weights)
        return loss, diagnostics

    def _critic_module(self) -> tuple[nn.Module, TensorDictBase]:
        return self.qvalue_network, self.qvalue_network_params

    def _decoded_after_vmap(self, vmapped: Callable, *in_dims) -> Callable:
        """The ensemble's vmapped critic call that TorchRL's ``_make_vmap`` built
        (``_vmap_func(qvalue_network, *in_dims)``), for a :class:`CategoricalQValueCritic`
        with only its network under ``vmap`` and the stacked logits decoded once after it:
        the same entries, without the decoder's ops each paying vmap's per-op cost (SAC and
        TD3 call the ensemble 3 times per update). Any other critic: ``vmapped`` unchanged."""
        critic = self.qvalue_network
        if not isinstance(critic, CategoricalQValueCritic):
            return vmapped
        logits = _vmap_func(
            critic,
            *in_dims,
            func="forward_logits",
            randomness=self.vmap_randomness,
            pseudo_vmap=self.deactivate_vmap,
        )

        def critic_call(tensordict: TensorDictBase, params: TensorDictBase) -> TensorDictBase:
            if not critic._splits_like_forward():  # checked per call: the critic may change
                return vmapped(tensordict, params)
            return critic.forward_value(logits(tensordict, params))

        return critic_call

    def critic_state_dict(self, member: int = 0) -> dict[str, Tensor]:
        """The trained critic's ``state_dict``: the weights of ensemble member ``member`` (the
        online network for DQN) and the support's state, copied.

        Load it into a critic built like this one (``CategoricalQValueCritic`` /
        ``CategoricalQValueActor`` on any support of the same class and ``num_bins``) with
        ``load_state_dict``: it then decodes exactly as the trained critic does. (For an
        ensemble, the loss's parameters are not the critic module's own: TorchRL's
        ``convert_to_functional`` made ``num_qvalue_nets`` new copies, so ``critic.state_dict()``
        would hold the untrained weights.)
        """
        critic, params = self._critic_module()
        if params.batch_dims:
            if not -params.batch_size[0] <= member < params.batch_size[0]:
                raise IndexError(
                    f"member must index one of the {params.batch_size[0]} critics, got {member}"
                )
            params = params[member]
        elif member != 0:
            raise IndexError(
                f"{type(self).__name__} has one critic: member must be 0, got {member}"
            )
        with params.detach().to_module(critic):
            return {k: v.clone() for k, v in critic.state_dict().items()}


class DQNTargetMixin:
    """``DQNLoss``'s TD target and ``td_error`` priority, shared by :class:`AHLGaussianDQNLoss`
    and :class:`~torchrl_ahl.baselines.MSEDQNLoss` (mix into a ``DQNLoss`` subclass)."""

    def td_target(self, td_copy: TensorDictBase) -> Tensor:
        """The TD target ``(batch,)`` of ``DQNLoss.forward`` for a shallow copy of the batch on
        which the online network has run: TorchRL's value estimator on the target network,
        with the online network's greedy next action under ``double_dqn``.

        Copied from torchrl 0.15.0, ``torchrl/objectives/dqn.py``, ``DQNLoss.forward`` (the
        ``if self.double_dqn`` block and the ``value_estimate`` call), unchanged;
        ``tests/test_parity_torchrl.py`` checks it equals ``DQNLoss``'s target.
        """
        if self.double_dqn:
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
            next_value = _select_action_value(
                self.action_space, next_action, next_pred_val, keepdim=True
            )
        else:
            next_value = None
        return self.value_estimator.value_estimate(
            td_copy, target_params=self.target_value_network_params, next_value=next_value
        ).squeeze(-1)

    def _online_values(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, Tensor, Tensor]:
        # DQNLoss.forward's first lines: the online network on a shallow copy of the batch, the
        # taken action and its value
        td_copy = tensordict.clone(False)
        with self.value_network_params.to_module(self.value_network, preserve_module_state=False):
            self.value_network(td_copy)
        action = tensordict.get(self.tensor_keys.action)
        pred_val_index = _select_action_value(
            self.action_space, action, td_copy.get(self.tensor_keys.action_value)
        )
        return td_copy, action, pred_val_index

    def _set_priority(self, tensordict: TensorDictBase, pred: Tensor, target: Tensor) -> None:
        # DQNLoss.forward's priority, with 0 where the target is not finite (a NaN priority
        # would corrupt the replay buffer's sum tree)
        with torch.no_grad():
            priority = (pred - target).pow(2)
            priority = torch.nan_to_num(priority, nan=0.0, posinf=0.0, neginf=0.0)
            priority = priority.unsqueeze(-1)
        if tensordict.device is not None:
            priority = priority.to(tensordict.device)
        tensordict.set(self.tensor_keys.priority, priority, inplace=True)


class AHLGaussianDQNLoss(_CategoricalCriticMixin, DQNTargetMixin, DQNLoss):
    """DQN with a categorical critic trained by cross-entropy (HL-Gauss, AHL-Gaussian, ...).

    Same arguments as TorchRL's :class:`~torchrl.objectives.DQNLoss` (``delay_value``,
    ``double_dqn``, ``action_space``, ``reduction``, ``use_prioritized_weights``), except
    ``loss_function`` and the deprecated ``priority_key`` (set the key with
    ``loss.set_keys(priority=...)``), plus the ``support``. The value network writes the logits
    ``(..., num_actions, num_bins)`` under ``action_value_logits`` and the decoded values under
    ``action_value`` (see :class:`~torchrl_ahl.CategoricalQValueActor`).

    The ``td_error`` priority is the squared error of the decoded chosen-action value, as in
    ``DQNLoss``. Output: ``loss`` and the diagnostics.

    Args:
        value_network: a :class:`~torchrl_ahl.CategoricalQValueActor` or equivalent.
        support: the critic's support; found in the value network when omitted.
        log_diagnostics: return the diagnostics (default ``True``; see
            :class:`DiagnosticsSwitch`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import OneHot
        >>> from torchrl.modules import MLP
        >>> from torchrl_ahl import AdaptiveSupport, AHLGaussianDQNLoss, CategoricalQValueActor
        >>> _ = torch.manual_seed(0)
        >>> support = AdaptiveSupport(-1.0, 1.0, num_bins=51)
        >>> actor = CategoricalQValueActor(
        ...     MLP(in_features=4, out_features=2 * 51, num_cells=[32]), support, OneHot(2)
        ... )
        >>> loss = AHLGaussianDQNLoss(actor, action_space="one-hot", delay_value=True)
        >>> _ = loss.make_value_estimator(gamma=0.99)
        >>> no = torch.zeros(32, 1, dtype=torch.bool)
        >>> batch = TensorDict(
        ...     observation=torch.randn(32, 4), action=OneHot(2).rand((32,)),
        ...     next=TensorDict(observation=torch.randn(32, 4), reward=torch.full((32, 1), 5.0),
        ...                     done=no, terminated=no, batch_size=[32]),
        ...     batch_size=[32],
        ... )
        >>> out = loss(batch)
        >>> out["loss"].backward()
        >>> support.num_updates.item(), out["v_max"].item() > 1.0  # one step, and wider
        (1, True)
    """

    @dataclass
    class _AcceptedKeys(DQNLoss._AcceptedKeys):
        """DQNLoss's keys plus ``action_value_logits`` (default ``"action_value_logits"``),
        where the value network writes its logits."""

        action_value_logits: NestedKey = "action_value_logits"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    _loss_keys = ("loss",)
    _logits_field = "action_value_logits"
    #: the action spaces whose chosen action has one value, hence one histogram
    ACTION_SPACES = ("one_hot", "categorical")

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
        log_diagnostics: bool = True,
    ) -> None:
        check_loss_options(type(self).__name__, {"reduction": reduction})
        super().__init__(
            value_network,
            delay_value=delay_value,
            double_dqn=double_dqn,
            action_space=action_space,
            reduction=reduction,
            use_prioritized_weights=use_prioritized_weights,
            log_diagnostics=log_diagnostics,
        )
        if self.action_space not in self.ACTION_SPACES:
            # a multi-discrete action's value is a sum of per-sub-action values, not one
            # histogram: the cross-entropy of summed logits would train another quantity
            raise ValueError(
                f"{type(self).__name__} got action_space={self.action_space!r}: a categorical "
                f"critic needs one of {self.ACTION_SPACES} (one value per chosen action)"
            )
        self._init_support(value_network, support)

    def _critic_module(self) -> tuple[nn.Module, TensorDictBase]:
        return self.value_network, self.value_network_params

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """The cross-entropy of the taken action's logits against the encoded TD target."""
        # torchrl 0.15.0 DQNLoss.forward (torchrl/objectives/dqn.py), with: the empty-batch
        # check; the support update after the target; the taken action's logits and the
        # cross-entropy against the encoded target in place of distance_loss; non-finite
        # targets masked; the diagnostics. Guarded by tests/test_parity_torchrl.py.
        check_batch(self, tensordict)
        td_copy, action, pred_val_index = self._online_values(tensordict)
        logits = _select_action_logits(self.action_space, action, self._logits(td_copy))
        target_value = self.td_target(td_copy)
        valid = loss_mask(self, tensordict, target_value)
        self.support.update(
            target_value, self._support_rewards(tensordict), logits=logits, mask=valid
        )
        self._set_priority(tensordict, pred_val_index, target_value)
        loss, diagnostics = self._cross_entropy(logits, target_value, valid)
        loss = self._reduce_loss(
            loss, tensordict=tensordict, weights=self._maybe_get_priority_weight(tensordict)
        )
        td_out = TensorDict(loss=loss, **diagnostics)
        self._clear_weakrefs(
            tensordict, td_out, "value_network_params", "target_value_network_params"
        )
        return td_out


def _select_action_logits(action_space: str, action: Tensor, logits: Tensor) -> Tensor:
    """The ``(..., num_bins)`` logits of the taken action, from ``(..., num_actions, num_bins)``
    (``_select_action_value`` for every bin)."""
    if action_space == "categorical":
        if action.ndim == logits.ndim - 2:
            action = action.unsqueeze(-1)
        index = action.unsqueeze(-1).expand(*action.shape, logits.shape[-1])
        return logits.gather(-2, index).squeeze(-2)
    return (logits * action.unsqueeze(-1).to(logits.dtype)).sum(-2)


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
        log_diagnostics: return the diagnostics (default ``True``; see
            :class:`DiagnosticsSwitch`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.data import Bounded
        >>> from torchrl.modules import MLP, ProbabilisticActor, TanhNormal
        >>> from torchrl_ahl import AHLGaussianSACLoss, CategoricalQValueCritic, FixedSupport
        >>> _ = torch.manual_seed(0)
        >>> spec = Bounded(-1.0, 1.0, (1,))
        >>> policy = TensorDictModule(
        ...     torch.nn.Sequential(MLP(in_features=3, out_features=2), NormalParamExtractor()),
        ...     in_keys=["observation"], out_keys=["loc", "scale"],
        ... )
        >>> actor = ProbabilisticActor(
        ...     policy, in_keys=["loc", "scale"], distribution_class=TanhNormal, spec=spec
        ... )
        >>> support = FixedSupport(-10.0, 10.0, num_bins=51)  # HL-Gauss
        >>> critic = CategoricalQValueCritic(MLP(in_features=3 + 1, out_features=51), support)
        >>> loss = AHLGaussianSACLoss(actor, critic, action_spec=spec)
        >>> no = torch.zeros(32, 1, dtype=torch.bool)
        >>> batch = TensorDict(
        ...     observation=torch.randn(32, 3), action=spec.rand((32,)),
        ...     next=TensorDict(observation=torch.randn(32, 3), reward=torch.randn(32, 1),
        ...                     done=no, terminated=no, batch_size=[32]),
        ...     batch_size=[32],
        ... )
        >>> out = loss(batch)
        >>> (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        >>> out["v_min"].item(), out["v_max"].item(), out["nonfinite_target_fraction"].item()
        (-10.0, 10.0, 0.0)
    """

    @dataclass
    class _AcceptedKeys(SACLoss._AcceptedKeys):
        """SACLoss's keys plus ``state_action_value_logits`` (default
        ``"state_action_value_logits"``), where the critic writes its logits."""

        state_action_value_logits: NestedKey = "state_action_value_logits"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    _loss_keys = SAC_LOSS_KEYS

    def __init__(
        self,
        actor_network: nn.Module,
        qvalue_network: nn.Module,
        *,
        support: Support | None = None,
        **kwargs,
    ) -> None:
        check_loss_options(type(self).__name__, kwargs)
        check_one_critic(type(self).__name__, qvalue_network)
        for unsupported in ("value_network", "loss_function"):
            if kwargs.get(unsupported) is not None:
                raise ValueError(
                    f"AHLGaussianSACLoss does not take {unsupported}: it implements SAC v2 "
                    "with a cross-entropy critic loss"
                )
        super().__init__(actor_network, qvalue_network, **kwargs)
        self._init_support(qvalue_network, support)
        self.__dict__["_pending_diagnostics"] = None

    def _make_vmap(self) -> None:
        super()._make_vmap()
        self._vmap_qnetworkN0 = self._decoded_after_vmap(self._vmap_qnetworkN0, (None, 0))

    def qvalue_v2_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        """Cross-entropy of each critic's logits against the encoded soft Bellman target."""
        # torchrl 0.15.0 SACLoss.qvalue_v2_loss (torchrl/objectives/sac.py), with: the support
        # update after the target and the online critics (td_error is decoded on the interval
        # the target was computed on, as in DQN and TD3); the cross-entropy in place of
        # distance_loss; non-finite targets masked. Guarded by tests/test_parity_torchrl.py.
        weights = self._maybe_get_priority_weight(tensordict)
        target_value = self._compute_target_v2(tensordict)
        tensordict_expand = self._vmap_qnetworkN0(
            tensordict.select(*self.qvalue_network.in_keys, strict=False),
            self.qvalue_network_params,
        )
        logits = self._logits(tensordict_expand)
        pred_val = tensordict_expand.get(self.tensor_keys.state_action_value).squeeze(-1)
        loss_qval, diagnostics = self._ensemble_critic_loss(
            tensordict, logits, target_value, weights
        )
        td_error = (pred_val - target_value).abs().detach().max(0)[0]
        td_error = torch.nan_to_num(td_error, nan=0.0, posinf=0.0, neginf=0.0)
        # SACLoss.forward keeps only td_error of this metadata: the rest waits for forward
        self.__dict__["_pending_diagnostics"] = diagnostics
        return loss_qval, {"td_error": td_error}

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """SACLoss's forward, plus the support diagnostics."""
        check_batch(self, tensordict)
        td_out = super().forward(tensordict)
        td_out.update(self.__dict__["_pending_diagnostics"])
        self.__dict__["_pending_diagnostics"] = None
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
        log_diagnostics: return the diagnostics (default ``True``; see
            :class:`DiagnosticsSwitch`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl.modules import MLP, Actor
        >>> from torchrl_ahl import AdaptiveSupport, AHLGaussianTD3Loss, CategoricalQValueCritic
        >>> _ = torch.manual_seed(0)
        >>> spec = Bounded(-1.0, 1.0, (1,))
        >>> actor = Actor(MLP(in_features=3, out_features=1), spec=spec)
        >>> support = AdaptiveSupport(-1.0, 1.0, num_bins=51)
        >>> critic = CategoricalQValueCritic(MLP(in_features=3 + 1, out_features=51), support)
        >>> loss = AHLGaussianTD3Loss(actor, critic, action_spec=spec)
        >>> no = torch.zeros(32, 1, dtype=torch.bool)
        >>> batch = TensorDict(
        ...     observation=torch.randn(32, 3), action=spec.rand((32,)),
        ...     next=TensorDict(observation=torch.randn(32, 3), reward=torch.randn(32, 1),
        ...                     done=no, terminated=no, batch_size=[32]),
        ...     batch_size=[32],
        ... )
        >>> target = loss.value_estimator.value_estimate(  # computing a target moves nothing
        ...     batch.clone().set(("next", "state_action_value"), torch.zeros(32, 1))
        ... )
        >>> support.num_updates.item()
        0
        >>> out = loss(batch)  # one forward, one update
        >>> support.num_updates.item(), sorted(out.keys())[:3]
        (1, ['loss_actor', 'loss_qvalue', 'next_state_value'])
    """

    @dataclass
    class _AcceptedKeys(TD3Loss._AcceptedKeys):
        """TD3Loss's keys plus ``state_action_value_logits`` (default
        ``"state_action_value_logits"``), where the critic writes its logits."""

        state_action_value_logits: NestedKey = "state_action_value_logits"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    _loss_keys = TD3_LOSS_KEYS

    def __init__(
        self,
        actor_network: nn.Module,
        qvalue_network: nn.Module,
        *,
        support: Support | None = None,
        **kwargs,
    ) -> None:
        check_loss_options(type(self).__name__, kwargs)
        check_one_critic(type(self).__name__, qvalue_network)
        if kwargs.get("loss_function") is not None:
            raise ValueError(
                "AHLGaussianTD3Loss does not take loss_function: it uses cross-entropy"
            )
        super().__init__(actor_network, qvalue_network, **kwargs)
        self._init_support(qvalue_network, support)

    def _make_vmap(self) -> None:
        super()._make_vmap()
        self._vmap_qvalue_network00 = self._decoded_after_vmap(self._vmap_qvalue_network00)

    def value_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict]:
        """Cross-entropy of each critic's logits against the encoded clipped double-Q target."""
        # torchrl 0.15.0 TD3Loss.value_loss (torchrl/objectives/td3.py), with: the support
        # update after the target; the cross-entropy of the online critics'
        # logits in place of distance_loss; non-finite targets masked (td_error 0); the
        # diagnostics in the metadata. Guarded by tests/test_parity_torchrl.py.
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
        qval_td = tensordict.select(*self.qvalue_network.in_keys, strict=False).expand(
            self.num_qvalue_nets, *tensordict.batch_size
        )
        current_td = self._vmap_qvalue_network00(qval_td, self.qvalue_network_params)
        logits = self._logits(current_td)
        current_qvalue = current_td.get(self.tensor_keys.state_action_value).squeeze(-1)
        target_value = self.value_estimator.value_estimate(tensordict).squeeze(-1)
        loss_qval, diagnostics = self._ensemble_critic_loss(
            tensordict, logits, target_value, weights
        )
        td_error = (current_qvalue - target_value).pow(2).detach()
        metadata = {
            "td_error": torch.nan_to_num(td_error, nan=0.0, posinf=0.0, neginf=0.0),
            "next_state_value": next_target_qvalue.detach(),
            "pred_value": current_qvalue.detach(),
            "target_value": target_value.detach(),
            **diagnostics,
        }
        self._clear_weakrefs(
            tensordict,
            "actor_network_params",
            "qvalue_network_params",
            "target_actor_network_params",
            "target_qvalue_network_params",
        )
        return loss_qval, metadata

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """TD3Loss's forward (whose output includes ``value_loss``'s metadata, hence the
        diagnostics), after the empty-batch check."""
        check_batch(self, tensordict)
        return super().forward(tensordict)
