"""torchrl_ahl: categorical value learning with an adaptive support (Adaptive HL-Gaussian).

Layers (each depends only on the ones above it):

- :mod:`torchrl_ahl.functional`: the histogram math (HL-Gauss, two-hot, decoding, projection
  error, truncated mass), pure functions on tensors;
- :mod:`torchrl_ahl.supports`: support strategies (fixed, adaptive, heuristics) behind one
  interface;
- :mod:`torchrl_ahl.modules`, :mod:`torchrl_ahl.objectives`: categorical critics and the
  TorchRL losses;
- :mod:`torchrl_ahl.baselines`: TorchRL's MSE and C51 losses with the same diagnostics, for
  comparisons;
- :mod:`torchrl_ahl.rewards`: the other way to drop the range choice, a fixed support and the
  rewards divided by a running scale (SimbaV2's, BRC's), as TorchRL transforms.

The top level holds what a pipeline builds with: the supports, the critics, the losses and the
keys of their diagnostics. The histogram math stays under :mod:`torchrl_ahl.functional`, the
baselines under :mod:`torchrl_ahl.baselines`, the reward scalings under
:mod:`torchrl_ahl.rewards`.
"""

from torchrl_ahl.modules import (
    CategoricalQValueActor,
    CategoricalQValueCritic,
    SupportDecoder,
    break_ties,
)
from torchrl_ahl.objectives import (
    DIAGNOSTIC_KEYS,
    TARGET_KEYS,
    AHLGaussianDQNLoss,
    AHLGaussianSACLoss,
    AHLGaussianTD3Loss,
)
from torchrl_ahl.supports import (
    AdaptiveSupport,
    DySELSupport,
    FixedSupport,
    IntervalSupport,
    NormalisedRewardSupport,
    RewardRangeSupport,
    RunningStatsSupport,
    Support,
    TargetScaledSupport,
    TwoSidedAdaptiveSupport,
)

__version__ = "0.1.0"

__all__ = [
    "DIAGNOSTIC_KEYS",
    "TARGET_KEYS",
    "AHLGaussianDQNLoss",
    "AHLGaussianSACLoss",
    "AHLGaussianTD3Loss",
    "CategoricalQValueActor",
    "CategoricalQValueCritic",
    "SupportDecoder",
    "break_ties",
    "AdaptiveSupport",
    "FixedSupport",
    "IntervalSupport",
    "NormalisedRewardSupport",
    "RewardRangeSupport",
    "RunningStatsSupport",
    "Support",
    "TargetScaledSupport",
    "TwoSidedAdaptiveSupport",
    "DySELSupport",
]
