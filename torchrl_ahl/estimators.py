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


_CLASSES: dict[type, type] = {}


def support_estimator_class(cls: type[ValueEstimatorBase]) -> type:
    """The subclass of TorchRL estimator ``cls`` that hands its targets to a support."""
    if issubclass(cls, SupportTargetMixin):
        return cls
    if cls not in _CLASSES:
        name = f"Support{cls.__name__}"
        new = type(name, (SupportTargetMixin, cls), {"__module__": __name__})
        new.__doc__ = f"{cls.__name__} that hands its Bellman targets to a support."
        setattr(sys.modules[__name__], name, new)  # picklable by name
        _CLASSES[cls] = new
    return _CLASSES[cls]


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
