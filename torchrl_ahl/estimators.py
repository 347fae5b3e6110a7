"""The support-interval value estimator: TorchRL's estimators, handing their targets to a support.

:class:`SupportTargetMixin` wraps ``value_estimate`` of any TorchRL
:class:`~torchrl.objectives.value.ValueEstimatorBase`: it computes the Bellman targets exactly as
TorchRL does (TD(0), TD(1), TD(lambda); n-step returns through ``steps_to_next_obs`` as
:class:`~torchrl.data.postprocs.MultiStep` writes them) and then calls
``support.update(targets, rewards)``, so the support adapts once per critic update, before the
targets are encoded.

The losses of :mod:`torchrl_ahl.objectives` attach their support to whatever estimator
``make_value_estimator`` builds; :class:`SupportTD0Estimator` and friends are the same classes,
for pipelines that build estimators by hand.
"""

from __future__ import annotations

import sys

from tensordict import TensorDictBase
from torch import Tensor
from torchrl.objectives.value import (
    TD0Estimator,
    TD1Estimator,
    TDLambdaEstimator,
    ValueEstimatorBase,
)

from torchrl_ahl.supports import Support

__all__ = [
    "TargetRecorderMixin",
    "record_targets",
    "SupportTargetMixin",
    "SupportTD0Estimator",
    "SupportTD1Estimator",
    "SupportTDLambdaEstimator",
    "support_estimator_class",
    "attach_support",
]


class SupportTargetMixin:
    """Hands each batch of Bellman targets (and the rewards behind them) to ``self.support``.

    The support is referenced, not registered as a submodule: it belongs to the loss.
    """

    @property
    def support(self) -> Support | None:
        """The support the targets go to (set with :func:`attach_support`)."""
        return self.__dict__.get("_support")

    def value_estimate(self, tensordict: TensorDictBase, *args, **kwargs) -> Tensor:
        target = super().value_estimate(tensordict, *args, **kwargs)
        support = self.support
        if support is None:
            raise RuntimeError(
                f"{type(self).__name__} has no support: use attach_support(estimator, support) "
                "or build it through the loss's make_value_estimator"
            )
        reward = tensordict.get(("next", self.tensor_keys.reward), None)
        support.update(target, reward)
        return target


_CLASSES: dict[tuple[type, type], type] = {}


class TargetRecorderMixin:
    """Keeps the last batch of Bellman targets, detached, as ``last_target``.

    Used by the baselines (:class:`~torchrl_ahl.MSEDQNLoss` and friends) to report the range of
    their targets like the categorical losses do; it changes nothing else.
    """

    @property
    def last_target(self) -> Tensor | None:
        """The targets of the last ``value_estimate`` call (``None`` before the first)."""
        return self.__dict__.get("_last_target")

    def value_estimate(self, tensordict: TensorDictBase, *args, **kwargs) -> Tensor:
        target = super().value_estimate(tensordict, *args, **kwargs)
        self.__dict__["_last_target"] = target.detach()
        return target


def record_targets(estimator: ValueEstimatorBase) -> ValueEstimatorBase:
    """Make ``estimator`` (any TorchRL value estimator) keep its last targets as
    ``last_target``; its class becomes a subclass that adds only that."""
    if not isinstance(estimator, ValueEstimatorBase):
        raise TypeError(
            f"estimator must be a TorchRL ValueEstimatorBase, got {type(estimator).__name__}"
        )
    estimator.__class__ = _mixed_class(
        TargetRecorderMixin, type(estimator), "Recording", "that keeps its last Bellman targets."
    )
    return estimator


def _mixed_class(mixin: type, cls: type, prefix: str, what: str) -> type:
    """``class <prefix><cls>(mixin, cls)``, made once and registered in this module by name
    (so that estimators pickle)."""
    if issubclass(cls, mixin):
        return cls
    key = (mixin, cls)
    if key not in _CLASSES:
        name = f"{prefix}{cls.__name__}"
        new = type(name, (mixin, cls), {"__module__": __name__})
        new.__doc__ = f"{cls.__name__} {what}"
        setattr(sys.modules[__name__], name, new)
        _CLASSES[key] = new
    return _CLASSES[key]


def support_estimator_class(cls: type[ValueEstimatorBase]) -> type:
    """The subclass of TorchRL estimator ``cls`` that hands its targets to a support."""
    return _mixed_class(
        SupportTargetMixin, cls, "Support", "that hands its Bellman targets to a support."
    )


def attach_support(estimator: ValueEstimatorBase, support: Support) -> ValueEstimatorBase:
    """Make ``estimator`` (any TorchRL value estimator) hand its targets to ``support``.

    The estimator keeps its state and configuration; its class becomes the matching
    :func:`support_estimator_class`, which only adds the hand-over to ``value_estimate``.
    """
    if not isinstance(estimator, ValueEstimatorBase):
        raise TypeError(
            f"estimator must be a TorchRL ValueEstimatorBase, got {type(estimator).__name__}"
        )
    if not isinstance(support, Support):
        raise TypeError(f"support must be a torchrl_ahl Support, got {type(support).__name__}")
    estimator.__class__ = support_estimator_class(type(estimator))
    # a reference, not a submodule (nn.Module.__setattr__ would register it)
    estimator.__dict__["_support"] = support
    return estimator


SupportTD0Estimator = support_estimator_class(TD0Estimator)
SupportTD1Estimator = support_estimator_class(TD1Estimator)
SupportTDLambdaEstimator = support_estimator_class(TDLambdaEstimator)
