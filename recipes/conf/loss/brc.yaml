# BRC's return normalisation (Nauman et al. 2025, "Bigger, Regularized, Categorical"): HL-Gauss on
# the fixed support [-10, 10], rewards of every update divided by the largest discounted return of
# the finished trajectories (truncated ones bootstrapped with their mean reward / (1 - gamma)),
# plus half of SAC's entropy bonus, over 10 (torchrl_ahl.rewards.BRCReturnNormalization).
# BRC uses 101 bins; the recipes keep their own bin count, and HL-Gauss as the encoding (as
# simba_v2 does), so that only the reward normalisation differs from hl_gauss.
name: brc
support:
  _target_: torchrl_ahl.FixedSupport
  v_min: -10.0
  v_max: 10.0
  num_bins: ${network.num_bins}
  sigma_ratio: 0.75
  encoding: hl_gauss
  symlog: false
reward_scaling:
  _target_: torchrl_ahl.rewards.BRCReturnNormalization
  gamma: ${optim.gamma}
  v_max: ${loss.support.v_max}
