"""torchrl_ahl: categorical value learning with an adaptive support (Adaptive HL-Gaussian).

Layers (each depends only on the ones above it):

- :mod:`torchrl_ahl.functional`: the histogram math (HL-Gauss, two-hot, decoding, projection
  error, truncated mass), pure functions on tensors;
- :mod:`torchrl_ahl.supports`: support strategies (fixed, adaptive, heuristics) behind one
  interface;
- :mod:`torchrl_ahl.modules`, :mod:`torchrl_ahl.estimators`, :mod:`torchrl_ahl.objectives`:
  categorical critics, the support-interval value estimator, and the TorchRL losses.
"""

from torchrl_ahl.estimators import (
    SupportTargetMixin,
    SupportTD0Estimator,
    SupportTD1Estimator,
    SupportTDLambdaEstimator,
    TargetRecorderMixin,
    attach_support,
    record_targets,
)
from torchrl_ahl.functional import (
    bin_centres,
    expected_value,
    hl_gauss_probs,
    projection_error,
    symexp,
    symlog,
    truncated_mass,
    two_hot_probs,
)
from torchrl_ahl.modules import (
    BinsView,
    CategoricalQValueActor,
    CategoricalQValueCritic,
    SupportDecoder,
)
from torchrl_ahl.objectives import (
    DIAGNOSTIC_KEYS,
    TARGET_KEYS,
    AHLGaussianDQNLoss,
    AHLGaussianSACLoss,
    AHLGaussianTD3Loss,
    C51DQNLoss,
    MSEDQNLoss,
    MSESACLoss,
    MSETD3Loss,
)
from torchrl_ahl.supports import (
    AdaptiveSupport,
    FixedSupport,
    IntervalSupport,
    NormalisedRewardSupport,
    RewardRangeSupport,
    RunningStatsSupport,
    Support,
    TargetScaledSupport,
)

__version__ = "0.1.0"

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
    "BinsView",
    "CategoricalQValueActor",
    "CategoricalQValueCritic",
    "SupportDecoder",
    "SupportTargetMixin",
    "SupportTD0Estimator",
    "SupportTD1Estimator",
    "SupportTDLambdaEstimator",
    "TargetRecorderMixin",
    "attach_support",
    "record_targets",
    "AdaptiveSupport",
    "FixedSupport",
    "IntervalSupport",
    "NormalisedRewardSupport",
    "RewardRangeSupport",
    "RunningStatsSupport",
    "Support",
    "TargetScaledSupport",
    "bin_centres",
    "expected_value",
    "hl_gauss_probs",
    "projection_error",
    "symexp",
    "symlog",
    "truncated_mass",
    "two_hot_probs",
]
