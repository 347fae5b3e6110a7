# SimbaV2's reward scaling (Lee et al. 2025): HL-Gauss on the fixed support [-5, 5], rewards of
# every update divided by max(std of the running discounted return, its largest |G| / 5), so the
# values fit the support whatever the reward units (torchrl_ahl.rewards.SimbaV2RewardScaling).
# SimbaV2 uses 101 bins; the recipes keep their own bin count for comparability.
name: simba_v2
support:
  _target_: torchrl_ahl.FixedSupport
  v_min: -5.0
  v_max: 5.0
  num_bins: ${network.num_bins}
  sigma_ratio: 0.75
  encoding: hl_gauss
  symlog: false
reward_scaling:
  _target_: torchrl_ahl.rewards.SimbaV2RewardScaling
  gamma: ${optim.gamma}
  v_max: ${loss.support.v_max}
