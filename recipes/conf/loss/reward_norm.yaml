# Method 3 of the AHL paper: rewards normalised to [-1, 1], support +-1 / (1 - gamma).
name: reward_norm
support:
  _target_: torchrl_ahl.NormalisedRewardSupport
  v_min: -1.0
  v_max: 1.0
  num_bins: ${network.num_bins}
  sigma_ratio: 0.75
  gamma: ${optim.gamma}
  encoding: hl_gauss
  symlog: false
