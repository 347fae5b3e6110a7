# Two-hot on a fixed support, in symlog space by default (DreamerV3): [-10, 10] there covers
# values up to +-22,000. loss.support.symlog=false for a linear support.
name: two_hot
support:
  _target_: torchrl_ahl.FixedSupport
  v_min: -10.0
  v_max: 10.0
  num_bins: ${network.num_bins}
  encoding: two_hot
  symlog: true
  sigma_ratio: 0.75
