"""torchrl_ahl: categorical value learning with an adaptive support (Adaptive HL-Gaussian).

Layers (each depends only on the ones above it):

- :mod:`torchrl_ahl.functional`: the histogram math (HL-Gauss, two-hot, decoding, projection
  error, truncated mass), pure functions on tensors;
- :mod:`torchrl_ahl.supports`: support strategies (fixed, adaptive, heuristics) behind one
  interface.
"""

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
