# Method 2 of the AHL paper: [r_min, r_max] / (1 - gamma) from the rewards seen so far.
name: reward_range
support:
  _target_: torchrl_ahl.RewardRangeSupport
  v_min: -1.0
  v_max: 1.0
  num_bins: ${network.num_bins}
  sigma_ratio: 0.75
  gamma: ${optim.gamma}
  encoding: hl_gauss
  symlog: false
